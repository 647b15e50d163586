"""Figures people would rather see than read: meshes side by side, coloured point sets.

Rendering uses matplotlib's 3D axes with the Agg backend, so it works headless. Meshes
are decimated to a face budget first; these are thumbnails, not renders.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
import trimesh  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

_LIGHT = np.array([0.4, -0.5, 0.77])


def _face_budget(mesh: trimesh.Trimesh, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangles [F', 3, 3] and their normals [F', 3] of a mesh simplified to about
    max_faces faces. Vertex clustering (open3d) keeps the surface closed; dropping faces
    at random would leave a speckle of tiny triangles."""
    if len(mesh.faces) > max_faces:
        simple = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                           o3d.utility.Vector3iVector(mesh.faces))
        voxel = float(np.max(mesh.extents)) / np.sqrt(max_faces / 6.0)
        simple = simple.simplify_vertex_clustering(voxel_size=voxel)
        simple.remove_degenerate_triangles()
        mesh = trimesh.Trimesh(np.asarray(simple.vertices), np.asarray(simple.triangles),
                               process=False)
    return mesh.triangles, mesh.face_normals


def set_equal_axes(ax, points: np.ndarray) -> None:
    """Equal-scale 3D axes around points [N, 3] (a cube, no ticks)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 + 1e-9
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_axis_off()


def save_figure(fig, path: Path) -> Path:
    """Tight layout, write the PNG (folders made), close the figure. Returns the path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_mesh(ax, mesh: trimesh.Trimesh, color=(0.55, 0.7, 0.9), max_faces: int = 8000) -> None:
    """Flat-shaded mesh on a 3D axis."""
    triangles, normals = _face_budget(mesh, max_faces)
    shade = 0.35 + 0.65 * np.abs(normals @ (_LIGHT / np.linalg.norm(_LIGHT)))
    colors = np.clip(np.asarray(color)[None] * shade[:, None], 0, 1)
    ax.add_collection3d(Poly3DCollection(triangles, facecolors=colors, edgecolors="none"))
    set_equal_axes(ax, mesh.vertices)


def mesh_grid_figure(rows: Sequence[Sequence[trimesh.Trimesh | None]], row_titles: Sequence[str],
                     column_titles: Sequence[str], path: Path, view=(20, -60)) -> Path:
    """Saves a grid of meshes (rows x columns) as a PNG; None cells are left blank."""
    num_rows, num_cols = len(rows), max(len(r) for r in rows)
    fig = plt.figure(figsize=(2.6 * num_cols, 2.6 * num_rows))
    for i, row in enumerate(rows):
        for j, mesh in enumerate(row):
            ax = fig.add_subplot(num_rows, num_cols, i * num_cols + j + 1, projection="3d")
            ax.view_init(*view)
            if mesh is None:
                ax.set_axis_off()
                ax.text2D(0.3, 0.5, "no surface", transform=ax.transAxes)
            else:
                draw_mesh(ax, mesh)
            if i == 0:
                ax.set_title(column_titles[j], fontsize=8)
            if j == 0:
                ax.text2D(-0.1, 0.5, row_titles[i], transform=ax.transAxes, rotation=90,
                          va="center", fontsize=9)
    return save_figure(fig, path)


def point_sets_figure(point_sets: Sequence[np.ndarray], colors: Sequence[np.ndarray],
                      titles: Sequence[str], path: Path, view=(20, -60), size: float = 2.0
                      ) -> Path:
    """Saves point sets [N_i, 3] with per-point RGB colours [N_i, 3] side by side."""
    fig = plt.figure(figsize=(2.8 * len(point_sets), 3.0))
    for i, (points, color, title) in enumerate(zip(point_sets, colors, titles)):
        ax = fig.add_subplot(1, len(point_sets), i + 1, projection="3d")
        ax.view_init(*view)
        ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=np.clip(color, 0, 1), s=size,
                   depthshade=False, linewidths=0)
        set_equal_axes(ax, points)
        ax.set_title(title, fontsize=8)
    return save_figure(fig, path)
