"""Signed distance to real (non-watertight) meshes, and the ground-truth SDF samples
that neural SDFs and warps are fitted to (paper appendix "Warping Training").

    field = MeshSDF(mesh_unit)                        # build once per mesh
    sdf = field(points)                               # points [N, 3] -> [N], < 0 inside
    grid = grid_samples(mesh_unit, res=64)            # the paper's grid sampler
    near = surface_samples(mesh_unit, 250_000)        # DeepSDF-style near-surface set
    grid = cached_samples(mesh_unit, kind="grid", res=256)   # computed once, then read
    data = training_samples(mesh_unit, SDFSampleConfig())   # grid + surface, cached

How the sign is found, and why (measured on the meshes in shared/meshes):

- Magnitude: the exact unsigned distance to the triangles (open3d RaycastingScene
  point queries). Only the sign needs care.
- The shared meshes are open in different ways. The ShapeNet mugs 1a97 and 1c9f store
  every face twice, once flipped (dropped here as duplicates); what remains is a
  double-walled, thick surface (inner and outer wall both modelled, 0.025-0.045 file
  units apart) with small holes where the handle meets the body. Mug 5d72 (55
  vertices) is a single sheet: walls and bottom have no thickness and the whole top is
  one open boundary loop. The kettles are single sheets too (one ray hit per wall),
  closed by the lid, with seams and holes in the body wall, an open spout, and
  overlapping parts (lid into body, handle and spout ends into the body wall). The
  rack is watertight.
- Ray parity gets the double-walled mugs right (a ray leaving the cavity crosses walls
  in pairs) and the closed kettle bodies right (most rays from inside cross the body
  sheet once), and is exact on watertight meshes. But it fills the open cavity of
  the single-sheet mug 5d72 (from the cavity most rays cross the sheet once: 22% of
  the grid volume wrongly inside), and overlapping parts give even crossings inside
  the solid. open3d's own `compute_signed_distance(nsamples=7)` behaves like one ray
  here (same errors for nsamples 1 and 7): on the test points of
  tests/test_sdf_samples.py it gets 98% of the mug wall points, 89-96% of the kettle
  body points and 7/32 of the 5d72 cavity points right, and calls one far-outside
  point of kettle_1 inside. Generalized winding numbers behave like soft parity (the
  5d72 cavity has winding ~0.9) and need an orientation double-sided models lack.
- A flood fill from outside on a voxel grid gets the 5d72 cavity right but leaks into
  the kettles through the spout and seams (kettle_1 for band radii below 0.03 of its
  size, kettle_4 below 0.015), leaving hollow shells.
- So `method="robust"` is parity corrected by a flood fill of balls:
    1. majority of `n_rays` ray-parity votes in fixed generic directions (3 rays,
       then 4 more only where the first 3 disagree; this outvotes rays that graze an
       edge or slip through a seam);
    2. points that a ball of radius `hole_radius` * L (L the largest extent) reaches
       from outside without touching the surface are outside. Openings narrower than
       about 2 * hole_radius * L count as closed (kettle spouts and seams); wide ones
       (a mug's top) do not. Such a point lies in a surface-free ball, so this never
       turns a truly inside point of a watertight mesh outside;
    3. open meshes only: points parity calls outside, clearly beyond the reach of the
       balls, from which fewer than 5% of 64 rays escape to infinity, are inside
       (overlapping parts: the mug handle ends inside the wall, the kettle lid).
  `method="auto"` (default) is pure parity for watertight meshes, which then gives the
  exact SDF (checked against a box's analytic SDF to 2e-6), and "robust" otherwise.
- Result on the test points (far outside, mug wall material, mug cavity, handle holes,
  kettle body interior; about 1,800 points): all right with "robust". On a 64^3 grid it
  changes parity's sign at 22% of the points for 5d72, 0.2% for kettle_1, 0.06% for
  mug 1a97, about 0 elsewhere.
- Caveat: on the cavity side of a single sheet, a skin about 4 flood voxels thick
  (0.03 L at flood_resolution 128) stays inside (the balls keep a safety margin), so
  single-sheet walls come out as solid walls of that thickness, with the SDF jumping
  from -0.03 L to +0.03 L at the skin's inner face.

Speed (2-core CPU, 8k-face mug): the exact distance dominates (about 1.5 us per point
near the surface, 6 us far away, both cores busy); parity costs about 0.3 us per ray;
the flood fill about 1 s per mesh. 2M uniform points take about 9 s (7 s distance,
2 s sign); grid_samples takes about 2 s at res 64, 7 s at 128 and 45 s at 256, which
is why samples are cached. `grid_samples` skips grid points that a coarse exact grid
proves farther than `clip` (distance is 1-Lipschitz) before any exact query.

Randomness: host-side numpy generators from an integer `seed` (same seed, same
samples); nothing here runs on an accelerator.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage

from shapegen_jax.errors import ConfigError, ShapeGenError
from shapegen_jax.shapes.mesh_io import clean_mesh, validate_mesh

log = logging.getLogger(__name__)

# Bump when sampling or sign code changes what is computed: cached sample files are
# keyed by it.
SDF_SAMPLES_VERSION = "sdf-samples-1"
CACHE_ENV_VAR = "SHAPEGEN_CACHE"
# Points are processed in chunks of this many so memory stays bounded (a 256^3 grid is
# 16.7M points).
CHUNK_SIZE = 1 << 20
# Step 3 of the robust sign (module docstring): rays cast from a candidate point, and
# the share of them reaching infinity below which the point counts as sealed in.
ESCAPE_RAYS = 64
ESCAPE_FRACTION = 0.05


# ----------------------------------------------------------------------------- rays


def _sphere_directions(n: int) -> np.ndarray:
    """n well-spread unit vectors [n, 3] (Fibonacci sphere), turned by a fixed generic
    rotation so that none lies along an axis or a diagonal: axis-aligned rays run along
    the edges and faces of boxes and grid-like meshes, where hits are ambiguous."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    ring = np.sqrt(1.0 - z ** 2)
    dirs = np.stack([ring * np.cos(phi), ring * np.sin(phi), z], axis=1)
    a, b, c = 0.4137, 1.0921, 0.7313  # fixed Euler angles (radians), nothing special
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rx = np.array([[1, 0, 0], [0, np.cos(c), -np.sin(c)], [0, np.sin(c), np.cos(c)]])
    return (dirs @ (rz @ ry @ rx).T).astype(np.float32)


