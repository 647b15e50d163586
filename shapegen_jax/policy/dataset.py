"""The policy's training data: DP3/ManiFlow zarrs (generation/writer.py's layout) read
into memory, each frame's cloud cut to the policy's N_pol points once, and sequence
windows with DP3's sampler semantics as precomputed index arrays.

    episodes = load_episodes(["generated/hang_mug_0.zarr"], ObservationConfig(128))
    windows = window_indices(episodes.episode_ends, horizon=16, pad_before=1, pad_after=7)
    points = episodes.points[windows[:, :2]]        # [W, To, N_pol, 3]
    chunks = action_chunks(episodes.action, episodes.state, windows, 2, "relative")
                                                    # [W, Tp, A] targets

Observation processing (the same for training data and closed-loop rollouts):
  1. workspace crop above the table: points lower than `crop_margin` above the table top
     (z = 0 in the base frame) are dropped. About 92% of a generated frame's 8192 points
     lie within 5 mm of the table, which would leave a policy of 128 points a handful on
     the mug, gripper and rack (DP3's and ManiFlow's users crop it too);
  2. farthest-point sampling to N_pol points (generation/sampling.py; fewer points are
     padded by repeating). With `local_points` L > 0, L of them are FPS of the points
     within `local_radius` of that frame's EE position (the L nearest when none is) and
     the other N_pol - L FPS of the whole cloud: FPS spreads 128 points over the rack,
     arm and mug, so only 7-16 lie within 5 cm of the EE as it reaches the rim
     (measured on a generated hang_mug episode, frames 20-44, where the stored 1024 hold
     46-88), and the grasp height is read from those (off by default: it did not move
     the closed loop either, README).
  3. with points_frame "gripper", each cloud is translated by minus that frame's EE
     position (the state's first three columns), so the policy sees the object where
     it is relative to the fingers, whatever the layout.
Step 2 is done once per stored frame at load time and cached by content.

Sampling augmentation (`samplings` K > 1): each stored frame is cut to N_pol points K
times, with K different FPS seeds, and training draws one of them per observed frame.
A policy trained on one sampling per frame learns the frames by their sampling pattern:
measured on one hang_mug demo, 2400 steps, the open-loop error of the executed rows is
1.2 mm with the sampling it trained on and 7.9 mm (90th percentile 20 mm) when the same
stored clouds are cut with another FPS seed, as every rendered frame of a rollout is;
with 8 samplings it is 2.0 and 2.4 mm. The closed loop on the test mugs did not move
with it, so it is off by default (README, "Sampling, local points").

Sampler (DP3's SequenceSampler): an episode of L frames yields windows starting at
-pad_before .. L - horizon + pad_after (inclusive); a window's slots before the episode
repeat its first frame and slots after it its last. With To = 2 and n_action_steps = 8
DP3 sets pad_before = To - 1 and pad_after = n_action_steps - 1.

Action frames (`action_chunks`): "absolute" targets are the zarr's action rows of the
window, as DP3 and ManiFlow train; "relative" ones are those rows minus the state row
of the window's current frame (To - 1) on the position and rotation columns (the
writer's state and action rows share one layout: position, two rotation columns,
width), and the policy adds the current state back when it acts. The width stays
absolute: it is a level (open, pre-grasp, closed), and offsets from a commanded width
fed back as state would drift like a random walk. A chunk relative to where the gripper is
spans centimetres instead of the workspace, so the normaliser's [-1, 1] resolves
millimetres, and the network need not copy the state through itself to its output
(UMI's relative trajectories make the same choice). Measured: README, "Policies".
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np
import zarr

from shapegen_jax.errors import ConfigError, DatasetError
from shapegen_jax.generation import sampling
from shapegen_jax.training.fit_policy import ACTION_FRAMES
from shapegen_jax.utils.cache import ContentCache, content_key

POINTS_KEY, STATE_KEY, ACTION_KEY = "data/point_cloud", "data/state", "data/action"
AGENT_POS_KEY = "data/agent_pos"  # the state under DemoGen's name (writer's state_key)
ENDS_KEY = "meta/episode_ends"
POSE_ROW_WIDTH = 10  # writer.pose_rows: position, two rotation columns, width
# Relative chunks subtract the current position and rotation columns, not the width.
RELATIVE_COLUMNS = np.array([1.0] * 9 + [0.0], np.float32)
POINTS_FRAMES = ("base", "gripper")


@dataclasses.dataclass(frozen=True)
class ObservationConfig:
    """What the policy sees of a stored cloud."""

    num_points: int = 128  # N_pol points per frame (paper: 8192; CPU default 128).
    crop_margin: float = 0.005  # m above the table top below which points are dropped (0: no crop).
    method: str = "fps"  # downsampling to N_pol: fps | voxel_fps | random (generation/sampling.py).
    points_frame: str = "base"  # base | gripper: each cloud minus that frame's EE position (state columns 0-2).
    samplings: int = 1  # K: N_pol samplings of each stored frame (different FPS seeds), one drawn per observed frame in training.
    local_points: int = 0  # of the N_pol points, how many are FPS of the cloud near the EE (0: all FPS of the whole cloud).
    local_radius: float = 0.08  # m around the EE position from which the local_points are drawn.

    def __post_init__(self):
        if not 0 <= self.local_points <= self.num_points:
            raise ConfigError(f"local_points: {self.local_points} is not in [0, num_points = "
                              f"{self.num_points}]")
        if self.samplings < 1:
            raise ConfigError(f"samplings: must be >= 1, got {self.samplings}")
        if self.points_frame not in POINTS_FRAMES:
            raise ConfigError(f"points_frame: unknown '{self.points_frame}'; known: "
                               + ", ".join(POINTS_FRAMES))


@dataclasses.dataclass
class Episodes:
    """Frames of one or more zarrs, concatenated.

    Attributes:
      points: [T, N_pol, 3] float32, base frame (or the points_frame): the first
        sampling of each frame.
      resampled: [K - 1, T, N_pol, 3] float32, its other samplings (ObservationConfig
        .samplings; training draws from all K).
      state: [T, S] float32.
      action: [T, A] float32.
      episode_ends: [E] int64 cumulative frame counts.
      sources: the zarr of each episode.
    """

    points: np.ndarray
    state: np.ndarray
    action: np.ndarray
    episode_ends: np.ndarray
    sources: list[str]
    resampled: np.ndarray | None = None

    def __post_init__(self):
        if self.resampled is None:
            self.resampled = np.zeros((0,) + self.points.shape, np.float32)

    @property
    def samplings(self) -> np.ndarray:
        """Every sampling of every frame: [K, T, N_pol, 3] float32."""
        return np.concatenate([self.points[None], self.resampled])

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0


def read_zarr(path: str | Path, absolute_actions: bool = True
              ) -> tuple[zarr.Array, np.ndarray, np.ndarray, np.ndarray]:
    """The zarr at `path`, validated: (point_cloud array (lazy) [T, N, 3], state [T, S],
    action [T, A], episode_ends [E]). DatasetError names the file and field.
    absolute_actions: refuse a zarr of delta actions (the policy predicts poses; the
    viewer, which shows states, reads either)."""
    path = Path(path)
    if not (path / ".zgroup").is_file():
        raise DatasetError(f"{path}: not a zarr group (no .zgroup)")
    root = zarr.open_group(str(path), mode="r")
    state_key = STATE_KEY if STATE_KEY in root or AGENT_POS_KEY not in root else AGENT_POS_KEY
    for key in (POINTS_KEY, state_key, ACTION_KEY, ENDS_KEY):
        if key not in root:
            raise DatasetError(f"{path}: {key}: missing")
    if absolute_actions and root.attrs.get("action_mode", "absolute") != "absolute":
        raise DatasetError(f"{path}: action_mode {root.attrs['action_mode']}: this policy "
                           "predicts absolute poses; write the zarr with --action_mode absolute")
    points, state, action = root[POINTS_KEY], root[state_key][:], root[ACTION_KEY][:]
    ends = np.asarray(root[ENDS_KEY][:], np.int64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise DatasetError(f"{path}: {POINTS_KEY}: shape {list(points.shape)}, expected "
                           "[T, N, 3]")
    total = points.shape[0]
    for key, array in ((state_key, state), (ACTION_KEY, action)):
        if array.ndim != 2 or array.shape[0] != total:
            raise DatasetError(f"{path}: {key}: shape {list(array.shape)}, expected [{total}, D]")
        bad = ~np.isfinite(array).all(1)
        if bad.any():
            raise DatasetError(f"{path}: {key}: frame {int(np.argmax(bad))} contains NaN or inf")
    if ends.ndim != 1 or len(ends) == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise DatasetError(f"{path}: {ENDS_KEY}: must be strictly increasing positive frame "
                           f"counts, got {ends[:5].tolist()}...")
    if ends[-1] != total:
        raise DatasetError(f"{path}: {ENDS_KEY}: ends at {int(ends[-1])} frames, but "
                           f"{POINTS_KEY} has {total}")
    return points, state.astype(np.float32), action.astype(np.float32), ends


def zarr_table_margin(path: str | Path) -> float:
    """The crop above the table the zarr's clouds were sampled after (its .zattrs
    "table_margin", written by generation/writer.py; 0, the table kept, when absent)."""
    return float(zarr.open_group(str(path), mode="r").attrs.get("table_margin", 0.0))


def policy_points(clouds: np.ndarray, config: ObservationConfig, seed: int = 0,
                  ee_positions: np.ndarray | None = None) -> np.ndarray:
    """Observation processing (module docstring): clouds [T, M, 3] base frame, and with
    config.local_points the EE positions ee_positions [T, 3] -> [T, N_pol, 3] float32
    (the local points last)."""
    local = config.local_points
    if local and ee_positions is None:
        raise ConfigError("local_points: the observation needs each frame's EE position")
    out = np.empty((len(clouds), config.num_points, 3), np.float32)
    for t, cloud in enumerate(clouds):
        kept = cloud[cloud[:, 2] > config.crop_margin] if config.crop_margin > 0 else cloud
        if local < config.num_points:
            out[t, :config.num_points - local] = sampling.downsample(
                kept, config.num_points - local, config.method, seed=seed + t)
        if local:
            distance = np.linalg.norm(kept - np.asarray(ee_positions[t], np.float32), axis=1)
            near = kept[distance < config.local_radius]
            if not len(near):
                near = kept[np.argsort(distance)[:local]]
            out[t, config.num_points - local:] = sampling.downsample(
                near, local, config.method, seed=seed + t)
    return out


def in_points_frame(points: np.ndarray, ee_positions: np.ndarray,
                    config: ObservationConfig) -> np.ndarray:
    """Step 3 of the observation processing: points [T, N, 3], ee_positions [T, 3] ->
    [T, N, 3] float32."""
    if config.points_frame == "gripper":
        points = points - np.asarray(ee_positions, np.float32)[:, None, :]
    return points.astype(np.float32)


# Seeds of sampling k: frame t of the zarr uses SAMPLING_SEED_STRIDE * k + t, so the
# first sampling is the one every earlier version made.
SAMPLING_SEED_STRIDE = 1_000_003


def _processed_points(path: Path, points: zarr.Array, state: np.ndarray,
                      config: ObservationConfig, cache_dir: Path | None) -> np.ndarray:
    """[K, T, N_pol, 3] float32: the zarr's clouds after steps 1-2, K samplings."""
    def compute() -> np.ndarray:
        out = np.empty((config.samplings, points.shape[0], config.num_points, 3), np.float32)
        for i in range(0, points.shape[0], 256):
            stored = points[i:i + 256]
            for k in range(config.samplings):
                out[k, i:i + len(stored)] = policy_points(
                    stored, config, seed=SAMPLING_SEED_STRIDE * k + i,
                    ee_positions=state[i:i + len(stored), :3])
        return out

    if cache_dir is None:
        return compute()
    # Keyed by content: the states identify the episodes, the first and last clouds the
    # observations, so a regenerated zarr at the same path is processed again.
    key = content_key(config, state, points.shape, points[0], points[points.shape[0] - 1])
    entry, _ = ContentCache(cache_dir, "policy_points").file(
        key, ".npy", lambda target: np.save(target, compute()))
    return np.load(entry)


