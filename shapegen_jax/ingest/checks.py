"""The checks a user needs before trusting an imported recording. Each measures one
number per frame, summarises it, and compares it with a bound, so the import report can
say what was seen and the importer can stop with a message that names the likely cause.

  pose jumps       tracked object poses that move more between frames than an object
                   can (a FoundationPose re-initialisation, a dropped frame);
  mask overlap     IoU of the SAM2 mask with the scanned mesh rendered at the tracked
                   pose: a wrong object, wrong intrinsics or wrong mesh units;
  depth agreement  observed depth against the rendered mesh depth on the pixels both
                   cover: a wrong depth scale, or poses in the wrong units;
  hand-eye         distance from the logged end effector to the nearest observed
                   robot point (depth off the empty workspace, outside every object
                   mask): a wrong hand-eye transform, quaternion order or robot units;
  time alignment   the carried object's spread in the gripper frame (timing.py): a
                   wrong clock offset or quaternion order.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from shapegen_jax.geometry import transforms
from shapegen_jax.geometry.raycast import ObjectRenderer, pixel_rays

# Depth that differs from the empty workspace by more than this is foreground.
FOREGROUND_DEPTH = 0.01  # m


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Bounds of the import checks (each a flag of import_demo.py)."""

    max_speed: float = 1.5  # m/s: a tracked object faster than this between frames is a jump.
    max_angular_speed: float = 720.0  # deg/s: the same for rotation (a tracker flip is 90-180 deg in one frame).
    min_mask_iou: float = 0.5  # median IoU of mask and rendered mesh over the frames.
    max_depth_error: float = 0.01  # m: median |observed - rendered depth| on the object.
    max_handeye_distance: float = 0.05  # m: median distance of the EE to observed robot points.
    max_grasp_residual: float = 6.0  # mm: carried object's spread in the gripper frame (1 mm / 0.5 deg tracking noise reads about 2).


