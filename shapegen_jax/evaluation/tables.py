"""The layout of the paper's replay tables: tallies of replay records, the text table
and the bar figure (runs/table_realism.py, runs/table_ablation.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.visualization.figures import plt, save_figure
from shapegen_jax.world.expert import TASKS

def check_tasks(tasks: Sequence[str]) -> None:
    """A ConfigError unless tasks are one or more known task names."""
    if not tasks:
        raise ConfigError("eval.tasks: give at least one task")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ConfigError(f"eval.tasks: unknown {unknown}; known: " + ", ".join(TASKS))


def text_table(rows: dict[str, dict[str, dict]], columns: Sequence[str]) -> str:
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


def bar_figure(rows: dict[str, dict[str, dict]], columns: Sequence[str], path: Path,
               title: str, ylabel: str = "replay success",
               reference: dict[str, dict[str, float]] | None = None) -> str:
    """Success rate per task (groups) and row (bars) as a PNG; reference: row ->
    column -> rate drawn over the row's bars as open markers (the paper's numbers)."""
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(columns), 3.2))
    width = 0.8 / max(len(rows), 1)
    for i, (name, cells) in enumerate(rows.items()):
        rates = [cells[c]["success"] / max(cells[c]["total"], 1) for c in columns]
        x = np.arange(len(columns)) + (i - (len(rows) - 1) / 2) * width
        ax.bar(x, rates, width, label=name)
        marks = [(reference or {}).get(name, {}).get(c, np.nan) for c in columns]
        if not np.all(np.isnan(marks)):
            ax.plot(x, marks, "o", mfc="none", mec="k", label=f"{name} (paper)")
    ax.set_xticks(np.arange(len(columns)), columns, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=min(len(rows) * (2 if reference else 1), 4), loc="upper center",
              bbox_to_anchor=(0.5, -0.12))
    return str(save_figure(fig, path))


def tally(records: Sequence[dict]) -> dict:
    """{success, total} of records."""
    return {"success": int(sum(r["success"] for r in records)), "total": len(records)}


def failure_reasons(records: Sequence[dict]) -> dict:
    """reason -> count over the failed records."""
    out: dict = {}
    for r in records:
        if not r["success"]:
            out[r["reason"]] = out.get(r["reason"], 0) + 1
    return dict(sorted(out.items()))
