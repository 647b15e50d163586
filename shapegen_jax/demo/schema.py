"""The source-demo folder's schema: what a robot user records with an RGB-D camera, SAM2 and
FoundationPose, and what function-aware generation reads.

    demo/
      meta.json            {"intrinsics": [[fx,0,cx],[0,fy,cy],[0,0,1]], "width": W,
                            "height": H, "depth_scale": 0.001, "T_c2b": [[4x4]], "fps": 10,
                            "objects": {"<name>": {"category": "mug", "up_axis": "z",
                                        "front_axis": "x", "center": "base"}},
                            "task": "hang_mug"}                 # task optional
      rgb/%06d.png         optional, 8-bit RGB
      depth/%06d.png       uint16, depth_scale metres per unit (millimetres), 0 = no reading
      masks/<name>/%06d.png  8-bit, 0 background / 255 object
      poses/<name>.npy     [L, 4, 4] mesh-file frame -> camera (FoundationPose)
      actions.npy          [L, 4, 4] end-effector pose in the robot base frame
      gripper.npy          [L] gripper width, metres
      empty_depth.png      uint16, the empty workspace
      meshes/<name>.obj    the scanned S_a, metres (.ply/.stl/.off/.glb also read)
      annotation.json      the paper's schema, see annotation.py

    demo = load_demo("demos/hang_mug_0", library_categories=["mug"])
    depth = demo.depth(12)                   # [H, W] float32 metres
    T = demo.objects["mug"].poses[12]        # canonical mug frame -> camera

Canonical frames. The annotator clicks keypoints on the mesh file and FoundationPose
tracks the mesh file's frame, but generation works in the object's canonical frame (z
up, base on z = 0, centred on the body axis, front toward +x; see shapes/mesh_io.py).
meta.json's `up_axis`/`front_axis` (default "z"/"x") say how the file is oriented, and
`center` (default "base") how its origin is found:

  "base"  mesh_io.load_shape's rule: after the rotation (up -> +z, front -> +x) the mesh
          is TRANSLATED so its base lies on z = 0 and its body axis on x = y = 0, the
          body axis being the centre of the bounding box of the cross-section 5% up the
          height. Right for scans with an arbitrary origin. Note: where a mug's handle
          reaches that low, the section includes the handle and the "axis" moves toward
          it (procedural mug seed 1: 7 mm).
  "bbox"  the same with the xy bounding-box centre as the axis.
  "none"  rotation only: the file's origin is kept. write_demo writes this, since its
          meshes are canonical already, so poses and keypoints come back bit for bit.

That gives the rigid `file_to_canonical` F [4, 4], and everything in a SourceDemo is
in canonical frames:

    mesh_canonical = F · mesh_file
    poses_canonical[t] = poses_file[t] @ inv(F)     # so poses·points is unchanged
    points_canonical = F · points_file              # annotation keypoints, anchors

No rescale: load_shape gets neither metric_size nor a category, so its scale is exactly
1 (the same as metric_size = the mesh's own largest extent, without the float round
trip): a demo mesh is metric already. With "z"/"x" a mesh that already satisfies the
chosen centring gets F = identity: translations under SNAP_TRANSLATION (1 micron; the
body-axis section of a marching-cubes mesh is off by ~5e-9 m) are rounding, and dropped.

Validation. `load_demo` checks everything before it returns, and raises DemoFormatError
with one line "<file>: <field>: <problem>" for: a missing file or folder, bad JSON,
meta.json fields that are missing or of the wrong shape (K 3x3, T_c2b rigid, ...), a
frame count that disagrees between depth/, rgb/, masks/<name>/, poses, actions and
gripper, missing frames (gaps in the %06d numbering), an image of the wrong size or
dtype, poses or actions that are not rigid or contain NaN, everything parse_annotation
checks (tstamps, modes, "ditto" first, "rigid" with < 3 points, gripped without
gripper_keypoint, ...), annotated objects absent from meta.json, a category mismatch, a
category the Shape Library lacks, and keypoints more than KEYPOINT_TOLERANCE (1 cm)
from the scanned mesh. Reading stays lazy where that is cheap: validation reads only
PNG headers (size and mode), and `depth(t)` reads one PNG.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import re
from typing import Any, Mapping

import cv2
import jax
import numpy as np
from PIL import Image
import trimesh

from shapegen_jax.demo.annotation import Annotation
from shapegen_jax.errors import ConfigError, DemoFormatError
from shapegen_jax.geometry import se3
from shapegen_jax.shapes import mesh_io

META_FILE = "meta.json"
ANNOTATION_FILE = "annotation.json"
ACTIONS_FILE = "actions.npy"
GRIPPER_FILE = "gripper.npy"
EMPTY_DEPTH_FILE = "empty_depth.png"
DEPTH_DIR, RGB_DIR, MASKS_DIR, POSES_DIR, MESHES_DIR = "depth", "rgb", "masks", "poses", "meshes"
# Everything write_demo creates; it clears exactly these before writing again.
DEMO_ENTRIES = (META_FILE, ANNOTATION_FILE, ACTIONS_FILE, GRIPPER_FILE, EMPTY_DEPTH_FILE,
                DEPTH_DIR, RGB_DIR, MASKS_DIR, POSES_DIR, MESHES_DIR)
FRAME_NAME = re.compile(r"^(\d{6})\.png$")

# Max of |R^T R - I|, |det R - 1| and the last row's error (se3.rigidity_error). float32
# pose files from trackers sit near 1e-7; a scaled or sheared matrix is far above.
RIGIDITY_TOLERANCE = 1e-4
# Annotated points farther than this from the scanned surface are a click on the wrong
# object or in the wrong frame (paper: points are clicked on the mesh in Blender).
KEYPOINT_TOLERANCE = 0.01
SNAP_TRANSLATION = 1e-6
DEFAULT_UP_AXIS, DEFAULT_FRONT_AXIS, DEFAULT_CENTER = "z", "x", "base"
CENTERS = ("base", "bbox", "none")

# PIL modes by image kind. PIL reads only the header, so checking all frames is cheap.
DEPTH_MODES = ("I;16", "I;16B", "I;16L")
MASK_MODES = ("L", "1")
RGB_MODES = ("RGB",)


# ----------------------------------------------------------------------------- records


@dataclasses.dataclass(frozen=True)
class CameraMeta:
    """The camera part of meta.json.

    Attributes:
      intrinsics: [3, 3] float64 K (OpenCV pinhole, pixels).
      width, height: image size W, H in pixels.
      depth_scale: metres per depth-PNG unit (0.001: millimetres).
      T_c2b: [4, 4] float64, camera frame -> robot base frame (p_b = T_c2b p_c).
      fps: frames per second of the recording.
    """

    intrinsics: np.ndarray
    width: int
    height: int
    depth_scale: float
    T_c2b: np.ndarray
    fps: float

    def __post_init__(self):
        object.__setattr__(self, "intrinsics", np.asarray(self.intrinsics, np.float64))
        object.__setattr__(self, "T_c2b", np.asarray(self.T_c2b, np.float64))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "depth_scale", float(self.depth_scale))
        object.__setattr__(self, "fps", float(self.fps))

    def to_json(self) -> dict:
        fps = int(self.fps) if float(self.fps).is_integer() else float(self.fps)
        return {"intrinsics": self.intrinsics.tolist(), "width": self.width,
                "height": self.height, "depth_scale": self.depth_scale,
                "T_c2b": self.T_c2b.tolist(), "fps": fps}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = META_FILE) -> "CameraMeta":
        """Validates the camera fields of a meta.json dict; DemoFormatError on failure."""
        intrinsics = matrix_field(data, "intrinsics", (3, 3), source)
        if not np.allclose(intrinsics[2], [0.0, 0.0, 1.0]) or intrinsics[0, 0] <= 0 \
                or intrinsics[1, 1] <= 0:
            raise DemoFormatError(f"{source}: intrinsics: must be [[fx,0,cx],[0,fy,cy],"
                                  f"[0,0,1]] with fx, fy > 0, got {intrinsics.tolist()}")
        T_c2b = matrix_field(data, "T_c2b", (4, 4), source)
        error = float(rigidity_errors(T_c2b)[0])
        if not error < RIGIDITY_TOLERANCE:
            raise DemoFormatError(f"{source}: T_c2b: not a rigid transform (rigidity error "
                                  f"{error:.3g} > {RIGIDITY_TOLERANCE:g})")
        return cls(intrinsics=intrinsics, width=positive_field(data, "width", source, integer=True),
                   height=positive_field(data, "height", source, integer=True),
                   depth_scale=positive_field(data, "depth_scale", source),
                   T_c2b=T_c2b, fps=positive_field(data, "fps", source))


@dataclasses.dataclass(frozen=True)
class DemoObject:
    """One tracked object, in its canonical frame.

    Attributes:
      name: key in meta.json objects (and masks/, poses/, meshes/).
      category: e.g. "mug".
      mesh: the scanned S_a, trimesh, metres, canonical frame (cleaned by mesh_io).
      poses: [L, 4, 4] float64, canonical object frame -> camera, per frame.
      file_to_canonical: [4, 4] float64 rigid F, mesh-file frame -> canonical frame.
      mesh_path: the mesh file it was read from.
      up_axis, front_axis: the mesh file's up and front directions (meta.json).
      center: how the canonical origin was found ("base", "bbox" or "none").
    """

    name: str
    category: str
    mesh: trimesh.Trimesh
    poses: np.ndarray
    file_to_canonical: np.ndarray
    mesh_path: Path | None = None
    up_axis: str = DEFAULT_UP_AXIS
    front_axis: str = DEFAULT_FRONT_AXIS
    center: str = DEFAULT_CENTER


@dataclasses.dataclass
class SourceDemo:
    """A validated source demo (see load_demo). Images are read lazily from `root`.

    Attributes:
      root: the demo folder.
      camera: CameraMeta.
      num_frames: L.
      objects: name -> DemoObject (canonical meshes and poses).
      actions: [L, 4, 4] float64, end-effector pose in the base frame.
      gripper: [L] float64, gripper width in metres.
      empty_depth: [H, W] float32 metres, the empty workspace (0 = no reading).
      annotation: Annotation with every point in its object's canonical frame (None
        from load_recording, which reads the folder without annotation.json).
      task: meta.json "task", or None.
    """

    root: Path
    camera: CameraMeta
    num_frames: int
    objects: dict[str, DemoObject]
    actions: np.ndarray
    gripper: np.ndarray
    empty_depth: np.ndarray
    annotation: Annotation | None
    task: str | None = None

    @property
    def has_rgb(self) -> bool:
        return (self.root / RGB_DIR).is_dir()

    def _frame(self, t: int) -> int:
        t = int(t)
        if not 0 <= t < self.num_frames:
            raise IndexError(f"frame {t} outside [0, {self.num_frames - 1}] of {self.root}")
        return t

    def depth(self, t: int) -> np.ndarray:
        """Frame t's depth, [H, W] float32 metres (0 = no reading)."""
        path = self.root / DEPTH_DIR / f"{self._frame(t):06d}.png"
        return read_depth(path, self.camera)

    def rgb(self, t: int) -> np.ndarray | None:
        """Frame t's colour image, [H, W, 3] uint8 RGB, or None without rgb/."""
        t = self._frame(t)
        if not self.has_rgb:
            return None
        path = self.root / RGB_DIR / f"{t:06d}.png"
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise DemoFormatError(f"{path}: cannot be read as a PNG")
        return np.ascontiguousarray(image[..., ::-1])  # OpenCV reads BGR

    def mask(self, name: str, t: int) -> np.ndarray:
        """Object `name`'s mask in frame t, [H, W] bool."""
        if name not in self.objects:
            raise KeyError(f"no object '{name}' in {self.root}; objects: "
                           + ", ".join(self.objects))
        path = self.root / MASKS_DIR / name / f"{self._frame(t):06d}.png"
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DemoFormatError(f"{path}: cannot be read as a PNG")
        if image.ndim == 3:
            image = image[..., 0]
        return image > 0

    def depth_stack(self) -> np.ndarray:
        """All depth frames, [L, H, W] float32 metres."""
        return np.stack([self.depth(t) for t in range(self.num_frames)])

    def masks_stack(self, name: str) -> np.ndarray:
        """All masks of object `name`, [L, H, W] bool."""
        return np.stack([self.mask(name, t) for t in range(self.num_frames)])


