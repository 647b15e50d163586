"""Generation speed: frames of N points per second, end to end, and peak memory.

    python experiments/bench_generate.py
    python experiments/bench_generate.py --generate_demo demos/hang_mug_0 \
        --generate_library libraries/mug --num_episodes 15

Writes results/bench_generate/metrics.json: fps, seconds_per_demo (300 frames),
peak_rss_mb, device, the RSS after every episode and each sampler's time and coverage.
"""

from shapegen_jax.runs import bench_generate
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(bench_generate.BenchGenerateConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(bench_generate.BenchGenerateConfig, bench_generate.QUICK)
    metrics = bench_generate.run(config, workspace)
    print(f"fps={metrics['fps']:.1f} seconds_per_demo={metrics['seconds_per_demo']:.1f} "
          f"peak_rss_mb={metrics['peak_rss_mb']:.0f} device={metrics['device']}")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
