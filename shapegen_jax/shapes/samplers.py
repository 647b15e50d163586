"""The ground-truth SDF samples that neural SDFs and warps are fitted to (paper
appendix "Warping Training"), in a shape's unit-cube frame; the sign comes from
`signed_distance.MeshSDF`.

    grid = grid_samples(mesh_unit, res=64)            # the paper's grid sampler
    near = surface_samples(mesh_unit, 250_000)        # DeepSDF-style near-surface set
    points, normals = sample_surface(mesh_unit, 10_000)   # points on the surface

`SDFSampleConfig` says which samples a shape's SDF is fitted to;
`sample_cache.training_samples` draws them (and keeps them on disk).

Speed (2-core CPU, 8k-face mug): grid_samples takes about 2 s at res 64, 7 s at 128
and 45 s at 256, which is why samples are cached. `grid_samples` skips grid points
that a coarse exact grid proves farther than `clip` (distance is 1-Lipschitz) before
any exact query.

Randomness: host-side numpy generators from an integer `seed` (same seed, same
samples); nothing here runs on an accelerator.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
import tempfile

import numpy as np
import trimesh

from shapegen_jax.errors import ConfigError, ShapeGenError
from shapegen_jax.shapes.mesh_io import clean_mesh, validate_mesh
from shapegen_jax.shapes.signed_distance import CHUNK_SIZE, MeshSDF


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
                   field: MeshSDF | None = None,
                   sheet_wall: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted points on the surface with their face normals (for chamfer
    distances and warp training).

    With `orient`, each normal is flipped to point where the SDF grows (outward):
    face winding of real meshes is not reliable (double-sided models, flipped faces).
    Near a single sheet both sides are outside and the orientation stays arbitrary.
    With `sheet_wall` > 0 (and `orient`) the normal of such a point is zero instead: a
    point whose inward ray meets no other surface within `sheet_wall` (mesh units) is
    taken for a single sheet. The SDF cannot tell it: it makes an open sheet a thin slab
    on one side (measured on an open cylinder: negative just off one side of the sheet,
    positive off the other), so every normal of a sheet-modelled mug points one way.

    Returns points [n, 3] float32, normals [n, 3] float32 (unit, or zero where
    `sheet_wall` marks a single sheet).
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
        if sheet_wall > 0:
            wall = field.hit_distance(points - step * normals, -normals)
            normals[wall > sheet_wall] = 0.0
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
    cache_dir: str = ""  # sample cache root (<root>/sdf_samples/); "" for the default.

    def __post_init__(self):
        if self.grid_resolution < 2 and self.num_surface <= 0:
            raise ConfigError("sdf samples: need grid_resolution >= 2 or num_surface > 0")
        if self.num_surface < 0 or self.num_held_out < 0:
            raise ConfigError("sdf samples: sample counts must not be negative")
        if self.clip <= 0:
            raise ConfigError(f"sdf samples: clip must be positive, got {self.clip}")
        if self.sign_method not in ("auto", "parity", "robust"):
            raise ConfigError(f"sdf samples: unknown sign_method '{self.sign_method}'")


__all__ = ["SDFSampleConfig", "SDFSamples", "grid_points", "grid_samples", "sample_surface",
           "surface_samples"]
