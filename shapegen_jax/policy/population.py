"""Policies trained together: each member's data prepared (normalisers, windows, action
chunks), the population fitted in one vmapped run (training/fit_policy.py), and each
member returned as a Policy ready to act.

    members = [Member(source_episodes, seed=0), Member(shapegen_episodes, seed=0)]
    policies, result = train_population(members, PolicyFitConfig(), observation)

A member's normalisers are fitted on its own training episodes (DP3's LinearNormalizer:
the state rows, and the action chunks in the fit's action frame, per slot with
`slot_limits`), so two members on
different data are two independent policies that merely share compiled steps.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import jax
import numpy as np

from shapegen_jax.errors import ConfigError, DatasetError
from shapegen_jax.policy.dataset import (POSE_ROW_WIDTH, Episodes, ObservationConfig,
                                         action_chunks, window_indices)
from shapegen_jax.policy.gripper import driven_episode_widths
from shapegen_jax.policy.inference import Policy
from shapegen_jax.policy.normalizer import LinearNormalizer
from shapegen_jax.training.fit_policy import PolicyData, PolicyFitConfig, fit_policies
from shapegen_jax.training.loop import OnChunk, TrainResult


@dataclasses.dataclass(frozen=True, eq=False)
class Member:
    """One policy of a population: its episodes (the first num_episodes train it; None:
    all) and its seed."""

    episodes: Episodes
    seed: int
    num_episodes: int | None = None

    def __post_init__(self):
        total = len(self.episodes.episode_ends)
        if self.num_episodes is not None and not 1 <= self.num_episodes <= total:
            raise ConfigError(f"num_episodes: {self.num_episodes} of {total} episodes")

    @property
    def train_ends(self) -> np.ndarray:
        """episode_ends of the training episodes."""
        return self.episodes.episode_ends[:self.num_episodes]

    @property
    def train_frames(self) -> int:
        return int(self.train_ends[-1])


def prepared(member: Member, fit: PolicyFitConfig, points_frame: str = "base"
             ) -> tuple[PolicyData, LinearNormalizer, LinearNormalizer]:
    """(the member's normalised PolicyData, its state normaliser, its action normaliser);
    points_frame: the observation's (ObservationConfig), which decides whether a scene
    shift moves the points."""
    episodes, frames, ends = member.episodes, member.train_frames, member.train_ends
    state, action = episodes.state[:frames], episodes.action[:frames]
    points = episodes.samplings[:, :frames]
    if fit.width_driver_band > 0:
        state, action = driven_rows(state, action, ends, fit)
    if fit.idle_tolerance > 0:
        keep = active_frames(state, action, ends, fit.idle_tolerance)
        state, action, points = state[keep], action[keep], points[:, keep]
        ends = np.cumsum(keep)[np.asarray(ends) - 1]
    windows = window_indices(ends, fit.horizon, fit.pad_before, fit.pad_after)
    chunks = action_chunks(action, state, windows, fit.obs_horizon, fit.action_frame)
    state_norm = LinearNormalizer.fit(state)
    action_norm = LinearNormalizer.fit(chunks, event_dims=2 if fit.slot_limits else 1)
    basis = np.zeros((3, 3 + state.shape[1]), np.float32)
    if points_frame == "base":  # gripper-frame points do not move with the scene
        basis[:, :3] = np.eye(3)
    basis[:, 3:6] = np.diag(state_norm.scale[:3])  # the pose row starts with x, y, z
    data = PolicyData(points=points, state=state_norm.normalize(state),
                      windows=windows, chunks=action_norm.normalize(chunks),
                      shift_basis=basis)
    return data, state_norm, action_norm


def driven_rows(state: np.ndarray, action: np.ndarray, episode_ends: np.ndarray,
                fit: PolicyFitConfig) -> tuple[np.ndarray, np.ndarray]:
    """State and action rows [T, 10] with their width column replaced by the widths the
    rollouts' gripper driver would execute (policy/gripper.py; a chunk's commands are
    the Tp - To + 1 rows from the current frame on): the state a rollout feeds back.
    The writer's layout: the width is the last column, action[t] is the row of t + 1."""
    if state.shape[1] != POSE_ROW_WIDTH or action.shape[1] != POSE_ROW_WIDTH:
        raise DatasetError(f"width_driver_band: needs the writer's pose rows ({POSE_ROW_WIDTH} "
                           f"columns) as state and action, got {state.shape[1]} and "
                           f"{action.shape[1]}")
    held = driven_episode_widths(state[:, -1], episode_ends, fit.width_driver_band,
                                 fit.horizon - fit.obs_horizon + 1).astype(np.float32)
    following = np.concatenate([held[1:], held[-1:]])
    last = np.zeros(len(held), bool)
    last[np.asarray(episode_ends) - 1] = True
    state, action = state.copy(), action.copy()
    state[:, -1] = held
    action[:, -1] = np.where(last, held, following)   # an episode's last row repeats itself
    return state, action


def active_frames(state: np.ndarray, action: np.ndarray, episode_ends: np.ndarray,
                  tolerance: float) -> np.ndarray:
    """Which frames to train on, [T] bool: every frame whose action row (the state row
    of the next frame, in the writer's layout) differs from its state row by more than
    `tolerance` in some column, and every episode's last frame.

    Why: the scripted experts hold still (5 frames at the start, the arm at rest while
    the fingers close, at the release, at the end), and with driven widths the closing
    itself is one step. Windows inside a hold look alike but their targets differ by
    how long the hold has lasted, so the policy learns their mean: a slow creep, which
    closed loop carries the arm on past where the demo stopped. Dropping the held
    frames joins the motion on either side, and the chain stays consistent: a kept
    frame's action is the state of the next kept frame (a dropped frame's next state
    equals its own). Real-robot pipelines drop no-op steps for the same reason."""
    keep = np.abs(action - state).max(axis=1) > tolerance
    keep[np.asarray(episode_ends) - 1] = True
    return keep


def train_population(members: Sequence[Member], fit: PolicyFitConfig,
                     observation: ObservationConfig, inference_steps: int = 2,
                     checkpoint_dir: Path | str | None = None, progress: bool = True,
                     names: list[str] | None = None, on_chunk: OnChunk | None = None
                     ) -> tuple[list[Policy], TrainResult]:
    """Trains every member at once; returns (their EMA policies, the loop's result)."""
    prepared_members = [prepared(m, fit, observation.points_frame) for m in members]
    result = fit_policies([p[0] for p in prepared_members], fit, [m.seed for m in members],
                          checkpoint_dir=checkpoint_dir, progress=progress, names=names,
                          on_chunk=on_chunk)
    policies = []
    for index, (_, state_norm, action_norm) in enumerate(prepared_members):
        ema = jax.tree_util.tree_map(lambda leaf: np.asarray(leaf[index]),
                                     result.params["ema"])
        policies.append(Policy(model=fit.model, params=ema, state_normalizer=state_norm,
                               action_normalizer=action_norm, obs_horizon=fit.obs_horizon,
                               horizon=fit.horizon, n_action_steps=fit.n_action_steps,
                               num_points=observation.num_points,
                               inference_steps=inference_steps,
                               action_frame=fit.action_frame))
    return policies, result
