"""Generation over 1, 2 and 4 processes on this machine, and the cost model for scale.

    python experiments/bench_processes.py
    python experiments/bench_processes.py --processes 1,2 --generate_demo demos/hang_mug_0 \
        --generate_library libraries/mug

Writes results/bench_processes/metrics.json (frames/s, speed-up, wall time and merge
time per process count, whether each dataset equals the 1-process one, the cost model's
predictions of these runs and of a 1000-shape x 100-demo x 15 run on K hosts) and
processes.png. Run it on an otherwise idle machine: the processes share its cores.
"""

from shapegen_jax.runs import bench_processes
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(bench_processes.BenchProcessesConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(bench_processes.BenchProcessesConfig,
                                       bench_processes.QUICK)
    metrics = bench_processes.run(config, workspace)
    for num, entry in metrics["processes"].items():
        print(f"{num} process(es): {entry['fps']:.1f} frames/s (x{entry['speedup']:.2f}), "
              f"wall {entry['wall_s']:.0f} s, merge {entry['seconds_merge']:.1f} s, same "
              f"episodes: {entry['same_episodes_as_baseline']}")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
