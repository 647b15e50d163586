"""Writes a demo folder as a lab would have recorded it (lab_layout.py), so the importer
can be tested end to end without a robot: FoundationPose's per-frame pose files, SAM2's
mask folders, a robot log on its own clock and at its own rate, a quaternion hand-eye
file, and the scanned mesh in millimetres, y up and turned about its up axis, with its
origin away from the body axis, as a phone scan comes.

    recording = export_lab(load_demo("demos/hang_mug_0"), Path("lab/hang_mug_0"))
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
import shutil

import numpy as np
import trimesh

from shapegen_jax.demo.schema import DEPTH_DIR, EMPTY_DEPTH_FILE, MASKS_DIR, RGB_DIR, SourceDemo
from shapegen_jax.errors import RecordingError
from shapegen_jax.geometry import transforms
from shapegen_jax.ingest import lab_layout as lab
from shapegen_jax.ingest.timing import resample
from shapegen_jax.shapes import mesh_io

@dataclasses.dataclass(frozen=True)
class ExportOptions:
    """How the exported recording differs from the demo folder's conventions."""

    robot_rate: float = 30.0  # Hz: the robot log's own sample rate.
    time_offset: float = 0.37  # s: robot clock minus camera clock.
    camera_start: float = 1000.0  # s: camera clock of frame 0 (timestamps.txt).
    log_margin: float = 1.0  # s the log runs before the first and after the last frame.
    quat_order: str = "xyzw"  # order of the robot log's (and a .txt hand-eye's) quaternions.
    mesh_units: str = "mm"  # units of the exported scan (m | cm | mm).
    mesh_up: str = "y"  # the scan's up axis.
    mesh_yaw: float = 37.0  # degrees the scan is turned about its up axis.
    mesh_origin: tuple[float, float, float] = (0.021, -0.013, 0.008)  # m: canonical origin in the scan frame.
    handeye_format: str = "yaml"  # yaml (easy_handeye, named keys) | txt (x y z + quaternion).
    pose_noise_mm: float = 0.0  # std of tracking noise on each ob_in_cam translation (mm, per axis).
    pose_noise_deg: float = 0.0  # std of tracking noise on each ob_in_cam rotation (deg).
    log_jitter_ms: float = 0.0  # std of the robot log's sampling-time jitter (ms; clipped to 0.4 periods).
    seed: int = 0  # seed of the noise.


def scan_frame(options: ExportOptions) -> np.ndarray:
    """[4, 4] canonical object frame -> metric scan frame."""
    file_to_canonical = mesh_io.canonical_rotation(options.mesh_up, None)
    turn = transforms.rot_z(np.radians(options.mesh_yaw))
    return transforms.pose(file_to_canonical.T @ turn, options.mesh_origin)


