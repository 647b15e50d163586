"""Shared machinery of the procedural families: parts, the union SDF, narrow-band
marching cubes, projection onto the surface, and ground-truth dense correspondence.

A family module (mug.py, kettle.py) turns a `params` dict into a list of `Part`s
(each an SDF plus a (u, v) surface parametrization) and a set of keypoints and
metadata; `assemble_shape` meshes the union and returns a `ProceduralShape`.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh
from skimage import measure

from shapegen_jax.errors import ConfigError, ShapeGenError
from shapegen_jax.shapes.procedural import _sdf_primitives as prim
from shapegen_jax.shapes.procedural._sdf_primitives import Culled, smooth_min
from shapegen_jax.utils.cache import ContentCache, code_digest, content_key

MESH_CACHE_NAMESPACE = "procedural_meshes"  # <cache root>/procedural_meshes/<key>.npz

# A point counts as on the surface when the analytic SDF there is below this (metres).
SURFACE_TOLERANCE = 1e-5
# Parametric points farther than this from their own part's surface after projection
# onto the union (they were under a fillet or a clipped end) are reported invalid.
MAX_PROJECTION_SHIFT = 2.0e-3
# Parts are evaluated exactly only inside their bounding box grown by this; outside, the
# distance to the box is used, a lower bound that never reaches the zero set or a fillet.
CULL_MARGIN = 1.0e-2


@dataclasses.dataclass(frozen=True)
class Part:
    """One labelled part of a shape.

    Attributes:
      name: part name, e.g. "handle".
      sdf: callable points [N, 3] -> [N], the part's own solid (clipping included).
      surface_point: callable uv [N, 2] -> [N, 3], the (u, v) parametrization, on the
        part's own zero set.
      u_density: callable u [G] -> [G], surface area per unit u (for area-ish sampling).
      bounds: (lo [3], hi [3]) box that contains the part's solid.
    """

    name: str
    sdf: Callable[[np.ndarray], np.ndarray]
    surface_point: Callable[[np.ndarray], np.ndarray]
    u_density: Callable[[np.ndarray], np.ndarray]
    bounds: tuple[np.ndarray, np.ndarray]


class SDFModel:
    """Smooth union of parts. Part values are culled outside their bounding boxes."""

    def __init__(self, parts: list[Part], blend_radius: float):
        self.parts = tuple(parts)
        self.blend_radius = float(blend_radius)
        self._culled = [Culled(p.sdf, p.bounds[0], p.bounds[1], CULL_MARGIN) for p in parts]

    def part_values(self, points: np.ndarray) -> np.ndarray:
        """points: [N, 3]. Returns [N, P]: each part's SDF (exact near the part)."""
        points = np.asarray(points, float).reshape(-1, 3)
        return np.stack([f(points) for f in self._culled], axis=1)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Union SDF. points: [N, 3]. Returns [N]."""
        points = np.asarray(points, float).reshape(-1, 3)
        out = self._culled[0](points)
        for evaluate in self._culled[1:]:
            out = smooth_min(out, evaluate(points), self.blend_radius)
        return out

    def gradient(self, points: np.ndarray, step: float = 1e-5) -> np.ndarray:
        """Central-difference gradient of the union SDF. points: [N, 3]. Returns [N, 3]."""
        offsets = np.concatenate([np.eye(3), -np.eye(3)]) * step
        values = self.sdf((points[:, None, :] + offsets[None]).reshape(-1, 3))
        values = values.reshape(len(points), 6)
        return (values[:, :3] - values[:, 3:]) / (2.0 * step)

    def project(self, points: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Newton steps onto the union's zero set. points: [N, 3]. Returns [N, 3]."""
        points = np.array(points, float).reshape(-1, 3)
        # Each point iterates until it converges, alone: its result does not depend on
        # which other points share the batch.
        active = np.arange(len(points))
        for _ in range(iterations):
            value = self.sdf(points[active])
            moving = np.abs(value) >= 1e-9
            active, value = active[moving], value[moving]
            if not len(active):
                break
            grad = self.gradient(points[active])
            step = value[:, None] * grad / np.maximum(np.sum(grad ** 2, 1, keepdims=True), 1e-12)
            # The SDF is only first-order exact away from the surface; small steps keep
            # Newton from jumping to another sheet (e.g. across a thin wall).
            norm = np.linalg.norm(step, axis=1, keepdims=True)
            points[active] -= step * np.minimum(1.0, 2e-3 / np.maximum(norm, 1e-30))
        return points

    def ray_hit(self, origin: np.ndarray, direction: np.ndarray, max_distance: float = 0.5,
                ) -> np.ndarray:
        """First zero crossing along a ray from outside (sphere tracing, then projection).

        origin, direction: [3]. Returns [3].
        """
        direction = np.asarray(direction, float) / np.linalg.norm(direction)
        travelled = 0.0
        for _ in range(2000):
            value = float(self.sdf(origin[None] + travelled * direction[None])[0])
            if value < 1e-6:
                break
            # 0.8: the tube SDFs are only first-order distances; a shorter step cannot
            # tunnel through a thin part.
            travelled += max(0.8 * value, 1e-6)
            if travelled > max_distance:
                raise ShapeGenError("ray_hit: the ray misses the shape")
        return self.project(origin[None] + travelled * direction[None])[0]