def _rays(points: np.ndarray, direction: np.ndarray) -> o3d.core.Tensor:
    """points: [N, 3], direction: [3] -> open3d rays [N, 6]."""
    rays = np.empty((len(points), 6), dtype=np.float32)
    rays[:, :3] = points
    rays[:, 3:] = direction
    return o3d.core.Tensor(rays)


# ----------------------------------------------------------------------------- flood fill


def _mark_surface_voxels(triangles: np.ndarray, origin: np.ndarray, voxel: float,
                         shape: tuple[int, int, int]) -> np.ndarray:
    """Boolean grid [X, Y, Z], True at voxels holding a point of a barycentric lattice
    laid on every triangle with spacing voxel / 2 (so every surface point is within
    voxel / 3 of a lattice point). triangles: [F, 3, 3]."""
    occupied = np.zeros(shape, dtype=bool)
    spacing = 0.5 * voxel
    edges = np.linalg.norm(triangles[:, [1, 2, 0]] - triangles, axis=2).max(axis=1)
    steps = np.maximum(1, np.ceil(edges / spacing)).astype(np.int64)
    upper = np.array(shape) - 1
    for k in np.unique(steps):
        group = triangles[steps == k]
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = i + j <= k
        a = (i[keep] / k)[None, :, None]
        b = (j[keep] / k)[None, :, None]
        # Bound the lattice points per batch: a few huge triangles can hold millions.
        per_batch = max(1, (1 << 22) // a.shape[1])
        for start in range(0, len(group), per_batch):
            t = group[start:start + per_batch]
            points = t[:, None, 0] + a * (t[:, None, 1] - t[:, None, 0]) \
                + b * (t[:, None, 2] - t[:, None, 0])
            index = np.rint((points.reshape(-1, 3) - origin) / voxel).astype(np.int64)
            index = np.clip(index, 0, upper)
            occupied[index[:, 0], index[:, 1], index[:, 2]] = True
    return occupied


@dataclasses.dataclass(frozen=True)
class _OpenRegion:
    """What balls of radius `radius` reach from outside, on a voxel grid.

    Attributes:
      origin: [3], centre of voxel (0, 0, 0).
      voxel: edge length of a voxel.
      radius: ball radius (hole_radius * L).
      distance_to_reached: [X, Y, Z] float32, distance from each voxel centre to the
        nearest centre of a ball that the flood fill reached.
    """

    origin: np.ndarray
    voxel: float
    radius: float
    distance_to_reached: np.ndarray

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Trilinear distance_to_reached at points [N, 3] -> [N]; points beyond the grid
        take the border value, 0 (the border is reached)."""
        coords = ((np.asarray(points, np.float64) - self.origin) / self.voxel).T
        return ndimage.map_coordinates(self.distance_to_reached, coords, order=1,
                                       mode="nearest")

    def opened(self, points: np.ndarray) -> np.ndarray:
        """[N] bool: the point lies inside a reached, surface-free ball. The margin of 3
        voxels covers the lattice (voxel / 3), the voxelization (0.87 voxel) and the
        trilinear interpolation (1.73 voxel) errors."""
        return self.distance(points) < self.radius - 3.0 * self.voxel

    def enclosed(self, points: np.ndarray) -> np.ndarray:
        """[N] bool: clearly beyond the reach of the balls (2 voxels past it)."""
        return self.distance(points) > self.radius + 2.0 * self.voxel


def _open_region(mesh: trimesh.Trimesh, hole_radius: float,
                 resolution: int) -> _OpenRegion:
    """Flood fill of balls of radius hole_radius * L from outside the bounding box."""
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    size = float(np.max(bounds[1] - bounds[0]))
    voxel = size / resolution
    radius = hole_radius * size
    pad = radius + 3.0 * voxel
    origin = bounds[0] - pad
    shape = tuple(int(n) for n in np.ceil((bounds[1] - bounds[0] + 2.0 * pad) / voxel) + 1)
    occupied = _mark_surface_voxels(np.asarray(mesh.triangles, np.float64), origin, voxel,
                                    shape)
    # Ball centres: voxels at least `radius` from every surface voxel.
    free = ndimage.distance_transform_edt(~occupied, sampling=voxel) >= radius
    labels, _ = ndimage.label(free)
    border = np.concatenate([labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(),
                             labels[:, -1].ravel(), labels[:, :, 0].ravel(),
                             labels[:, :, -1].ravel()])
    border = np.unique(border[border > 0])
    reached = np.isin(labels, border)
    distance = ndimage.distance_transform_edt(~reached, sampling=voxel).astype(np.float32)
    return _OpenRegion(origin=origin, voxel=voxel, radius=radius,
                       distance_to_reached=distance)


# ----------------------------------------------------------------------------- SDF


class MeshSDF:
    """Signed distance to a triangle mesh, negative inside; sign robust to open,
    double-sided and multi-part meshes (module docstring).

    Build once per mesh and call on as many points as needed:
        field = MeshSDF(mesh); sdf = field(points)   # [N, 3] -> [N] float32

    Args:
      mesh: any trimesh; a cleaned copy is used (duplicate and flipped duplicate faces
        would make every ray crossing count twice).
      method: "auto" (parity if watertight, else robust), "parity" or "robust".
      n_rays: rays of the parity vote, odd.
      hole_radius: ball radius of the flood fill, as a fraction of the largest extent:
        openings narrower than about twice this are treated as closed.
      flood_resolution: voxels along the largest extent for the flood fill.
    """

    def __init__(self, mesh: trimesh.Trimesh, method: str = "auto", n_rays: int = 7,
                 hole_radius: float = 0.04, flood_resolution: int = 128):
        if method not in ("auto", "parity", "robust"):
            raise ConfigError(f"unknown sign method '{method}'; use auto, parity or robust")
        if n_rays < 1 or n_rays % 2 == 0:
            raise ConfigError(f"n_rays must be a positive odd number, got {n_rays}")
        if not 0.0 < hole_radius < 0.5:
            raise ConfigError(f"hole_radius must be in (0, 0.5), got {hole_radius}")
        if flood_resolution < 16:
            raise ConfigError(f"flood_resolution must be at least 16, got {flood_resolution}")
        geometry = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64),
                                   np.asarray(mesh.faces), process=False)
        geometry, _ = clean_mesh(geometry)
        validate_mesh(geometry, "<mesh given to MeshSDF>")
        self.mesh = geometry
        self.watertight = bool(geometry.is_watertight)
        self.method = ("parity" if self.watertight else "robust") if method == "auto" else method
        self.n_rays = int(n_rays)
        self.hole_radius = float(hole_radius)
        self.flood_resolution = int(flood_resolution)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(geometry.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(geometry.faces, dtype=np.uint32)))
        self._directions = _sphere_directions(self.n_rays)
        self._escape_directions = _sphere_directions(ESCAPE_RAYS)
        self._region: _OpenRegion | None = None

    @property
    def open_region(self) -> _OpenRegion:
        """The flood fill (built on first use: about 1 s at resolution 128)."""
        if self._region is None:
            self._region = _open_region(self.mesh, self.hole_radius, self.flood_resolution)
        return self._region

    def unsigned_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact distance to the triangles. points: [N, 3] -> [N] float32."""
        points = _as_points(points)
        out = np.empty(len(points), dtype=np.float32)
        for start in range(0, len(points), CHUNK_SIZE):
            chunk = o3d.core.Tensor(points[start:start + CHUNK_SIZE])
            out[start:start + CHUNK_SIZE] = self._scene.compute_distance(chunk).numpy()
        return out

    def _crossings(self, points: np.ndarray, direction: np.ndarray) -> np.ndarray:
        return self._scene.count_intersections(_rays(points, direction)).numpy()

    def parity_inside(self, points: np.ndarray) -> np.ndarray:
        """Majority of ray-parity tests. points: [N, 3] float32 -> [N] bool."""
        first = min(3, self.n_rays)
        odd = np.zeros(len(points), dtype=np.int32)
        for direction in self._directions[:first]:
            odd += self._crossings(points, direction) % 2
        if self.n_rays > first:
            # Only points whose first votes disagree need the remaining rays.
            split = np.flatnonzero((odd > 0) & (odd < first))
            for direction in self._directions[first:]:
                if len(split):
                    odd[split] += self._crossings(points[split], direction) % 2
            total = np.full(len(points), first, dtype=np.int32)
            total[split] = self.n_rays
        else:
            total = np.full(len(points), first, dtype=np.int32)
        return 2 * odd > total

    def escape_fraction(self, points: np.ndarray) -> np.ndarray:
        """Share of ESCAPE_RAYS directions in which a ray from the point meets no
        surface at all. points: [N, 3] float32 -> [N]."""
        escaped = np.zeros(len(points), dtype=np.int32)
        for direction in self._escape_directions:
            escaped += self._crossings(points, direction) == 0
        return escaped / len(self._escape_directions)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """points: [N, 3] -> [N] bool, True inside the solid."""
        points = _as_points(points)
        out = np.empty(len(points), dtype=bool)
        for start in range(0, len(points), CHUNK_SIZE):
            out[start:start + CHUNK_SIZE] = self._inside_chunk(points[start:start + CHUNK_SIZE])
        return out

    def _inside_chunk(self, points: np.ndarray) -> np.ndarray:
        inside = self.parity_inside(points)
        if self.method == "parity":
            return inside
        region = self.open_region
        inside &= ~region.opened(points)
        if not self.watertight:
            candidates = np.flatnonzero(~inside)
            candidates = candidates[region.enclosed(points[candidates])]
            if len(candidates):
                sealed = self.escape_fraction(points[candidates]) < ESCAPE_FRACTION
                inside[candidates[sealed]] = True
        return inside

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Signed distance, negative inside. points: [N, 3] -> [N] float32."""
        points = _as_points(points)
        distance = self.unsigned_distance(points)
        inside = self.inside(points)
        return np.where(inside, -distance, distance).astype(np.float32)


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ConfigError(f"points must have shape [N, 3], got {points.shape}")
    return np.ascontiguousarray(points, dtype=np.float32)


def signed_distance(mesh: trimesh.Trimesh, points: np.ndarray, **options) -> np.ndarray:
    """Signed distance from points [N, 3] to a mesh -> [N] float32, negative inside;
    exact for watertight meshes, sign robust to open ones. `options` go to MeshSDF
    (method, n_rays, hole_radius, flood_resolution). For many calls on one mesh build
    a MeshSDF once."""
    return MeshSDF(mesh, **options)(points)


# ----------------------------------------------------------------------------- samples


@dataclasses.dataclass
class SDFSamples:
    """Ground-truth SDF samples of one shape, in its unit-cube frame.

    Attributes:
      points: [N, 3] float32.
      sdf: [N] float32, negative inside.
    """

    points: np.ndarray
    sdf: np.ndarray

    def __post_init__(self):
        self.points = np.asarray(self.points, dtype=np.float32).reshape(-1, 3)
        self.sdf = np.asarray(self.sdf, dtype=np.float32).reshape(-1)
        if len(self.points) != len(self.sdf):
            raise ConfigError(
                f"SDFSamples: {len(self.points)} points but {len(self.sdf)} sdf values")

    def __len__(self) -> int:
        return len(self.sdf)

    def save(self, path: str | os.PathLike, metadata: dict | None = None) -> Path:
        """Writes an .npz atomically (temporary file + rename), so a reader never sees
        a half-written file. metadata: JSON-able dict stored beside the arrays."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        descriptor, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                                           suffix=".tmp")
        try:
            with os.fdopen(descriptor, "wb") as handle:
                np.savez(handle, points=self.points, sdf=self.sdf,
                         metadata=np.array(json.dumps(metadata or {}, sort_keys=True)))
                handle.flush()
                os.fsync(handle.fileno())
            # mkstemp makes the file private (0600); a cache is meant to be shared.
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SDFSamples":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                return cls(points=data["points"], sdf=data["sdf"])
        except FileNotFoundError:
            raise ShapeGenError(f"{path}: SDF samples file does not exist") from None
        except Exception as error:  # noqa: BLE001 - one line for any corrupt file
            raise ShapeGenError(f"{path}: not a readable SDF samples file ({error})") from None

    @staticmethod
    def load_metadata(path: str | os.PathLike) -> dict:
        with np.load(Path(path), allow_pickle=False) as data:
            return json.loads(str(data["metadata"])) if "metadata" in data else {}


def grid_points(res: int, lo: float = -0.05, hi: float = 1.05) -> np.ndarray:
    """The res^3 grid over [lo, hi]^3 (end points included), x slowest. -> [res^3, 3]."""
    axis = np.linspace(lo, hi, res, dtype=np.float32)
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)


