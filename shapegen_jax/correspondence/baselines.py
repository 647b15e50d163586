"""Correspondence baselines that stand in for the composite warp W_aj.

Every method has one signature, so an ablation can drop any of them in for the warp:

    points_b = method(points_a, shape_a, shape_b, **options)   # [N, 3] metres -> [N, 3]

points_a are points of S_a in metres in S_a's canonical frame; the result are the
corresponding points of S_b in metres in S_b's canonical frame. shape_a and shape_b are
ShapeRecords, or `PreparedShape`s that keep their surface samples and closest-point
index between calls (pass those when one shape is matched many times).

  uniform_scaling  identity in the unit cube (u_a -> the same u in S_b's unit frame,
                   metres through each shape's Normalization), then refinement onto S_b:
                   the paper's "w/o f.w.a." ablation (a warp that is a uniform scaling).
  cpd              non-rigid Coherent Point Drift (Myronenko & Song 2010), Interaction
                   Warping's way of relating shapes: S_a's surface samples drift onto
                   S_b's, a query moves with the CPD displacement field, then snaps to
                   the closest point of S_b's mesh.
  fpfh_nn          nearest neighbour in FPFH feature space: the paper's "naive feature
                   matching" with a geometric descriptor in place of DINOv3.

All three work in the unit cube of each shape (largest extent 1), as the warps do, so
their hyperparameters are scale-free.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Union

import jax
import jax.numpy as jnp
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
import trimesh

from shapegen_jax.errors import ConfigError
from shapegen_jax.geometry.cpd import CPDConfig, nonrigid_cpd
from shapegen_jax.geometry.raycast import raycasting_scene
from shapegen_jax.library.composite import RefineConfig, make_refiner
from shapegen_jax.models.sdf import SDFModelConfig
from shapegen_jax.shapes.samplers import sample_surface
from shapegen_jax.shapes.signed_distance import MeshSDF
from shapegen_jax.shapes.sources import ShapeLike, ShapeRecord, as_record

# (points_a [N, 3] metres, shape_a, shape_b) -> points_b [N, 3] metres.
CorrespondenceMethod = Callable[..., np.ndarray]


@dataclasses.dataclass(eq=False)
class PreparedShape:
    """A ShapeRecord with memoised surface samples and a closest-point index.

    Attributes:
      record: the shape (metres, canonical frame, normalization, part labels).
    """

    record: ShapeRecord

    def __post_init__(self):
        self._samples: dict = {}
        self._scene = None
        self._part_scenes = None
        self._field = None

    @property
    def name(self) -> str:
        return self.record.name

    def surface_samples(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Area-weighted points on the surface in the unit cube [n, 3] and outward unit
        normals [n, 3] (float64), the same for the same (n, seed)."""
        key = (int(n), int(seed))
        if key not in self._samples:
            mesh = self.record.mesh_unit
            if self._closed():
                # A closed, consistently wound mesh of positive volume (every procedural
                # shape) has outward face normals already; orienting them through an
                # SDF, as sample_surface does for real meshes, would only cost time.
                points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
                normals = np.asarray(mesh.face_normals)[faces]
            else:
                if self._field is None:
                    self._field = MeshSDF(mesh)  # built once: its flood fill takes seconds
                points, normals = sample_surface(mesh, n, seed=seed, field=self._field)
            self._samples[key] = (np.asarray(points, np.float64),
                                  np.asarray(normals, np.float64))
        return self._samples[key]

    def _closed(self) -> bool:
        if self.record.procedural is not None:
            return True  # meshed from an analytic SDF and checked watertight
        mesh = self.record.mesh_unit
        return bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)

    def closest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest points of the mesh (metres) to points [N, 3] (metres), and the index
        of the face each lies on [N] (into record.mesh.faces)."""
        if self._scene is None:
            self._scene = raycasting_scene(self.record.mesh.vertices, self.record.mesh.faces)
        query = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        result = self._scene.compute_closest_points(query)
        return (result["points"].numpy().astype(np.float64),
                result["primitive_ids"].numpy().astype(np.int64))

    def part_labels(self, points: np.ndarray) -> np.ndarray:
        """Part index [N] of the face nearest to each point [N, 3] (metres)."""
        if self.record.face_parts is None:
            raise ConfigError(f"{self.name}: shape has no part labels")
        _, faces = self.closest_points(points)
        return np.asarray(self.record.face_parts)[faces]

    def near_parts(self, points: np.ndarray, tolerance: float) -> np.ndarray:
        """Which parts' surfaces lie within `tolerance` (metres) of the nearest surface,
        for each point [N, 3] (metres): [N, P] bool, P = len(record.part_names). A
        point on one part's surface is near that part alone, unless another part's
        surface runs within `tolerance` of it (a lid modelled under the body's top)."""
        if self.record.face_parts is None:
            raise ConfigError(f"{self.name}: shape has no part labels")
        if self._part_scenes is None:
            mesh, parts = self.record.mesh, np.asarray(self.record.face_parts)
            faces = [np.asarray(mesh.faces)[parts == k]
                     for k in range(len(self.record.part_names))]
            self._part_scenes = [raycasting_scene(mesh.vertices, f) if len(f) else None
                                 for f in faces]
        query = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        distances = np.stack([np.full(len(query), np.inf) if scene is None else
                              scene.compute_distance(query).numpy()
                              for scene in self._part_scenes], 1)      # [N, P]
        return distances <= distances.min(1, keepdims=True) + tolerance


ShapeInput = Union[PreparedShape, ShapeRecord, ShapeLike]


def prepare(shape: ShapeInput) -> PreparedShape:
    """Any shape input as a PreparedShape (a PreparedShape is returned as it is)."""
    if isinstance(shape, PreparedShape):
        return shape
    return PreparedShape(as_record(shape))


def _to_unit(shape: PreparedShape, points: np.ndarray) -> np.ndarray:
    return shape.record.normalization.to_unit(np.asarray(points, np.float64).reshape(-1, 3))


def _to_metric(shape: PreparedShape, points: np.ndarray) -> np.ndarray:
    return shape.record.normalization.to_metric(points)


# ----------------------------------------------------------------------- uniform scaling

UnitRefiner = Callable[[np.ndarray], np.ndarray]  # unit-cube points [N, 3] -> [N, 3]


# Query sets are mapped in blocks of this many points (the last one padded), so one
# compiled function serves query sets of every size.
QUERY_BLOCK = 1024


def map_in_blocks(fn: Callable[[np.ndarray], np.ndarray], points: np.ndarray,
                  block: int = QUERY_BLOCK) -> np.ndarray:
    """fn applied to points [N, 3] in fixed-size blocks; fn must be pointwise (row n of
    its output depends on row n of its input only). Returns [N, 3]."""
    points = np.asarray(points)
    if len(points) == 0:
        return np.zeros((0, 3))
    out = []
    for start in range(0, len(points), block):
        chunk = points[start:start + block]
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], block - len(chunk), axis=0)])
        out.append(np.asarray(fn(padded))[:len(chunk)])
    return np.concatenate(out)