# --------------------------------------------------------------------------- params


def fit_loop_handle(params: dict, centerline_fn, *, min_clearance: float,
                    max_clearance: float, min_thickness: float, ratio: float = 1.3) -> None:
    """Adjusts the params of a loop handle (mug, kettle side) in place until its
    centreline nowhere bends tighter than ratio × its in-plane semi-axis, where the
    tube's inner side would fold.

    Where the tight bend is at the apex the handle is too wide for its height: the apex
    moves to the middle of the span, then the hole narrows. Elsewhere (the corners) a D
    is rounded, then the hole widens, then a C's arc opens. The thickness shrinks as a
    last resort. centerline_fn: params -> (centreline [K, 3], hole point [3]).
    """
    for _ in range(200):
        centerline = centerline_fn(params)[0]
        bend, where = prim.min_curvature_radius(centerline, return_point=True)
        semi_n = params["handle_thickness"]
        if bend >= ratio * semi_n:
            return
        x_extreme = np.abs(centerline[:, 0]).max()
        at_apex = abs(where[0]) > x_extreme - 0.5 * (params["handle_clearance"] + semi_n)
        apex_off = params["handle_apex_fraction"] - 0.5
        if at_apex and abs(apex_off) > 0.02:
            params["handle_apex_fraction"] -= np.sign(apex_off) * 0.02
        elif at_apex and params["handle_clearance"] > min_clearance:
            params["handle_clearance"] = max(min_clearance, params["handle_clearance"] - 1.5e-3)
        elif not at_apex and params["handle_corner_exponent"] > 2.2:
            params["handle_corner_exponent"] = max(2.2, params["handle_corner_exponent"] - 0.3)
        elif not at_apex and params["handle_clearance"] < max_clearance:
            params["handle_clearance"] = min(max_clearance, params["handle_clearance"] + 1.5e-3)
        elif not at_apex and params["handle_junction_angle_deg"] > 92.0:
            params["handle_junction_angle_deg"] = max(
                90.0, params["handle_junction_angle_deg"] - 3.0)
        elif semi_n > min_thickness:
            scale = max(min_thickness / semi_n, 0.95)
            params["handle_thickness"] = semi_n * scale
            params["handle_width"] = max(params["handle_width"] * scale, min_thickness)
        else:
            break
    raise ConfigError("handle params: no handle of this size fits without folding")


# --------------------------------------------------------------------------- meshing


