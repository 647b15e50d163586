"""Turns a lab recording (lab_layout.py) into a source-demo folder (demo/schema.py).

    report = import_recording(recording, Path("demos/mug_scan_0"), ImportOptions())

Steps, each with the convention it settles (printed, and kept in the report):
  1. frames: depth/ (and rgb/) matched by stem with every object's masks and
     FoundationPose poses; a frame missing from any of them is an error naming it.
     Camera times from rgbd/timestamps.txt, or frame / --camera_fps.
  2. depth: raw units times --depth_scale (0.001: millimetres).
  3. hand-eye: the camera's pose in the base frame (T_c2b); quaternions in --quat_order
     where the file does not name them.
  4. meshes: --mesh_units (auto: the unit of m, cm, mm whose mesh, rendered at the
     first tracked pose, best overlaps the first mask), --mesh_up (auto: the table's
     normal seen in the mesh frame at frame 0, since the object stands on the table when
     the recording starts; snapped to the nearest axis within 10 deg), --mesh_front
     (auto: mesh_io's geometric front finder). The mesh is written in its canonical
     frame and the poses follow it: T_canonical(t) = T_file(t) · F^-1.
  5. time: --time_offset (auto: timing.estimate_offset); the log is resampled at the
     camera frames (slerp and lerp for poses, lerp for the gripper width).
  6. checks (checks.py), then the demo is written to a scratch folder, validated by
     load_demo and renamed into place, so nothing half-written is ever left at `out`.
  7. annotation: --annotation (points in the mesh file's frame and units) mapped to the
     canonical frame; without one, a starting annotation names the carried object as
     gripped, with its suggested gripper_keypoint (the surface point nearest the TCP
     when the object first moves) and no functionals yet.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
import shutil
from typing import Callable

import numpy as np
import trimesh

from shapegen_jax.demo.annotation import parse_annotation, read_json
from shapegen_jax.demo.schema import META_FILE, CameraMeta
from shapegen_jax.demo.write import write_demo
from shapegen_jax.errors import ConfigError, MeshLoadError, RecordingError
from shapegen_jax.geometry import transforms
from shapegen_jax.geometry.raycast import ObjectRenderer
from shapegen_jax.ingest import checks as C
from shapegen_jax.ingest import lab_layout as lab
from shapegen_jax.ingest import timing
from shapegen_jax.ingest.figures import report_figure
from shapegen_jax.shapes import mesh_io

REPORT_FILE = "import_report.json"
REPORT_FIGURE = "import_report.png"
UP_SNAP_DEG = 10.0
AUTO = "auto"


@dataclasses.dataclass(frozen=True)
class ImportOptions:
    """Conventions and bounds of an import (each a flag of import_demo.py)."""

    quat_order: str = "xyzw"  # order of unnamed quaternions (robot log q0..q3, hand-eye .txt): xyzw (ROS, scipy) | wxyz.
    depth_scale: float = 0.001  # metres per depth-PNG unit (0.001: millimetres).
    mesh_units: str = AUTO  # the scan's units: m | cm | mm | auto (best mask overlap at frame 0).
    mesh_up: str = AUTO  # the scan's up axis (x, -y, ...) | auto (the table normal at frame 0).
    mesh_front: str = AUTO  # the scan's front axis (mug handle, kettle spout) | auto (from the geometry).
    robot_units: str = "m"  # units of the robot log's positions and widths: m | mm.
    time_offset: str = AUTO  # robot clock minus camera clock, seconds | auto (from the carried object).
    max_time_offset: float = 5.0  # s: how far auto searches.
    camera_fps: float = 0.0  # camera rate when rgbd/ has no timestamps.txt (0: timestamps.txt is required).
    bounds: C.Bounds = C.Bounds()  # the checks' bounds.
    warn_only: bool = False  # report failed checks as warnings instead of stopping.

    def __post_init__(self):
        if self.quat_order not in lab.QUAT_ORDERS:
            raise ConfigError(f"quat_order: '{self.quat_order}' unknown; use "
                              + " or ".join(lab.QUAT_ORDERS))
        if self.mesh_units not in (*lab.MESH_UNITS, AUTO):
            raise ConfigError(f"mesh_units: '{self.mesh_units}' unknown; use "
                              + ", ".join((*lab.MESH_UNITS, AUTO)))
        if self.robot_units not in ("m", "mm"):
            raise ConfigError(f"robot_units: '{self.robot_units}' unknown; use m or mm")
        if self.time_offset != AUTO:
            try:
                float(self.time_offset)
            except ValueError:
                raise ConfigError(f"time_offset: '{self.time_offset}' is neither auto nor a "
                                  "number of seconds") from None
        if not self.depth_scale > 0:
            raise ConfigError(f"depth_scale: must be > 0, got {self.depth_scale}")


@dataclasses.dataclass
class ImportReport:
    """What an import did and measured (written as import_report.json)."""

    demo: str
    num_frames: int
    conventions: dict
    time: dict
    checks: list[C.Check]
    warnings: list[str]

    def to_json(self) -> dict:
        return {"demo": self.demo, "num_frames": self.num_frames,
                "conventions": self.conventions, "time": self.time,
                "checks": [c.to_json() for c in self.checks], "warnings": self.warnings,
                "ok": all(c.ok for c in self.checks)}


# ----------------------------------------------------------------------------- frames


@dataclasses.dataclass
class _Frames:
    stems: list[str]
    times: np.ndarray                 # [L] camera clock (s)
    depth: np.ndarray                 # [L, H, W] float32 m
    rgb: np.ndarray | None            # [L, H, W, 3] uint8
    intrinsics: np.ndarray            # [3, 3]


def _matched(files: dict[str, Path], stems: list[str], folder: Path, what: str) -> list[Path]:
    """files in the order of `stems`; a stem missing from `files` is an error."""
    missing = [s for s in stems if s not in files]
    if missing:
        shown = ", ".join(f"{s}" for s in missing[:3])
        raise RecordingError(f"{folder}: {what} missing for frame(s) {shown}"
                             + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
                             + f" ({len(stems)} depth frames, {len(files)} {what} files)")
    return [files[s] for s in stems]


def _read_frames(rgbd: Path, options: ImportOptions) -> _Frames:
    depth_files = lab.frame_files(rgbd / lab.DEPTH_DIR, ".png")
    stems = list(depth_files)
    intrinsics = lab.read_cam_K(rgbd / lab.CAM_K_FILE)
    depth = []
    for stem, path in depth_files.items():
        raw = lab.read_png(path)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise RecordingError(f"{path}: depth must be a single-channel uint16 PNG, got "
                                 f"{raw.dtype} with shape {list(raw.shape)}")
        if depth and raw.shape != depth[0].shape:
            raise RecordingError(f"{path}: size {raw.shape[::-1]} differs from frame "
                                 f"{stems[0]}'s {depth[0].shape[::-1]}")
        depth.append(raw)
    depth = np.stack(depth).astype(np.float32) * np.float32(options.depth_scale)
    rgb = None
    if (rgbd / lab.RGB_DIR).is_dir():
        paths = _matched(lab.frame_files(rgbd / lab.RGB_DIR, ".png"), stems,
                         rgbd / lab.RGB_DIR, "rgb")
        rgb = np.stack([lab.read_png(p)[..., ::-1] for p in paths])  # OpenCV reads BGR
        if rgb.shape[1:3] != depth.shape[1:]:
            raise RecordingError(f"{rgbd / lab.RGB_DIR}: size {rgb.shape[2]}x{rgb.shape[1]} "
                                 f"differs from the depth's {depth.shape[2]}x{depth.shape[1]}")
    stamp_path = rgbd / lab.TIMESTAMPS_FILE
    if stamp_path.is_file():
        times = np.loadtxt(stamp_path, dtype=np.float64, ndmin=1)
        if times.shape != (len(stems),):
            raise RecordingError(f"{stamp_path}: {times.size} times for {len(stems)} frames")
        if np.any(np.diff(times) <= 0):
            raise RecordingError(f"{stamp_path}: times must increase")
    elif options.camera_fps > 0:
        times = np.arange(len(stems)) / options.camera_fps
    else:
        raise RecordingError(f"{stamp_path}: file missing, and no --camera_fps given: the "
                             "camera frames need times to be matched with the robot log")
    return _Frames(stems, times, depth, rgb, intrinsics)


# ----------------------------------------------------------------------------- meshes


@dataclasses.dataclass
class _Object:
    name: str
    category: str
    mesh: trimesh.Trimesh              # canonical, metres
    poses: np.ndarray                  # [L, 4, 4] canonical -> camera
    masks: np.ndarray                  # [L, H, W] bool
    file_to_canonical: np.ndarray      # [4, 4] similarity: file units -> canonical metres
    conventions: dict


def _iou(renderer: ObjectRenderer, pose: np.ndarray, mask: np.ndarray) -> float:
    hit = np.isfinite(renderer.render(pose))
    union = (hit | mask).sum()
    return float((hit & mask).sum() / union) if union else 0.0


def _up_rotation(up: np.ndarray) -> tuple[np.ndarray, str]:
    """[3, 3] rotation taking the file direction `up` [3] to +z, and how it was chosen
    (an axis name when `up` is within UP_SNAP_DEG of one)."""
    name = max(("x", "-x", "y", "-y", "z", "-z"),
               key=lambda n: float(mesh_io.axis_vector(n) @ up))
    axis = mesh_io.axis_vector(name)
    if np.degrees(np.arccos(np.clip(np.dot(axis, up), -1, 1))) <= UP_SNAP_DEG:
        return mesh_io.canonical_rotation(name, None), name
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(up, z), float(np.dot(up, z))
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    rotation = np.eye(3) + k + k @ k / (1.0 + c) if c > -1 + 1e-9 else np.diag([1.0, -1.0, -1.0])
    return rotation, "[" + ", ".join(f"{u:.3f}" for u in up) + "]"


def _load_object(name: str, recording: lab.LabRecording, frames: _Frames, T_c2b: np.ndarray,
                 options: ImportOptions) -> _Object:
    category = recording.categories.get(name)
    if not category:
        raise RecordingError(f"--category: no category for object '{name}' (give "
                             f"{name}=mug, {name}=kettle, ...)")
    mask_dir = recording.masks / name
    mask_paths = _matched(lab.frame_files(mask_dir, ".png"), frames.stems, mask_dir, "mask")
    masks = np.stack([lab.read_mask(p) for p in mask_paths])
    if masks.shape[1:] != frames.depth.shape[1:]:
        raise RecordingError(f"{mask_dir}: masks are {masks.shape[2]}x{masks.shape[1]}, the "
                             f"depth {frames.depth.shape[2]}x{frames.depth.shape[1]}")
    pose_dir = lab.pose_folder(recording.poses, name, single=len(recording.meshes) == 1)
    pose_paths = _matched(lab.frame_files(pose_dir, ".txt"), frames.stems, pose_dir, "pose")
    file_poses = np.stack([lab.read_matrix_txt(p) for p in pose_paths])
    lab.check_rigid(file_poses, lambda t: str(pose_paths[t]))
    path = recording.meshes[name]
    try:
        raw = mesh_io.load_mesh(path)
    except MeshLoadError as error:
        raise RecordingError(str(error)) from None
    conventions = {}

    # Units: FoundationPose's poses are metric, so the right unit makes the mesh cover
    # the mask at the first pose.
    K, H, W = frames.intrinsics, frames.depth.shape[1], frames.depth.shape[2]
    if options.mesh_units == AUTO:
        # The mesh scaled by f at pose (R, t) covers the pixels of the unscaled mesh at
        # (R, t / f), so one renderer serves every unit.
        renderer = ObjectRenderer(raw, K, W, H)
        overlaps = {}
        for unit, factor in lab.MESH_UNITS.items():
            pose = file_poses[0].copy()
            pose[:3, 3] /= factor
            overlaps[unit] = _iou(renderer, pose, masks[0])
        units = max(overlaps, key=overlaps.get)
        conventions["mesh_units"] = {"value": units, "how": "auto: mask IoU at frame 0 "
                                     + ", ".join(f"{u} {v:.2f}" for u, v in overlaps.items())}
    else:
        units = options.mesh_units
        conventions["mesh_units"] = {"value": units, "how": "given"}
    scale = lab.MESH_UNITS[units]
    metric = trimesh.Trimesh(np.asarray(raw.vertices) * scale, raw.faces, process=False)

    # Up: the object stands on the table at frame 0, so base +z seen in the mesh frame.
    if options.mesh_up == AUTO:
        up = (T_c2b[:3, :3] @ file_poses[0, :3, :3]).T @ np.array([0.0, 0.0, 1.0])
        up_rotation, up_name = _up_rotation(up / np.linalg.norm(up))
        conventions["mesh_up"] = {"value": up_name, "how": "auto: the table normal at frame 0"}
    else:
        try:
            up_rotation = mesh_io.canonical_rotation(options.mesh_up, None)
        except ConfigError as error:
            raise RecordingError(f"mesh_up: {error}") from None
        up_name = options.mesh_up
        conventions["mesh_up"] = {"value": up_name, "how": "given"}
    front = options.mesh_front
    if front != AUTO:
        # The given front is a file axis; name it in the up-rotated frame.
        vector = up_rotation @ mesh_io.axis_vector(front)
        k = int(np.argmax(np.abs(vector)))
        if abs(vector[k]) < 0.99:
            raise RecordingError(f"mesh_front: '{front}' is not horizontal once '{up_name}' "
                                 "is up")
        front = ("-" if vector[k] < 0 else "") + "xyz"[k]
    upright = metric.copy()
    upright.apply_transform(transforms.pose(up_rotation, np.zeros(3)))
    try:
        mesh, to_canonical = mesh_io.to_canonical_frame(
            upright, up_axis="z", front_axis=front, category=category, source=str(path))
    except (MeshLoadError, ConfigError) as error:
        raise RecordingError(str(error)) from None
    conventions["mesh_front"] = {"value": options.mesh_front,
                                 "how": "given" if options.mesh_front != AUTO
                                 else "auto: from the geometry"}
    rigid = to_canonical @ transforms.pose(up_rotation, np.zeros(3))   # metric file -> canonical
    return _Object(name=name, category=category, mesh=mesh,
                   poses=file_poses @ transforms.invert(rigid), masks=masks,
                   file_to_canonical=rigid @ np.diag([scale, scale, scale, 1.0]),
                   conventions=conventions)


# ----------------------------------------------------------------------------- time


def _align_time(log: lab.RobotLog, frames: _Frames, objects: dict[str, _Object],
                T_c2b: np.ndarray, options: ImportOptions) -> tuple[float, dict, C.Check]:
    """The offset (given or estimated), the report's time block, and the grasp check."""
    candidates = {name: (T_c2b @ obj.poses, np.asarray(trimesh.bounds.corners(obj.mesh.bounds)))
                  for name, obj in objects.items()}
    bound = options.bounds.max_grasp_residual
    try:
        estimate = timing.estimate_offset(log, frames.times, candidates, options.max_time_offset)
    except RecordingError as error:
        if options.time_offset == AUTO:
            raise
        estimate, reason = None, str(error)
    block = {"camera_span_s": [float(frames.times[0]), float(frames.times[-1])],
             "robot_span_s": [float(log.times[0]), float(log.times[-1])],
             "robot_rate_hz": float((len(log.times) - 1) / (log.times[-1] - log.times[0]))}
    if options.time_offset == AUTO:
        offset, residual = estimate.offset, estimate.residual_mm
        block.update(offset_s=offset, how="auto", estimate=estimate.to_json())
    else:
        offset = float(options.time_offset)
        block.update(offset_s=offset, how="given",
                     estimate=None if estimate is None else estimate.to_json())
        if estimate is None:
            block["estimate_failed"] = reason
            residual = 0.0
        else:
            poses, corners = candidates[estimate.object]
            residual = float(timing.grasp_residual_mm(
                log, frames.times, poses, corners,
                timing.carried_frames(poses, corners), np.array([offset]))[0])
    block["grasp_residual_mm"] = residual
    ok = residual <= bound
    if ok:
        message = f"time offset {offset:+.4f} s; carried object's spread {residual:.2f} mm"
    elif options.time_offset != AUTO and estimate is not None \
            and estimate.residual_mm <= bound:
        message = (f"{log.source}: at --time_offset {offset:+.3f} s the carried object "
                   f"'{estimate.object}' moves {residual:.1f} mm in the gripper frame (bound "
                   f"{bound} mm), but at {estimate.offset:+.3f} s only "
                   f"{estimate.residual_mm:.2f} mm: the robot clock is shifted; pass "
                   f"--time_offset auto or {estimate.offset:.3f}")
    else:
        message = (f"{log.source}: the carried object '{estimate.object}' does not move "
                   f"rigidly with the logged end effector at any time offset (best "
                   f"{estimate.offset:+.3f} s leaves {estimate.residual_mm:.1f} mm, bound "
                   f"{bound} mm): check --quat_order ({options.quat_order}), the hand-eye "
                   "file and --robot_units")
    return offset, block, C.Check("time_alignment", residual, bound, ok, message)


