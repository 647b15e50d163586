#!/usr/bin/env bash
# Reproduces every committed benchmark in results/ on this machine, one after another.
# Each writes results/<name>/metrics.json and config.json. One process each, except
# bench_processes, which runs generation through launch/local.sh with 1, 2 and 4: the
# vmapped fits shard their stacked axis over all local devices on their own
# (jax.sharding Mesh with a "shapes" axis), so a multi-GPU host needs nothing else.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
py=.venv/bin/python
$py experiments/fit_sdfs.py --category mug --num_shapes 6
$py experiments/fit_sdfs.py --mesh_dir ../shared/meshes/mug --up_axis y --front_axis=-z \
    --num_shapes 3 --out_dir results/fit_sdfs_shapenet_mug
$py experiments/train_library.py --category mug
$py experiments/eval_correspondence.py
$py experiments/make_demo.py --task hang_mug --num_demos 1
$py experiments/bench_generate.py
$py experiments/import_demo.py
$py experiments/train_library.py --category kettle
$py experiments/table_realism.py
$py experiments/table_ablation.py
$py experiments/table_runtime.py
$py experiments/generate.py   # generated/hang_mug_0.zarr, the README's main command
$py experiments/bench_processes.py   # after table_runtime: its T_sdf, T_wrp, T_plug
$py experiments/annotate.py --library libraries/mug --preview_shape mug_00003 \
    --preview_scale 1.2 --frame 120 --port 0 --screenshot results/browser/annotate.png
$py experiments/view.py demos/hang_mug_0 --compare generated/hang_mug_0.zarr --beside 12 \
    --frame 120 --port 0 --screenshot results/browser/view.png
$py experiments/table_main.py
$py experiments/table_sr_variance.py
# The replay filter on the policy tables' generation settings (their 5 demos per task,
# made by table_main above): results/replay_filter_<task>/.
for task in hang_mug hang_mug_hard serve_kettle pour_water; do
  $py experiments/generate.py --demo "demos/${task}_[0-4]" --num_points 1024 \
      --table_margin 0.005 --figure=false --replay_filter \
      --out generated/replay_filter_${task}.zarr --out_dir results/replay_filter_${task}
done