def mesh_sdf(sdf: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray,
             voxel: float, levels: int = 4, lipschitz: float = 1.5,
             inside_overshoot: float = 0.0) -> trimesh.Trimesh:
    """Watertight marching-cubes mesh of {sdf < 0} inside the box [lo, hi].

    The SDF is evaluated coarse-to-fine: at each level the centres of blocks of 2^l
    voxels are evaluated and only blocks that can hold a voxel within one cell diagonal
    of the zero set are refined, so the cost scales with surface area, not volume.
    Unrefined voxels keep the sign of their block. The box is padded so the zero set
    never touches the grid border, which makes the mesh closed.

    Args:
      sdf: callable points [N, 3] -> [N], negative inside.
      lo, hi: [3] box that contains the solid.
      voxel: grid spacing in metres.
      levels: number of coarse levels above the voxel grid.
      lipschitz: bound on how much the SDF may underestimate distances (safety factor).
      inside_overshoot: how much the SDF may overstate depth inside (e.g. smooth-union
        radius / 4), added to the refinement threshold.
    Returns: trimesh.Trimesh with outward normals (positive volume).
    """
    lo = np.asarray(lo, float) - 4.0 * voxel
    hi = np.asarray(hi, float) + 4.0 * voxel
    block = 2 ** levels
    dims = (np.ceil((hi - lo) / voxel).astype(int) + 1 + block - 1) // block * block
    cell_reach = voxel * np.sqrt(3.0)

    coarse_dims = dims // block
    index = np.stack(np.meshgrid(*[np.arange(d) for d in coarse_dims], indexing="ij"),
                     -1).reshape(-1, 3)
    sign = None            # dense sign volume at the current level
    for level in range(levels, -1, -1):
        size = 2 ** level
        centres = lo + (index * size + (size - 1) / 2.0) * voxel
        values = sdf(centres)
        level_dims = dims // size
        if sign is None:
            sign = np.ones(level_dims, np.float32)
        else:
            sign = sign.repeat(2, 0).repeat(2, 1).repeat(2, 2)
        if level == 0:
            # Voxels never evaluated are at least a cell from the surface: any value of
            # the right sign gives no crossing.
            volume = sign * np.float32(4.0 * voxel)
            volume[index[:, 0], index[:, 1], index[:, 2]] = values
            break
        sign[index[:, 0], index[:, 1], index[:, 2]] = np.where(values < 0.0, -1.0, 1.0)
        block_reach = (size - 1) / 2.0 * cell_reach
        keep = np.abs(values) <= lipschitz * (block_reach + cell_reach) + inside_overshoot
        kept = index[keep]
        children = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
        index = (kept[:, None, :] * 2 + children[None]).reshape(-1, 3)

    # A closed surface needs outside values all around the border.
    volume[0], volume[-1] = np.abs(volume[0]), np.abs(volume[-1])
    volume[:, 0], volume[:, -1] = np.abs(volume[:, 0]), np.abs(volume[:, -1])
    volume[:, :, 0], volume[:, :, -1] = np.abs(volume[:, :, 0]), np.abs(volume[:, :, -1])
    # Values at grid points within a micrometre of zero put several cube vertices at one
    # spot, and merging those makes non-manifold edges; a 1 µm nudge outward avoids it.
    volume[np.abs(volume) < 1e-6] = np.float32(1e-6)
    vertices, faces, _, _ = measure.marching_cubes(volume, 0.0, spacing=(voxel,) * 3)
    mesh = trimesh.Trimesh(vertices + lo, faces, process=True)
    if signed_volume(mesh) < 0.0:
        mesh.invert()
    return mesh


