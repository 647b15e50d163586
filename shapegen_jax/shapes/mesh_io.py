"""Loading real meshes into the canonical object frame, in metres, with the unit-cube
normalization that SDFs and warps use.

Real meshes (ShapeNet models, SAM3D generations, phone scans, part files) arrive in
their own up axis, with no scale, as scenes of several geometries, and messy
(duplicated or flipped faces, degenerate triangles, holes). This module turns a file or
a directory of part files into ONE `trimesh.Trimesh`:

    mesh, info = load_shape("mug.obj", up_axis="y", front_axis="-z", category="mug")
    mesh_unit, norm = normalize_to_unit_cube(mesh)      # u = norm.scale * x + norm.offset

Canonical frame (ARCHITECTURE.md, "Conventions"): z up, base on z = 0, centred on the
body axis; the category's front (mug handle, kettle spout) toward +x. `up_axis` names
the file's up direction and `front_axis` the file's front direction; both are mapped by
a proper rotation (det +1, never a reflection). ShapeNet mugs and kettles are y-up with
the handle (mug) or spout (kettle) toward -z: `up_axis="y", front_axis="-z"`.

`front_axis="auto"` finds the front from the geometry, for scans and models that come
with any yaw (mugs and kettles; it needs `category`): the mesh is lifted to z up and
centred as without a front, `orientation.estimate_front` finds the azimuth of the
handle (mug) or spout (kettle), the mesh turns about z to bring it to +x and is
centred again. A shape too symmetric to tell its front raises MeshLoadError rather
than guess; `ShapeInfo.front_confidence` and `front_detail` say how sure it was.

Body axis. By default (`center="base"`) the xy origin is the centre of the bounding box
of the cross-section 5% of the height above the base: handles and spouts stick out
higher up, so near the base the section is the body alone and its centre is the body
axis. Where that section is empty or degenerate the xy bounding-box centre is used;
`center="bbox"` always uses it.

Scale. Files carry no trustworthy unit. `metric_size` (metres, the largest extent of the
bounding box; experiment scripts expose it as `--metric_size`) wins; else the
category's `CATEGORY_TYPICAL_SIZE`; else the file's units are taken as metres (phone
scans are metric).

Every bad input raises `MeshLoadError` with one line "<path>: <problem>".
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import os
from pathlib import Path
from typing import Iterator

import numpy as np
import trimesh

from shapegen_jax.errors import ConfigError, MeshLoadError
from shapegen_jax.shapes.orientation import FrontEstimate, estimate_front

# Largest bounding-box extent of a typical object of the category, in metres. Used when
# a mesh carries no scale and no explicit `metric_size` is given.
CATEGORY_TYPICAL_SIZE = {"mug": 0.10, "kettle": 0.20, "hammer": 0.30}

MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")

# A mesh needs at least this many non-degenerate faces to have a surface worth sampling
# (a tetrahedron is the smallest closed surface).
MIN_FACES = 4
# Relative tolerances, as fractions of the largest bounding-box extent L: a face is
# degenerate below area (FACE_AREA_TOL * L)^2, a mesh is flat (coplanar or collinear)
# when its thinnest principal extent is below FLAT_TOL * L.
FACE_AREA_TOL = 1e-7
FLAT_TOL = 1e-6
# The base cross-section used to find the body axis sits this far up the height.
BASE_SECTION_HEIGHT = 0.05

_AXES = {
    "x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0),
    "-x": (-1.0, 0.0, 0.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0),
}


# ----------------------------------------------------------------------------- loading


@contextlib.contextmanager
def _quiet_trimesh() -> Iterator[None]:
    """Silences trimesh's per-file warnings (missing .mtl files, unknown materials):
    textures are optional here, so those warnings are noise."""
    logger = logging.getLogger("trimesh")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _check_file(path: Path) -> None:
    if not path.exists():
        raise MeshLoadError(f"{path}: file does not exist")
    if path.is_dir():
        raise MeshLoadError(f"{path}: is a directory, not a mesh file (use load_part_meshes)")
    if path.suffix.lower() not in MESH_EXTENSIONS:
        raise MeshLoadError(
            f"{path}: unknown mesh extension '{path.suffix}'; supported: "
            + ", ".join(MESH_EXTENSIONS))
    if path.stat().st_size == 0:
        raise MeshLoadError(f"{path}: file is empty")


def _scene_to_mesh(scene: trimesh.Scene) -> trimesh.Trimesh | None:
    """Concatenates every triangle geometry of a scene, each moved by its scene-graph
    transform. Returns None when the scene holds no triangles."""
    meshes = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry.get(geometry_name)
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        placed = geometry.copy()
        placed.apply_transform(transform)
        meshes.append(placed)
    if not meshes:
        return None
    if len(meshes) == 1:
        return meshes[0]
    try:
        return trimesh.util.concatenate(meshes)
    except Exception:  # noqa: BLE001 - visuals that cannot be merged: geometry only
        return _concatenate_geometry(meshes)


def _concatenate_geometry(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Vertices and faces of several meshes in one mesh, without visuals."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return trimesh.Trimesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + offset for m, offset in zip(meshes, offsets)]),
        process=False)


def _read_scene(path: Path) -> trimesh.Scene:
    """Reads a file with materials when possible, else geometry only (a texture that
    is missing or cannot be decoded must never stop a load)."""
    with _quiet_trimesh():
        try:
            return trimesh.load_scene(str(path), process=False)
        except Exception as first_error:  # noqa: BLE001 - any trimesh failure is retried
            if path.suffix.lower() != ".obj":
                raise first_error
            return trimesh.load_scene(str(path), process=False, skip_materials=True)


# The meshes load_mesh read last, by (resolved path, content hash, clean): a run reads a
# demo's object meshes several times (its tasks, replays and generation each load the
# demo), and parsing a 115k-vertex OBJ takes about a second (hashing it, 20 ms). An
# edited file is read again. Only the file itself is hashed: an OBJ's material or
# texture edited beside it is not seen until the process restarts.
LOADED_MESHES_KEPT = 16
_LOADED: dict[tuple, trimesh.Trimesh] = {}


def load_mesh(path: str | os.PathLike, clean: bool = True) -> trimesh.Trimesh:
    """Loads a mesh file (OBJ, PLY, STL, GLB/GLTF, OFF) as ONE triangle mesh, in the
    file's own coordinates and units.

    Scenes and multi-object files are merged with their scene-graph transforms applied.
    Materials and textures are kept when trimesh can read them, and dropped otherwise.
    With `clean`, duplicate vertices are merged and degenerate and duplicate faces
    (including flipped copies of a face) dropped; see `clean_mesh`.

    Raises MeshLoadError ("<path>: <problem>") for a missing, empty, unreadable or
    non-mesh file, an unknown extension, non-finite vertices, or a degenerate or too
    small mesh.
    """
    path = Path(path)
    _check_file(path)
    key = (str(path.resolve()), hashlib.sha1(path.read_bytes()).hexdigest(), clean)
    if key not in _LOADED:
        try:
            scene = _read_scene(path)
        except Exception as error:  # noqa: BLE001 - one clear line instead of a deep traceback
            reason = (str(error).strip().splitlines()[0] if str(error).strip()
                      else type(error).__name__)
            raise MeshLoadError(f"{path}: cannot be read as a mesh ({reason})") from None
        mesh = _scene_to_mesh(scene)
        if mesh is None:
            raise MeshLoadError(f"{path}: contains no triangles (empty or not a mesh file)")
        _LOADED[key] = _validated(mesh, path, clean)
        while len(_LOADED) > LOADED_MESHES_KEPT:
            del _LOADED[next(iter(_LOADED))]
    # A copy: callers move and rescale what they get.
    return _LOADED[key].copy()


def _validated(mesh: trimesh.Trimesh, source: str | os.PathLike,
               clean: bool) -> trimesh.Trimesh:
    # The raw mesh first, so the message names the real problem (identical vertices,
    # zero area) rather than what cleanup left of it (no faces).
    validate_mesh(mesh, source)
    if clean:
        mesh, _ = clean_mesh(mesh)
        validate_mesh(mesh, source)
    return mesh


def load_part_meshes(directory: str | os.PathLike,
                     clean: bool = True) -> tuple[trimesh.Trimesh, np.ndarray, list[str]]:
    """Loads every mesh file of a directory (e.g. a kettle's body/handle/lid/spout .obj)
    and merges them, labelling each face with its part.

    Part files are taken in sorted file-name order; a part's name is its file stem.

    Returns:
      mesh: the merged mesh, in the files' coordinates and units (parts are not welded
        together: each keeps its own vertices).
      face_parts: [F] int, index into part_names of each face of `mesh`.
      part_names: [P] names, e.g. ["body", "handle", "lid", "spout"].
    """
    directory = Path(directory)
    if not directory.exists():
        raise MeshLoadError(f"{directory}: directory does not exist")
    if not directory.is_dir():
        raise MeshLoadError(f"{directory}: is not a directory of part meshes")
    files = sorted(p for p in directory.iterdir()
                   if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
    if not files:
        raise MeshLoadError(
            f"{directory}: no part mesh files ({', '.join(MESH_EXTENSIONS)}) in directory")
    parts = [load_mesh(p, clean=clean) for p in files]
    names = [p.stem for p in files]
    if len(set(names)) != len(names):
        raise MeshLoadError(f"{directory}: two part files share a name: {sorted(names)}")
    mesh = _concatenate_geometry(parts)
    face_parts = np.concatenate(
        [np.full(len(p.faces), i, dtype=np.int32) for i, p in enumerate(parts)])
    return mesh, face_parts, names


# ----------------------------------------------------------------------------- cleanup


def clean_mesh(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Light cleanup that leaves the geometry as it is: merges vertices at the same
    position, drops degenerate (near zero-area) faces, duplicate faces (a flipped copy
    counts as a duplicate: double-sided models repeat every face reversed) and
    unreferenced vertices.

    Returns:
      mesh: the cleaned copy.
      kept_faces: [F'] int, index of each kept face in the input's faces, so per-face
        labels can follow the cleanup.
    """
    mesh = mesh.copy()
    # Positions only: UV seams and split normals would otherwise keep coincident
    # vertices apart and make a closed surface look open.
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    kept = np.arange(len(mesh.faces))
    if len(mesh.faces):
        scale = float(np.max(mesh.extents)) if len(mesh.vertices) else 0.0
        # Twice the area over the longest edge is the triangle's smallest height.
        nondegenerate = mesh.nondegenerate_faces(height=max(scale, 1e-30) * FACE_AREA_TOL)
        mesh.update_faces(nondegenerate)
        kept = kept[nondegenerate]
        unique = np.asarray(mesh.unique_faces())
        # trimesh returns a mask in some versions and indices in others.
        unique = np.flatnonzero(unique) if unique.dtype == bool else np.sort(unique)
        mesh.update_faces(unique)
        kept = kept[unique]
    mesh.remove_unreferenced_vertices()
    return mesh, kept


