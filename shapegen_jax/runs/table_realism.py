"""The paper's Table "Results of data realism", replay columns, on held-out test shapes,
with the observation fidelity of ShapeGen's composites: the run behind
`experiments/table_realism.py`.

    python experiments/table_realism.py

Every task over num_demos source demos x num_test_shapes held-out test shapes x scales
(the defaults: 4 x 5 x 5 x 3 = 300 episodes per row), each trajectory replayed on the
test shape (evaluation/episodes.py) and judged by the paper's evaluation protocol
(world/predicates.py). Verdicts are cached by config, inputs and code, so
table_ablation.py reuses this run's full and source replays and a rerun only reprints.

Policy columns (the paper's: hang_mug and hang_mug_hard, source 0/5 and ShapeGen 5/5 on
the scanned mug_white). For each of `policy_tasks`, the test shape number
`policy_test_shape` stands in for the scanned object: ShapeGen generates one episode
from each source demo onto it (it is in the eval library, scale 1.0), "shapegen"
policies train on those episodes alone, and both they and table_main's "source"
policies (trained on the source demos; reused when table_main ran with the same
settings) run closed-loop on that object at the 5 source layouts
(runs/policy_setup.py). metrics.json: policy.tasks.<task>.{shapegen,source} =
{success, total, per_seed, ...} summed over seeds; policy.png.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation import episodes as ep
from shapegen_jax.evaluation.closed_loop import rollout_cases
from shapegen_jax.evaluation.episodes import EvalConfig
from shapegen_jax.evaluation.fidelity import FidelityMeter, summarize
from shapegen_jax.evaluation.tables import (bar_figure, check_tasks, failure_reasons, tally,
                                            text_table)
from shapegen_jax.generation.substitution import relative_scale_factor
from shapegen_jax.runs.policy_setup import (QUICK_POLICY, PolicyDataConfig, TaskData,
                                            evaluated_cell, generated_zarrs, task_data,
                                            trained_policies)
from shapegen_jax.runs.replay_setup import QUICK as REPLAY_QUICK, task_setups
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json

__all__ = ["QUICK", "TableRealismConfig", "run"]


@dataclasses.dataclass(frozen=True)
class TableRealismConfig:
    """python experiments/table_realism.py"""

    eval: EvalConfig = EvalConfig()
    fidelity_every: int = 25  # observation fidelity on frames 0, k, 2k, ... of every episode; 0: off.
    policy_tasks: tuple[str, ...] = ("hang_mug", "hang_mug_hard")  # policy columns (the paper's), each one of eval.tasks; none: replay only.
    policy_test_shape: int = 0  # which of the eval test shapes the policy columns generate onto and test on.
    policy: PolicyDataConfig = PolicyDataConfig()  # the policies' data, seeds and training (table_main's).
    max_steps_factor: float = 1.5  # rollout length / source demo length.
    out_dir: str = ""  # metrics.json, config.json, table.png; "": <workdir>/results/table_realism.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("table_realism")


QUICK = {**REPLAY_QUICK, **QUICK_POLICY, "policy_tasks": ("hang_mug",),
         "max_steps_factor": 0.3}
# The paper's policy columns (x/5 on the scanned mug_white).
POLICY_PAPER = {"hang_mug": {"source": 0, "shapegen": 5},
                "hang_mug_hard": {"source": 0, "shapegen": 5}}


def check_policy_columns(config: TableRealismConfig) -> None:
    """A ConfigError unless every policy task is a replay task and the test shape exists."""
    missing = [t for t in config.policy_tasks if t not in config.eval.tasks]
    if missing:
        raise ConfigError(f"policy_tasks: {missing} are not in eval.tasks "
                          f"{list(config.eval.tasks)}")
    if config.policy_tasks and not 0 <= config.policy_test_shape < config.eval.num_test_shapes:
        raise ConfigError(f"policy_test_shape: {config.policy_test_shape} is not one of the "
                          f"{config.eval.num_test_shapes} test shapes (eval.num_test_shapes)")


def policy_columns(config: TableRealismConfig, setup: ep.TaskSetup, workspace: Workspace,
                   out_dir: Path, progress: bool = True) -> dict:
    """One task's policy columns (module docstring): {"shapegen": cell, "source": cell,
    "test_shape", "scale_factor", "seconds_train", "seconds"}."""
    began = time.perf_counter()
    task = setup.task
    main = task_data(config.policy, workspace, task, progress, variants=())
    index = setup.test_indices[config.policy_test_shape]
    name = setup.library.names[index]
    generated = generated_zarrs(config.policy, workspace, main.demos, f"policy_{task}_realism",
                                progress, library=str(setup.library_dir), shapes=(name,),
                                scales=(1.0,))
    ours = TaskData(task, main.demos, {"shapegen": generated})
    folders, seconds = trained_policies(config.policy, workspace, "table_realism", ours,
                                        ("shapegen",), progress)
    found, spent = trained_policies(config.policy, workspace, "table_main", main, ("source",),
                                    progress)
    folders.update(found)
    # The object the generated episodes hold: the test shape at the factor that scale 1.0
    # gives it (its bounding-box diagonal that of the source object).
    factor = relative_scale_factor(setup.library.records[index].mesh,
                                   setup.plugged.record.mesh, 1.0)
    cases, views = rollout_cases(task, main.demos, [setup.shapes[name]], factor,
                                 config.max_steps_factor)
    label = f"{setup.shapes[name].seed}x{factor:.4f}"
    cells = {policy: evaluated_cell(folders, policy, config.policy, cases, views, [label],
                                    [d.name for d in main.demos], out_dir / "rollouts", task,
                                    progress)[0]
             for policy in ("shapegen", "source")}
    return {**cells, "test_shape": name, "scale_factor": factor,
            "seconds_train": seconds + spent, "seconds": time.perf_counter() - began}


def run(config: TableRealismConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """The realism table: ShapeGen and source replay success per task, and the
    observation fidelity of ShapeGen's composites against ground-truth renders."""
    check_tasks(config.eval.tasks)
    check_policy_columns(config)
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    cache = workspace.cache()
    began = time.perf_counter()
    records: dict[str, dict[str, list]] = {}
    fidelity_episodes, fidelity_tasks = [], {}
    policy: dict = {}
    for setup in task_setups(config.eval, workspace, progress):
        task = setup.task
        if task in config.policy_tasks:
            policy[task] = policy_columns(config, setup, workspace, out_dir, progress)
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
    if policy:
        columns = list(policy)
        policy_rows = {"source": {t: policy[t]["source"] for t in columns},
                       "ShapeGen": {t: policy[t]["shapegen"] for t in columns}}
        metrics["policy"] = {
            "tasks": policy, "paper": {t: POLICY_PAPER[t] for t in columns if t in POLICY_PAPER},
            "table": text_table(policy_rows, columns),
            "figure": bar_figure(
                policy_rows, columns, out_dir / "policy.png",
                "policies closed loop on the object generated onto", "policy success",
                {row: {t: POLICY_PAPER[t][key] / 5 for t in columns if t in POLICY_PAPER}
                 for row, key in (("source", "source"), ("ShapeGen", "shapegen"))})}
    save_json(metrics, out_dir / "metrics.json")
    return metrics
