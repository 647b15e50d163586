"""The files a lab records, read and written in the layouts of the tools that make them.

    rgbd/
      rgb/<frame>.png          8-bit colour (optional)
      depth/<frame>.png        uint16 depth, --depth_scale metres per unit (mm: 0.001)
      cam_K.txt                3 x 3 intrinsics, as FoundationPose reads them
      timestamps.txt           optional: one camera time (s) per frame, in frame order;
                               without it, frame i is at i / --camera_fps
    masks/<object>/<frame>.png SAM2 masks, any value > 0 is the object
    poses/<object>/ob_in_cam/<frame>.txt   FoundationPose's 4 x 4 object -> camera
                               (poses/<object>/<frame>.txt and, for one object,
                               poses/ob_in_cam/ are read too)
    robot_log.csv | .npy       timestamped end-effector poses and gripper widths
    handeye.yaml | .json | .txt   the camera's pose in the robot base frame (T_c2b)
    empty_depth.png            the empty workspace

Frames are matched by file stem (`000012.png` <-> `000012.txt`); stems sort numerically
when they are numbers (FoundationPose names frames by index or by timestamp).

Robot log. CSV with a header row: a time column (`t`, `time`, `timestamp` or `stamp`, in
seconds), the position `x, y, z`, the orientation as either named quaternion columns
(`qw, qx, qy, qz` in any order: the names fix the order) or unnamed ones (`q0..q3` or
`q1..q4`: --quat_order fixes it), or 16 columns `m00..m33` of the 4 x 4, and the width
(`gripper`, `width` or `gripper_width`). A .npy is [N, 9] (t, x, y, z, quaternion in
--quat_order, width) or [N, 18] (t, the row-major 4 x 4, width).

Hand-eye. YAML or JSON with named keys (easy_handeye's `transformation: {x, y, z, qx,
qy, qz, qw}`, or the same at the top level), or text: 7 numbers (x y z and a quaternion
in --quat_order) or a 4 x 4.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
import re

import cv2
import numpy as np
import yaml

from shapegen_jax.demo.schema import RIGIDITY_TOLERANCE, rigidity_errors
from shapegen_jax.errors import RecordingError
from shapegen_jax.geometry import transforms

QUAT_ORDERS = ("wxyz", "xyzw")
MESH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # metres per unit of a scan file
CAM_K_FILE = "cam_K.txt"
TIMESTAMPS_FILE = "timestamps.txt"
RGB_DIR, DEPTH_DIR, OB_IN_CAM_DIR = "rgb", "depth", "ob_in_cam"
TIME_COLUMNS = ("t", "time", "timestamp", "stamp")
WIDTH_COLUMNS = ("gripper", "width", "gripper_width")
_NUMBER = re.compile(r"^\d+$")


def _check_order(order: str) -> None:
    if order not in QUAT_ORDERS:
        raise RecordingError(f"quat_order: '{order}' unknown; use " + " or ".join(QUAT_ORDERS))


def quaternion_to_rotation(quaternion: np.ndarray, order: str) -> np.ndarray:
    """[..., 4] in `order` (any norm > 0) -> [..., 3, 3] float64."""
    _check_order(order)
    q = np.asarray(quaternion, np.float64)
    wxyz = q if order == "wxyz" else np.concatenate([q[..., 3:], q[..., :3]], -1)
    return transforms.quaternion_to_matrix(wxyz)


def rotation_to_quaternion(rotation: np.ndarray, order: str) -> np.ndarray:
    """[..., 3, 3] -> unit quaternions [..., 4] in `order` (w >= 0), float64."""
    _check_order(order)
    q = transforms.matrix_to_quaternion(rotation)
    return q if order == "wxyz" else np.concatenate([q[..., 1:], q[..., :1]], -1)


def check_rigid(poses: np.ndarray, where) -> None:
    """RecordingError "<where(t)>: not a rigid transform ..." for the first of
    poses [N, 4, 4] that the demo loader would refuse (schema.rigidity_errors)."""
    errors = rigidity_errors(poses)
    if not np.all(errors < RIGIDITY_TOLERANCE):
        t = int(np.argmax(~(errors < RIGIDITY_TOLERANCE)))
        raise RecordingError(f"{where(t)}: not a rigid transform (rigidity error "
                             f"{errors[t]:.3g} > {RIGIDITY_TOLERANCE:g})")


# ----------------------------------------------------------------------------- frames


def _stem_key(stem: str):
    return (0, int(stem), stem) if _NUMBER.match(stem) else (1, 0, stem)


def frame_files(directory: Path, suffix: str) -> dict[str, Path]:
    """stem -> path of every `*<suffix>` in `directory`, in frame order."""
    if not directory.is_dir():
        raise RecordingError(f"{directory}: folder missing")
    files = {p.stem: p for p in directory.iterdir()
             if p.suffix.lower() == suffix and not p.name.startswith(".")}
    if not files:
        raise RecordingError(f"{directory}: no {suffix} files")
    return {stem: files[stem] for stem in sorted(files, key=_stem_key)}


def read_cam_K(path: Path) -> np.ndarray:
    """FoundationPose's cam_K.txt -> [3, 3] float64."""
    if not path.is_file():
        raise RecordingError(f"{path}: file missing (the 3 x 3 intrinsics)")
    try:
        K = np.loadtxt(path, dtype=np.float64).reshape(3, 3)
    except ValueError:
        raise RecordingError(f"{path}: must hold 9 numbers (the 3 x 3 intrinsics)") from None
    if not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RecordingError(f"{path}: not a pinhole K [[fx,0,cx],[0,fy,cy],[0,0,1]]: "
                             f"{K.tolist()}")
    return K


