"""Ray casting a mesh into a pinhole camera (open3d RaycastingScene, host side): the
depth a mesh at a pose would give. Generation renders substituted shapes with it, the
evaluation renders ground truth, and the recording importer renders the scanned mesh at
the tracked pose to check masks and depth.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from shapegen_jax.geometry import transforms


def pixel_rays(intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions through pixel centres with z = 1, so a ray parameter
    is the depth itself. Returns [H, W, 3] float32."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).astype(np.float32)


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """An open3d ray-casting scene of one mesh (vertices [V, 3], faces [F, 3])."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return scene


class ObjectRenderer:
    """Ray-casts one mesh (in its own canonical frame) into the camera at any pose.

    Only the pixels inside the projected bounding box of the mesh are cast: an object
    covers a small part of the image, and a full 640x480 cast of a ~220k-face library
    mesh costs ~70 ms against ~1-3 ms for its box.
    """

    def __init__(self, mesh: trimesh.Trimesh, intrinsics: np.ndarray, width: int,
                 height: int, max_faces: int = 0):
        """mesh: metres, canonical frame. max_faces: decimate above this many faces
        (quadric, open3d); 0 keeps the mesh as it is."""
        vertices = np.asarray(mesh.vertices, np.float64)
        faces = np.asarray(mesh.faces, np.int64)
        if max_faces and len(faces) > max_faces:
            legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                               o3d.utility.Vector3iVector(faces))
            legacy = legacy.simplify_quadric_decimation(int(max_faces))
            vertices, faces = np.asarray(legacy.vertices), np.asarray(legacy.triangles)
        self.num_faces = len(faces)
        self.scene = raycasting_scene(vertices, faces)
        lo, hi = vertices.min(0), vertices.max(0)
        self.corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                 for z in (lo[2], hi[2])])  # [8, 3]
        self.intrinsics = np.asarray(intrinsics, np.float64)
        self.width, self.height = int(width), int(height)
        self.rays = pixel_rays(self.intrinsics, self.width, self.height)

    def _box(self, pose: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (u0, u1, v0, v1), end-exclusive, that holds the projection of
        the mesh at pose; None when it is entirely off screen or behind the camera."""
        corners = transforms.apply(pose, self.corners)
        if np.all(corners[:, 2] <= 1e-6):
            return None
        if np.any(corners[:, 2] <= 1e-6):  # straddles the camera plane: cast everything
            return 0, self.width, 0, self.height
        pixels = corners[:, :2] / corners[:, 2:] * np.diag(self.intrinsics)[:2] \
            + self.intrinsics[:2, 2]
        u0, v0 = np.floor(pixels.min(0)).astype(int) - 1
        u1, v1 = np.ceil(pixels.max(0)).astype(int) + 2
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.width), min(v1, self.height)
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, u1, v0, v1

    def render(self, pose: np.ndarray) -> np.ndarray:
        """Depth of the mesh at pose [4, 4] (mesh frame -> camera). Returns [H, W]
        float32 metres, +inf where the mesh is not hit."""
        depth = np.full((self.height, self.width), np.inf, np.float32)
        pose = np.asarray(pose, np.float64)
        box = self._box(pose)
        if box is None:
            return depth
        u0, u1, v0, v1 = box
        directions = self.rays[v0:v1, u0:u1].reshape(-1, 3)
        # Cast in the mesh frame: the scene is built once per shape, not per pose.
        rotation_t = pose[:3, :3].T
        origin = (-rotation_t @ pose[:3, 3]).astype(np.float32)
        rays = np.empty((len(directions), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = directions @ rotation_t.T.astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        depth[v0:v1, u0:u1] = hit.reshape(v1 - v0, u1 - u0)  # open3d gives inf on a miss
        return depth
