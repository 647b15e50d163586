# DP3 task config for a zarr written by experiments/generate.py (default layout).
# Copy into 3D-Diffusion-Policy/diffusion_policy_3d/config/task/ and train with
#   bash scripts/train_policy.sh dp3 shapegen_hang_mug 0000 0 0
# policy.use_pc_color must be false (the clouds are xyz only); set the point count to
# generate.py's --num_points (DP3 users train on 512-1024).
name: shapegen_hang_mug

task_name: ${name}

shape_meta: &shape_meta
  obs:
    point_cloud:
      shape: [1024, 3]        # generate.py --num_points 1024 (its default is 8192)
      type: point_cloud
    agent_pos:
      shape: [10]             # x, y, z, first two rotation columns, gripper width
      type: low_dim
  action:
    shape: [10]               # the pose row of the next frame (absolute)

env_runner: null              # the embedded world is not a DP3 env: evaluate with
                              # python experiments/eval_policy.py

dataset:
  # MetaworldDataset reads data/state (as agent_pos), data/action and
  # data/point_cloud with DP3's SequenceSampler: the layout generate.py writes.
  _target_: diffusion_policy_3d.dataset.metaworld_dataset.MetaworldDataset
  zarr_path: generated/hang_mug_0.zarr
  horizon: ${horizon}
  pad_before: ${eval:'${n_obs_steps}-1'}
  pad_after: ${eval:'${n_action_steps}-1'}
  seed: 42
  val_ratio: 0.02
  max_train_episodes: null