def _quat_order_hint(recording: lab.LabRecording, frames: _Frames,
                     objects: dict[str, _Object], options: ImportOptions) -> str | None:
    """A message when the other quaternion order makes the carried object move rigidly
    with the gripper: the likeliest cause of a failed hand-eye or time check. None when
    it does not help (or the files name their quaternion fields, so the order is moot)."""
    other = next(o for o in lab.QUAT_ORDERS if o != options.quat_order)
    alternative = dataclasses.replace(options, quat_order=other, time_offset=AUTO)
    try:
        robot = lab.read_robot_log(Path(recording.robot_log), other,
                                   1.0 if options.robot_units == "m" else 0.001)
        T_c2b = lab.read_handeye(Path(recording.handeye), other)
        _, block, check = _align_time(robot, frames, objects, T_c2b, alternative)
    except RecordingError:
        return None
    if not check.ok:
        return None
    return (f"{recording.robot_log}, {recording.handeye}: the unnamed quaternions are "
            f"{other}, not {options.quat_order}: read as {other}, the carried object moves "
            f"rigidly with the logged gripper ({block['grasp_residual_mm']:.2f} mm at "
            f"{block['offset_s']:+.3f} s); pass --quat_order {other}")


# ----------------------------------------------------------------------------- annotation


def _annotation(recording: lab.LabRecording, objects: dict[str, _Object], actions: np.ndarray,
                T_c2b: np.ndarray, num_frames: int) -> tuple[dict, str]:
    if recording.annotation is not None:
        path = Path(recording.annotation)
        parsed = parse_annotation(read_json(path), str(path), num_frames)
        missing = [n for n in parsed.objects if n not in objects]
        if missing:
            raise RecordingError(f"{path}: objects.{missing[0]}: not an imported object "
                                 f"({', '.join(objects)})")
        moved = parsed.transformed({n: o.file_to_canonical for n, o in objects.items()})
        return moved.to_json(), f"{path}, mapped to the canonical frames"
    entries = {}
    for name, obj in objects.items():
        poses_base = T_c2b @ obj.poses
        carried = timing.carried_frames(poses_base, np.asarray(
            trimesh.bounds.corners(obj.mesh.bounds)))
        entry = {"category": obj.category, "gripped": False, "functionals": []}
        if len(carried) >= timing.MIN_CARRIED_FRAMES:
            t = int(carried[0])
            tcp = transforms.apply(transforms.invert(poses_base[t]), actions[t, :3, 3][None])
            vertices = np.asarray(obj.mesh.vertices)
            nearest = vertices[int(np.argmin(((vertices - tcp[0]) ** 2).sum(-1)))]
            entry.update(gripped=True, gripper_keypoint=[nearest.tolist()])
        entries[name] = entry
    return {"objects": entries}, ("none given: the carried object is marked gripped, with a "
                                  "suggested gripper_keypoint and no functionals yet")


