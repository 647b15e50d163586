"""The paper's Table "Ablation on system components", at replay level, for all four
tasks, with the correspondence baselines dropped in for the warp: the run behind
`experiments/table_ablation.py`.

    python experiments/table_ablation.py

The same episodes as table_realism.py, one row per variant (evaluation/episodes.py
VARIANTS); the full and source rows come from the realism run's cached replays.

Policy rows (the paper's ablation is policy-level: w/o f.w.a. 0/20, w/o g.a.c. 4/20,
full 9/20 on hang_mug): for each of `policy_tasks`, policies trained on the source
demos plus episodes generated with each variant (runs/policy_setup.py; "full" and
"source" are table_main.py's policies, reused when it has run with the same settings),
each run closed-loop on table_main's cell (4 held-out instances x the 5 source
layouts). metrics.json: policy.variants.<name> = {success, total, per_seed} summed over
tasks and seeds, policy.per_task.<task>.<name> likewise.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation import episodes as ep
from shapegen_jax.evaluation.closed_loop import rollout_cases
from shapegen_jax.evaluation.episodes import EvalConfig
from shapegen_jax.evaluation.heldout import task_test_shapes
from shapegen_jax.evaluation.tables import (bar_figure, check_tasks, failure_reasons, tally,
                                            text_table)
from shapegen_jax.runs.eval_policy import POLICY_TEST_FIRST_SEED
from shapegen_jax.runs.policy_setup import (GENERATED, POLICIES, QUICK_POLICY,
                                            PolicyDataConfig, evaluated_cell, task_data,
                                            trained_policies)
from shapegen_jax.runs.replay_setup import QUICK as REPLAY_QUICK, task_setups
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json

__all__ = ["QUICK", "TableAblationConfig", "run"]

# Policy rows: the table's row name -> the policy (policy_setup) trained for it.
POLICY_ROWS = {"full": "shapegen", "nofwa": "nofwa", "nogac": "nogac", "source": "source"}


@dataclasses.dataclass(frozen=True)
class TableAblationConfig:
    """python experiments/table_ablation.py"""

    eval: EvalConfig = EvalConfig()
    variants: tuple[str, ...] = ("full", "nofwa", "nogac", "source", "uniform_scaling",
                                 "cpd", "fpfh_nn")  # rows of the table (episodes.VARIANTS).
    policy_rows: tuple[str, ...] = ("full", "nofwa", "nogac", "source")  # policy-level rows (POLICY_ROWS); none: replay only.
    policy_tasks: tuple[str, ...] = ("hang_mug",)  # tasks of the policy rows.
    policy: PolicyDataConfig = PolicyDataConfig()  # the policies' data, seeds and training (table_main's).
    policy_test_shapes: int = 4  # held-out test instances per task (table_main's cell).
    policy_test_first_seed: int = POLICY_TEST_FIRST_SEED  # held-out shapes from this seed on.
    max_steps_factor: float = 1.5  # rollout length / source demo length.
    out_dir: str = ""  # metrics.json, config.json, table.png; "": <workdir>/results/table_ablation.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("table_ablation")


QUICK = {**REPLAY_QUICK, **QUICK_POLICY, "policy_test_shapes": 1, "max_steps_factor": 0.3}


def policy_rows(config: TableAblationConfig, workspace: Workspace, out_dir: Path,
                progress: bool = True) -> dict:
    """The policy rows (module docstring): {"variants": {row: cell}, "per_task": {task:
    {row: cell}}, "seconds_train": training seconds this run spent}."""
    unknown = [r for r in config.policy_rows if r not in POLICY_ROWS]
    if unknown:
        raise ConfigError(f"policy_rows: unknown {unknown}; known: " + ", ".join(POLICY_ROWS))
    check_tasks(config.policy_tasks)
    names = [POLICY_ROWS[r] for r in config.policy_rows]
    per_task, seconds = {}, 0.0
    for task in config.policy_tasks:
        data = task_data(config.policy, workspace, task, progress,
                         [n for n in GENERATED if n in names])
        folders = {}
        for table, group in (("table_main", [n for n in POLICIES if n in names]),
                             ("table_ablation", [n for n in names if n not in POLICIES])):
            if group:
                found, spent = trained_policies(config.policy, workspace, table, data, group,
                                                progress)
                folders.update(found)
                seconds += spent
        shapes = task_test_shapes(task, config.policy_test_shapes, (1.0,),
                                  config.policy_test_first_seed)
        cases, views = rollout_cases(task, data.demos, shapes, 1.0, config.max_steps_factor)
        per_task[task] = {}
        for row, name in zip(config.policy_rows, names):
            per_task[task][row], _ = evaluated_cell(
                folders, name, config.policy, cases, views, [s.seed for s in shapes],
                [d.name for d in data.demos], out_dir / "rollouts", task, progress)
    rows = {row: {"success": sum(per_task[t][row]["success"] for t in per_task),
                  "total": sum(per_task[t][row]["total"] for t in per_task),
                  "per_seed": [sum(v) for v in zip(*(per_task[t][row]["per_seed"]
                                                     for t in per_task))]}
            for row in config.policy_rows}
    return {"variants": rows, "per_task": per_task, "seconds_train": seconds}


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
    }
    if config.policy_rows:
        metrics["policy"] = policy_rows(config, workspace, out_dir, progress)
    metrics["seconds"] = time.perf_counter() - began
    metrics["table"] = text_table(per_task, tasks)
    metrics["figure"] = bar_figure(per_task, tasks, out_dir / "table.png",
                                    "ablation: replay success per variant")
    save_json(metrics, out_dir / "metrics.json")
    return metrics