@functools.lru_cache(maxsize=None)
def _jitted_refiner(sdf_model: SDFModelConfig, config: RefineConfig):
    # One compiled refiner per (architecture, line search); params are an argument.
    return jax.jit(make_refiner(sdf_model, config))


def sdf_refiner(sdf_model: SDFModelConfig, sdf_params, config: RefineConfig = RefineConfig(),
                ) -> UnitRefiner:
    """The library's refinement onto one neural SDF f_j (appendix "Warping Refinement")
    as a function of S_j's unit-cube points [N, 3] -> [N, 3].

    sdf_params: ONE shape's params (no leading stack axis).
    """
    fn = _jitted_refiner(sdf_model, config)

    def refine_block(points: np.ndarray) -> np.ndarray:
        refined, _ = fn(sdf_params, jnp.asarray(points, jnp.float32))
        return np.asarray(refined, np.float64)

    return lambda points: map_in_blocks(refine_block, points)


# The baselines' snap onto S_b: their maps (the identity between unit cubes, above all)
# can land centimetres off the surface, farther than the warps' short refinement reaches.
BASELINE_REFINE = RefineConfig(max_distance=0.25)


def library_refiner(library, j, refine: RefineConfig | None = None) -> UnitRefiner:
    """`sdf_refiner` on shape j of a ShapeLibrary, with the library's refine config."""
    j = library.index(j)
    params = jax.tree_util.tree_map(lambda leaf: leaf[j], library.sdf_params)
    return sdf_refiner(library.config.sdf.model, params, refine or library.config.refine)


