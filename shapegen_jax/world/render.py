"""Depth and masks of the tabletop world by ray casting (open3d RaycastingScene).

A frame is a z-buffer of casts that each return depth directly (the rays have unit
camera z, and a rigid transform of a ray keeps its parameter):
  - the static props, cast once per World;
  - the robot (gripper + arm, a few hundred triangles: its BVH is rebuilt per frame);
  - each object mesh, cast in its own canonical frame against a scene built once per
    mesh, so a ~220k-face procedural mesh never has its BVH rebuilt (about 0.13 s).
The robot and objects are cast only over the image box of their bounding boxes.
"""

from __future__ import annotations

from collections import OrderedDict
import dataclasses
from typing import Mapping

import numpy as np
import open3d as o3d
import trimesh

from shapegen_jax.geometry import transforms as T
from shapegen_jax.world import scene as W

# Farther hits read as no return (0), like a depth camera's range limit.
MAX_DEPTH = 4.0
ROBOT = "robot"


@dataclasses.dataclass(frozen=True)
class Frame:
    """A rendered frame.

    Attributes:
      depth: [H, W] float32 metres, 0 where nothing was hit.
      labels: [H, W] int16 index into `names` of what each pixel sees, -1 for nothing.
      names: names of the labels: props ("table", "rack", "block"), "robot", objects.
    """

    depth: np.ndarray
    labels: np.ndarray
    names: tuple[str, ...]

    def mask(self, name: str) -> np.ndarray:
        """[H, W] bool pixels that see `name` (all False if it is not in the frame)."""
        if name not in self.names:
            return np.zeros(self.depth.shape, bool)
        return self.labels == self.names.index(name)

    @property
    def masks(self) -> dict[str, np.ndarray]:
        return {name: self.mask(name) for name in self.names}


def _scene_of(meshes: list) -> o3d.t.geometry.RaycastingScene:
    """A scene of meshes (trimesh or (vertices [V, 3], faces [F, 3])); geometry id i is
    meshes[i]."""
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        verts, faces = (mesh.vertices, mesh.faces) if hasattr(mesh, "faces") else mesh
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts, np.float32)),
                            o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    return scene