def grid_samples(mesh_unit: trimesh.Trimesh, res: int = 64, lo: float = -0.05,
                 hi: float = 1.05, clip: float = 0.2,
                 sdf_options: dict | None = None) -> SDFSamples:
    """The paper's grid sampler: res^3 points over [lo, hi]^3 in the unit-cube frame,
    keeping those with |sdf| <= clip (the paper: res 256, [-0.05, 1.05], clip 0.2).

    Grid points that a coarse exact grid proves farther than clip (distance is
    1-Lipschitz) are dropped before any exact query; the rest go through MeshSDF in
    chunks, so memory stays bounded at res 256 (16.7M points).

    Returns SDFSamples, points in grid order (x slowest).
    """
    if res < 2:
        raise ConfigError(f"grid res must be at least 2, got {res}")
    if not hi > lo:
        raise ConfigError(f"grid needs hi > lo, got lo={lo}, hi={hi}")
    field = MeshSDF(mesh_unit, **(sdf_options or {}))
    axis = np.linspace(lo, hi, res, dtype=np.float32)

    # Coarse exact distances bound the fine ones: |d(p) - d(c)| <= |p - c|.
    coarse_res = max(2, int(math.ceil(res / 4)))
    coarse_axis = np.linspace(lo, hi, coarse_res)
    coarse_step = (hi - lo) / (coarse_res - 1)
    coarse = field.unsigned_distance(grid_points(coarse_res, lo, hi)).reshape((coarse_res,) * 3)
    nearest = np.clip(np.rint((axis - lo) / coarse_step).astype(np.int64), 0, coarse_res - 1)
    offset = np.abs(axis - coarse_axis[nearest])  # [res], per-axis distance to the coarse point

    points_out, sdf_out = [], []
    rows = max(1, CHUNK_SIZE // (res * res))
    for start in range(0, res, rows):
        ix = np.arange(start, min(res, start + rows))
        i, j, k = np.meshgrid(ix, np.arange(res), np.arange(res), indexing="ij")
        i, j, k = i.ravel(), j.ravel(), k.ravel()
        gap = np.sqrt(offset[i] ** 2 + offset[j] ** 2 + offset[k] ** 2)
        lower = coarse[nearest[i], nearest[j], nearest[k]] - gap
        keep = lower <= clip
        points = np.stack([axis[i[keep]], axis[j[keep]], axis[k[keep]]], axis=1)
        if not len(points):
            continue
        sdf = field(points)
        near = np.abs(sdf) <= clip
        points_out.append(points[near])
        sdf_out.append(sdf[near])
    if not points_out:
        return SDFSamples(np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
    return SDFSamples(np.concatenate(points_out), np.concatenate(sdf_out))


def _area_weighted_faces(mesh: trimesh.Trimesh, n: int,
                         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points on the surface. Returns points [n, 3] float64, face ids [n]."""
    triangles = np.asarray(mesh.triangles, dtype=np.float64)
    areas = 0.5 * np.linalg.norm(
        np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    faces = rng.choice(len(areas), size=n, p=areas / areas.sum())
    # Folding the unit square onto the triangle keeps the density uniform.
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = triangles[faces]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return points, faces


def sample_surface(mesh: trimesh.Trimesh, n: int, seed: int = 0, orient: bool = True,
                   field: MeshSDF | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted points on the surface with their face normals (for chamfer
    distances and warp training).

    With `orient`, each normal is flipped to point where the SDF grows (outward):
    face winding of real meshes is not reliable (double-sided models, flipped faces).
    Near a single sheet both sides are outside and the orientation stays arbitrary.

    Returns points [n, 3] float32, normals [n, 3] float32 (unit).
    """
    if n < 1:
        raise ConfigError(f"number of surface samples must be positive, got {n}")
    geometry, _ = clean_mesh(trimesh.Trimesh(np.asarray(mesh.vertices, np.float64),
                                             np.asarray(mesh.faces), process=False))
    validate_mesh(geometry, "<mesh given to sample_surface>")
    rng = np.random.default_rng(seed)
    points, faces = _area_weighted_faces(geometry, n, rng)
    normals = np.asarray(geometry.face_normals, dtype=np.float64)[faces]
    if orient:
        field = field or MeshSDF(geometry)
        # A step well below wall thicknesses (0.025 L and up on the shared meshes) and
        # well above float32 resolution.
        step = 2e-3 * float(np.max(geometry.extents))
        ahead = field(points + step * normals)
        behind = field(points - step * normals)
        normals[ahead < behind] *= -1.0
    return points.astype(np.float32), normals.astype(np.float32)


def surface_samples(mesh_unit: trimesh.Trimesh, n: int = 250_000,
                    sigmas: tuple[float, ...] = (0.0025, 0.025),
                    uniform_fraction: float = 0.1, seed: int = 0, lo: float = -0.05,
                    hi: float = 1.05, sdf_options: dict | None = None) -> SDFSamples:
    """Surface-concentrated SDF samples (as DeepSDF and Instant-NGP train SDFs): points
    on the surface (area-weighted) moved by isotropic Gaussian noise, the near-surface
    share split evenly over `sigmas`, plus `uniform_fraction` of the points uniform
    in [lo, hi]^3.

    Default sigmas, in unit-cube units: 0.0025 is about half a voxel of the paper's
    256^3 grid over [-0.05, 1.05] (0.0043), so the zero set is resolved at least as
    finely as that grid does; 0.025 is on the order of the shared mugs' wall thickness
    (0.035-0.065 in the unit cube) and an eighth of the paper's 0.2 band, so the SDF
    slope away from the surface and across thin walls is seen too. The uniform share
    keeps the far field and the sign of empty space pinned.

    Returns SDFSamples, in the order: per sigma the near-surface points, then uniform.
    """
    if n < 1:
        raise ConfigError(f"number of samples must be positive, got {n}")
    if not 0.0 <= uniform_fraction <= 1.0:
        raise ConfigError(f"uniform_fraction must be in [0, 1], got {uniform_fraction}")
    sigmas = tuple(float(s) for s in sigmas)
    if any(s <= 0.0 for s in sigmas) or (not sigmas and uniform_fraction < 1.0):
        raise ConfigError(f"sigmas must be positive (and at least one), got {sigmas}")
    field = MeshSDF(mesh_unit, **(sdf_options or {}))
    rng = np.random.default_rng(seed)
    n_uniform = int(round(n * uniform_fraction)) if sigmas else n
    n_near = n - n_uniform
    counts = [n_near // len(sigmas) + (1 if i < n_near % len(sigmas) else 0)
              for i in range(len(sigmas))] if sigmas else []
    parts = []
    for sigma, count in zip(sigmas, counts):
        if count == 0:
            continue
        surface, _ = _area_weighted_faces(field.mesh, count, rng)
        parts.append(surface + sigma * rng.standard_normal((count, 3)))
    if n_uniform:
        parts.append(rng.uniform(lo, hi, size=(n_uniform, 3)))
    points = np.concatenate(parts).astype(np.float32)
    return SDFSamples(points, field(points))


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class SDFSampleConfig:
    """Ground-truth samples for fitting one shape's SDF: the paper's grid plus a
    surface-concentrated set. Experiment scripts expose every field as a flag."""

    grid_resolution: int = 64  # grid points per axis over [grid_lo, grid_hi]^3 (paper: 256).
    grid_lo: float = -0.05  # lower corner of the grid cube, unit-cube units.
    grid_hi: float = 1.05  # upper corner of the grid cube, unit-cube units.
    clip: float = 0.2  # grid points with |sdf| above this are dropped (paper: 0.2).
    num_surface: int = 250000  # surface-concentrated samples added to the grid (0: none).
    sigmas: tuple[float, ...] = (0.0025, 0.025)  # surface noise scales, unit-cube units.
    uniform_fraction: float = 0.1  # share of the surface set drawn uniformly in the cube.
    num_held_out: int = 20000  # near-surface samples of the held-out (evaluation) set.
    seed: int = 0  # sampling seed; the held-out set uses its own stream.
    sign_method: str = "auto"  # sign: auto (parity if watertight, else robust), parity, robust.
    hole_radius: float = 0.04  # holes below 2x this (x largest extent) count as closed.
    use_cache: bool = True  # read/write the sample cache (cache/ or $SHAPEGEN_CACHE).
    cache_dir: str = ""  # sample cache directory; "" for the default.

    def __post_init__(self):
        if self.grid_resolution < 2 and self.num_surface <= 0:
            raise ConfigError("sdf samples: need grid_resolution >= 2 or num_surface > 0")
        if self.num_surface < 0 or self.num_held_out < 0:
            raise ConfigError("sdf samples: sample counts must not be negative")
        if self.clip <= 0:
            raise ConfigError(f"sdf samples: clip must be positive, got {self.clip}")
        if self.sign_method not in ("auto", "parity", "robust"):
            raise ConfigError(f"sdf samples: unknown sign_method '{self.sign_method}'")


# A fixed offset of the seed keeps the held-out set apart from the training set.
_HELD_OUT_SEED_OFFSET = 7_919


def training_samples(mesh_unit: trimesh.Trimesh, config: SDFSampleConfig = SDFSampleConfig(),
                     held_out: bool = False) -> SDFSamples:
    """The samples an SDF is fitted to (grid + surface set), or with `held_out` an
    independent near-surface set for evaluation (no uniform share, another seed).
    Cached on disk unless config.use_cache is False."""
    sdf_options = {"method": config.sign_method, "hole_radius": config.hole_radius}
    cache_dir = config.cache_dir or None

    def sample(kind: str, **params) -> SDFSamples:
        if config.use_cache:
            return cached_samples(mesh_unit, kind=kind, cache_dir=cache_dir,
                                  sdf_options=sdf_options, **params)
        sampler = grid_samples if kind == "grid" else surface_samples
        return sampler(mesh_unit, sdf_options=sdf_options, **params)

    if held_out:
        if config.num_held_out <= 0:
            raise ConfigError("sdf samples: num_held_out must be positive for a held-out set")
        return sample("surface", n=config.num_held_out, sigmas=config.sigmas,
                      uniform_fraction=0.0, seed=config.seed + _HELD_OUT_SEED_OFFSET,
                      lo=config.grid_lo, hi=config.grid_hi)
    parts = []
    if config.grid_resolution >= 2:
        parts.append(sample("grid", res=config.grid_resolution, lo=config.grid_lo,
                            hi=config.grid_hi, clip=config.clip))
    if config.num_surface > 0:
        parts.append(sample("surface", n=config.num_surface, sigmas=config.sigmas,
                            uniform_fraction=config.uniform_fraction, seed=config.seed,
                            lo=config.grid_lo, hi=config.grid_hi))
    return SDFSamples(np.concatenate([p.points for p in parts]),
                      np.concatenate([p.sdf for p in parts]))


# ----------------------------------------------------------------------------- cache


def default_cache_dir() -> Path:
    """$SHAPEGEN_CACHE/sdf_samples if that variable is set, else cache/sdf_samples
    under the repository root (git-ignored)."""
    root = os.environ.get(CACHE_ENV_VAR)
    if root:
        return Path(root) / "sdf_samples"
    return Path(__file__).resolve().parents[2] / "cache" / "sdf_samples"


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """sha256 of the vertex (float64) and face (int64) bytes."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return digest.hexdigest()


_SAMPLERS = {"grid": "grid_samples", "surface": "surface_samples"}


def _json_ready(value):
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def sampling_params(kind: str, **params) -> dict:
    """The full parameter set of a sampler call (defaults filled in), JSON-ready, so
    that `res=64` given or defaulted gives the same cache key."""
    if kind not in _SAMPLERS:
        raise ConfigError(f"unknown sample kind '{kind}'; use " + " or ".join(_SAMPLERS))
    signature = _SAMPLER_SIGNATURES[kind]
    try:
        bound = signature.bind(None, **params)
    except TypeError as error:
        raise ConfigError(f"bad parameters for {kind} samples: {error}") from None
    bound.apply_defaults()
    arguments = dict(bound.arguments)
    arguments.pop(next(iter(signature.parameters)))  # the mesh
    return _json_ready(arguments)


def cache_key(mesh_unit: trimesh.Trimesh, kind: str, **params) -> str:
    """Hex key of (code version, kind, mesh bytes, full sampling parameters)."""
    record = {"version": SDF_SAMPLES_VERSION, "kind": kind, "mesh": mesh_hash(mesh_unit),
              "params": sampling_params(kind, **params)}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def cached_samples(mesh_unit: trimesh.Trimesh, kind: str = "grid",
                   cache_dir: str | os.PathLike | None = None, **params) -> SDFSamples:
    """grid_samples or surface_samples (kind "grid" or "surface"), read from the disk
    cache when this mesh was sampled with these parameters by this code version
    before, else computed and written (atomically) to cache_dir/<kind>_<key>.npz.
    cache_dir defaults to default_cache_dir()."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    full_params = sampling_params(kind, **params)
    path = cache_dir / f"{kind}_{cache_key(mesh_unit, kind, **params)[:24]}.npz"
    if path.exists():
        try:
            samples = SDFSamples.load(path)
            log.info("SDF samples cache hit: %s", path)
            return samples
        except ShapeGenError as error:
            log.warning("recomputing unreadable cache file: %s", error)
    sampler = globals()[_SAMPLERS[kind]]
    start = time.perf_counter()
    samples = sampler(mesh_unit, **params)
    log.info("%s samples: %d points in %.1f s -> %s", kind, len(samples),
             time.perf_counter() - start, path)
    samples.save(path, metadata={"version": SDF_SAMPLES_VERSION, "kind": kind,
                                 "mesh_hash": mesh_hash(mesh_unit), "params": full_params})
    return samples


# Taken from the functions themselves at import, so cache keys do not change when a
# test wraps or replaces a sampler.
_SAMPLER_SIGNATURES = {kind: inspect.signature(globals()[name])
                       for kind, name in _SAMPLERS.items()}


__all__ = [
    "CACHE_ENV_VAR", "MeshSDF", "SDFSampleConfig", "SDFSamples", "SDF_SAMPLES_VERSION",
    "cache_key", "cached_samples", "default_cache_dir", "grid_points", "grid_samples",
    "mesh_hash", "sample_surface", "sampling_params", "signed_distance", "surface_samples",
    "training_samples",
]