def validate_mesh(mesh: trimesh.Trimesh, source: str | os.PathLike = "<mesh>") -> None:
    """Raises MeshLoadError ("<source>: <problem>") if the mesh cannot be used for SDFs
    and sampling: non-finite vertices, no faces, fewer than MIN_FACES non-degenerate
    faces, zero surface area, or all vertices identical, collinear or coplanar."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    if not np.all(np.isfinite(vertices)):
        raise MeshLoadError(f"{source}: vertices contain NaN or inf")
    if len(faces) == 0 or len(vertices) == 0:
        raise MeshLoadError(f"{source}: mesh has no faces")
    used = vertices[np.unique(faces)]
    extent = float(np.max(used.max(axis=0) - used.min(axis=0)))
    if extent <= 0.0:
        raise MeshLoadError(f"{source}: all vertices are identical (degenerate mesh)")
    triangles = vertices[faces]
    areas = 0.5 * np.linalg.norm(
        np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    good = areas > (FACE_AREA_TOL * extent) ** 2
    if not good.any():
        raise MeshLoadError(f"{source}: all faces have zero area (degenerate mesh)")
    if int(good.sum()) < MIN_FACES:
        raise MeshLoadError(
            f"{source}: only {int(good.sum())} non-degenerate faces, too small to sample "
            f"(need at least {MIN_FACES})")
    # Singular values of the centred vertices: the smallest one is the thickness of the
    # point set along its thinnest direction.
    singular = np.linalg.svd(used - used.mean(axis=0), compute_uv=False)
    thinnest = singular[-1] / np.sqrt(len(used))
    if thinnest < FLAT_TOL * extent:
        shape = "collinear" if singular[1] / np.sqrt(len(used)) < FLAT_TOL * extent else "coplanar"
        raise MeshLoadError(f"{source}: all vertices are {shape}; a flat mesh has no inside")


# ----------------------------------------------------------------------------- frames


def axis_vector(name: str) -> np.ndarray:
    """'x', 'y', 'z', '-x', '-y', '-z' -> unit vector [3]."""
    key = str(name).strip().lower().lstrip("+")
    if key not in _AXES:
        raise ConfigError(f"unknown axis '{name}'; use one of " + ", ".join(_AXES))
    return np.array(_AXES[key])


def canonical_rotation(up_axis: str = "y", front_axis: str | None = None) -> np.ndarray:
    """Proper rotation [3, 3] (det +1) taking the file's `up_axis` to +z and, if given,
    its `front_axis` to +x. Without `front_axis` the rotation is the smallest one that
    lifts `up_axis` to +z (a y-up file turns about x: y -> z, z -> -y).

    Apply as x_canonical = R @ x_file.
    """
    up = axis_vector(up_axis)
    if front_axis is not None:
        front = axis_vector(front_axis)
        if abs(float(front @ up)) > 0.5:
            raise ConfigError(
                f"front_axis '{front_axis}' must be perpendicular to up_axis '{up_axis}'")
        # Rows are the file-frame directions that become x, y, z: right-handed because
        # y = z cross x.
        return np.stack([front, np.cross(up, front), up])
    z = np.array([0.0, 0.0, 1.0])
    cos = float(up @ z)
    if cos > 0.5:
        return np.eye(3)
    if cos < -0.5:
        # Upside down: half a turn about x keeps x and flips y and z.
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(up, z)
    axis /= np.linalg.norm(axis)
    # Quarter turn about `axis` (Rodrigues with sin = 1, cos = 0).
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + k + k @ k


def body_axis_xy(mesh: trimesh.Trimesh, center: str = "base") -> np.ndarray:
    """xy of the body axis [2] of a z-up mesh (see the module docstring)."""
    bounds = np.asarray(mesh.bounds)
    bbox_xy = bounds.mean(axis=0)[:2]
    if center == "bbox":
        return bbox_xy
    if center != "base":
        raise ConfigError(f"unknown center '{center}'; use 'base' or 'bbox'")
    height = bounds[1, 2] - bounds[0, 2]
    z_section = bounds[0, 2] + BASE_SECTION_HEIGHT * height
    try:
        segments = trimesh.intersections.mesh_plane(
            mesh, plane_normal=[0.0, 0.0, 1.0], plane_origin=[0.0, 0.0, z_section])
    except Exception:  # noqa: BLE001 - a failed section only means: use the bbox
        return bbox_xy
    points = np.asarray(segments).reshape(-1, 3)
    if len(points) < 3:
        return bbox_xy
    section_extent = points[:, :2].max(axis=0) - points[:, :2].min(axis=0)
    # A section much smaller than the footprint (a single foot, a sliver) says little
    # about the body axis.
    if np.min(section_extent) < 0.05 * np.max(mesh.extents[:2]):
        return bbox_xy
    return 0.5 * (points[:, :2].max(axis=0) + points[:, :2].min(axis=0))


def _is_auto(front_axis: str | None) -> bool:
    return isinstance(front_axis, str) and front_axis.strip().lower() == "auto"


def _recentre(moved: trimesh.Trimesh, transform: np.ndarray, center: str) -> np.ndarray:
    """Translates `moved` in place so its base lies on z = 0 and its body axis on
    x = y = 0; returns `transform` [4, 4] followed by that translation."""
    axis_xy = body_axis_xy(moved, center)
    shift = np.eye(4)
    shift[:3, 3] = [-axis_xy[0], -axis_xy[1], -float(moved.bounds[0, 2])]
    moved.apply_translation(shift[:3, 3])
    return shift @ transform


def _canonical(mesh: trimesh.Trimesh, up_axis: str, front_axis: str | None, center: str,
               category: str | None, source: str
               ) -> tuple[trimesh.Trimesh, np.ndarray, FrontEstimate | None]:
    """to_canonical_frame, plus the FrontEstimate of front_axis="auto" (else None)."""
    auto = _is_auto(front_axis)
    if auto and category is None:
        raise ConfigError(f"{source}: front_axis auto needs the category (mug or kettle)")
    transform = np.eye(4)
    transform[:3, :3] = canonical_rotation(up_axis, None if auto else front_axis)
    moved = mesh.copy()
    moved.apply_transform(transform)
    transform = _recentre(moved, transform, center)
    if not auto:
        return moved, transform, None
    estimate = estimate_front(moved, category, source=source)
    # Turn about z by -angle, about the body axis: the front's azimuth goes to 0 (+x).
    offset = np.asarray(estimate.detail["axis_offset"], np.float64)
    cos, sin = np.cos(estimate.angle), np.sin(estimate.angle)
    yaw = np.eye(4)
    yaw[:2, :2] = [[cos, sin], [-sin, cos]]
    yaw[:2, 3] = -yaw[:2, :2] @ offset
    moved.apply_transform(yaw)
    if np.any(offset):
        # The refit found the base section off the body (a handle reaching the base):
        # the refit axis is now at x = y = 0; only the base goes to z = 0.
        lift = np.eye(4)
        lift[2, 3] = -float(moved.bounds[0, 2])
        moved.apply_transform(lift)
        return moved, lift @ yaw @ transform, estimate
    # Re-centre: the bounding box of the base section is not yaw-invariant, so its
    # centre moves a little with the turn.
    return moved, _recentre(moved, yaw @ transform, center), estimate


def to_canonical_frame(mesh: trimesh.Trimesh, up_axis: str = "y",
                       front_axis: str | None = None, center: str = "base",
                       category: str | None = None,
                       source: str = "<mesh>") -> tuple[trimesh.Trimesh, np.ndarray]:
    """Rotates a mesh into the canonical frame: `up_axis` -> +z, `front_axis` -> +x,
    then translates it so the base lies on z = 0 and the body axis (see
    `body_axis_xy`) on x = y = 0. Units are unchanged.

    front_axis "auto" finds the front from the geometry (module docstring); it needs
    `category` ("mug" or "kettle") and names `source` in its errors.

    Returns:
      mesh: the moved copy.
      transform: [4, 4] rigid transform (proper rotation) from file to canonical frame.
    """
    moved, transform, _ = _canonical(mesh, up_axis, front_axis, center, category, source)
    return moved, transform


def metric_scale(mesh: trimesh.Trimesh, metric_size: float | None = None,
                 category: str | None = None) -> float:
    """Factor that brings a mesh to metres: makes the largest bounding-box extent
    `metric_size` (metres), else the category's typical size, else 1 (the file's units
    are taken to be metres)."""
    if metric_size is None and category is None:
        return 1.0
    if metric_size is None:
        if category not in CATEGORY_TYPICAL_SIZE:
            raise ConfigError(
                f"no typical size for category '{category}'; known: "
                + ", ".join(CATEGORY_TYPICAL_SIZE) + " (or pass --metric_size)")
        metric_size = CATEGORY_TYPICAL_SIZE[category]
    metric_size = float(metric_size)
    if not np.isfinite(metric_size) or metric_size <= 0.0:
        raise ConfigError(f"metric_size must be a positive number of metres, got {metric_size}")
    return metric_size / float(np.max(mesh.extents))


# ----------------------------------------------------------------------------- unit cube


@dataclasses.dataclass(frozen=True)
class Normalization:
    """Similarity into the unit cube: u = scale * x + offset (x in metres).

    Attributes:
      scale: float, unit-cube units per metre.
      offset: [3] float64.
    """

    scale: float
    offset: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "offset", np.asarray(self.offset, dtype=np.float64).reshape(3))

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        """points: [..., 3] metres -> [..., 3] unit-cube coordinates."""
        return self.scale * np.asarray(points, dtype=np.float64) + self.offset

    def to_metric(self, points: np.ndarray) -> np.ndarray:
        """points: [..., 3] unit-cube coordinates -> [..., 3] metres."""
        return (np.asarray(points, dtype=np.float64) - self.offset) / self.scale

    def distance_to_metric(self, distances: np.ndarray) -> np.ndarray:
        """SDF values or lengths in unit-cube units -> metres."""
        return np.asarray(distances, dtype=np.float64) / self.scale

    def to_dict(self) -> dict:
        """JSON-able {"scale": float, "offset": [x, y, z]}."""
        return {"scale": self.scale, "offset": [float(v) for v in self.offset]}

    @classmethod
    def from_dict(cls, data: dict) -> "Normalization":
        try:
            return cls(scale=float(data["scale"]), offset=np.asarray(data["offset"], float))
        except (KeyError, TypeError, ValueError) as error:
            raise ConfigError(f"bad normalization record {data!r}: {error}") from None

    def __eq__(self, other) -> bool:
        return (isinstance(other, Normalization) and self.scale == other.scale
                and np.array_equal(self.offset, other.offset))

    def __hash__(self) -> int:
        return hash((self.scale, tuple(self.offset)))


def unit_cube_normalization(mesh: trimesh.Trimesh) -> Normalization:
    """The paper's normalization: the largest bounding-box extent becomes 1 and the
    bounding-box centre goes to (0.5, 0.5, 0.5)."""
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    scale = 1.0 / float(np.max(bounds[1] - bounds[0]))
    return Normalization(scale=scale, offset=0.5 - scale * bounds.mean(axis=0))


def normalize_to_unit_cube(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, Normalization]:
    """Returns the mesh moved into the unit cube (largest extent 1, bbox centre at
    0.5) and the Normalization that did it."""
    norm = unit_cube_normalization(mesh)
    unit = mesh.copy()
    unit.vertices = norm.to_unit(mesh.vertices)
    return unit, norm


# ----------------------------------------------------------------------------- one call


@dataclasses.dataclass
class ShapeInfo:
    """Where a loaded shape came from and how it was moved.

    Attributes:
      source: the file or part directory.
      file_to_metric: [4, 4] similarity (uniform scale times a proper rotation, plus a
        translation) from file coordinates to the metric canonical frame.
      metric_scale: the uniform scale in it (metres per file unit).
      face_parts: [F] int part index per face, or None for a single file.
      part_names: part names (file stems), or None.
      front_confidence: with front_axis "auto", how sure the front is (0 to 1), else
        None.
      front_detail: with front_axis "auto", the JSON-able numbers behind it
        (orientation.FrontEstimate.detail), else None.
    """

    source: str
    file_to_metric: np.ndarray
    metric_scale: float
    face_parts: np.ndarray | None = None
    part_names: list[str] | None = None
    front_confidence: float | None = None
    front_detail: dict | None = None


def load_shape(path: str | os.PathLike, up_axis: str = "z", front_axis: str | None = None,
               metric_size: float | None = None, category: str | None = None,
               center: str = "base") -> tuple[trimesh.Trimesh, ShapeInfo]:
    """Loads a mesh file or a directory of part files into the metric canonical frame
    (z up, base on z = 0, body axis at x = y = 0, front toward +x, metres).

    Args:
      path: a mesh file, or a directory of part meshes (see load_part_meshes).
      up_axis: the file's up direction, e.g. "y" for ShapeNet, glTF and phone scans.
      front_axis: the file's front direction (mug handle, kettle spout), e.g. "-z" for
        ShapeNet mugs and kettles; None keeps the smallest rotation; "auto" finds it
        from the geometry (needs `category`; MeshLoadError if the shape is too
        symmetric).
      metric_size: largest bounding-box extent in metres (the `--metric_size` flag).
      category: falls back to CATEGORY_TYPICAL_SIZE[category] without metric_size;
        tells front_axis "auto" what to look for.
      center: "base" or "bbox", how the body axis is found (module docstring).

    Returns:
      mesh: the cleaned mesh in metres, canonical frame.
      info: ShapeInfo (source, file_to_metric transform, part labels if any).
    """
    path = Path(path)
    face_parts, part_names = None, None
    if path.is_dir():
        mesh, face_parts, part_names = load_part_meshes(path)
    else:
        mesh = load_mesh(path)
    canonical, rigid, front = _canonical(mesh, up_axis, front_axis, center, category,
                                         source=str(path))
    scale = metric_scale(canonical, metric_size=metric_size, category=category)
    canonical.apply_scale(scale)
    file_to_metric = np.diag([scale, scale, scale, 1.0]) @ rigid
    return canonical, ShapeInfo(source=str(path), file_to_metric=file_to_metric,
                                metric_scale=scale, face_parts=face_parts,
                                part_names=part_names,
                                front_confidence=None if front is None else front.confidence,
                                front_detail=None if front is None else front.detail)


__all__ = [
    "CATEGORY_TYPICAL_SIZE", "MESH_EXTENSIONS", "Normalization", "ShapeInfo",
    "axis_vector", "body_axis_xy", "canonical_rotation", "clean_mesh", "load_mesh",
    "load_part_meshes", "load_shape", "metric_scale", "normalize_to_unit_cube",
    "to_canonical_frame", "unit_cube_normalization", "validate_mesh",
]
