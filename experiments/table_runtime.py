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

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation import cost_model
from shapegen_jax.runs import table_runtime
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(table_runtime.TableRuntimeConfig)


def main(argv):
    del argv
    try:
        config, workspace = run_from_flags(table_runtime.TableRuntimeConfig,
                                           table_runtime.QUICK)
    except ValueError as error:  # a list flag item of the wrong type, e.g. --n_shapes=5,x
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"bad flag value: {error}") from None
    metrics = table_runtime.run(config, workspace)
    print()
    print(cost_model.runtime_table(metrics))
    print()
    print(cost_model.cost_table_text(metrics))
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