def read_matrix_txt(path: Path) -> np.ndarray:
    """A 4 x 4 text matrix (FoundationPose's ob_in_cam/<frame>.txt) -> [4, 4] float64."""
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
    except ValueError:
        raise RecordingError(f"{path}: must hold a 4 x 4 matrix of numbers") from None
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise RecordingError(f"{path}: must hold a finite 4 x 4 matrix, got shape "
                             f"{list(matrix.shape)}")
    return matrix


def read_png(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise RecordingError(f"{path}: cannot be read as an image")
    return image


def read_mask(path: Path) -> np.ndarray:
    """A SAM2 mask PNG -> [H, W] bool (any channel > 0)."""
    image = read_png(path)
    return (image.max(axis=-1) if image.ndim == 3 else image) > 0


def pose_folder(poses_dir: Path, name: str, single: bool) -> Path:
    """Where object `name`'s ob_in_cam/*.txt are (module docstring)."""
    for candidate in (poses_dir / name / OB_IN_CAM_DIR, poses_dir / name):
        if candidate.is_dir():
            return candidate
    if single:
        for candidate in (poses_dir / OB_IN_CAM_DIR, poses_dir):
            if candidate.is_dir() and any(candidate.glob("*.txt")):
                return candidate
    raise RecordingError(f"{poses_dir / name / OB_IN_CAM_DIR}: folder missing (the "
                         f"FoundationPose poses of object '{name}')")


# ----------------------------------------------------------------------------- robot log


@dataclasses.dataclass(frozen=True)
class RobotLog:
    """End-effector poses on the robot's clock.

    Attributes:
      times: [N] seconds, strictly increasing.
      poses: [N, 4, 4] float64 EE pose in the base frame (metres).
      widths: [N] gripper width (metres).
      source: the file.
    """

    times: np.ndarray
    poses: np.ndarray
    widths: np.ndarray
    source: str


def _column(names: list[str], wanted: tuple[str, ...], path: Path, what: str) -> int:
    for name in wanted:
        if name in names:
            return names.index(name)
    raise RecordingError(f"{path}: no {what} column; the header has {', '.join(names)} "
                         f"(expected one of {', '.join(wanted)})")


def _log_from_rows(path: Path, names: list[str], rows: np.ndarray, quat_order: str,
                   units: float) -> RobotLog:
    time = rows[:, _column(names, TIME_COLUMNS, path, "time")]
    width = rows[:, _column(names, WIDTH_COLUMNS, path, "gripper width")]
    if all(f"m{i}{j}" in names for i in range(4) for j in range(4)):
        poses = np.stack([rows[:, names.index(f"m{i}{j}")] for i in range(4) for j in range(4)],
                         -1).reshape(-1, 4, 4)
    else:
        position = np.stack([rows[:, _column(names, (axis,), path, axis)] for axis in "xyz"], -1)
        if all(f"q{c}" in names for c in "wxyz"):   # named: the names fix the order
            quat, order = np.stack([rows[:, names.index(f"q{c}")] for c in "wxyz"], -1), "wxyz"
        else:
            for first in (0, 1):
                cols = [f"q{first + i}" for i in range(4)]
                if all(c in names for c in cols):
                    quat = np.stack([rows[:, names.index(c)] for c in cols], -1)
                    order = quat_order
                    break
            else:
                raise RecordingError(f"{path}: no orientation columns; the header has "
                                     f"{', '.join(names)} (expected qw,qx,qy,qz or q0..q3 "
                                     "or m00..m33)")
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, :3] = quaternion_to_rotation(quat, order)
        poses[:, :3, 3] = position
    poses = poses.copy()
    poses[:, :3, 3] *= units
    return _checked_log(path, time, poses, width * units)


