"""How well a neural SDF reproduces its shape: marching-cubes surfaces, Chamfer-L1 and
normal consistency against the ground-truth mesh, SDF error on held-out points."""

from __future__ import annotations

import jax
import numpy as np
import open3d as o3d
from skimage import measure
import trimesh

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


def evaluate_reconstructions(model_config: SDFModelConfig, params, records, held_out,
                             resolution: int = 160, num_points: int = 50000,
                             seed: int = 0) -> dict:
    """Per-shape metrics at real size (mm) and the reconstructed meshes (metres).

    params: K stacked SDFs [K, ...] of records (ShapeRecords, unit-cube frames);
    held_out: per record, SDFSamples never trained on (unit-cube units). Chamfer-L1 and
    normal consistency of the marching-cubes surface at `resolution` against the record's
    mesh over num_points surface points; SDF mean absolute error on the held-out points.
    Returns {chamfer_l1_mm, normal_consistency, sdf_mae_mm, meshes}, one entry per shape.
    """
    unit_meshes = extract_meshes(model_config, params, resolution=resolution)
    counts = min(len(h.points) for h in held_out)
    held_points = np.stack([h.points[:counts] for h in held_out])
    predicted = evaluate_sdf(model_config, params, held_points)
    chamfers, consistencies, maes, meshes = [], [], [], []
    for k, record in enumerate(records):
        scale = record.normalization.scale  # unit-cube units per metre
        maes.append(float(np.mean(np.abs(predicted[k] - held_out[k].sdf[:counts])) / scale * 1e3))
        unit = unit_meshes[k]
        if unit is None:
            chamfers.append(float("inf"))
            consistencies.append(0.0)
            meshes.append(None)
            continue
        metric = trimesh.Trimesh(record.normalization.to_metric(unit.vertices), unit.faces,
                                 process=False)
        chamfer, consistency = chamfer_and_normals(metric, record.mesh, num_points, seed=seed)
        chamfers.append(chamfer * 1e3)
        consistencies.append(consistency)
        meshes.append(metric)
    return {"chamfer_l1_mm": chamfers, "normal_consistency": consistencies,
            "sdf_mae_mm": maes, "meshes": meshes}
