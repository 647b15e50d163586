"""Signed distance to real (non-watertight) meshes: the exact unsigned distance to the
triangles, with a sign that open, double-sided and multi-part meshes do not fool.

    field = MeshSDF(mesh_unit)                        # build once per mesh
    sdf = field(points)                               # points [N, 3] -> [N], < 0 inside
    sdf = signed_distance(mesh_unit, points)          # one-off call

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
2 s sign). Nothing here runs on an accelerator.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
from scipy import ndimage
import trimesh

from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes.mesh_io import clean_mesh, validate_mesh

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

    def hit_distance(self, points: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance along each ray to the first triangle it meets (inf: none).
        points, directions [N, 3] (unit) -> [N] float32."""
        points = _as_points(points)
        rays = np.concatenate([points, np.asarray(directions, np.float32)], axis=1)
        out = np.empty(len(points), dtype=np.float32)
        for start in range(0, len(points), CHUNK_SIZE):
            chunk = o3d.core.Tensor(np.ascontiguousarray(rays[start:start + CHUNK_SIZE]))
            out[start:start + CHUNK_SIZE] = self._scene.cast_rays(chunk)["t_hit"].numpy()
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


__all__ = ["CHUNK_SIZE", "ESCAPE_FRACTION", "ESCAPE_RAYS", "MeshSDF", "signed_distance"]
