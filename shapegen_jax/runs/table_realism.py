"""The paper's Table "Results of data realism", replay columns, on held-out test shapes,
with the observation fidelity of ShapeGen's composites: the run behind
`experiments/table_realism.py`.

    python experiments/table_realism.py

Every task over num_demos source demos x num_test_shapes held-out test shapes x scales
(the defaults: 4 x 5 x 5 x 3 = 300 episodes per row), each trajectory replayed on the
test shape (evaluation/episodes.py) and judged by the paper's evaluation protocol
(world/predicates.py). Verdicts are cached by config, inputs and code, so
table_ablation.py reuses this run's full and source replays and a rerun only reprints.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

from shapegen_jax.evaluation import episodes as ep
from shapegen_jax.evaluation.episodes import EvalConfig
from shapegen_jax.evaluation.fidelity import FidelityMeter, summarize
from shapegen_jax.evaluation.tables import (bar_figure, check_tasks, failure_reasons, tally,
                                            text_table)
from shapegen_jax.runs.replay_setup import QUICK, task_setups
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json

__all__ = ["QUICK", "TableRealismConfig", "run"]


@dataclasses.dataclass(frozen=True)
class TableRealismConfig:
    """python experiments/table_realism.py"""

    eval: EvalConfig = EvalConfig()
    fidelity_every: int = 25  # observation fidelity on frames 0, k, 2k, ... of every episode; 0: off.
    out_dir: str = ""  # metrics.json, config.json, table.png; "": <workdir>/results/table_realism.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("table_realism")


def run(config: TableRealismConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """The realism table: ShapeGen and source replay success per task, and the
    observation fidelity of ShapeGen's composites against ground-truth renders."""
    check_tasks(config.eval.tasks)
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    cache = workspace.cache()
    began = time.perf_counter()
    records: dict[str, dict[str, list]] = {}
    fidelity_episodes, fidelity_tasks = [], {}
    for setup in task_setups(config.eval, workspace, progress):
        task = setup.task
        meter = (FidelityMeter(setup, config.fidelity_every)
                 if config.fidelity_every > 0 else None)
        records[task] = {"shapegen": ep.run_variant(config.eval, setup, "full", cache, progress,
                                                    fidelity=meter),
                         "source": ep.run_variant(config.eval, setup, "source", cache,
                                                  progress)}
        if meter is not None:
            measured = [r["fidelity"] for r in records[task]["shapegen"]]
            fidelity_episodes += measured
            fidelity_tasks[task] = summarize(measured)
    tasks = {t: {v: tally(r) for v, r in by.items()} for t, by in records.items()}
    total = {v: tally([r for by in records.values() for r in by[v]])
             for v in ("shapegen", "source")}
    fidelity = summarize(fidelity_episodes) if fidelity_episodes else {}
    metrics = {
        "tasks": tasks, "total": total,
        "success_rate": {v: total[v]["success"] / max(total[v]["total"], 1) for v in total},
        "fidelity_chamfer_mm_mean": fidelity.get("shapegen_mean"),
        "fidelity_chamfer_mm_p95": fidelity.get("shapegen_p95"),
        "source_fidelity_chamfer_mm_mean": fidelity.get("source_mean"),
        "source_fidelity_chamfer_mm_p95": fidelity.get("source_p95"),
        "fidelity_foreground_chamfer_mm_mean": fidelity.get("shapegen_foreground_mean"),
        "fidelity_foreground_chamfer_mm_p95": fidelity.get("shapegen_foreground_p95"),
        "source_fidelity_foreground_chamfer_mm_mean": fidelity.get("source_foreground_mean"),
        "fidelity_frames": fidelity.get("frames", 0),
        "fidelity_per_task": fidelity_tasks,
        "failure_reasons": {v: failure_reasons([r for by in records.values()
                                                   for r in by[v]])
                            for v in ("shapegen", "source")},
        "failures": [{k: r[k] for k in ("task", "demo", "shape", "scale", "reason")}
                     for by in records.values() for r in by["shapegen"] if not r["success"]],
        "seconds": time.perf_counter() - began,
    }
    rows = {"source": {t: tasks[t]["source"] for t in tasks},
            "ShapeGen": {t: tasks[t]["shapegen"] for t in tasks}}
    metrics["table"] = text_table(rows, list(tasks))
    metrics["figure"] = bar_figure(rows, list(tasks), out_dir / "table.png",
                                    "replay success on held-out test shapes")
    save_json(metrics, out_dir / "metrics.json")
    return metrics
