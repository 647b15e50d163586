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


@dataclasses.dataclass(frozen=True)
class CPDConfig:
    """Non-rigid Coherent Point Drift, in unit-cube units (largest extent 1)."""

    num_points: int = 1000  # surface samples of each shape that CPD registers.
    alpha: float = 2.0  # lambda: weight of the motion-coherence prior (pycpd's default).
    beta: float = 2.0  # width of G (pycpd's default; best of 0.1-2 on TEST_SEEDS pairs).
    outlier_weight: float = 0.0  # w: share of the target explained by uniform outliers.
    max_iterations: int = 50  # EM iterations.
    tolerance: float = 1e-6  # stop when sigma^2 changes by less than this.
    num_eigen: int = 0  # low-rank G from its top eigenvectors (fast CPD); 0: exact solve.
    seed: int = 0  # sampling seed of the surface points (the same for both shapes).


@dataclasses.dataclass
class CPDResult:
    """A fitted CPD displacement field v(x) = sum_m G(x, y_m) W_m.

    Attributes:
      source: the moving points Y [M, 3].
      weights: W [M, 3].
      beta: kernel width.
      sigma2: final variance of the mixture.
      iterations: EM iterations run.
    """

    source: np.ndarray
    weights: np.ndarray
    beta: float
    sigma2: float
    iterations: int

    def displacement(self, points: np.ndarray) -> np.ndarray:
        """v at points [N, 3] -> [N, 3]."""
        return gaussian_kernel(points, self.source, self.beta) @ self.weights

    def transform(self, points: np.ndarray) -> np.ndarray:
        """x + v(x) for points [N, 3] -> [N, 3]."""
        return np.asarray(points, np.float64) + self.displacement(points)


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N, 3], [M, 3] -> [N, M] squared distances."""
    d2 = (a ** 2).sum(1)[:, None] + (b ** 2).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d2, 0.0)


def gaussian_kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """G[n, m] = exp(-|a_n - b_m|^2 / (2 beta^2)). a: [N, 3], b: [M, 3] -> [N, M]."""
    return np.exp(-_squared_distances(np.asarray(a, np.float64), np.asarray(b, np.float64))
                  / (2.0 * beta ** 2))


def nonrigid_cpd(source: np.ndarray, target: np.ndarray,
                 config: CPDConfig = CPDConfig()) -> CPDResult:
    """Registers the source Y [M, 3] onto the target X [N, 3] with non-rigid CPD.

    EM on a Gaussian mixture centred at T = Y + G W (Myronenko & Song 2010, Fig. 4):
    E-step posteriors P [M, N]; M-step (G + lambda sigma^2 d(P1)^-1) W = d(P1)^-1 P X - Y,
    solved as (d(P1) G + lambda sigma^2 I) W = P X - d(P1) Y, which stays finite where
    a source point has no posterior mass; with num_eigen, G = Q L Q^T (top eigenpairs)
    and the Woodbury identity make each M-step O(M k^2).
    """
    y = np.asarray(source, np.float64)
    x = np.asarray(target, np.float64)
    (m, dim), n = y.shape, len(x)
    g = gaussian_kernel(y, y, config.beta)
    if config.num_eigen:
        values, vectors = np.linalg.eigh(g)
        keep = np.argsort(values)[::-1][:config.num_eigen]
        values, vectors = np.maximum(values[keep], 1e-12), vectors[:, keep]
    w = np.zeros_like(y)
    moved = y.copy()
    sigma2 = float(_squared_distances(x, y).sum() / (dim * m * n))
    iterations = 0
    for iterations in range(1, config.max_iterations + 1):
        # E-step, with the shift by the row minimum so tiny sigma^2 does not underflow.
        d2 = _squared_distances(moved, x)  # [M, N]
        logits = -d2 / (2.0 * sigma2)
        shift = logits.max(axis=0, keepdims=True)
        p = np.exp(logits - shift)
        denominator = p.sum(axis=0, keepdims=True)
        if config.outlier_weight > 0:
            # The uniform outlier term c, scaled by the same shift (in log space).
            log_c = (0.5 * dim * np.log(2.0 * np.pi * sigma2) + np.log(config.outlier_weight)
                     - np.log1p(-config.outlier_weight) + np.log(m / n))
            denominator = denominator + np.exp(np.minimum(log_c - shift, 700.0))
        p /= denominator
        p1 = p.sum(axis=1)  # [M]
        pt1 = p.sum(axis=0)  # [N]
        px = p @ x  # [M, 3]
        total = max(float(p1.sum()), 1e-12)
        # M-step.
        lam = config.alpha * sigma2
        rhs = px - p1[:, None] * y
        if config.num_eigen:
            # (A + Q L Q^T)^-1 with A = lam d(P1)^-1: A^-1 = d(P1) / lam.
            a_inv_rhs = rhs / lam
            a_inv_q = p1[:, None] * vectors / lam
            inner = np.diag(1.0 / values) + vectors.T @ a_inv_q
            w = a_inv_rhs - a_inv_q @ np.linalg.solve(inner, vectors.T @ a_inv_rhs)
            gw = vectors @ (values[:, None] * (vectors.T @ w))
        else:
            w = np.linalg.solve(p1[:, None] * g + lam * np.eye(m), rhs)
            gw = g @ w
        moved = y + gw
        previous = sigma2
        sigma2 = float((pt1 @ (x ** 2).sum(1) - 2.0 * (px * moved).sum()
                        + p1 @ (moved ** 2).sum(1)) / (total * dim))
        sigma2 = max(sigma2, 1e-10)
        if abs(previous - sigma2) < config.tolerance:
            break
    return CPDResult(source=y, weights=w, beta=config.beta, sigma2=sigma2,
                     iterations=iterations)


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
