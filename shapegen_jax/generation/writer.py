"""A DP3 / ManiFlow replay-buffer zarr, written one episode at a time.

Layout (zarr v2, blosc zstd compression):

    data/point_cloud  [T, N, 3] float32   base frame, metres
    data/state        [T, 10]  float32    robot state at frame t (see below)
    data/action       [T, 10]  float32    commanded pose (see below)
    meta/episode_ends [E]      int64      cumulative frame counts (DP3's ReplayBuffer)
    .zattrs           {"state_layout", "action_layout", "table_margin",
                       "episodes": [per-episode metadata]; from runs/generate.py also
                       "generation_code", a digest of the code that made the episodes}

A pose row is [x, y, z, r11, r21, r31, r12, r22, r32, width]: the end-effector position
in the base frame (metres), the first two columns of its rotation matrix (the continuous
"6D" rotation of Zhou et al. 2019: rebuild the third column by a cross product), and
the gripper width (metres). state[t] is the pose at frame t, what the observation shows;
action[t] is the pose commanded next, a_{t+1} (the last frame repeats a_{L-1}), the DP3
real-world convention. With action_is_next=False, action[t] = state[t].

Options for the tools users train with (both default to the layout above):
  state_key="agent_pos"  the state array is data/agent_pos (DemoGen's and DP3's
                         real-robot datasets read that name) instead of data/state;
  action_mode="delta"    action[t] is the change to the next pose instead of the pose:
                         [dx, dy, dz] = p_{t+1} - p_t in the base frame (metres), then the
                         6D rotation (first two columns) of R_t^T R_{t+1}, the rotation
                         change in the EE frame at t, then the width at t+1 (absolute,
                         metres); the last frame's delta is zero motion. Needs
                         action_is_next. The layout is in .zattrs "action_layout".

Memory: `add_episode` receives one episode and appends it; nothing from earlier episodes
is kept, so memory is bounded by one episode however many are written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr
from numcodecs import Blosc

from shapegen_jax.errors import GenerationError

POSE_LAYOUT = ["x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32", "gripper_width"]
POSE_DIM = len(POSE_LAYOUT)
DELTA_LAYOUT = ["dx", "dy", "dz", "dr11", "dr21", "dr31", "dr12", "dr22", "dr32",
                "gripper_width"]
STATE_KEYS = ("state", "agent_pos")
ACTION_MODES = ("absolute", "delta")


def delta_rows(poses: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The action_mode "delta" rows (module docstring) of poses [L, 4, 4], widths [L]
    -> [L, 10] float32."""
    poses = np.asarray(poses, np.float64)
    following = np.concatenate([poses[1:], poses[-1:]], 0)
    change = np.einsum("lji,ljk->lik", poses[:, :3, :3], following[:, :3, :3])
    widths = np.asarray(widths, np.float64)
    next_widths = np.concatenate([widths[1:], widths[-1:]])
    return np.concatenate([following[:, :3, 3] - poses[:, :3, 3], change[:, :, 0],
                           change[:, :, 1], next_widths[:, None]], 1).astype(np.float32)


