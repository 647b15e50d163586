"""What both browser tools share: the viser server, a frame player, and the drawing of
one recorded frame (a depth image back-projected, posed meshes, the gripper).

Everything is drawn in the robot base frame (metres, z up), the frame the generated
point clouds and the actions live in, so a demo and a dataset look the same.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Callable

import numpy as np
import open3d as o3d
import trimesh
import viser

from shapegen_jax.errors import ConfigError
from shapegen_jax.geometry import transforms as T
from shapegen_jax.geometry.raycast import pixel_rays
from shapegen_jax.world import scene as W

# Colours (RGB 0-255) used by both tools.
OBJECT_COLOR = (120, 170, 220)
KEYPOINT_COLOR = (230, 40, 40)
GRIPPER_KEYPOINT_COLOR = (250, 200, 0)
ANCHOR_COLOR = (40, 200, 90)
FINGER_COLOR = (60, 60, 60)
# Points drawn per back-projected frame: enough to read the scene, few enough to send.
MAX_SCENE_POINTS = 40_000
# The initial camera aims this many box radii right of the box's centre (frame_view).
PANEL_SHIFT = 0.35
# Meshes drawn in the browser: the page's CPU WebGL redraws every face.
DISPLAY_MAX_FACES, DISPLAY_CELLS = 30_000, 40


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def start_server(host: str, port: int) -> viser.ViserServer:
    """A viser server on host:port (port 0: a free one). The scene's up is +z."""
    if not 0 <= port < 65536:
        raise ConfigError(f"port: {port} is not a TCP port (0-65535; 0 picks a free one)")
    server = viser.ViserServer(host=host, port=port or free_port(host), verbose=False)
    server.scene.set_up_direction("+z")
    return server


def url(server: viser.ViserServer) -> str:
    host = server.get_host()
    return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{server.get_port()}"


def frame_view(server: viser.ViserServer, lo, hi, direction=(-1.0, -0.45, 0.8),
               fov_deg: float = 50.0, distance: float = 1.5) -> None:
    """The initial camera of every new page: looking at the box [lo, hi] (base frame)
    from `direction` (from behind the robot and above by default), `distance` times
    the box's radius over tan(fov / 2) away (1.5: the whole box fits the view)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre, radius = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    fov = np.deg2rad(fov_deg)
    # The control panel covers the right of the page: aim right of the box's centre, so
    # the box sits in the open part.
    right = np.cross(-direction, [0.0, 0.0, 1.0])
    centre = centre + PANEL_SHIFT * radius * right / max(np.linalg.norm(right), 1e-9)
    server.initial_camera.fov = fov
    server.initial_camera.look_at = centre
    server.initial_camera.position = centre + direction * distance * radius / np.tan(0.5 * fov)


def set_pose(handle, transform: np.ndarray) -> None:
    """Places a scene node at a rigid transform [4, 4] (node frame -> world)."""
    for key, value in pose_kwargs(transform).items():
        setattr(handle, key, value)


def pose_kwargs(transform: np.ndarray) -> dict:
    """position= and wxyz= of a rigid transform [4, 4], for scene.add_*."""
    transform = np.asarray(transform, np.float64)
    return {"position": transform[:3, 3], "wxyz": T.matrix_to_quaternion(transform[:3, :3])}


def depth_cloud(depth: np.ndarray, intrinsics: np.ndarray, camera_to_base: np.ndarray,
                rgb: np.ndarray | None = None, max_points: int = MAX_SCENE_POINTS,
                box: tuple[np.ndarray, np.ndarray] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """A depth image [H, W] (m, 0 = no reading) back-projected into the base frame.

    Returns points [N, 3] float32 and colours [N, 3] uint8 (the RGB image's where given,
    else by height), N <= max_points (every k-th pixel), only those inside `box`
    (lo, hi [3], base frame) when given.
    """
    height, width = depth.shape
    rays = pixel_rays(intrinsics, width, height)
    valid = np.isfinite(depth) & (depth > 0)
    points = T.apply(np.asarray(camera_to_base, np.float64),
                     rays[valid] * depth[valid][:, None]).astype(np.float32)
    colors = (rgb[valid].astype(np.uint8) if rgb is not None else height_colors(points))
    if box is not None:
        inside = np.all((points >= box[0]) & (points <= box[1]), axis=1)
        points, colors = points[inside], colors[inside]
    stride = max(1, int(np.ceil(len(points) / max_points)))   # keeps the image's order
    points, colors = points[::stride], colors[::stride]
    return points, colors


def height_colors(points: np.ndarray) -> np.ndarray:
    """[N, 3] uint8 colours of points [N, 3] by height (z): dark at the lowest, bright
    at the highest, so the table, objects and the gripper separate."""
    z = np.asarray(points, np.float64)[:, 2]
    if len(z) == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(z, 2), np.percentile(z, 98)
    u = np.clip((z - lo) / max(hi - lo, 1e-6), 0.0, 1.0)[:, None]
    low, high = np.array([40, 60, 140.0]), np.array([255, 190, 60.0])
    return (low + u * (high - low)).astype(np.uint8)


def fingertips(ee_pose: np.ndarray, width: float) -> np.ndarray:
    """[2, 3] the fingertips' pad centres (base frame) at an EE pose [4, 4] and opening
    (m), on the embedded world's gripper (world/scene.py: pads at y = +-width/2 in the
    EE frame, FINGER_TIP_REACH past the TCP)."""
    local = np.array([[0.0, 0.5 * width, W.FINGER_TIP_REACH - 0.5 * W.FINGER_LENGTH],
                      [0.0, -0.5 * width, W.FINGER_TIP_REACH - 0.5 * W.FINGER_LENGTH]])
    return T.apply(np.asarray(ee_pose, np.float64), local)


def add_gripper(scene, name: str, ee_pose: np.ndarray, width: float) -> None:
    """The EE frame and both fingers (boxes) at a pose [4, 4] and opening (m)."""
    scene.add_frame(f"{name}/ee", axes_length=0.04, axes_radius=0.002, **pose_kwargs(ee_pose))
    for i, box in enumerate(W.finger_boxes(ee_pose, width)):
        mesh = trimesh.creation.box(extents=box.size)
        add_mesh(scene, f"{name}/finger_{i}", (mesh.vertices.astype(np.float32),
                                              mesh.faces.astype(np.uint32)),
                 color=FINGER_COLOR, **pose_kwargs(box.pose))


def add_points(scene, name: str, points, color, size: float = 0.006, **pose):
    """Marker points [N, 3] (keypoints) drawn as round dots; none drawn: an empty node."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    return scene.add_point_cloud(name, points, color, point_size=size, point_shape="circle",
                                 point_shading="flat", **pose)


