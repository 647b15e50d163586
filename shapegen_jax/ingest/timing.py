"""The robot's clock against the camera's: resampling the robot log at the camera frames,
and finding the constant offset between the two clocks from the data.

Convention: `offset` is robot clock minus camera clock, so camera frame i (camera time
c_i) is matched with the log at robot time c_i + offset.

Estimation. FoundationPose tracks the grasped object in the camera frame; the robot log
gives the end effector E(t) in the base frame. While the object is carried, it moves
rigidly with the gripper: X_i = E(c_i + offset)^-1 · T_c2b · O_i is the same transform in
every carried frame. At a wrong offset, X_i drifts along the motion. So the estimate is
the offset that minimises the spread of X_i, measured on the corners of the object's
bounding box (mm, frame-independent), over the frames in which the object moves. A
coarse grid over +-max_offset is followed by a fine grid and a parabola through the
minimum, so the estimate is far finer than one frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shapegen_jax.errors import RecordingError
from shapegen_jax.geometry import transforms
from shapegen_jax.ingest.lab_layout import RobotLog

# An object corner that moves more than this per frame (over a window of +-MOTION_WINDOW
# frames) marks the frame as carried.
MOTION_PER_FRAME = 0.001  # m
MOTION_WINDOW = 2
MIN_CARRIED_FRAMES = 5

def _bracket(log: RobotLog, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices i0, i1 [...] and weights w [...] with times between log.times[i0] and
    log.times[i1]; times outside the log are clamped to its ends."""
    clamped = np.clip(times, log.times[0], log.times[-1])
    i1 = np.clip(np.searchsorted(log.times, clamped, side="right"), 1, len(log.times) - 1)
    i0 = i1 - 1
    weight = (clamped - log.times[i0]) / (log.times[i1] - log.times[i0])
    return i0, i1, weight


def resample(log: RobotLog, times: np.ndarray, clamp: bool = False
             ) -> tuple[np.ndarray, np.ndarray]:
    """The log at robot-clock `times` [...]: poses [..., 4, 4] by slerp of the rotation
    and lerp of the position, widths [...] by linear interpolation.

    clamp: hold the first and last sample outside the log; otherwise a time outside it
    is a RecordingError naming the gap."""
    times = np.asarray(times, np.float64)
    outside = (times < log.times[0] - 1e-9) | (times > log.times[-1] + 1e-9)
    if not clamp and np.any(outside):
        raise RecordingError(
            f"{log.source}: covers robot time [{log.times[0]:.3f}, {log.times[-1]:.3f}] s, "
            f"but the camera frames need [{times.min():.3f}, {times.max():.3f}] s (robot "
            "clock = camera clock + time offset): the log is too short or the offset wrong")
    i0, i1, weight = _bracket(log, times)
    poses = transforms.interpolate(log.poses[i0], log.poses[i1], weight)
    widths = (1.0 - weight) * log.widths[i0] + weight * log.widths[i1]
    return poses, widths