def signed_volume(mesh: trimesh.Trimesh) -> float:
    """Enclosed volume, positive for outward normals (m³); cheaper than mesh.volume,
    which computes all mass properties."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    return float(np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0)


def _area_weighted_vertex_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """Unit vertex normals, the sum of adjacent face normals weighted by area. [V, 3]."""
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    tri = vertices[faces]
    face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # 2 × area
    normal = np.stack([np.bincount(faces.ravel(), weights=np.repeat(face_normal[:, c], 3),
                                   minlength=len(vertices)) for c in range(3)], -1)
    return normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)


# --------------------------------------------------------------------------- shapes


@dataclasses.dataclass(eq=False)
class ProceduralShape:
    """One member of a procedural family, in metres, in the canonical object frame
    (z up, base on z = 0, centred on the body axis).

    Attributes:
      name: e.g. "mug_00012".
      category: family name, e.g. "mug".
      seed: the seed its params were sampled with (None for hand-written params).
      params: the dict that fully determines the shape.
      mesh: watertight, winding-consistent trimesh.Trimesh.
      face_parts: [F] int, index into part_names of each face.
      part_names: names of the parts, in part-index order.
      keypoints: name -> [3] ground-truth functional keypoints.
      on_surface_keypoints: names of keypoints that lie on the surface; the rest (a rim
        centre, an orifice centre, a grasp centre) are documented per family.
      metadata: task metadata (arrays in metres), documented per family.
      model: the analytic SDF model the mesh was made from.
    """

    name: str
    category: str
    seed: int | None
    params: dict
    mesh: trimesh.Trimesh
    face_parts: np.ndarray
    part_names: tuple[str, ...]
    keypoints: dict[str, np.ndarray]
    on_surface_keypoints: tuple[str, ...]
    metadata: dict
    model: SDFModel = dataclasses.field(repr=False)

    def __getstate__(self):
        # trimesh pickles its caches (tens of MB); the vertices and faces suffice.
        state = dict(self.__dict__)
        state["mesh"] = (np.asarray(self.mesh.vertices), np.asarray(self.mesh.faces))
        return state

    def __setstate__(self, state):
        vertices, faces = state["mesh"]
        state["mesh"] = trimesh.Trimesh(vertices, faces, process=False)
        self.__dict__.update(state)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Analytic SDF in metres, negative inside. points: [N, 3]. Returns [N]."""
        return self.model.sdf(np.asarray(points, float).reshape(-1, 3))

    def part_sdf(self, points: np.ndarray) -> np.ndarray:
        """Each part's own SDF. points: [N, 3]. Returns [N, P]."""
        return self.model.part_values(points)

    def part_areas(self) -> np.ndarray:
        """Mesh surface area per part, m². Returns [P]."""
        return np.bincount(self.face_parts, weights=self.mesh.area_faces,
                           minlength=len(self.part_names))

    def surface_points(self, part: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface points at parametric coordinates (part, u, v).

        The parametric point on the part's own surface is projected onto the union's zero
        set (it moves only on fillets). It is invalid where it is buried in another part
        (a handle end inside the body wall) or would move more than MAX_PROJECTION_SHIFT.

        part: [N] int in [0, P); uv: [N, 2] in [0, 1]².
        Returns (points [N, 3], valid [N] bool).
        """
        part = np.asarray(part, int).reshape(-1)
        uv = np.asarray(uv, float).reshape(-1, 2)
        if len(part) != len(uv):
            raise ConfigError(f"surface_points: {len(part)} part labels for {len(uv)} uv rows")
        if len(part) and (part.min() < 0 or part.max() >= len(self.part_names)):
            raise ConfigError("surface_points: part index out of range "
                              f"0..{len(self.part_names) - 1}")
        own = np.zeros((len(part), 3))
        for j, p in enumerate(self.model.parts):
            sel = part == j
            if sel.any():
                own[sel] = p.surface_point(uv[sel])
        values = self.model.part_values(own)
        others = np.where(np.arange(values.shape[1])[None, :] == part[:, None], np.inf, values)
        not_buried = others.min(axis=1) > 2e-4
        projected = self.model.project(own)
        shift = np.linalg.norm(projected - own, axis=1)
        on_surface = np.abs(self.model.sdf(projected)) < SURFACE_TOLERANCE
        return projected, not_buried & on_surface & (shift < MAX_PROJECTION_SHIFT)


def snap_vertices(mesh: trimesh.Trimesh, sdf: Callable[[np.ndarray], np.ndarray],
                  max_step: float, iterations: int = 1) -> None:
    """Moves mesh vertices onto the zero set along their normals, in place.

    Marching cubes interpolates the SDF linearly along cube edges, which cuts into
    tight fillets by a few tenths of a millimetre at a ~1 mm voxel; with a near-distance
    SDF one step p - sdf(p) · n removes most of that. Steps are capped (half a
    voxel) so a chamfered sharp edge stays a chamfer rather than folding.
    """
    vertices = np.array(mesh.vertices)
    normals = _area_weighted_vertex_normals(mesh)
    for _ in range(iterations):
        step = np.clip(sdf(vertices), -max_step, max_step)
        vertices -= step[:, None] * normals
    mesh.vertices = vertices


def label_faces(mesh: trimesh.Trimesh, model: SDFModel) -> np.ndarray:
    """Part of each face: the part whose own SDF is smallest at the face centroid. [F]."""
    return np.argmin(model.part_values(mesh.triangles_center), axis=1).astype(np.int32)


def check_mesh(mesh: trimesh.Trimesh, name: str) -> None:
    """Raises ShapeGenError unless the mesh is watertight, consistent and positive."""
    volume = signed_volume(mesh)
    if not (mesh.is_watertight and mesh.is_winding_consistent and volume > 0.0):
        raise ShapeGenError(
            f"{name}: meshing gave a bad mesh (watertight={mesh.is_watertight}, "
            f"winding_consistent={mesh.is_winding_consistent}, volume={volume:.3g})")


def _meshed(model: SDFModel, voxel: float, name: str, category: str,
            params: dict) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The checked mesh of the model and its faces' parts [F], from the content cache
    (<cache root>/procedural_meshes/) when this family's code made it before with
    these params: marching cubes and labelling take about a second per shape, and the
    libraries, tests and tables make the same shapes over and over."""
    def build(path: Path) -> None:
        lo = np.min([p.bounds[0] for p in model.parts], axis=0)
        hi = np.max([p.bounds[1] for p in model.parts], axis=0)
        mesh = mesh_sdf(model.sdf, lo, hi, voxel, inside_overshoot=model.blend_radius / 4.0)
        snap_vertices(mesh, model.sdf, max_step=0.5 * voxel)
        check_mesh(mesh, name)
        np.savez(path, vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces),
                 face_parts=label_faces(mesh, model))

    key = content_key(_family_code(), category, params, voxel)
    path, _ = ContentCache(None, MESH_CACHE_NAMESPACE).file(key, ".npz", build)
    with np.load(path) as data:
        mesh = trimesh.Trimesh(data["vertices"], data["faces"], process=False)
        return mesh, data["face_parts"]


