"""Generation speed: frames of N points per second, end to end, and peak memory.

    python experiments/bench_generate.py
    python experiments/bench_generate.py --generate_demo demos/hang_mug_0 \
        --generate_library libraries/mug --num_episodes 15

Writes results/bench_generate/metrics.json: fps, seconds_per_demo (300 frames),
peak_rss_mb, device, the RSS after every episode and each sampler's time and coverage.
"""

from absl import flags

from shapegen_jax.generation.bench import QUICK, BenchGenerateConfig, run_bench_generate
from shapegen_jax.utils import cli
from shapegen_jax.utils.config_flags import config_from_flags, define_experiment_flags

define_experiment_flags(BenchGenerateConfig)


def main(argv):
    del argv
    config = config_from_flags(BenchGenerateConfig, quick=QUICK)
    metrics = run_bench_generate(config, quick=flags.FLAGS.quick)
    print(f"fps={metrics['fps']:.1f} seconds_per_demo={metrics['seconds_per_demo']:.1f} "
          f"peak_rss_mb={metrics['peak_rss_mb']:.0f} device={metrics['device']}")
    print(f"wrote {config.out_dir}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