def load_episodes(paths: Sequence[str | Path], config: ObservationConfig,
                  cache_dir: Path | None = None) -> Episodes:
    """The zarrs at `paths` in memory, clouds processed to N_pol points (cached under
    cache_dir/policy_points when given). All must share state and action widths."""
    if not paths:
        raise DatasetError("policy data: no zarr given")
    parts, widths = [], None
    for path in paths:
        points, state, action, ends = read_zarr(path)
        if widths is None:
            widths = (state.shape[1], action.shape[1], Path(path))
        elif (state.shape[1], action.shape[1]) != widths[:2]:
            raise DatasetError(f"{path}: state/action widths {state.shape[1]}/{action.shape[1]} "
                               f"differ from {widths[2]}'s {widths[0]}/{widths[1]}")
        processed = _processed_points(Path(path), points, state, config, cache_dir)
        parts.append((np.stack([in_points_frame(p, state[:, :3], config) for p in processed]),
                      state, action, ends, str(path)))
    offsets = np.cumsum([0] + [len(p[1]) for p in parts])[:-1]
    samplings = np.concatenate([p[0] for p in parts], axis=1)
    return Episodes(points=samplings[0], resampled=samplings[1:],
                    state=np.concatenate([p[1] for p in parts]),
                    action=np.concatenate([p[2] for p in parts]),
                    episode_ends=np.concatenate([p[3] + o for p, o in zip(parts, offsets)]),
                    sources=[p[4] for p in parts for _ in p[3]])