# ----------------------------------------------------------------------------- small checks


# se3.rigidity_error run op by op compiles ~40 small XLA programs per input shape (3 s
# for a demo). Jitted, and with the batch padded to a multiple of _RIGIDITY_BUCKET with
# identities, it compiles once per process for every demo of up to that many frames.
_rigidity_error_jit = jax.jit(se3.rigidity_error)
_RIGIDITY_BUCKET = 512


def rigidity_errors(transforms: np.ndarray) -> np.ndarray:
    """se3.rigidity_error of transforms [N, 4, 4] -> [N] float (NaN where not finite)."""
    transforms = np.asarray(transforms, np.float64).reshape(-1, 4, 4)
    count = len(transforms)
    padded = -(-max(count, 1) // _RIGIDITY_BUCKET) * _RIGIDITY_BUCKET
    batch = np.tile(np.eye(4), (padded, 1, 1))
    batch[:count] = transforms
    return np.asarray(_rigidity_error_jit(batch), np.float64)[:count]


def matrix_field(data: Mapping[str, Any], key: str, shape: tuple[int, ...], source: str) -> np.ndarray:
    if key not in data:
        raise DemoFormatError(f"{source}: {key}: missing")
    try:
        array = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise DemoFormatError(f"{source}: {key}: must be a {shape} array of numbers") from None
    if array.shape != shape:
        raise DemoFormatError(f"{source}: {key}: must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise DemoFormatError(f"{source}: {key}: contains NaN or inf")
    return array


def positive_field(data: Mapping[str, Any], key: str, source: str, integer: bool = False):
    if key not in data:
        raise DemoFormatError(f"{source}: {key}: missing")
    value = data[key]
    kind = int if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kind) or not np.isfinite(value) \
            or value <= 0:
        what = "a positive integer" if integer else "a positive number"
        raise DemoFormatError(f"{source}: {key}: must be {what}, got {value!r}")
    return value


def frame_count(directory: Path, expected: int | None, reference: str | None) -> int:
    """Number of %06d.png frames in `directory`, which must be numbered 0..L-1 without
    gaps, and equal `expected` (the count of `reference`) when given."""
    if not directory.is_dir():
        raise DemoFormatError(f"{directory}: folder missing")
    indices = []
    for path in directory.iterdir():
        if path.name.startswith(".") or path.suffix.lower() != ".png":
            continue  # .DS_Store, notes, ...: not frames
        match = FRAME_NAME.match(path.name)
        if match is None:
            raise DemoFormatError(f"{path}: frame name must be %06d.png (e.g. 000000.png)")
        indices.append(int(match.group(1)))
    if not indices:
        raise DemoFormatError(f"{directory}: no %06d.png frames")
    count = max(indices) + 1
    missing = sorted(set(range(count)) - set(indices))
    if missing:
        shown = ", ".join(f"{i:06d}.png" for i in missing[:5])
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise DemoFormatError(f"{directory}: missing frame(s) {shown}{more} (frames must be "
                              "numbered from 000000.png without gaps)")
    if expected is not None and count != expected:
        raise DemoFormatError(f"{directory}: {count} frames, but {reference} has {expected}")
    return count


def check_images(directory: Path, count: int, camera: CameraMeta, modes: tuple[str, ...],
                  what: str) -> None:
    """Reads only the PNG headers of frames 0..count-1: size must be W x H and the mode
    one of `modes`."""
    for t in range(count):
        check_image(directory / f"{t:06d}.png", camera, modes, what)


def check_image(path: Path, camera: CameraMeta, modes: tuple[str, ...], what: str) -> None:
    if not path.is_file():
        raise DemoFormatError(f"{path}: file missing")
    try:
        with Image.open(path) as image:
            size, mode, kind = image.size, image.mode, image.format
    except Exception:  # noqa: BLE001 - PIL raises many types for a broken file
        raise DemoFormatError(f"{path}: cannot be read as a PNG") from None
    if kind != "PNG":
        raise DemoFormatError(f"{path}: is {kind}, not a PNG")
    if size != (camera.width, camera.height):
        raise DemoFormatError(f"{path}: size {size[0]}x{size[1]} differs from the depth size "
                              f"{camera.width}x{camera.height} (meta.json width x height)")
    if mode not in modes:
        raise DemoFormatError(f"{path}: must be {what}, got PIL mode {mode}")


def read_depth(path: Path, camera: CameraMeta) -> np.ndarray:
    """uint16 depth PNG -> [H, W] float32 metres."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DemoFormatError(f"{path}: cannot be read as a PNG")
    if raw.dtype != np.uint16 or raw.shape != (camera.height, camera.width):
        raise DemoFormatError(f"{path}: must be uint16 {camera.height}x{camera.width}, "
                              f"got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) * np.float32(camera.depth_scale)


def _surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance [N] of points [N, 3] to the mesh surface (open3d; trimesh's
    proximity query needs rtree, which is not installed)."""
    import open3d as o3d  # lazy: open3d is slow to import and only this check needs it

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    query = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
    return scene.compute_distance(query).numpy().astype(np.float64)


def check_keypoints(annotation: Annotation, objects: dict[str, DemoObject],
                     source: str) -> None:
    """Every annotated point (canonical frame) within KEYPOINT_TOLERANCE of its mesh:
    functional points and gripper_keypoint on the object, anchor points on the anchor."""
    # (object whose mesh the points lie on, field name, points [N, 3]) per check.
    groups: list[tuple[str, str, np.ndarray]] = []
    for name, obj in annotation.objects.items():
        if obj.gripper_keypoint is not None:
            groups.append((name, f"objects.{name}.gripper_keypoint", obj.gripper_keypoint[None]))
        for i, functional in enumerate(obj.functionals):
            if functional.ditto:
                continue  # the same points as an entry already checked
            field = f"objects.{name}.functionals[{i}]"
            groups.append((name, f"{field}.keypoints.points", functional.points))
            if functional.anchor_object is not None:
                groups.append((functional.anchor_object, f"{field}.anchor.points",
                               functional.anchor_points))
    for target in {g[0] for g in groups}:
        mine = [g for g in groups if g[0] == target]
        distances = _surface_distance(objects[target].mesh,
                                      np.concatenate([g[2] for g in mine]))
        start = 0
        for _, field, points in mine:
            chunk = distances[start:start + len(points)]
            start += len(points)
            if np.all(chunk <= KEYPOINT_TOLERANCE):
                continue
            k = int(np.argmax(chunk))
            raise DemoFormatError(
                f"{source}: {field}[{k}]: {chunk[k]:.4f} m from the surface of "
                f"{objects[target].mesh_path} (limit {KEYPOINT_TOLERANCE} m; points are in "
                "the mesh file's frame, metres)")


# ----------------------------------------------------------------------------- loading


def parse_meta_objects(meta: Mapping[str, Any], source: str) -> dict[str, dict]:
    objects = meta.get("objects")
    if objects is None:
        raise DemoFormatError(f"{source}: objects: missing")
    if not isinstance(objects, dict) or not objects:
        raise DemoFormatError(f"{source}: objects: must be a non-empty object of "
                              "name -> {category, up_axis, front_axis}")
    parsed = {}
    for name, entry in objects.items():
        field = f"objects.{name}"
        if not isinstance(entry, dict):
            raise DemoFormatError(f"{source}: {field}: must be an object with a category")
        if not name or "/" in name or name.startswith("."):
            raise DemoFormatError(f"{source}: {field}: not usable as a file name")
        category = entry.get("category")
        if not isinstance(category, str) or not category:
            raise DemoFormatError(f"{source}: {field}.category: must be a string, "
                                  f"got {category!r}")
        up_axis = entry.get("up_axis", DEFAULT_UP_AXIS)
        front_axis = entry.get("front_axis", DEFAULT_FRONT_AXIS)
        try:
            mesh_io.canonical_rotation(str(up_axis), str(front_axis))
        except ConfigError as error:
            raise DemoFormatError(f"{source}: {field}.up_axis/front_axis: {error}") from None
        center = entry.get("center", DEFAULT_CENTER)
        if center not in CENTERS:
            raise DemoFormatError(f"{source}: {field}.center: {center!r} unknown; use "
                                  + ", ".join(CENTERS))
        parsed[name] = {"category": category, "up_axis": str(up_axis),
                        "front_axis": str(front_axis), "center": center}
    return parsed
