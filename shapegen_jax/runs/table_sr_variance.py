"""The paper's appendix Table "Analysis of SR Variance": the run behind
`experiments/table_sr_variance.py`.

    python experiments/table_sr_variance.py

hang_mug's source and +ShapeGen policies of seed `policy_seed` (the main table's: the
same data, training and folders, so a finished table_main run is reused) on
`num_instances` held-out mugs x the 5 source layouts = 10 initial configurations, each
run `repeats` times after a "full reset" with small variation: the mug's start pose
moved by up to start_shift and turned by up to start_yaw_deg (closed_loop.jittered),
and Gaussian depth noise of depth_noise on every frame. The paper finds outcomes highly
repeatable per configuration (a column is 0/5 or 5/5); the figure shows how repeatable
ours are. Writes metrics.json
(rows.<policy>.per_position = [{success, total}] per configuration, with the
configuration's shape and layout), config.json and table.png.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import jax
import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation.closed_loop import (evaluate_policy, jittered, rollout_cases,
                                                 stored_generation)
from shapegen_jax.evaluation.heldout import task_test_shapes
from shapegen_jax.policy.store import load_policy, policy_record
from shapegen_jax.runs.eval_policy import POLICY_TEST_FIRST_SEED
from shapegen_jax.runs.policy_setup import (POLICIES, QUICK_POLICY, PolicyDataConfig, task_data,
                                            trained_policies)
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.visualization.figures import plt, save_figure

TASK = "hang_mug"


@dataclasses.dataclass(frozen=True)
class TableSRVarianceConfig:
    """python experiments/table_sr_variance.py"""

    policy: PolicyDataConfig = PolicyDataConfig()  # the main table's data and training.
    policy_seed: int = 0  # which of its seeds' policies is rolled out.
    num_instances: int = 2  # held-out mugs (the main table's first ones).
    repeats: int = 5  # rollouts per initial configuration.
    start_shift: float = 0.002  # m, largest start-position change per reset (x and y).
    start_yaw_deg: float = 1.0  # largest start-yaw change per reset.
    depth_noise: float = 0.001  # m, std of the depth noise of every frame.
    test_first_seed: int = POLICY_TEST_FIRST_SEED  # held-out shapes from this seed on.
    max_steps_factor: float = 1.5  # rollout length / source demo length.
    seed: int = 0  # the resets' and the noise's randomness.
    out_dir: str = ""  # "": <workdir>/results/table_sr_variance.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("table_sr_variance")


QUICK = {"num_instances": 1, "repeats": 2, "max_steps_factor": 0.3, **QUICK_POLICY}


def variance_figure(rows: dict, path: Path, repeats: int) -> None:
    """Successes out of `repeats` per initial configuration, one bar group per row."""
    fig, ax = plt.subplots(figsize=(7.0, 3.0))
    count = len(next(iter(rows.values()))["per_position"])
    for i, (name, row) in enumerate(rows.items()):
        ax.bar(np.arange(count) + (i - 0.5) * 0.4, [p["success"] for p in row["per_position"]],
               0.38, label=name)
    ax.set_xticks(np.arange(count), [f"{p['shape']}\n{p['layout']}" for p in
                                     next(iter(rows.values()))["per_position"]], fontsize=6)
    ax.set_ylim(0, repeats + 0.3)
    ax.set_ylabel(f"successes of {repeats}")
    ax.set_title(f"{TASK}: repeated rollouts per initial configuration (full resets)",
                 fontsize=9)
    ax.legend(fontsize=7)
    save_figure(fig, path)


def run(config: TableSRVarianceConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    out = config.results_dir(workspace)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out)
    began = time.perf_counter()
    data = task_data(config.policy, workspace, TASK, progress)
    folders, _ = trained_policies(config.policy, workspace, "table_main", data, POLICIES,
                                  progress)
    shapes = task_test_shapes(TASK, config.num_instances, (1.0,), config.test_first_seed)
    cases, views = rollout_cases(TASK, data.demos, shapes, 1.0, config.max_steps_factor)
    rng = np.random.default_rng(config.seed)
    # Every configuration repeated, each repeat with its own reset: repeat-major.
    resets = [jittered(case, rng, config.start_shift, config.start_yaw_deg)
              for _ in range(config.repeats) for case in cases]
    positions = [(s.seed, d.name) for s in shapes for d in data.demos]
    rows = {}
    if config.policy_seed not in config.policy.seeds:
        raise ConfigError(f"policy_seed: {config.policy_seed} is not one of policy.seeds "
                          f"{config.policy.seeds}")
    seed = config.policy_seed
    for policy_name in POLICIES:
        folder = folders[(policy_name, seed)]
        policy, observation = load_policy(folder,
                                          inference_noise=config.policy.inference_noise)
        entry, _ = evaluate_policy(
            policy, observation, stored_generation(policy_record(folder)), resets,
            views * config.repeats, list(range(config.repeats)), [f"{s}/{d}" for s, d in positions],
            jax.random.PRNGKey(config.seed), config.depth_noise, config.policy.gripper_deadband)
        per_repeat = np.array([[r["success"] for r in entry["rollouts"][k * len(cases):
                                                                        (k + 1) * len(cases)]]
                               for k in range(config.repeats)])     # [repeats, positions]
        rows[policy_name] = {
            "per_position": [{"success": int(per_repeat[:, j].sum()), "total": config.repeats,
                              "shape": s, "layout": d}
                             for j, (s, d) in enumerate(positions)],
            "success": int(per_repeat.sum()), "total": int(per_repeat.size),
            "reasons": entry["reasons"],
            # A configuration is repeatable when all its rollouts agree.
            "repeatable_positions": int(np.sum((per_repeat.sum(0) == 0)
                                               | (per_repeat.sum(0) == config.repeats)))}
        if progress:
            print(f"{policy_name}: " + " ".join(f"{p['success']}/{p['total']}"
                                               for p in rows[policy_name]["per_position"]))
    metrics = {"task": TASK, "rows": rows, "seconds_total": time.perf_counter() - began,
               "resets": {"start_shift": config.start_shift,
                          "start_yaw_deg": config.start_yaw_deg,
                          "depth_noise": config.depth_noise}}
    variance_figure(rows, out / "table.png", config.repeats)
    save_json(metrics, out / "metrics.json")
    return metrics