def _checked_log(path: Path, times, poses, widths) -> RobotLog:
    if len(times) < 2:
        raise RecordingError(f"{path}: needs at least 2 samples, has {len(times)}")
    finite = np.isfinite(times) & np.isfinite(widths) & \
        np.isfinite(poses.reshape(len(poses), -1)).all(1)
    if not finite.all():
        raise RecordingError(f"{path}: row {int(np.argmin(finite))} contains NaN or inf")
    steps = np.diff(times)
    if np.any(steps <= 0):
        raise RecordingError(f"{path}: timestamps must increase; row {int(np.argmax(steps <= 0)) + 1} "
                             "does not")
    check_rigid(poses, lambda t: f"{path}: row {t}")
    return RobotLog(times=np.asarray(times, np.float64), poses=np.asarray(poses, np.float64),
                    widths=np.asarray(widths, np.float64), source=str(path))


def read_robot_log(path: Path, quat_order: str, units: float = 1.0) -> RobotLog:
    """The robot log (module docstring); `units` converts its lengths to metres."""
    if not path.is_file():
        raise RecordingError(f"{path}: file missing (the robot log)")
    if path.suffix.lower() == ".npy":
        rows = np.load(path, allow_pickle=False).astype(np.float64)
        if rows.ndim != 2 or rows.shape[1] not in (9, 18):
            raise RecordingError(f"{path}: shape {list(rows.shape)}, expected [N, 9] (t, xyz, "
                                 "quaternion, width) or [N, 18] (t, 4 x 4, width)")
        if rows.shape[1] == 9:
            names = ["t", "x", "y", "z", "q0", "q1", "q2", "q3", "gripper"]
        else:
            names = ["t"] + [f"m{i}{j}" for i in range(4) for j in range(4)] + ["gripper"]
        return _log_from_rows(path, names, rows, quat_order, units)
    with path.open(newline="") as handle:
        table = list(csv.reader(handle))
    if len(table) < 2:
        raise RecordingError(f"{path}: needs a header row and samples")
    names = [name.strip().lower() for name in table[0]]
    try:
        rows = np.array([[float(v) for v in row] for row in table[1:] if row], np.float64)
    except ValueError as error:
        raise RecordingError(f"{path}: a value is not a number ({error})") from None
    if rows.ndim != 2 or rows.shape[1] != len(names):
        raise RecordingError(f"{path}: rows must have {len(names)} values, as the header")
    return _log_from_rows(path, names, rows, quat_order, units)


def write_robot_log(path: Path, times: np.ndarray, poses: np.ndarray, widths: np.ndarray,
                    quat_order: str) -> None:
    """CSV with unnamed quaternion columns q0..q3 in `quat_order` (how many loggers write
    them, which is why the importer needs --quat_order)."""
    quat = rotation_to_quaternion(poses[:, :3, :3], quat_order)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["timestamp", "x", "y", "z", "q0", "q1", "q2", "q3", "gripper"])
        for t, pose, q, width in zip(times, poses, quat, widths):
            writer.writerow([repr(float(v)) for v in (t, *pose[:3, 3], *q, width)])