class World:
    """The camera, the table and the props of one demo, and a renderer for frames.

    render(objects, ee_pose, width) gives depth and masks for any object meshes at any
    poses, so source demos, replays and ground-truth renders share one world.
    """

    def __init__(self, camera: W.Camera, layout: W.Layout, cache_size: int = 8):
        self.camera = camera
        self.layout = layout
        self._dirs_c = camera.ray_directions()                    # [H*W, 3]
        self._dirs_b = self._dirs_c @ camera.T_c2b[:3, :3].T     # [H*W, 3]
        self._origin_b = camera.T_c2b[:3, 3]
        self._prop_meshes = {name: W.union_triangles(prims)
                             for name, prims in layout.props().items()}
        depth, ids = self._cast(_scene_of(list(self._prop_meshes.values())), np.eye(4))
        self._props_depth = depth
        labels = np.where(np.isfinite(depth), ids.astype(np.int64), -1)
        self._props_labels = labels.astype(np.int16)
        # id(mesh) -> (mesh, scene); holding the mesh keeps its id from being reused.
        self._object_scenes: OrderedDict = OrderedDict()
        self._cache_size = cache_size

    # ------------------------------------------------------------------ casting

    def _cast(self, scene, T_m2b: np.ndarray, pixels: np.ndarray | slice = slice(None),
              ) -> tuple[np.ndarray, np.ndarray]:
        """Rays of the chosen pixels (flat indices, or a slice) into a scene whose meshes
        are in frame m (T_m2b [4, 4]). Returns (depth [P] float32, inf for none;
        geometry id [P] uint32)."""
        rot, trans = T_m2b[:3, :3], T_m2b[:3, 3]
        dirs_m = self._dirs_b[pixels] @ rot                       # rot^T applied per row
        rays = np.empty((len(dirs_m), 6), np.float32)
        rays[:, :3] = rot.T @ (self._origin_b - trans)
        rays[:, 3:] = dirs_m
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        return hit["t_hit"].numpy(), hit["geometry_ids"].numpy()

    def _pixels_of(self, points_b: np.ndarray) -> np.ndarray | slice:
        """Flat indices of the pixels inside the image box that points [N, 3] (the
        corners of a bounding box) project into, grown by 2 pixels; all pixels when a
        point is behind the camera. Casting only these is what keeps frames cheap."""
        uv, z = self.camera.project(points_b)
        if not (z > 1e-3).all():
            return slice(None)
        w, h = self.camera.width, self.camera.height
        u0, v0 = np.clip(np.floor(uv.min(0)).astype(int) - 2, 0, [w, h])
        u1, v1 = np.clip(np.ceil(uv.max(0)).astype(int) + 3, 0, [w, h])
        rows, cols = np.arange(v0, v1), np.arange(u0, u1)
        return (rows[:, None] * w + cols[None, :]).reshape(-1)

    def _object_scene(self, mesh: trimesh.Trimesh):
        key = id(mesh)
        if key in self._object_scenes:
            self._object_scenes.move_to_end(key)
            return self._object_scenes[key][1]
        scene = _scene_of([mesh])
        self._object_scenes[key] = (mesh, scene)
        while len(self._object_scenes) > self._cache_size:
            self._object_scenes.popitem(last=False)
        return scene

    # ------------------------------------------------------------------ frames

    def render(self, objects: Mapping[str, tuple[trimesh.Trimesh, np.ndarray]] | None = None,
               ee_pose: np.ndarray | None = None, width: float = W.MAX_WIDTH,
               props: bool = True, frame: str = "base") -> Frame:
        """Renders one frame.

        Args:
          objects: name -> (mesh in its canonical frame, pose [4, 4] canonical -> base, or
            -> camera when frame == "camera").
          ee_pose: [4, 4] EE pose in the base frame; None leaves the robot out.
          width: gripper opening (m).
          props: whether the table and props are in the frame.
          frame: "base" or "camera", the frame the object poses map into.
        Returns: Frame (depth [H, W] float32 m, labels, names).
        """
        n_pix = self.camera.width * self.camera.height
        names = list(self._prop_meshes) if props else []
        if props:
            depth, labels = self._props_depth.copy(), self._props_labels.copy()
        else:
            depth = np.full(n_pix, np.inf, np.float32)
            labels = np.full(n_pix, -1, np.int16)
        casts = []
        if ee_pose is not None:
            verts, faces = W.union_triangles(W.robot_primitives(np.asarray(ee_pose, float),
                                                                width))
            casts.append((ROBOT, _scene_of([(verts, faces)]), np.eye(4), verts))
        for name, (mesh, obj_pose) in (objects or {}).items():
            obj_pose = np.asarray(obj_pose, float)
            if frame == "camera":
                obj_pose = self.camera.T_c2b @ obj_pose
            corners = trimesh.bounds.corners(mesh.bounds)
            casts.append((name, self._object_scene(mesh), obj_pose, T.apply(obj_pose, corners)))
        for name, scene, T_m2b, extent in casts:
            pixels = self._pixels_of(extent)
            if not isinstance(pixels, slice) and not len(pixels):
                names.append(name)          # out of view
                continue
            t_hit, _ = self._cast(scene, T_m2b, pixels)
            closer = t_hit < depth[pixels]
            index = np.arange(n_pix)[pixels][closer]
            depth[index] = t_hit[closer]
            labels[index] = len(names)
            names.append(name)
        far = ~(depth < MAX_DEPTH)
        depth[far] = 0.0
        labels[far] = -1
        shape = (self.camera.height, self.camera.width)
        return Frame(depth.reshape(shape).astype(np.float32), labels.reshape(shape),
                     tuple(names))

    def empty_depth(self) -> np.ndarray:
        """[H, W] float32 depth of the workspace with props only (no robot, no objects)."""
        return self.render().depth
