"""How well a neural SDF reproduces its shape: marching-cubes surfaces, Chamfer-L1 and
normal consistency against the ground-truth mesh, SDF error on held-out points."""

from __future__ import annotations

import jax
import numpy as np
import open3d as o3d
import trimesh
from skimage import measure

from shapegen_jax.models.sdf import DOMAIN_PAD, SDFModelConfig
from shapegen_jax.training.fit_sdf import evaluate_sdf


def grid_points(resolution: int, lo: float = -DOMAIN_PAD, hi: float = 1.0 + DOMAIN_PAD
                ) -> np.ndarray:
    """[R^3, 3] vertices of a regular grid over [lo, hi]^3, x-major (index i*R*R + j*R + k)."""
    axis = np.linspace(lo, hi, resolution, dtype=np.float32)
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)


def extract_meshes(model_config: SDFModelConfig, params, resolution: int = 128,
                   lo: float = -DOMAIN_PAD, hi: float = 1.0 + DOMAIN_PAD
                   ) -> list[trimesh.Trimesh | None]:
    """Zero level sets of K stacked SDFs as meshes in the unit-cube frame.

    params: stacked pytree [K, ...]. Returns K meshes (None where the field has no zero
    crossing, e.g. a diverged fit), with outward normals.
    """
    grid = grid_points(resolution, lo, hi)
    num_shapes = jax.tree_util.tree_leaves(params)[0].shape[0]
    values = evaluate_sdf(model_config, params, np.broadcast_to(grid, (num_shapes,) + grid.shape))
    spacing = (hi - lo) / (resolution - 1)
    meshes = []
    for k in range(num_shapes):
        volume = values[k].reshape(resolution, resolution, resolution)
        if not (volume.min() < 0 < volume.max()):
            meshes.append(None)
            continue
        verts, faces, _, _ = measure.marching_cubes(volume, level=0.0, spacing=(spacing,) * 3)
        mesh = trimesh.Trimesh(verts + lo, faces, process=True)
        if mesh.volume < 0:
            mesh.invert()
        meshes.append(mesh)
    return meshes


def _closest_on_surface(mesh: trimesh.Trimesh, points: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance [N] from points [N, 3] to the triangles of `mesh`, and the index
    [N] of the closest triangle."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    query = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    closest = query["points"].numpy()
    return np.linalg.norm(closest - points, axis=1), query["primitive_ids"].numpy()


def chamfer_and_normals(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh,
                        num_points: int = 50000, seed: int = 0) -> tuple[float, float]:
    """Symmetric Chamfer-L1 and normal consistency between two surfaces.

    Chamfer-L1 = (mean_a d(a, B) + mean_b d(b, A)) / 2, with a, b area-uniform samples
    of each surface and d the exact distance to the OTHER SURFACE (not to its samples:
    point-to-point distances have a floor of about half the sample spacing, ~0.3 mm for
    a mug at 50k points, which would hide the error being measured). In the meshes'
    units. Normal consistency = mean |n_a . n_b| at those closest points over both
    directions (1 is perfect; unsigned, so a flipped face is not punished twice).
    """
    pa, fa = trimesh.sample.sample_surface(mesh_a, num_points, seed=seed)
    pb, fb = trimesh.sample.sample_surface(mesh_b, num_points, seed=seed + 1)
    dist_ab, tri_ab = _closest_on_surface(mesh_b, np.asarray(pa))
    dist_ba, tri_ba = _closest_on_surface(mesh_a, np.asarray(pb))
    chamfer = 0.5 * (dist_ab.mean() + dist_ba.mean())
    na, nb = mesh_a.face_normals, mesh_b.face_normals
    consistency = 0.5 * (np.abs(np.sum(na[fa] * nb[tri_ab], axis=1)).mean()
                         + np.abs(np.sum(nb[fb] * na[tri_ba], axis=1)).mean())
    return float(chamfer), float(consistency)