def display_mesh(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] float32, faces [F, 3] uint32) to draw. A mesh of more than
    DISPLAY_MAX_FACES is simplified by vertex clustering on a grid of 1/DISPLAY_CELLS
    of its largest extent (2.5 mm on a 10 cm mug: 40 ms, where quadric decimation of a
    230k-face marching-cubes mesh takes 2.6 s). Clicks are cast against the full mesh."""
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(faces) > DISPLAY_MAX_FACES:
        legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                           o3d.utility.Vector3iVector(faces))
        legacy = legacy.simplify_vertex_clustering(
            voxel_size=float(np.max(mesh.extents)) / DISPLAY_CELLS)
        vertices, faces = np.asarray(legacy.vertices), np.asarray(legacy.triangles)
    return vertices.astype(np.float32), faces.astype(np.uint32)


def add_mesh(scene, name: str, mesh: tuple[np.ndarray, np.ndarray], color=OBJECT_COLOR,
             opacity: float | None = None, **pose):
    """Draws display_mesh's (vertices, faces), without shadows (costly, and they hide
    the keypoints)."""
    vertices, faces = mesh
    return scene.add_mesh_simple(name, vertices, faces, color=color, opacity=opacity,
                                 cast_shadow=False, receive_shadow=False, **pose)


class FramePlayer:
    """A frame slider with a play button: `draw(t)` is called whenever the frame changes,
    from the slider, from playback (at `fps`), or from `show(t)`."""

    def __init__(self, server: viser.ViserServer, num_frames: int,
                 draw: Callable[[int], None], fps: float = 10.0, label: str = "Frame"):
        self.draw = draw
        self.slider = server.gui.add_slider(label, min=0, max=max(num_frames - 1, 1), step=1,
                                            initial_value=0,
                                            disabled=num_frames <= 1)
        self.playing = server.gui.add_checkbox("Play", initial_value=False)
        self.fps = server.gui.add_number("Frames per second", initial_value=float(fps),
                                         min=0.5, max=60.0, step=0.5)
        self.num_frames = num_frames
        self._lock = threading.RLock()
        self.slider.on_update(lambda _: self._draw(int(self.slider.value)))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play, daemon=True)
        self._thread.start()

    @property
    def frame(self) -> int:
        return int(self.slider.value)

    def show(self, t: int) -> None:
        """Moves to frame t (clipped to the demo) and draws it."""
        t = int(np.clip(t, 0, self.num_frames - 1))
        if t != self.frame:
            self.slider.value = t   # viser runs on_update (which draws) synchronously
        else:
            self._draw(t)

    def set_num_frames(self, num_frames: int) -> None:
        self.num_frames = num_frames
        self.slider.max = max(num_frames - 1, 1)
        self.slider.disabled = num_frames <= 1

    def _draw(self, t: int) -> None:
        with self._lock:   # playback and the slider may both ask at once
            self.draw(t)

    def _play(self) -> None:
        while not self._stop.is_set():
            if self.playing.value and self.num_frames > 1:
                self.slider.value = (self.frame + 1) % self.num_frames
            time.sleep(1.0 / max(float(self.fps.value), 0.5))

    def close(self) -> None:
        self._stop.set()


__all__ = ["FramePlayer", "add_gripper", "add_mesh", "add_points", "depth_cloud", "display_mesh",
           "fingertips", "frame_view", "free_port", "height_colors", "pose_kwargs", "set_pose",
           "start_server", "url"]
