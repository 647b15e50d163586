"""The paper's Table "Results of ShapeGen for shape generalizability", policy level: the
run behind `experiments/table_main.py`.

    python experiments/table_main.py

For each task, two kinds of policy, each with every seed (runs/policy_setup.py):
"source" trains on the 5 source demos, "shapegen" on them plus the 15 episodes
generated from each onto the default library. Each policy runs closed-loop
(world/rollout.py) on the first `num_test_shapes` held-out shapes from
eval_policy's POLICY_TEST_FIRST_SEED on (never in a library, demo or replay test),
each at the 5 source demos' layouts: x/5 per instance, a total out of 20 per seed.
Writes metrics.json (tasks.<task>.<policy> = {success, total, per_instance,
per_seed}, summed over seeds), config.json, and table.png beside the paper's numbers.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import numpy as np

from shapegen_jax.evaluation.closed_loop import rollout_cases
from shapegen_jax.evaluation.heldout import task_test_shapes
from shapegen_jax.evaluation.tables import check_tasks
from shapegen_jax.policy.store import policy_record
from shapegen_jax.runs.eval_policy import POLICY_TEST_FIRST_SEED
from shapegen_jax.runs.policy_setup import (POLICIES, QUICK_POLICY, PolicyDataConfig,
                                            evaluated_cell, task_data, trained_policies)
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.visualization.figures import plt, save_figure
from shapegen_jax.world import expert as E

# The paper's Table "Results of ShapeGen for shape generalizability" (ManiFlow, x/20).
PAPER = {"hang_mug": {"source": 1, "shapegen": 9},
         "hang_mug_hard": {"source": 1, "shapegen": 10},
         "serve_kettle": {"source": 7, "shapegen": 15},
         "pour_water": {"source": 11, "shapegen": 12}}


@dataclasses.dataclass(frozen=True)
class TableMainConfig:
    """python experiments/table_main.py"""

    tasks: tuple[str, ...] = E.TASKS  # columns of the table.
    policy: PolicyDataConfig = PolicyDataConfig()  # data, seeds and training.
    num_test_shapes: int = 4  # held-out test instances per task.
    test_first_seed: int = POLICY_TEST_FIRST_SEED  # held-out shapes from this seed on.
    max_steps_factor: float = 1.5  # rollout length / source demo length.
    out_dir: str = ""  # "": <workdir>/results/table_main.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("table_main")


QUICK = {"tasks": ("hang_mug",), "num_test_shapes": 1, "max_steps_factor": 0.3,
         **QUICK_POLICY}


def per_seed_total(cell: dict) -> int:
    """Rollouts of one seed's policy in a cell (instances x layouts)."""
    return cell["total"] // max(len(cell["per_seed"]), 1)


def table_figure(tasks, cells: dict, path: Path) -> None:
    """Success out of 20 per task: bars for the mean over seeds (the spread as an error
    bar), the paper's numbers as open markers."""
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(tasks), 3.4))
    for i, policy in enumerate(POLICIES):
        x = np.arange(len(tasks)) + (i - 0.5) * 0.38
        means = [np.mean(cells[t][policy]["per_seed"]) for t in tasks]
        spread = [np.std(cells[t][policy]["per_seed"]) for t in tasks]
        ax.bar(x, means, 0.36, yerr=spread, capsize=3, label=f"{policy} (ours)")
        paper = [PAPER.get(t, {}).get(policy, np.nan) for t in tasks]
        ax.plot(x, paper, "os"[i], mfc="none", mec="k", label=f"{policy} (paper)")
    per_cell = per_seed_total(cells[tasks[0]][POLICIES[0]])
    ax.set_xticks(np.arange(len(tasks)), tasks, fontsize=8)
    ax.set_ylim(0, per_cell + 0.5)
    ax.set_ylabel(f"successes of {per_cell}")
    ax.set_title("policy success on held-out shapes (mean over seeds)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    save_figure(fig, path)


def text_table(tasks, cells: dict) -> str:
    lines = [" | ".join(["policy"] + list(tasks))]
    for policy in POLICIES:
        row = [policy]
        for t in tasks:
            seeds = cells[t][policy]["per_seed"]
            row.append(f"{np.mean(seeds):.1f}/{per_seed_total(cells[t][policy])} (" + ", ".join(map(str, seeds)) + ")"
                       + (f" [paper {PAPER[t][policy]}]" if t in PAPER else ""))
        lines.append(" | ".join(row))
    return "\n".join(lines)


def run(config: TableMainConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    check_tasks(config.tasks)
    out = config.results_dir(workspace)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out)
    began = time.perf_counter()
    cells: dict = {}
    train_seconds: list = []
    rollout_seconds, rollouts, inference_ms = 0.0, 0, []
    for task in config.tasks:
        data = task_data(config.policy, workspace, task, progress)
        folders, _ = trained_policies(config.policy, workspace, "table_main", data, POLICIES,
                                      progress)
        train_seconds.extend(policy_record(f).get("seconds_train") for f in folders.values())
        shapes = task_test_shapes(task, config.num_test_shapes, (1.0,), config.test_first_seed)
        cases, views = rollout_cases(task, data.demos, shapes, 1.0, config.max_steps_factor)
        cells[task] = {}
        for policy in POLICIES:
            cell, entries = evaluated_cell(folders, policy, config.policy, cases, views,
                                           [s.seed for s in shapes],
                                           [d.name for d in data.demos], out / "rollouts",
                                           task, progress)
            cells[task][policy] = {**cell, "test_shapes": [s.seed for s in shapes]}
            rollout_seconds += sum(e["seconds"] for e in entries)
            rollouts += sum(e["total"] for e in entries)
            inference_ms.extend(e["inference_ms_per_chunk"] for e in entries)
    metrics = {"tasks": cells, "paper": {t: PAPER[t] for t in config.tasks if t in PAPER},
               "seconds_total": time.perf_counter() - began,
               # From the policies' records, so a resumed run reports the training it used.
               "seconds_train_per_policy": float(np.mean(train_seconds))
               if train_seconds and None not in train_seconds else None,
               "rollouts_per_second": rollouts / rollout_seconds if rollout_seconds else None,
               "inference_ms_per_chunk": float(np.median(inference_ms)) if inference_ms
               else None}
    metrics["table"] = text_table(list(config.tasks), cells)
    table_figure(list(config.tasks), cells, out / "table.png")
    save_json(metrics, out / "metrics.json")
    return metrics
