"""The paper's Table "System runtime analysis" and its cost model, measured here.

    python experiments/table_runtime.py
    python experiments/table_runtime.py --reuse library,generate   # committed numbers

Builds the default library fresh (T_sdf per shape, T_wrp per warp, vmapped as
train_library does), plugs the demo's object (T_wrp(plug)) and times generation of
300-frame demos (T_gen, bench_generate's routine); then evaluates the paper's
T(N_shape, N_demo) against teleoperation T' and the break-even N_shape, with our times and
the paper's RTX A6000 ones. Writes metrics.json, config.json, costs.png and
bench_generate/ into --out_dir.
"""

from absl import flags

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation.runtime import (QUICK, TableRuntimeConfig, cost_table_text,
                                             run_table_runtime, runtime_table)
from shapegen_jax.utils import cli
from shapegen_jax.utils.config_flags import config_from_flags, define_experiment_flags

define_experiment_flags(TableRuntimeConfig)


def main(argv):
    del argv
    try:
        config = config_from_flags(TableRuntimeConfig, quick=QUICK)
    except ValueError as error:  # a list flag item of the wrong type, e.g. --n_shapes=5,x
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"bad flag value: {error}") from None
    metrics = run_table_runtime(config, quick=flags.FLAGS.quick)
    print()
    print(runtime_table(metrics))
    print()
    print(cost_table_text(metrics))
    print(f"wrote {config.out_dir}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
