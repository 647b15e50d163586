"""Correspondence benchmark: keypoint transfer, dense correspondence and part-label
transfer of the composite warp against uniform scaling, CPD and FPFH matching.

    python experiments/eval_correspondence.py --categories mug,kettle
    python experiments/eval_correspondence.py --quick
    python experiments/eval_correspondence.py --paper_config     # + the paper's warps

Writes metrics.json, config.json and correspondence.png to --out_dir (default
results/correspondence/) and prints the table.
"""

import os

# CPD and FPFH run small dense linear algebra on a shared 2-core CPU, where OpenBLAS's
# threads (measured: 1000x1000 solves 2.7x slower with 2 threads than 1) oversubscribe.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from shapegen_jax.runs import eval_correspondence  # noqa: E402
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags  # noqa: E402
from shapegen_jax.utils import cli  # noqa: E402

define_run_flags(eval_correspondence.CorrespondenceConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(eval_correspondence.CorrespondenceConfig,
                                       eval_correspondence.QUICK)
    metrics = eval_correspondence.run(config, workspace)
    print(eval_correspondence.format_table(metrics))
    print(f"seconds_total={metrics['seconds_total']:.1f}; wrote "
          f"{config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
