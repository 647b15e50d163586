"""Closed-loop evaluation of trained policies: the run behind `experiments/eval_policy.py`.

    python experiments/eval_policy.py --policy policies/hang_mug --task hang_mug

Every seed folder under --policy (or the one given) runs on the same cell: the first
--num_test_shapes held-out shapes from --test_first_seed on that every task of the
category can do (evaluation/heldout.py; 13000 by default, apart from the replay
tables' 12000 so no policy test object is a replay test object), each at the layouts
of the task's source demos <workdir>/demos/<task>_0.. (made if missing), in lockstep
(world/rollout.py, evaluation/closed_loop.py). The verdict of each rollout is replay's.
Prints success per test object and per layout with failure reasons; writes
metrics.json, config.json, rollout.png (rollout 0's observations) and, per policy,
rollouts_<policy>.zarr: what each rollout observed, with its verdict, for
`python experiments/view.py --rollouts <out_dir>/rollouts_<policy>.zarr`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax

from shapegen_jax.errors import ConfigError, MissingInputError
from shapegen_jax.evaluation.closed_loop import (evaluate_policy, rollout_cases,
                                                 rollout_figure, stored_generation,
                                                 write_rollouts)
from shapegen_jax.evaluation.heldout import task_test_shapes
from shapegen_jax.policy.store import POLICY_FILE, load_policy, policy_record
from shapegen_jax.runs import inputs
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.world import expert as E

POLICY_TEST_FIRST_SEED = 13000


@dataclasses.dataclass(frozen=True)
class EvalPolicyConfig:
    """python experiments/eval_policy.py --policy policies/hang_mug --task hang_mug"""

    policy: str = ""  # a policy folder, or one holding seed_<s> folders; "": <workdir>/policies/<task>.
    task: str = "hang_mug"  # hang_mug | hang_mug_hard | serve_kettle | pour_water.
    num_demos: int = 5  # layouts: the source demos <task>_0 .. (recorded if missing).
    num_test_shapes: int = 4  # held-out test objects.
    test_first_seed: int = POLICY_TEST_FIRST_SEED  # held-out shapes from this seed on.
    scale: float = 1.0  # test objects' uniform scale.
    max_steps_factor: float = 1.5  # rollout length / source demo length.
    inference_steps: int = 0  # Euler steps per chunk; 0: the policy's own.
    inference_noise: float = 0.0  # scale of each chunk's starting noise (policy/inference.py); 1: as trained, 0: x0 = 0, deterministic chunks.
    seed: int = 0  # sampling noise of the policies.
    gripper_deadband: float = 0.005  # m, the gripper driver (evaluation/closed_loop.py); 0: the predicted widths as they are.
    out_dir: str = ""  # "": <workdir>/results/eval_policy_<task>.

    def policy_dir(self, workspace: Workspace) -> Path:
        return Path(self.policy) if self.policy else Path(
            workspace.root, "policies", *(("quick",) if workspace.quick else ()), self.task)

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results(
            f"eval_policy_{self.task}")


QUICK = {"num_demos": 1, "num_test_shapes": 1, "max_steps_factor": 0.3}


def policy_folders(path: Path) -> list[Path]:
    """`path` itself when it is a policy, else its seed_* policies."""
    if (path / POLICY_FILE).is_file():
        return [path]
    folders = sorted(p for p in path.glob("seed_*") if (p / POLICY_FILE).is_file())
    if not folders:
        raise MissingInputError(f"{path}: no policy (policy.json) here or in seed_*/; train "
                                "one with python experiments/train_policy.py")
    return folders


def run(config: EvalPolicyConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    if config.task not in E.TASKS:
        raise ConfigError(f"task: unknown '{config.task}'; known: " + ", ".join(E.TASKS))
    folders = policy_folders(config.policy_dir(workspace))
    shapes = task_test_shapes(config.task, config.num_test_shapes, (config.scale,),
                              config.test_first_seed)
    demos = inputs.source_demos(workspace, config.task, config.num_demos, progress=progress)
    cases, views = rollout_cases(config.task, demos, shapes, config.scale,
                                 config.max_steps_factor)
    metrics: dict = {"task": config.task, "test_shapes": [s.seed for s in shapes],
                     "layouts": [str(d) for d in demos], "policies": {}}
    out = config.results_dir(workspace)
    figure_clouds = None
    for folder in folders:
        policy, observation = load_policy(folder, config.inference_steps or None,
                                          inference_noise=config.inference_noise)
        entry, observed = evaluate_policy(
            policy, observation, stored_generation(policy_record(folder)), cases,
            views, [s.seed for s in shapes], [d.name for d in demos],
            jax.random.PRNGKey(config.seed), gripper_deadband=config.gripper_deadband)
        metrics["policies"][folder.name] = entry
        write_rollouts(out / f"rollouts_{folder.name}.zarr", observed, entry, str(folder))
        if progress:
            print(f"{folder}: {entry['success']}/{entry['total']}; per test object "
                  f"{entry['per_instance']} (of {len(demos)}), per layout {entry['per_layout']}; "
                  f"failures {entry['reasons']}; grasp against the expert's (mm): "
                  f"{entry['grasp_offset_mm']}")
        figure_clouds = figure_clouds or [cloud for cloud, _ in observed[0]]
    if figure_clouds:
        rollout_figure(figure_clouds, out / "rollout.png")
    save_json(metrics, out / "metrics.json")
    save_config(config, workspace, out)
    return metrics