def window_indices(episode_ends: np.ndarray, horizon: int, pad_before: int,
                   pad_after: int) -> np.ndarray:
    """DP3's sequence windows (module docstring) as global frame indices [W, horizon]
    int32, edge frames repeated in padded slots."""
    windows = []
    start = 0
    for end in np.asarray(episode_ends, np.int64):
        length = int(end - start)
        first = np.arange(-pad_before, length - horizon + pad_after + 1)
        if len(first):
            slots = np.clip(first[:, None] + np.arange(horizon)[None], 0, length - 1)
            windows.append(slots + start)
        start = int(end)
    if not windows:
        raise DatasetError(f"policy data: no episode is long enough for a window of "
                           f"{horizon} frames (pad {pad_before} + {pad_after})")
    return np.concatenate(windows).astype(np.int32)


def action_chunks(action: np.ndarray, state: np.ndarray, windows: np.ndarray,
                  obs_horizon: int, frame: str) -> np.ndarray:
    """The training targets of every window (module docstring): action [T, A], state
    [T, S], windows [W, Tp] -> [W, Tp, A] float32, `frame` absolute or relative (to
    the state at slot obs_horizon - 1)."""
    if frame not in ACTION_FRAMES:
        raise DatasetError(f"action_frame: unknown '{frame}'; known: " + ", ".join(ACTION_FRAMES))
    chunks = action[windows]
    if frame == "absolute":
        return chunks.astype(np.float32)
    if state.shape[1] != POSE_ROW_WIDTH or action.shape[1] != POSE_ROW_WIDTH:
        raise DatasetError(f"action_frame: relative needs the writer's pose rows ({POSE_ROW_WIDTH} "
                           f"columns) as state and action, got {state.shape[1]} and "
                           f"{action.shape[1]}; train with --fit_action_frame absolute")
    return (chunks - relative_anchor(state[windows[:, obs_horizon - 1]])[:, None]).astype(
        np.float32)


def relative_anchor(state):
    """What a relative chunk is measured from: the state rows [..., 10] with the width
    column zeroed (the width stays absolute) -> [..., 10] (numpy or jnp)."""
    return state * RELATIVE_COLUMNS
