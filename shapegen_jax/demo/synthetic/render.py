"""Depth and masks of the tabletop world by ray casting (open3d RaycastingScene).

One frame = the props and the robot (a few hundred triangles, rebuilt per frame: the
BVH build is cheap at that size) plus each object mesh, cast in the object's own
canonical frame against a scene built once per mesh. A rigid transform keeps ray
parameters, and the rays have unit camera z, so every cast returns depth directly and
the frame is their per-pixel minimum (a z-buffer). This avoids rebuilding the BVH of a
~220k-face procedural mesh every frame (about 0.13 s) for a ~7 ms cast.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Mapping

import numpy as np
import open3d as o3d
import trimesh

from shapegen_jax.demo.synthetic import world as W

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


def _scene_of(meshes: list[trimesh.Trimesh]) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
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
        self._prop_meshes = {name: W.union_mesh(prims) for name, prims in layout.props().items()}
        # id(mesh) -> (mesh, scene); holding the mesh keeps its id from being reused.
        self._object_scenes: OrderedDict = OrderedDict()
        self._cache_size = cache_size

    # ------------------------------------------------------------------ casting

    def _cast(self, scene, T_m2b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays of every pixel into a scene whose meshes are in frame m (T_m2b [4, 4]).
        Returns (depth [H*W] float32, inf for none; geometry id [H*W] uint32)."""
        rot, trans = T_m2b[:3, :3], T_m2b[:3, 3]
        origin_m = rot.T @ (self._origin_b - trans)
        dirs_m = self._dirs_b @ rot                               # rot^T applied per row
        rays = np.empty((len(dirs_m), 6), np.float32)
        rays[:, :3] = origin_m
        rays[:, 3:] = dirs_m
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        return hit["t_hit"].numpy(), hit["geometry_ids"].numpy()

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
        names, meshes = [], []
        if props:
            names += list(self._prop_meshes)
            meshes += list(self._prop_meshes.values())
        if ee_pose is not None:
            names.append(ROBOT)
            meshes.append(W.union_mesh(W.robot_primitives(np.asarray(ee_pose, float), width)))
        n_pix = self.camera.width * self.camera.height
        depth = np.full(n_pix, np.inf, np.float32)
        labels = np.full(n_pix, -1, np.int16)
        if meshes:
            depth, ids = self._cast(_scene_of(meshes), np.eye(4))
            labels = np.where(np.isfinite(depth), ids.astype(np.int16), -1).astype(np.int16)
        for name, (mesh, obj_pose) in (objects or {}).items():
            obj_pose = np.asarray(obj_pose, float)
            if frame == "camera":
                obj_pose = self.camera.T_c2b @ obj_pose
            t_obj, _ = self._cast(self._object_scene(mesh), obj_pose)
            closer = t_obj < depth
            depth = np.where(closer, t_obj, depth)
            labels[closer] = len(names)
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