def uniform_scaling(points_a: np.ndarray, shape_a: ShapeInput, shape_b: ShapeInput,
                    refine_b: UnitRefiner | None = None) -> np.ndarray:
    """S_a -> S_b as the identity between the two unit cubes, then onto S_b's surface.

    points_a: [N, 3] metres. refine_b: refinement in S_b's unit cube (`library_refiner`,
    the library's line search on f_b); None snaps to the closest point of S_b's mesh.
    Returns [N, 3] metres.
    """
    shape_a, shape_b = prepare(shape_a), prepare(shape_b)
    unit = _to_unit(shape_a, points_a)
    if refine_b is not None:
        return _to_metric(shape_b, refine_b(unit))
    return shape_b.closest_points(_to_metric(shape_b, unit))[0]


# ----------------------------------------------------------------------- CPD


def cpd(points_a: np.ndarray, shape_a: ShapeInput, shape_b: ShapeInput,
        config: CPDConfig = CPDConfig()) -> np.ndarray:
    """S_a -> S_b by non-rigid CPD of their surface samples in their unit cubes.

    The query moves with the CPD displacement field (the kernel interpolation of the
    sample displacements, defined everywhere), then snaps to the closest point of S_b.
    points_a: [N, 3] metres. Returns [N, 3] metres.
    """
    shape_a, shape_b = prepare(shape_a), prepare(shape_b)
    source, _ = shape_a.surface_samples(config.num_points, config.seed)
    target, _ = shape_b.surface_samples(config.num_points, config.seed)
    field = nonrigid_cpd(source, target, config)
    moved = field.transform(_to_unit(shape_a, points_a))
    return shape_b.closest_points(_to_metric(shape_b, moved))[0]


# ----------------------------------------------------------------------- FPFH


@dataclasses.dataclass(frozen=True)
class FPFHConfig:
    """FPFH descriptors (Rusu et al. 2009, open3d), in unit-cube units."""

    num_points: int = 3000  # surface samples of each shape (the paper's ~3000 for DINOv3).
    radius: float = 0.1  # neighbourhood radius of the descriptor.
    max_nn: int = 100  # at most this many neighbours per descriptor.
    seed: int = 0  # sampling seed of the surface points (the same for both shapes).


def fpfh_features(points: np.ndarray, normals: np.ndarray,
                  config: FPFHConfig = FPFHConfig()) -> np.ndarray:
    """FPFH descriptors [N, 33] of points [N, 3] with unit normals [N, 3]."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=config.radius, max_nn=config.max_nn))
    return np.asarray(feature.data, np.float64).T


def fpfh_nn(points_a: np.ndarray, shape_a: ShapeInput, shape_b: ShapeInput,
            config: FPFHConfig = FPFHConfig()) -> np.ndarray:
    """S_a -> S_b by nearest neighbour in FPFH space (appendix "Feature Matching", with
    FPFH for DINOv3): a query takes the descriptor of its nearest sample of S_a and
    returns the sample of S_b whose descriptor is closest.

    Normals come from the mesh, oriented outward. points_a: [N, 3] metres. Returns
    [N, 3] metres, always samples of S_b.
    """
    shape_a, shape_b = prepare(shape_a), prepare(shape_b)
    samples_a, normals_a = shape_a.surface_samples(config.num_points, config.seed)
    samples_b, normals_b = shape_b.surface_samples(config.num_points, config.seed)
    features_a = fpfh_features(samples_a, normals_a, config)
    features_b = fpfh_features(samples_b, normals_b, config)
    _, nearest_a = cKDTree(samples_a).query(_to_unit(shape_a, points_a))
    _, match = cKDTree(features_b).query(features_a[nearest_a])
    return _to_metric(shape_b, samples_b[match])


BASELINES: dict[str, CorrespondenceMethod] = {
    "uniform_scaling": uniform_scaling,
    "cpd": cpd,
    "fpfh_nn": fpfh_nn,
}
