"""How well a neural SDF reproduces its shape: marching-cubes surfaces, Chamfer-L1 and
normal consistency against the ground-truth mesh, SDF error on held-out points."""

from __future__ import annotations

import jax
import numpy as np
import trimesh
from scipy.spatial import cKDTree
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


def chamfer_and_normals(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh,
                        num_points: int = 50000, seed: int = 0) -> tuple[float, float]:
    """Symmetric Chamfer-L1 and normal consistency between two surfaces.

    Chamfer-L1 = (mean_a d(a, B) + mean_b d(b, A)) / 2 over area-uniform surface samples,
    in the meshes' own units. Normal consistency = mean |n_a . n_nearest_b| over both
    directions (1 is perfect; unsigned, so a flipped face is not punished twice).
    """
    pa, fa = trimesh.sample.sample_surface(mesh_a, num_points, seed=seed)
    pb, fb = trimesh.sample.sample_surface(mesh_b, num_points, seed=seed + 1)
    na, nb = mesh_a.face_normals[fa], mesh_b.face_normals[fb]
    dist_ab, idx_ab = cKDTree(pb).query(pa, workers=-1)
    dist_ba, idx_ba = cKDTree(pa).query(pb, workers=-1)
    chamfer = 0.5 * (dist_ab.mean() + dist_ba.mean())
    consistency = 0.5 * (np.abs(np.sum(na * nb[idx_ab], axis=1)).mean()
                         + np.abs(np.sum(nb * na[idx_ba], axis=1)).mean())
    return float(chamfer), float(consistency)