# ----------------------------------------------------------------------------- the import


def _replace_folder(scratch: Path, out: Path) -> None:
    """Renames `scratch` to `out`; an earlier demo at `out` is replaced, anything else
    there is never deleted."""
    if out.exists():
        if not (out / META_FILE).is_file():
            shutil.rmtree(scratch)
            raise RecordingError(f"{out}: exists and is not a demo folder; not overwriting it")
        old = out.with_name(f".{out.name}.old")
        if old.exists():
            shutil.rmtree(old)
        out.rename(old)
        scratch.rename(out)
        shutil.rmtree(old)
    else:
        scratch.rename(out)


def import_recording(recording: lab.LabRecording, out: Path,
                     options: ImportOptions = ImportOptions(),
                     log: Callable[[str], None] = print) -> ImportReport:
    """Imports `recording` as the demo folder `out` (module docstring) and writes
    out/import_report.json and out/import_report.png. Raises RecordingError on a bad
    input or a failed check (unless options.warn_only), before anything is written."""
    out = Path(out)
    if out.exists() and not (out / META_FILE).is_file():  # before the work, not after it
        raise RecordingError(f"{out}: exists and is not a demo folder; not overwriting it")
    frames = _read_frames(Path(recording.rgbd), options)
    L = len(frames.stems)
    log(f"frames: {L} ({frames.depth.shape[2]}x{frames.depth.shape[1]}), camera "
        f"{frames.times[0]:.3f}-{frames.times[-1]:.3f} s; depth x {options.depth_scale} m")
    T_c2b = lab.read_handeye(Path(recording.handeye), options.quat_order)
    lab.check_rigid(T_c2b[None], lambda _: str(recording.handeye))
    empty_raw = lab.read_png(Path(recording.empty_depth))
    if empty_raw.dtype != np.uint16 or empty_raw.shape != frames.depth.shape[1:]:
        raise RecordingError(f"{recording.empty_depth}: must be uint16 "
                             f"{frames.depth.shape[2]}x{frames.depth.shape[1]}, got "
                             f"{empty_raw.dtype} {list(empty_raw.shape)[::-1]}")
    empty = empty_raw.astype(np.float32) * np.float32(options.depth_scale)
    robot = lab.read_robot_log(Path(recording.robot_log), options.quat_order,
                               1.0 if options.robot_units == "m" else 0.001)
    log(f"robot log: {len(robot.times)} samples, {robot.times[0]:.3f}-{robot.times[-1]:.3f} s; "
        f"quaternions {options.quat_order} where unnamed; positions in {options.robot_units}")
    if not recording.meshes:
        raise RecordingError("--mesh: no objects given (NAME=PATH)")
    objects = {name: _load_object(name, recording, frames, T_c2b, options)
               for name in recording.meshes}
    for obj in objects.values():
        log(f"object '{obj.name}' ({obj.category}): " + "; ".join(
            f"{k} {v['value']} ({v['how']})" for k, v in obj.conventions.items()))

    offset, time_block, grasp_check = _align_time(robot, frames, objects, T_c2b, options)
    # A failed alignment is reported by its check below; clamping keeps the other checks
    # running instead of stopping at the log's coverage.
    actions, widths = timing.resample(robot, frames.times + offset, clamp=not grasp_check.ok)
    log(f"time: offset {offset:+.4f} s ({time_block['how']}), carried-object spread "
        f"{time_block['grasp_residual_mm']:.2f} mm")

    # Checks, most basic first: the first failure is the likeliest cause of the others
    # (wrong mesh units or depth scale upset every later check).
    bounds = options.bounds
    overlap, jumps = [], []
    union = np.zeros(frames.depth.shape, bool)
    renders = {}
    for name, obj in objects.items():
        renderer = ObjectRenderer(obj.mesh, frames.intrinsics, frames.depth.shape[2],
                                  frames.depth.shape[1])
        renders[name] = C.rendered_depths(renderer, obj.poses)
        overlap.append(C.mask_overlap(name, renders[name], obj.masks, frames.depth, bounds,
                                      str(recording.masks / name)))
        overlap.append(C.depth_agreement(name, renders[name], obj.masks, frames.depth, bounds,
                                         str(recording.rgbd / lab.DEPTH_DIR)))
        jumps.append(C.pose_jumps(name, obj.poses, frames.times, bounds,
                                  str(lab.pose_folder(recording.poses, name,
                                                      len(objects) == 1))))
        union |= obj.masks
    handeye = C.handeye_distance(frames.depth, empty, union, frames.intrinsics, T_c2b,
                                 actions, bounds, str(recording.handeye))
    found = [*overlap, handeye, grasp_check, *jumps]
    failed = [c for c in found if not c.ok]
    for check in found:
        log(("FAILED " if not check.ok else "ok     ") + check.message)
    hint = None
    if {"handeye", "time_alignment"} & {c.name for c in failed}:
        hint = _quat_order_hint(recording, frames, objects, options)
    if hint:
        found.append(C.Check("quat_order", 0.0, 0.0, False, hint))
        failed.insert(0, found[-1])
        log("FAILED " + hint)
    if failed and not options.warn_only:
        more = (f" [{len(failed) - 1} more failed: " + ", ".join(c.name for c in failed[1:])
                + "]") if len(failed) > 1 else ""
        raise RecordingError(failed[0].message + more)

    annotation, annotation_how = _annotation(recording, objects, actions, T_c2b, L)
    camera = CameraMeta(intrinsics=frames.intrinsics, width=frames.depth.shape[2],
                        height=frames.depth.shape[1], depth_scale=0.001, T_c2b=T_c2b,
                        fps=float(round(1.0 / np.median(np.diff(frames.times)), 6)))
    scratch = out.with_name(f".{out.name}.importing")
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_demo(scratch, camera, frames.depth, {n: o.masks for n, o in objects.items()},
                   {n: (o.category, o.mesh, o.poses) for n, o in objects.items()},
                   actions, widths, empty, annotation, rgb=frames.rgb, task=recording.task)
    except Exception:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    report = ImportReport(
        demo=str(out), num_frames=L,
        conventions={"quat_order": options.quat_order, "depth_scale": options.depth_scale,
                     "robot_units": options.robot_units, "annotation": annotation_how,
                     "objects": {n: o.conventions for n, o in objects.items()}},
        time=time_block, checks=found, warnings=[c.message for c in failed])
    (scratch / REPORT_FILE).write_text(json.dumps(report.to_json(), indent=2) + "\n")
    report_figure(scratch / REPORT_FIGURE, frames, objects, renders, actions, T_c2b, found)
    _replace_folder(scratch, out)
    log(f"wrote {out} ({L} frames) and {out / REPORT_FILE}")
    return report
