"""The paper's Table "Ablation on system components", at replay level, for all four
tasks, with the correspondence baselines dropped in for the warp: the run behind
`experiments/table_ablation.py`.

    python experiments/table_ablation.py

The same episodes as table_realism.py, one row per variant (evaluation/episodes.py
VARIANTS); the full and source rows come from the realism run's cached replays.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation import episodes as ep
from shapegen_jax.evaluation.episodes import EvalConfig
from shapegen_jax.evaluation.tables import (bar_figure, check_tasks, failure_reasons, tally,
                                            text_table)
from shapegen_jax.runs.replay_setup import QUICK, task_setups
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json

__all__ = ["QUICK", "TableAblationConfig", "run"]


@dataclasses.dataclass(frozen=True)
class TableAblationConfig:
    """python experiments/table_ablation.py"""

    eval: EvalConfig = EvalConfig()
    variants: tuple[str, ...] = ("full", "nofwa", "nogac", "source", "uniform_scaling",
                                 "cpd", "fpfh_nn")  # rows of the table (episodes.VARIANTS).
    out_dir: str = ""  # metrics.json, config.json, table.png; "": <workdir>/results/table_ablation.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("table_ablation")


def run(config: TableAblationConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """The ablation table: replay success of every variant, per task and in total."""
    check_tasks(config.eval.tasks)
    unknown = [v for v in config.variants if v not in ep.VARIANTS]
    if unknown or not config.variants:
        raise ConfigError(f"variants: unknown {unknown or 'none given'}; known: "
                          + ", ".join(ep.VARIANTS))
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    began = time.perf_counter()
    records: dict[str, dict[str, list]] = {v: {} for v in config.variants}
    for setup in task_setups(config.eval, workspace, progress):
        for variant in config.variants:
            records[variant][setup.task] = ep.run_variant(config.eval, setup, variant,
                                                          workspace.cache(), progress)
    tasks = list(config.eval.tasks)
    per_task = {v: {t: tally(records[v][t]) for t in tasks} for v in config.variants}
    variants = {v: tally([r for t in tasks for r in records[v][t]])
                for v in config.variants}
    metrics = {
        "variants": variants, "per_task": per_task,
        "success_rate": {v: variants[v]["success"] / max(variants[v]["total"], 1)
                         for v in variants},
        "failure_reasons": {v: failure_reasons([r for t in tasks for r in records[v][t]])
                            for v in config.variants},
        "seconds": time.perf_counter() - began,
    }
    metrics["table"] = text_table(per_task, tasks)
    metrics["figure"] = bar_figure(per_task, tasks, out_dir / "table.png",
                                    "ablation: replay success per variant")
    save_json(metrics, out_dir / "metrics.json")
    return metrics
