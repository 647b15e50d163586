"""The paper's replay tables in the embedded world: data realism and the ablation of
system components (experiments/table_realism.py, experiments/table_ablation.py).

Both run every task over num_demos source demos x num_test_shapes held-out test shapes
x scales (the defaults: 4 x 5 x 5 x 3 = 300 episodes per variant), replay each
variant's trajectory on the test shape (episodes.py) and judge it by the paper's
evaluation protocol (predicates.py). They share one cache keyed by the EvalConfig, so
the ablation reuses the realism run's full and source replays, and a rerun only
reprints.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation import episodes as ep
from shapegen_jax.evaluation.episodes import EvalConfig
from shapegen_jax.utils.config_flags import save_json, to_dict

# --quick for both tables: one tiny demo of one mug and one kettle task (pour_water: both
# libraries and the substituted anchor), one test shape, one scale.
QUICK = {
    "eval.tasks": ("hang_mug", "pour_water"),
    "eval.quick_inputs": True,
    "eval.num_demos": 1,
    "eval.num_test_shapes": 1,
    "eval.scales": (1.0,),
}


@dataclasses.dataclass(frozen=True)
class TableRealismConfig:
    """python experiments/table_realism.py"""

    eval: EvalConfig = EvalConfig()
    fidelity_every: int = 25  # observation fidelity on frames 0, k, 2k, ... of every episode; 0: off.
    out_dir: str = "results/table_realism"  # metrics.json, config.json, table.png.


@dataclasses.dataclass(frozen=True)
class TableAblationConfig:
    """python experiments/table_ablation.py"""

    eval: EvalConfig = EvalConfig()
    variants: tuple[str, ...] = ("full", "nofwa", "nogac", "source", "uniform_scaling",
                                 "cpd", "fpfh_nn")  # rows of the table (episodes.VARIANTS).
    out_dir: str = "results/table_ablation"  # metrics.json, config.json, table.png.


def _check_tasks(tasks: Sequence[str]) -> None:
    from shapegen_jax.demo.synthetic.expert import TASKS

    if not tasks:
        raise ConfigError("eval.tasks: give at least one task")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ConfigError(f"eval.tasks: unknown {unknown}; known: " + ", ".join(TASKS))


def _table(rows: dict[str, dict[str, dict]], columns: Sequence[str]) -> str:
    """rows: name -> column -> {success, total}; a text table like the paper's."""
    head = [""] + list(columns) + ["total"]
    lines = []
    for name, cells in rows.items():
        total = {"success": sum(cells[c]["success"] for c in columns),
                 "total": sum(cells[c]["total"] for c in columns)}
        lines.append([name] + [f"{cells[c]['success']}/{cells[c]['total']}" for c in columns]
                     + [f"{total['success']}/{total['total']}"])
    widths = [max(len(str(r[i])) for r in [head] + lines) for i in range(len(head))]
    fmt = lambda r: " | ".join(str(v).rjust(w) for v, w in zip(r, widths))  # noqa: E731
    return "\n".join([fmt(head), "-+-".join("-" * w for w in widths)] + [fmt(r) for r in lines])


def _bar_figure(rows: dict[str, dict[str, dict]], columns: Sequence[str], path: Path,
                title: str) -> str:
    """Success rate per task (groups) and row (bars) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shapegen_jax.visualization.figures import save_figure

    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(columns), 3.2))
    width = 0.8 / max(len(rows), 1)
    for i, (name, cells) in enumerate(rows.items()):
        rates = [cells[c]["success"] / max(cells[c]["total"], 1) for c in columns]
        ax.bar(np.arange(len(columns)) + (i - (len(rows) - 1) / 2) * width, rates, width,
               label=name)
    ax.set_xticks(np.arange(len(columns)), columns, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("replay success")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=min(len(rows), 4), loc="upper center",
              bbox_to_anchor=(0.5, -0.12))
    return str(save_figure(fig, path))


def run_table_realism(config: TableRealismConfig, progress: bool = True) -> dict:
    """The realism table: ShapeGen and source replay success per task, and the
    observation fidelity of ShapeGen's composites against ground-truth renders."""
    from shapegen_jax.evaluation.fidelity import FidelityMeter, summarize

    _check_tasks(config.eval.tasks)
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_json(to_dict(config), out_dir / "config.json")
    began = time.perf_counter()
    records: dict[str, dict[str, list]] = {}
    fidelity_episodes, fidelity_tasks = [], {}
    for task in config.eval.tasks:
        setup = ep.prepare_task(config.eval, task, progress)
        meter = (FidelityMeter(setup, config.fidelity_every)
                 if config.fidelity_every > 0 else None)
        records[task] = {"shapegen": ep.run_variant(config.eval, setup, "full", progress,
                                                    fidelity=meter),
                         "source": ep.run_variant(config.eval, setup, "source", progress)}
        if meter is not None:
            measured = [r["fidelity"] for r in records[task]["shapegen"]]
            fidelity_episodes += measured
            fidelity_tasks[task] = summarize(measured)
    tasks = {t: {v: ep.tally(r) for v, r in by.items()} for t, by in records.items()}
    total = {v: ep.tally([r for by in records.values() for r in by[v]])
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
        "failure_reasons": {v: ep.failure_reasons([r for by in records.values()
                                                   for r in by[v]])
                            for v in ("shapegen", "source")},
        "failures": [{k: r[k] for k in ("task", "demo", "shape", "scale", "reason")}
                     for by in records.values() for r in by["shapegen"] if not r["success"]],
        "seconds": time.perf_counter() - began,
    }
    rows = {"source": {t: tasks[t]["source"] for t in tasks},
            "ShapeGen": {t: tasks[t]["shapegen"] for t in tasks}}
    metrics["table"] = _table(rows, list(tasks))
    metrics["figure"] = _bar_figure(rows, list(tasks), out_dir / "table.png",
                                    "replay success on held-out test shapes")
    save_json(metrics, out_dir / "metrics.json")
    return metrics


def run_table_ablation(config: TableAblationConfig, progress: bool = True) -> dict:
    """The ablation table: replay success of every variant, per task and in total."""
    _check_tasks(config.eval.tasks)
    unknown = [v for v in config.variants if v not in ep.VARIANTS]
    if unknown or not config.variants:
        raise ConfigError(f"variants: unknown {unknown or 'none given'}; known: "
                          + ", ".join(ep.VARIANTS))
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_json(to_dict(config), out_dir / "config.json")
    began = time.perf_counter()
    records: dict[str, dict[str, list]] = {v: {} for v in config.variants}
    for task in config.eval.tasks:
        setup = ep.prepare_task(config.eval, task, progress)
        for variant in config.variants:
            records[variant][task] = ep.run_variant(config.eval, setup, variant, progress)
    tasks = list(config.eval.tasks)
    per_task = {v: {t: ep.tally(records[v][t]) for t in tasks} for v in config.variants}
    variants = {v: ep.tally([r for t in tasks for r in records[v][t]])
                for v in config.variants}
    metrics = {
        "variants": variants, "per_task": per_task,
        "success_rate": {v: variants[v]["success"] / max(variants[v]["total"], 1)
                         for v in variants},
        "failure_reasons": {v: ep.failure_reasons([r for t in tasks for r in records[v][t]])
                            for v in config.variants},
        "seconds": time.perf_counter() - began,
    }
    metrics["table"] = _table(per_task, tasks)
    metrics["figure"] = _bar_figure(per_task, tasks, out_dir / "table.png",
                                    "ablation: replay success per variant")
    save_json(metrics, out_dir / "metrics.json")
    return metrics