# ----------------------------------------------------------------------------- hand-eye


def read_handeye(path: Path, quat_order: str) -> np.ndarray:
    """The camera's pose in the base frame, T_c2b [4, 4] (module docstring)."""
    if not path.is_file():
        raise RecordingError(f"{path}: file missing (the hand-eye calibration)")
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml", ".json"):
        try:
            data = json.loads(path.read_text()) if suffix == ".json" \
                else yaml.safe_load(path.read_text())
        except (ValueError, yaml.YAMLError) as error:
            raise RecordingError(f"{path}: cannot be parsed ({type(error).__name__})") from None
        block = data.get("transformation", data) if isinstance(data, dict) else None
        keys = ("x", "y", "z", "qw", "qx", "qy", "qz")
        if not isinstance(block, dict) or any(k not in block for k in keys):
            raise RecordingError(f"{path}: transformation: needs keys {', '.join(keys)}")
        try:
            values = {k: float(block[k]) for k in keys}
        except (TypeError, ValueError):
            raise RecordingError(f"{path}: transformation: values must be numbers") from None
        rotation = quaternion_to_rotation(
            np.array([values["qw"], values["qx"], values["qy"], values["qz"]]), "wxyz")
        return transforms.pose(rotation, [values["x"], values["y"], values["z"]])
    try:
        numbers = np.loadtxt(path, dtype=np.float64).ravel()
    except ValueError:
        raise RecordingError(f"{path}: must hold 7 numbers (x y z quaternion) or a 4 x 4") from None
    if numbers.size == 16:
        return numbers.reshape(4, 4)
    if numbers.size == 7:
        return transforms.pose(quaternion_to_rotation(numbers[3:], quat_order), numbers[:3])
    raise RecordingError(f"{path}: holds {numbers.size} numbers; expected 7 (x y z and a "
                         "quaternion) or 16 (a 4 x 4)")


def write_handeye_txt(path: Path, T_c2b: np.ndarray, quat_order: str) -> None:
    q = rotation_to_quaternion(T_c2b[:3, :3], quat_order)
    path.write_text(" ".join(repr(float(v)) for v in (*T_c2b[:3, 3], *q)) + "\n")


def write_handeye_yaml(path: Path, T_c2b: np.ndarray) -> None:
    """easy_handeye's layout (eye on base: the camera in the robot base frame)."""
    q = rotation_to_quaternion(T_c2b[:3, :3], "wxyz")
    block = {"x": float(T_c2b[0, 3]), "y": float(T_c2b[1, 3]), "z": float(T_c2b[2, 3]),
             "qw": float(q[0]), "qx": float(q[1]), "qy": float(q[2]), "qz": float(q[3])}
    path.write_text(yaml.safe_dump({"eye_on_hand": False, "robot_base_frame": "base",
                                    "tracking_base_frame": "camera",
                                    "transformation": block}, sort_keys=False))


# ----------------------------------------------------------------------------- a recording


@dataclasses.dataclass(frozen=True)
class LabRecording:
    """Where one recording's files are (module docstring), as import_demo.py's flags
    name them.

    Attributes:
      rgbd: the folder with depth/, optional rgb/, cam_K.txt, optional timestamps.txt.
      masks: one sub-folder of SAM2 masks per object.
      poses: FoundationPose's output, one sub-folder per object.
      meshes: object name -> scanned mesh file.
      categories: object name -> category (mug, kettle, ...).
      robot_log: the robot's EE log (.csv or .npy).
      handeye: the hand-eye calibration file.
      empty_depth: the empty workspace's depth PNG.
      annotation: optional annotation.json with points in the mesh files' frames and
        units (as clicked on the scan).
      task: optional task name for meta.json.
    """

    rgbd: Path
    masks: Path
    poses: Path
    meshes: dict[str, Path]
    categories: dict[str, str]
    robot_log: Path
    handeye: Path
    empty_depth: Path
    annotation: Path | None = None
    task: str | None = None
