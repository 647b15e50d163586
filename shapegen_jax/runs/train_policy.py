"""Trains flow policies on DP3/ManiFlow zarrs: the run behind `experiments/train_policy.py`.

    python experiments/train_policy.py --data generated/hang_mug_0.zarr,... \
        --out policies/hang_mug_shapegen --seeds 0,1

All seeds train at once as one vmapped population (training/fit_policy.py), each with
its own init and batches. The last episode of the data is held out (when there are at
least two) and each policy's mean EE position error on it, over the executed steps of
every window, is reported. Each seed's policy goes to <out>/seed_<s>
(policy/store.py). Without --data, the workspace's generated zarr of --task is used,
generated first (runs/generate.py) when missing.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import jax
import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.policy.dataset import (ObservationConfig, load_episodes, read_zarr,
                                         window_indices, zarr_table_margin)
from shapegen_jax.policy.inference import Policy, predict_chunks
from shapegen_jax.policy.population import Member, train_population
from shapegen_jax.policy.store import save_policy
from shapegen_jax.runs import generate
from shapegen_jax.runs.workspace import Workspace, quick_config, save_config
from shapegen_jax.training.fit_policy import PolicyFitConfig
from shapegen_jax.utils.config_flags import save_json


@dataclasses.dataclass(frozen=True)
class TrainPolicyConfig:
    """python experiments/train_policy.py --data generated/hang_mug_0.zarr --out policies/x"""

    data: tuple[str, ...] = ()  # zarrs to train on; (): <workdir>/generated/<task>_0.zarr (generated if missing).
    task: str = "hang_mug"  # the built-in task whose generated zarr is the default data.
    out: str = ""  # policy folder (one seed_<s> per seed); "": <workdir>/policies/<task>.
    out_dir: str = ""  # metrics, config; "": <workdir>/results/train_policy_<out name>.
    seeds: tuple[int, ...] = (0,)  # one policy per seed, trained as one population.
    holdout: bool = True  # hold out the last episode for the position-error report (needs >= 2).
    observation: ObservationConfig = ObservationConfig()  # what the policy sees.
    fit: PolicyFitConfig = PolicyFitConfig()  # training.
    inference_steps: int = 2  # Euler steps per chunk at evaluation (10: ManiFlow's configs).

    def policy_dir(self, workspace: Workspace) -> Path:
        return Path(self.out) if self.out else Path(workspace.root, "policies",
                                                     *(("quick",) if workspace.quick else ()),
                                                     self.task)

    def results_dir(self, workspace: Workspace) -> Path:
        return (Path(self.out_dir) if self.out_dir
                else workspace.results(f"train_policy_{self.policy_dir(workspace).name}"))


QUICK = {"fit.steps": 40, "fit.steps_per_call": 20, "fit.batch_size": 8,
         "fit.warmup_steps": 5, "fit.model.width": 32, "fit.model.depth": 1,
         "fit.model.heads": 2, "fit.model.state_width": 16, "observation.num_points": 32}


def default_data(config: TrainPolicyConfig, workspace: Workspace) -> list[Path]:
    """config.data, or the workspace's generated zarr of config.task (made if missing)."""
    if config.data:
        return [Path(p) for p in config.data]
    path = workspace.generated(f"{config.task}_0")
    if not (path / ".zgroup").is_file():
        print(f"no {path}: generating it (python experiments/generate.py --task {config.task}"
              f"{' --quick' if workspace.quick else ''})")
        gen = generate.GenerateConfig(task=config.task)
        if workspace.quick:
            gen = quick_config(gen, generate.QUICK)
        generate.run(gen, workspace)
    return [path]


def heldout_position_error(policy: Policy, episodes, windows, key) -> float:
    """Mean distance (m) between predicted and recorded EE positions over the executed
    steps To-1 .. To-2+n_action_steps of every window in `windows` [W, Tp]."""
    To = policy.obs_horizon
    obs = windows[:, :To]
    predicted = np.asarray(predict_chunks(policy, episodes.points[obs], episodes.state[obs],
                                          key))
    executed = slice(To - 1, To - 1 + policy.n_action_steps)
    recorded = episodes.action[windows][:, executed, :3]
    return float(np.linalg.norm(predicted[:, executed, :3] - recorded, axis=-1).mean())


def run(config: TrainPolicyConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Trains len(config.seeds) policies; returns metrics."""
    if not config.seeds:
        raise ConfigError("seeds: at least one")
    paths = default_data(config, workspace)
    episodes = load_episodes(paths, config.observation, cache_dir=workspace.cache())
    # The zarr's own point count: rollouts sample rendered frames to it first, as the
    # writer did, before the policy's processing.
    stored_points = int(read_zarr(paths[0])[0].shape[1])
    fit = config.fit
    ends = episodes.episode_ends
    split = len(ends) - 1 if config.holdout and len(ends) >= 2 else len(ends)
    members = [Member(episodes, seed, split) for seed in config.seeds]
    out = config.policy_dir(workspace)
    start = time.perf_counter()
    policies, result = train_population(
        members, fit, config.observation, config.inference_steps,
        checkpoint_dir=out.with_name(out.name + ".ckpt") if fit.checkpoint_every else None,
        progress=progress, names=[f"seed {s}" for s in config.seeds])
    seconds = time.perf_counter() - start
    train_frames = members[0].train_frames
    windows = window_indices(ends[:split], fit.horizon, fit.pad_before, fit.pad_after)
    heldout = None
    if split < len(ends):
        heldout = window_indices(ends[split:] - train_frames, fit.horizon, fit.pad_before,
                                 fit.pad_after) + train_frames
    metrics = {"data": [str(p) for p in paths], "frames": int(ends[-1]),
               "train_frames": train_frames, "windows": int(len(windows)),
               "heldout_windows": 0 if heldout is None else int(len(heldout)),
               "seconds_train": seconds, "steps": fit.steps,
               "seconds_per_step": seconds / max(fit.steps, 1),
               "num_params": int(sum(np.prod(leaf.shape[1:]) for leaf in
                                     jax.tree_util.tree_leaves(result.params["ema"]))),
               "policies": {}}
    for p, (seed, policy) in enumerate(zip(config.seeds, policies)):
        entry = {"flow_loss": float(result.terms[p, -1, 0]),
                 "consistency_loss": float(result.terms[p, -1, 1])}
        if heldout is not None:
            entry["heldout_position_error_mm"] = 1e3 * heldout_position_error(
                policy, episodes, heldout, jax.random.PRNGKey(seed))
        folder = save_policy(out / f"seed_{seed}", policy, config.observation,
                             episodes.state.shape[1], seed, [str(p) for p in paths],
                             {"fit": dataclasses.asdict(fit), "stored_points": stored_points,
                              "table_margin": zarr_table_margin(paths[0])})
        entry["folder"] = str(folder)
        metrics["policies"][str(seed)] = entry
    results = config.results_dir(workspace)
    save_json(metrics, results / "metrics.json")
    save_config(config, workspace, results)
    return metrics