@dataclasses.dataclass(frozen=True)
class OffsetEstimate:
    """Attributes:
      offset: robot clock minus camera clock, seconds.
      residual_mm: RMS spread of the carried object's corners in the gripper frame at
        that offset (0 for a perfectly rigid grasp and exact clocks).
      object: the tracked object used.
      frames: number of carried frames measured.
    """

    offset: float
    residual_mm: float
    object: str
    frames: int

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def carried_frames(object_poses_base: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Indices of frames in which the object is moving. object_poses_base: [L, 4, 4];
    corners: [8, 3] in the object frame.

    Motion is the largest corner displacement across a window of 2 * MOTION_WINDOW
    frames, so that tracking noise (which does not grow with the window) stays far below
    real motion. The threshold is also at least 4x the 20th percentile: a demo holds its
    objects still for more than a fifth of its frames (the approach, at least), so that
    percentile is the noise floor."""
    points = transforms.apply_frames(object_poses_base, corners)      # [L, 8, 3]
    w = MOTION_WINDOW
    if len(points) <= 2 * w:
        return np.zeros(0, int)
    moved = np.linalg.norm(points[2 * w:] - points[:-2 * w], axis=-1).max(-1)  # [L - 2w]
    threshold = max(2 * w * MOTION_PER_FRAME, 4.0 * float(np.percentile(moved, 20)))
    return np.nonzero(moved > threshold)[0] + w


def grasp_residual_mm(log: RobotLog, frame_times: np.ndarray, object_poses_base: np.ndarray,
                      corners: np.ndarray, frames: np.ndarray, offsets: np.ndarray
                      ) -> np.ndarray:
    """RMS spread (mm) of the object's corners in the EE frame over `frames`, for each
    offset [G] -> [G]. Frames whose robot time falls outside the log are left out; an
    offset with fewer than MIN_CARRIED_FRAMES left gets inf."""
    offsets = np.asarray(offsets, np.float64)
    times = frame_times[frames][None, :] + offsets[:, None]                   # [G, F]
    inside = (times >= log.times[0]) & (times <= log.times[-1])
    ee, _ = resample(log, times, clamp=True)                                  # [G, F, 4, 4]
    relative = transforms.invert(ee) @ object_poses_base[frames][None]       # [G, F, 4, 4]
    points = np.einsum("gfij,kj->gfki", relative[..., :3, :3], corners) \
        + relative[..., None, :3, 3]                                          # [G, F, 8, 3]
    weights = inside[..., None, None].astype(np.float64)
    count = np.maximum(inside.sum(1), 1)[:, None, None, None]
    centre = (points * weights).sum(1, keepdims=True) / count
    spread = ((points - centre) ** 2).sum(-1) * inside[..., None]             # [G, F, 8]
    rms = np.sqrt(spread.sum((1, 2)) / (count[:, 0, 0, 0] * corners.shape[0]))
    return np.where(inside.sum(1) >= MIN_CARRIED_FRAMES, 1000.0 * rms, np.inf)


def estimate_offset(log: RobotLog, frame_times: np.ndarray,
                    objects: dict[str, tuple[np.ndarray, np.ndarray]],
                    max_offset: float, step: float | None = None) -> OffsetEstimate:
    """The clock offset (module docstring).

    Args:
      log: the robot log.
      frame_times: [L] camera times of the frames (s).
      objects: name -> (poses [L, 4, 4] object -> base, corners [8, 3] object frame).
      max_offset: search +-max_offset seconds.
      step: coarse grid step (s); default a quarter of the frame period.

    Raises RecordingError when no object is carried (nothing moves), since then the
    clocks cannot be compared from the data.
    """
    carried = {name: carried_frames(poses, corners) for name, (poses, corners) in objects.items()}
    name = max(carried, key=lambda n: len(carried[n]))
    frames = carried[name]
    if len(frames) < MIN_CARRIED_FRAMES:
        raise RecordingError(
            f"time_offset auto: no tracked object moves in more than {len(frames)} frames "
            f"(objects: {', '.join(objects)}), so the robot's clock cannot be matched to the "
            "camera's; pass --time_offset SECONDS")
    poses, corners = objects[name]
    period = float(np.median(np.diff(frame_times)))
    step = step or period / 4.0
    # Only offsets at which the log covers every carried frame: with fewer frames, a
    # stretch where gripper and object both stand still would fit any offset.
    lo = max(-max_offset, log.times[0] - frame_times[frames].min())
    hi = min(max_offset, log.times[-1] - frame_times[frames].max())
    if lo > hi:
        raise RecordingError(
            f"{log.source}: covers robot time [{log.times[0]:.3f}, {log.times[-1]:.3f}] s, "
            f"which holds the carried frames (camera time {frame_times[frames].min():.3f}-"
            f"{frame_times[frames].max():.3f} s) at no time offset within +-{max_offset} s")
    grid = np.arange(lo, hi + step / 2, step)
    costs = grasp_residual_mm(log, frame_times, poses, corners, frames, grid)
    best = grid[int(np.argmin(costs))]
    fine = np.clip(np.linspace(best - step, best + step, 41), lo, hi)
    fine_costs = grasp_residual_mm(log, frame_times, poses, corners, frames, fine)
    k = int(np.argmin(fine_costs))
    offset = float(fine[k])
    if 0 < k < len(fine) - 1 and np.all(np.isfinite(fine_costs[k - 1:k + 2])):
        # Parabola through the minimum and its neighbours.
        left, mid, right = fine_costs[k - 1:k + 2]
        curvature = left - 2 * mid + right
        if curvature > 0:
            offset += 0.5 * (left - right) / curvature * (fine[1] - fine[0])
    residual = float(grasp_residual_mm(log, frame_times, poses, corners, frames,
                                       np.array([offset]))[0])
    return OffsetEstimate(offset=offset, residual_mm=residual, object=name, frames=len(frames))