@dataclasses.dataclass(frozen=True)
class Check:
    """One check's outcome: `value` against `bound` (`ok` when within: at most the bound,
    or at least it where `minimum`), a per-frame series for the report, and a message
    that says what a failure likely means."""

    name: str
    value: float
    bound: float
    ok: bool
    message: str
    per_frame: tuple[float, ...] = ()
    minimum: bool = False

    def severity(self) -> np.ndarray:
        """per_frame relative to the bound, > 1 where a frame is outside it."""
        series = np.asarray([np.nan if v is None else v for v in self.per_frame], float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.bound / series if self.minimum else series / self.bound

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["per_frame"] = [None if not np.isfinite(v) else round(float(v), 6)
                            for v in self.per_frame]
        return out


def rotation_angles_deg(relative: np.ndarray) -> np.ndarray:
    """Angles (deg) [...] of rotations [..., 3, 3] (or the rotation part of [..., 4, 4])."""
    cos = (np.trace(relative[..., :3, :3], axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def pose_jumps(name: str, poses: np.ndarray, frame_times: np.ndarray, bounds: Bounds,
               source: str) -> Check:
    """poses [L, 4, 4] object -> camera. value: the worst speed as a fraction of its
    bound (translation or rotation, whichever is worse)."""
    dt = np.maximum(np.diff(frame_times), 1e-9)
    relative = transforms.invert(poses[:-1]) @ poses[1:]
    speed = np.linalg.norm(poses[1:, :3, 3] - poses[:-1, :3, 3], axis=-1) / dt
    angular = rotation_angles_deg(relative) / dt
    ratio = np.maximum(speed / bounds.max_speed, angular / bounds.max_angular_speed)
    t = int(np.argmax(ratio)) if len(ratio) else 0
    worst = float(ratio[t]) if len(ratio) else 0.0
    message = (f"{source}: object '{name}' jumps between frames {t} and {t + 1}: "
               f"{speed[t]:.2f} m/s and {angular[t]:.0f} deg/s (bounds {bounds.max_speed} m/s, "
               f"{bounds.max_angular_speed} deg/s): a tracking loss or a dropped frame"
               if worst > 1.0 else f"object '{name}': fastest {speed.max(initial=0):.2f} m/s, "
               f"{angular.max(initial=0):.0f} deg/s")
    return Check(f"pose_jumps.{name}", worst, 1.0, worst <= 1.0, message,
                 tuple(np.concatenate([[0.0], ratio])))


def rendered_depths(renderer: ObjectRenderer, poses: np.ndarray) -> np.ndarray:
    """[L, H, W] float32 metres of the mesh at each pose, inf where it is not hit."""
    return np.stack([renderer.render(pose) for pose in poses])


def mask_overlap(name: str, rendered: np.ndarray, masks: np.ndarray, observed: np.ndarray,
                 bounds: Bounds, source: str) -> Check:
    """IoU of masks [L, H, W] with the rendered mesh [L, H, W], where the render is not
    hidden behind something nearer in the observed depth (the gripper holding it)."""
    hit = np.isfinite(rendered)
    hidden = (observed > 0) & (observed < rendered - FOREGROUND_DEPTH)
    visible = hit & ~hidden
    inter = (visible & masks).sum((1, 2))
    union = (visible | masks).sum((1, 2))
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    median = float(np.median(iou))
    area = float(np.median(visible.sum((1, 2)) / np.maximum(masks.sum((1, 2)), 1)))
    message = (f"{source}: object '{name}': the mask overlaps the mesh rendered at the "
               f"tracked pose with median IoU {median:.2f} (bound {bounds.min_mask_iou}; "
               f"rendered area / mask area {area:.2f}): wrong object, wrong intrinsics or "
               "wrong mesh units (--mesh_units)"
               if median < bounds.min_mask_iou else
               f"object '{name}': median mask IoU {median:.2f}, worst {iou.min():.2f} "
               f"(frame {int(np.argmin(iou))})")
    return Check(f"mask_iou.{name}", median, bounds.min_mask_iou,
                 median >= bounds.min_mask_iou, message, tuple(iou), minimum=True)


def depth_agreement(name: str, rendered: np.ndarray, masks: np.ndarray, observed: np.ndarray,
                    bounds: Bounds, source: str) -> Check:
    """Median |observed - rendered| (m) on pixels inside the mask that both see, per
    frame; the value is the median over frames."""
    both = np.isfinite(rendered) & masks & (observed > 0)
    errors, ratios = [], []
    for t in range(len(rendered)):
        if not both[t].any():
            errors.append(np.nan)
            continue
        o, r = observed[t][both[t]], rendered[t][both[t]]
        errors.append(float(np.median(np.abs(o - r))))
        ratios.append(float(np.median(o) / np.median(r)))
    errors = np.asarray(errors)
    if not np.isfinite(errors).any():
        return Check(f"depth.{name}", np.inf, bounds.max_depth_error, False,
                     f"{source}: object '{name}': no frame where the depth sees the mesh "
                     "inside its mask (wrong intrinsics, poses or masks)", tuple(errors))
    median = float(np.nanmedian(errors))
    ratio = float(np.median(ratios))
    if median > bounds.max_depth_error:
        hint = (f"the depth is {ratio:.4g} times the rendered mesh depth: --depth_scale is "
                f"off by that factor" if abs(np.log10(max(ratio, 1e-12))) > 0.3 else
                "the poses or the mesh are off (units, or the wrong mesh)")
        message = (f"{source}: object '{name}': observed depth differs from the mesh rendered "
                   f"at the tracked pose by a median {1000 * median:.1f} mm (bound "
                   f"{1000 * bounds.max_depth_error:.0f} mm): {hint}")
    else:
        message = (f"object '{name}': median depth error {1000 * median:.2f} mm, worst frame "
                   f"{1000 * np.nanmax(errors):.2f} mm")
    return Check(f"depth.{name}", median, bounds.max_depth_error,
                 median <= bounds.max_depth_error, message, tuple(errors))


def robot_points(depth: np.ndarray, empty: np.ndarray, object_masks: np.ndarray,
                 intrinsics: np.ndarray, T_c2b: np.ndarray) -> np.ndarray:
    """Base-frame points [N, 3] of one frame that are neither the empty workspace nor an
    object: the arm and gripper. depth, empty: [H, W] m; object_masks: [H, W] bool."""
    changed = (depth > 0) & ((empty <= 0) | (np.abs(depth - empty) > FOREGROUND_DEPTH))
    keep = changed & ~object_masks
    rays = pixel_rays(intrinsics, depth.shape[1], depth.shape[0])
    points_c = rays[keep] * depth[keep][:, None]
    return transforms.apply(T_c2b, points_c.astype(np.float64))


def handeye_distance(depth: np.ndarray, empty: np.ndarray, object_masks: np.ndarray,
                     intrinsics: np.ndarray, T_c2b: np.ndarray, ee_poses: np.ndarray,
                     bounds: Bounds, source: str) -> Check:
    """Per frame, the distance (m) from the logged TCP to the nearest observed robot
    point; frames with no robot point in view are NaN. depth: [L, H, W]; object_masks:
    [L, H, W] (union of every object); ee_poses: [L, 4, 4] base frame."""
    distances = np.full(len(depth), np.nan)
    for t in range(len(depth)):
        points = robot_points(depth[t], empty, object_masks[t], intrinsics, T_c2b)
        if len(points):
            distances[t] = cKDTree(points).query(ee_poses[t, :3, 3])[0]
    if not np.isfinite(distances).any():
        return Check("handeye", np.inf, bounds.max_handeye_distance, False,
                     f"{source}: no robot points in any frame (depth equals the empty "
                     "workspace outside the object masks): cannot check the hand-eye",
                     tuple(distances))
    median = float(np.nanmedian(distances))
    message = (f"{source}: the logged end effector lies a median {1000 * median:.0f} mm from "
               f"the nearest observed robot point (bound {1000 * bounds.max_handeye_distance:.0f}"
               " mm): wrong hand-eye calibration (direction, --quat_order), robot log units "
               "(--robot_units) or time offset"
               if median > bounds.max_handeye_distance else
               f"end effector to observed robot points: median {1000 * median:.1f} mm")
    return Check("handeye", median, bounds.max_handeye_distance,
                 median <= bounds.max_handeye_distance, message, tuple(distances))