@functools.cache
def _family_code() -> str:
    """A hash of the procedural package's source: a changed family is a new cache key."""
    return code_digest("shapegen_jax.shapes.procedural")


def assemble_shape(*, name: str, category: str, seed: int | None, params: dict,
                   model: SDFModel, voxel: float, keypoints: dict[str, np.ndarray],
                   on_surface_keypoints: tuple[str, ...], metadata: dict) -> ProceduralShape:
    """Meshes the model and bundles everything into a ProceduralShape.

    On-surface keypoints are projected onto the analytic zero set here, so families can
    give them approximately.
    """
    mesh, face_parts = _meshed(model, voxel, name, category, params)
    names = list(on_surface_keypoints)
    projected = model.project(np.stack([keypoints[k] for k in names]), iterations=16)
    off = np.abs(model.sdf(projected)) >= SURFACE_TOLERANCE
    if off.any():
        raise ShapeGenError(f"{name}: keypoints {[k for k, o in zip(names, off) if o]} "
                            "did not project onto the surface")
    keypoints = dict(keypoints)
    for k, point in zip(names, projected):
        keypoints[k] = point
    return ProceduralShape(
        name=name, category=category, seed=seed, params=dict(params), mesh=mesh,
        face_parts=face_parts, part_names=tuple(p.name for p in model.parts),
        keypoints={k: np.asarray(v, float) for k, v in keypoints.items()},
        on_surface_keypoints=tuple(on_surface_keypoints), metadata=metadata, model=model)


# --------------------------------------------------------------------------- correspondence


def sample_corresponding_points(shape_a: ProceduralShape, shape_b: ProceduralShape, n: int,
                                seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray]:
    """Ground-truth corresponding surface points on two members of one family.

    (part, u, v) are drawn with probability roughly proportional to area (the mean of
    both shapes' part areas and u densities; v uniform) and kept where valid on both.

    Returns (points_a [n, 3], points_b [n, 3], part [n] int, uv [n, 2]).
    """
    if shape_a.category != shape_b.category:
        raise ConfigError(f"sample_corresponding_points: categories differ "
                          f"('{shape_a.category}' vs '{shape_b.category}')")
    rng = np.random.default_rng(seed)
    area_a, area_b = shape_a.part_areas(), shape_b.part_areas()
    part_prob = area_a / area_a.sum() + area_b / area_b.sum()
    part_prob /= part_prob.sum()
    u_grid = np.linspace(0.0, 1.0, 513)
    u_cdf = []
    for j in range(len(part_prob)):
        density = sum(np.maximum(s.model.parts[j].u_density(u_grid), 0.0)
                      / max(np.trapezoid(np.maximum(s.model.parts[j].u_density(u_grid), 0.0),
                                         u_grid), 1e-30)
                      for s in (shape_a, shape_b))
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]))])
        u_cdf.append(cdf / cdf[-1])
    got_a, got_b, got_part, got_uv = [], [], [], []
    total = 0
    for _ in range(100):
        batch = max(2 * (n - total), 256)
        part = rng.choice(len(part_prob), size=batch, p=part_prob)
        uv = np.stack([rng.random(batch), rng.random(batch)], -1)
        for j in range(len(part_prob)):
            sel = part == j
            uv[sel, 0] = np.interp(uv[sel, 0], u_cdf[j], u_grid)
        points_a, valid_a = shape_a.surface_points(part, uv)
        points_b, valid_b = shape_b.surface_points(part, uv)
        keep = valid_a & valid_b
        got_a.append(points_a[keep])
        got_b.append(points_b[keep])
        got_part.append(part[keep])
        got_uv.append(uv[keep])
        total += int(keep.sum())
        if total >= n:
            break
    if total < n:
        raise ShapeGenError(f"sample_corresponding_points: only {total} of {n} valid points "
                            f"on {shape_a.name} and {shape_b.name}")
    return (np.concatenate(got_a)[:n], np.concatenate(got_b)[:n],
            np.concatenate(got_part)[:n], np.concatenate(got_uv)[:n])