def tracking_noise(poses: np.ndarray, options: ExportOptions,
                   rng: np.random.Generator) -> np.ndarray:
    """poses [L, 4, 4] with a tracker's per-frame noise: a rotation of N(0, deg) about a
    random axis (in the object frame) and N(0, mm) on each translation axis."""
    if options.pose_noise_mm <= 0 and options.pose_noise_deg <= 0:
        return poses
    axes = rng.normal(size=(len(poses), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.radians(rng.normal(0.0, options.pose_noise_deg, len(poses)))
    k = np.zeros((len(poses), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
    k = k - np.swapaxes(k, 1, 2)
    rotation = (np.eye(3) + np.sin(angles)[:, None, None] * k
                + (1 - np.cos(angles))[:, None, None] * k @ k)          # Rodrigues
    noisy = poses.copy()
    noisy[:, :3, :3] = poses[:, :3, :3] @ rotation
    noisy[:, :3, 3] += rng.normal(0.0, options.pose_noise_mm / 1000.0, (len(poses), 3))
    return noisy


def export_lab(demo: SourceDemo, out: Path, options: ExportOptions = ExportOptions()
               ) -> lab.LabRecording:
    """Writes `demo` in the lab layout under `out` (replaced if it exists). Returns the
    LabRecording that names every file, plus `out/annotation_scan.json`: the demo's
    annotation in the scan's frame and units, as a user clicks it on the scan."""
    if options.mesh_units not in lab.MESH_UNITS:
        raise RecordingError(f"mesh_units: '{options.mesh_units}' unknown; use "
                             + ", ".join(lab.MESH_UNITS))
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    rgbd = out / "rgbd"
    (rgbd / DEPTH_DIR).mkdir(parents=True)
    L = demo.num_frames
    for t in range(L):
        shutil.copyfile(demo.root / DEPTH_DIR / f"{t:06d}.png", rgbd / DEPTH_DIR / f"{t:06d}.png")
        if demo.has_rgb:
            (rgbd / RGB_DIR).mkdir(exist_ok=True)
            shutil.copyfile(demo.root / RGB_DIR / f"{t:06d}.png", rgbd / RGB_DIR / f"{t:06d}.png")
    np.savetxt(rgbd / lab.CAM_K_FILE, demo.camera.intrinsics)
    frame_times = options.camera_start + np.arange(L) / demo.camera.fps
    np.savetxt(rgbd / lab.TIMESTAMPS_FILE, frame_times, fmt="%.6f")
    shutil.copyfile(demo.root / EMPTY_DEPTH_FILE, out / EMPTY_DEPTH_FILE)

    rng = np.random.default_rng(options.seed)
    to_scan = scan_frame(options)                    # canonical -> metric scan frame
    from_scan = transforms.invert(to_scan)
    unit = lab.MESH_UNITS[options.mesh_units]
    meshes, categories = {}, {}
    for name, obj in demo.objects.items():
        shutil.copytree(demo.root / MASKS_DIR / name, out / "masks" / name)
        folder = out / "poses" / name / lab.OB_IN_CAM_DIR
        folder.mkdir(parents=True)
        poses = tracking_noise(obj.poses @ from_scan, options, rng)  # scan frame -> camera
        for t, pose in enumerate(poses):
            np.savetxt(folder / f"{t:06d}.txt", pose, fmt="%.17g")
        vertices = transforms.apply(to_scan, np.asarray(obj.mesh.vertices)) / unit
        meshes[name] = out / "meshes" / f"{name}.ply"
        meshes[name].parent.mkdir(exist_ok=True)
        trimesh.Trimesh(vertices, np.asarray(obj.mesh.faces), process=False).export(meshes[name])
        categories[name] = obj.category

    # The log: the demo's actions joined by slerp/lerp, sampled on the robot's clock.
    camera_log = lab.RobotLog(times=frame_times, poses=demo.actions, widths=demo.gripper,
                              source=str(demo.root))
    robot_times = np.arange(frame_times[0] + options.time_offset - options.log_margin,
                            frame_times[-1] + options.time_offset + options.log_margin,
                            1.0 / options.robot_rate)
    if options.log_jitter_ms > 0:
        limit = 0.4 / options.robot_rate
        robot_times = robot_times + np.clip(
            rng.normal(0.0, options.log_jitter_ms / 1000.0, len(robot_times)), -limit, limit)
    poses, widths = resample(camera_log, robot_times - options.time_offset, clamp=True)
    log_path = out / "robot_log.csv"
    lab.write_robot_log(log_path, robot_times, poses, widths, options.quat_order)

    if options.handeye_format == "yaml":
        handeye = out / "handeye.yaml"
        lab.write_handeye_yaml(handeye, demo.camera.T_c2b)
    elif options.handeye_format == "txt":
        handeye = out / "handeye.txt"
        lab.write_handeye_txt(handeye, demo.camera.T_c2b, options.quat_order)
    else:
        raise RecordingError(f"handeye_format: '{options.handeye_format}' unknown; use yaml "
                             "or txt")

    scan_units = np.diag([1 / unit, 1 / unit, 1 / unit, 1.0]) @ to_scan
    annotation = demo.annotation.transformed({name: scan_units for name in demo.objects})
    annotation_path = out / "annotation_scan.json"
    annotation_path.write_text(json.dumps(annotation.to_json(), indent=2) + "\n")
    return lab.LabRecording(rgbd=rgbd, masks=out / "masks", poses=out / "poses",
                            meshes=meshes, categories=categories, robot_log=log_path,
                            handeye=handeye, empty_depth=out / EMPTY_DEPTH_FILE,
                            annotation=annotation_path, task=demo.task)