def pose_rows(poses: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """poses [L, 4, 4], widths [L] -> [L, 10] float32 rows of POSE_LAYOUT."""
    poses = np.asarray(poses)
    rotation6d = np.concatenate([poses[:, :3, 0], poses[:, :3, 1]], axis=1)
    return np.concatenate([poses[:, :3, 3], rotation6d, np.asarray(widths)[:, None]],
                          axis=1).astype(np.float32)


def rows_to_poses(rows: np.ndarray) -> np.ndarray:
    """Inverse of `pose_rows` (without widths): [L, 10] -> [L, 4, 4], Gram-Schmidt on the
    two stored columns."""
    rows = np.asarray(rows, np.float64)
    a = rows[:, 3:6] / np.linalg.norm(rows[:, 3:6], axis=1, keepdims=True)
    b = rows[:, 6:9] - np.sum(a * rows[:, 6:9], axis=1, keepdims=True) * a
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = a, b, np.cross(a, b)
    poses[:, :3, 3] = rows[:, :3]
    return poses


class EpisodeWriter:
    """Appends episodes to a DP3/ManiFlow zarr.

        writer = EpisodeWriter("generated/hang_mug.zarr", num_points=8192)
        writer.add_episode(points [L, N, 3], actions [L, 4, 4], widths [L], metadata)
    """

    def __init__(self, path: Path | str, num_points: int, append: bool = False,
                 chunk_frames: int = 100, action_is_next: bool = True,
                 compression_level: int = 3, state_key: str = "state",
                 action_mode: str = "absolute", table_margin: float = 0.0):
        """path: the .zarr directory; append: keep the episodes already there (a partial
        last episode, from a crash, is cut off), else start a new store.
        chunk_frames: frames per zarr chunk. state_key, action_mode: module docstring.
        table_margin: the crop above the table top the clouds were sampled after
        (GenerationConfig.table_margin), recorded in .zattrs so that a policy's rollouts
        sample their frames the same way."""
        if state_key not in STATE_KEYS:
            raise GenerationError(f"state_key: '{state_key}' unknown; use "
                                  + " or ".join(STATE_KEYS))
        if action_mode not in ACTION_MODES:
            raise GenerationError(f"action_mode: '{action_mode}' unknown; use "
                                  + " or ".join(ACTION_MODES))
        if action_mode == "delta" and not action_is_next:
            raise GenerationError("action_mode delta: needs action_is_next (a change to the "
                                  "next pose)")
        self.path = Path(path)
        self.num_points = int(num_points)
        self.action_is_next = action_is_next
        self.state_key, self.action_mode = state_key, action_mode
        self.compressor = Blosc(cname="zstd", clevel=compression_level, shuffle=Blosc.SHUFFLE)
        exists = (self.path / ".zgroup").exists()
        self.root = zarr.open_group(str(self.path), mode="a" if append and exists else "w")
        if "data" not in self.root:
            data = self.root.create_group("data")
            meta = self.root.create_group("meta")
            data.zeros("point_cloud", shape=(0, self.num_points, 3),
                       chunks=(chunk_frames, self.num_points, 3), dtype="f4",
                       compressor=self.compressor)
            for key in (state_key, "action"):
                data.zeros(key, shape=(0, POSE_DIM), chunks=(max(chunk_frames, 1000), POSE_DIM),
                           dtype="f4", compressor=self.compressor)
            meta.zeros("episode_ends", shape=(0,), chunks=(1000,), dtype="i8",
                       compressor=self.compressor)
            self.root.attrs.update({
                "state_layout": POSE_LAYOUT, "state_key": state_key, "action_mode": action_mode,
                "action_layout": DELTA_LAYOUT if action_mode == "delta" else POSE_LAYOUT,
                "action_is_next": action_is_next, "table_margin": float(table_margin),
                "episodes": []})
        elif (self.root.attrs.get("state_key", "state"), self.root.attrs.get(
                "action_mode", "absolute"), float(self.root.attrs.get("table_margin", 0.0))
              ) != (state_key, action_mode, float(table_margin)):
            raise GenerationError(f"{self.path}: holds state_key/action_mode/table_margin "
                                  f"{self.root.attrs.get('state_key', 'state')}/"
                                  f"{self.root.attrs.get('action_mode', 'absolute')}/"
                                  f"{self.root.attrs.get('table_margin', 0.0)}; cannot "
                                  f"append {state_key}/{action_mode}/{table_margin}")
        self._truncate_partial()

    def _truncate_partial(self) -> None:
        ends = self.root["meta/episode_ends"][:]
        total = int(ends[-1]) if len(ends) else 0
        for key in ("point_cloud", self.state_key, "action"):
            array = self.root["data"][key]
            if array.shape[0] != total:
                array.resize((total,) + array.shape[1:])
        episodes = self.root.attrs.get("episodes", [])
        if len(episodes) != len(ends):
            self.root.attrs["episodes"] = episodes[:len(ends)]

    @property
    def num_episodes(self) -> int:
        return int(self.root["meta/episode_ends"].shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.root["data/point_cloud"].shape[0])

    def add_episode(self, points: np.ndarray, actions: np.ndarray, widths: np.ndarray,
                    metadata: dict | None = None) -> None:
        """points: [L, N, 3] float32 base frame; actions: [L, 4, 4] end-effector -> base;
        widths: [L] metres; metadata: JSON-able, stored in .zattrs["episodes"]."""
        points = np.asarray(points, np.float32)
        if points.ndim != 3 or points.shape[1:] != (self.num_points, 3):
            raise ValueError(f"points must be [L, {self.num_points}, 3], got {points.shape}")
        state = pose_rows(actions, widths)
        if self.action_mode == "delta":
            action = delta_rows(actions, widths)
        else:
            action = np.concatenate([state[1:], state[-1:]], 0) if self.action_is_next else state
        self.add_rows(points, state, action, metadata)

    def add_rows(self, points: np.ndarray, state: np.ndarray, action: np.ndarray,
                 metadata: dict | None = None) -> None:
        """Appends one episode given as stored rows: points [L, N, 3], state and action
        [L, 10] in this store's layout (another store's rows, when merging)."""
        data = self.root["data"]
        # Point clouds first, episode_ends last: a crash in between leaves frames past
        # the last end, which the next append-open cuts off.
        data["point_cloud"].append(np.asarray(points, np.float32))
        data[self.state_key].append(np.asarray(state, np.float32))
        data["action"].append(np.asarray(action, np.float32))
        episodes = list(self.root.attrs.get("episodes", []))
        episodes.append(json.loads(json.dumps(metadata or {}, default=jsonable)))
        self.root.attrs["episodes"] = episodes
        self.root["meta/episode_ends"].append(np.asarray([self.num_frames], np.int64))

    def truncate(self, num_episodes: int) -> None:
        """Keeps the first num_episodes episodes only."""
        ends = self.root["meta/episode_ends"]
        if num_episodes < ends.shape[0]:
            ends.resize((num_episodes,))
            self._truncate_partial()


def jsonable(value):
    """numpy values in episode metadata, as JSON (json.dumps' default)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)
