"""Geometry of the kinematic tabletop world: camera, table, task props, gripper and arm.

Frames. The base frame is the robot base: z up, the table top is the plane z = 0, the
robot stands at the origin and reaches toward +x. The camera stands in front of the
table (+x) and looks back at the workspace, about 45° down (OpenCV camera frame: x
right, y down, z forward; T_c2b maps camera points to base points).

End effector. The EE frame (the pose an action a_t gives) sits at the tool centre point
between the finger pads: z is the approach direction (out of the palm, toward the
object), y the closing direction (the fingers sit at y = ±width/2), x = y × z. The
fingertips reach FINGER_TIP_REACH past the TCP along z.

Everything is a union of simple primitives (boxes and capped cylinders) with analytic
signed distances, so the evaluation can test contacts and penetrations exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from shapegen_jax.geometry.transforms import apply, invert, pose, rot_z

# --------------------------------------------------------------------------- camera

# RealSense D435 depth stream at 424x240 (about 87° x 58° field of view): a calibrated
# unit's intrinsics, principal point slightly off centre as in real calibrations.
D435_WIDTH, D435_HEIGHT = 424, 240
D435_FX, D435_FY, D435_CX, D435_CY = 213.6, 213.6, 211.8, 119.6


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera fixed in the base frame.

    Attributes:
      intrinsics: [3, 3] K (pixels; pixel (u, v) has its centre at integer u, v).
      width, height: image size in pixels.
      T_c2b: [4, 4] camera -> base.
    """

    intrinsics: np.ndarray
    width: int
    height: int
    T_c2b: np.ndarray

    @property
    def T_b2c(self) -> np.ndarray:
        """[4, 4] base -> camera."""
        return invert(self.T_c2b)

    def project(self, points_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projects base-frame points [N, 3] to pixels [N, 2] (u, v) and depths [N] (m)."""
        points_c = apply(self.T_b2c, points_b)
        uvw = points_c @ self.intrinsics.T
        return uvw[:, :2] / uvw[:, 2:3], points_c[:, 2]

    def ray_directions(self) -> np.ndarray:
        """Per-pixel ray directions in the camera frame with unit z, [H*W, 3] row-major,
        so a hit's ray parameter is its depth."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float),
                           np.arange(self.height, dtype=float))
        k = self.intrinsics
        x = (u - k[0, 2] - k[0, 1] * (v - k[1, 2]) / k[1, 1]) / k[0, 0]
        y = (v - k[1, 2]) / k[1, 1]
        return np.stack([x, y, np.ones_like(x)], -1).reshape(-1, 3)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_c2b [4, 4] of an OpenCV camera at eye [3] looking at target [3] (x right, y down
    in the image, with `up` pointing up in the image)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pose(np.stack([x, y, z], 1), eye)


def make_camera(width: int = D435_WIDTH, height: int = D435_HEIGHT,
                eye=(0.95, 0.0, 0.55), target=(0.45, 0.0, 0.12)) -> Camera:
    """The world's camera: D435 depth intrinsics scaled to width x height, in front of
    the table, about 41° down onto the workspace (0.66 m from the target, inside the
    paper's 0.8 m depth cut-off), high enough to keep a lifted kettle in view."""
    sx, sy = width / D435_WIDTH, height / D435_HEIGHT
    # Scaling a pixel grid maps centre coordinates by (c + 0.5) * s - 0.5.
    k = np.array([[D435_FX * sx, 0.0, (D435_CX + 0.5) * sx - 0.5],
                  [0.0, D435_FY * sy, (D435_CY + 0.5) * sy - 0.5],
                  [0.0, 0.0, 1.0]])
    return Camera(intrinsics=k, width=int(width), height=int(height),
                  T_c2b=look_at(np.asarray(eye, float), np.asarray(target, float)))


# --------------------------------------------------------------------------- SE(3) (numpy)


# --------------------------------------------------------------------------- primitives

# Unit templates, transformed per primitive: building trimesh objects per frame would
# cost more than the ray casting itself.
_BOX_VERTS = trimesh.creation.box(extents=(1.0, 1.0, 1.0)).vertices.copy()
_BOX_FACES = trimesh.creation.box(extents=(1.0, 1.0, 1.0)).faces.copy()
_CYL = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=20)
_CYL_VERTS = _CYL.vertices + np.array([0.0, 0.0, 0.5])     # z in [0, 1]
_CYL_FACES = _CYL.faces.copy()


@dataclasses.dataclass(frozen=True)
class Box:
    """An oriented box: pose [4, 4] (box frame -> base, centred) and size [3] (m)."""

    pose: np.ndarray
    size: np.ndarray

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices [8, 3] in the base frame, faces [12, 3])."""
        return apply(self.pose, _BOX_VERTS * np.asarray(self.size)), _BOX_FACES

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(*self.triangles(), process=False)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m, negative inside) of base points [N, 3] -> [N]."""
        local = np.abs(apply(invert(self.pose), points)) - 0.5 * np.asarray(self.size)
        outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
        return outside + np.minimum(local.max(1), 0.0)


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """A capped cylinder from p0 [3] to p1 [3] with radius (m)."""

    p0: np.ndarray
    p1: np.ndarray
    radius: float

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices [V, 3] in the base frame, faces [F, 3]); 20 sections."""
        axis = np.asarray(self.p1, float) - self.p0
        length = np.linalg.norm(axis)
        z = axis / length
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        frame = pose(np.stack([x, np.cross(z, x), z], 1), self.p0)
        scale = np.array([self.radius, self.radius, length])
        return apply(frame, _CYL_VERTS * scale), _CYL_FACES

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(*self.triangles(), process=False)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m, negative inside) of base points [N, 3] -> [N]."""
        axis = np.asarray(self.p1, float) - self.p0
        length = np.linalg.norm(axis)
        axis = axis / length
        rel = points - self.p0
        along = rel @ axis
        radial = np.linalg.norm(rel - along[:, None] * axis, axis=1)
        d = np.stack([radial - self.radius, np.abs(along - 0.5 * length) - 0.5 * length], 1)
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(1), 0.0)


def union_sdf(primitives, points: np.ndarray) -> np.ndarray:
    """Signed distance to a union of primitives. points [N, 3] -> [N]."""
    return np.min(np.stack([p.sdf(points) for p in primitives]), axis=0)


def union_triangles(primitives) -> tuple[np.ndarray, np.ndarray]:
    """One triangle soup of the primitives (overlapping, not booleaned: fine for rays).
    Returns (vertices [V, 3], faces [F, 3])."""
    verts, faces, offset = [], [], 0
    for p in primitives:
        v, f = p.triangles()
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def union_mesh(primitives) -> trimesh.Trimesh:
    """union_triangles as a trimesh."""
    return trimesh.Trimesh(*union_triangles(primitives), process=False)


# --------------------------------------------------------------------------- props


TABLE_THICKNESS = 0.03


def table_box(x_range=(-0.05, 1.05), y_range=(-0.6, 0.6)) -> Box:
    """The table: a slab whose top face is z = 0."""
    centre = [np.mean(x_range), np.mean(y_range), -0.5 * TABLE_THICKNESS]
    size = [x_range[1] - x_range[0], y_range[1] - y_range[0], TABLE_THICKNESS]
    return Box(pose(np.eye(3), centre), np.asarray(size, float))


@dataclasses.dataclass(frozen=True)
class Rack:
    """A mug rack: a base plate, a vertical post and one peg tilted up from horizontal.

    Attributes:
      position: [2] xy of the post axis on the table.
      heading: direction (rad, about z from +x) the peg points to, horizontally.
      peg_tilt: elevation of the peg axis above horizontal (rad).
      peg_root_height: height where the peg axis meets the post axis (m).
      peg_length, peg_radius, post_radius, post_height, plate_size, plate_thickness: m.
    """

    position: np.ndarray
    heading: float = -0.5 * np.pi
    peg_tilt: float = np.deg2rad(30.0)
    peg_root_height: float = 0.14
    peg_length: float = 0.16
    peg_radius: float = 0.0045
    post_radius: float = 0.012
    post_height: float = 0.155
    plate_size: float = 0.12
    plate_thickness: float = 0.012

    @property
    def peg_direction(self) -> np.ndarray:
        """[3] unit peg axis, root -> tip."""
        c = np.cos(self.peg_tilt)
        return np.array([c * np.cos(self.heading), c * np.sin(self.heading),
                         np.sin(self.peg_tilt)])

    @property
    def peg_root(self) -> np.ndarray:
        """[3] the peg axis's root, on the post axis."""
        return np.array([self.position[0], self.position[1], self.peg_root_height])

    @property
    def peg_tip(self) -> np.ndarray:
        """[3] centre of the peg's end face."""
        return self.peg_root + self.peg_length * self.peg_direction

    def primitives(self) -> tuple:
        x, y = self.position
        plate = Box(pose(rot_z(self.heading), [x, y, 0.5 * self.plate_thickness]),
                    np.array([self.plate_size, self.plate_size, self.plate_thickness]))
        post = Cylinder(np.array([x, y, 0.0]), np.array([x, y, self.post_height]),
                        self.post_radius)
        peg = Cylinder(self.peg_root, self.peg_tip, self.peg_radius)
        return plate, post, peg


@dataclasses.dataclass(frozen=True)
class Block:
    """The wooden block the kettle is served onto: xy centre [2], yaw (rad), size [3]."""

    position: np.ndarray
    yaw: float = 0.0
    size: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.2, 0.2, 0.05]))

    @property
    def top_height(self) -> float:
        return float(self.size[2])

    def primitives(self) -> tuple:
        centre = [self.position[0], self.position[1], 0.5 * self.size[2]]
        return (Box(pose(rot_z(self.yaw), centre), np.asarray(self.size, float)),)

    def top_contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points xy [N, 2] lie on the top face, at least margin inside its edges."""
        local = (np.asarray(xy, float) - self.position) @ rot_z(self.yaw)[:2, :2]
        return np.all(np.abs(local) <= 0.5 * self.size[:2] - margin, axis=1)


# --------------------------------------------------------------------------- gripper, arm

FINGER_TIP_REACH = 0.010      # fingertips lie this far past the TCP along z
FINGER_LENGTH = 0.050         # finger extent along z (pads from the tip back)
FINGER_THICKNESS = 0.008      # finger extent along y (closing direction)
FINGER_DEPTH = 0.020          # finger extent along x
PALM_SIZE = (0.030, 0.110, 0.020)   # x, y, z of the palm (holds the fingers up to 0.09 m)
WRIST_LENGTH, WRIST_RADIUS = 0.070, 0.030
MAX_WIDTH = 0.085             # largest opening, as a Robotiq 2F-85
SHOULDER = np.array([0.0, 0.0, 0.30])
BASE_RADIUS = 0.06
UPPER_ARM, FOREARM = 0.44, 0.44     # link lengths (m)
LINK_RADIUS = 0.035


def finger_boxes(ee_pose: np.ndarray, width: float) -> tuple[Box, Box]:
    """The two fingers at an EE pose [4, 4] and opening (m): (+y finger, -y finger).
    Their inner faces are at y = ±width/2 in the EE frame."""
    boxes = []
    z_centre = FINGER_TIP_REACH - 0.5 * FINGER_LENGTH
    for side in (1.0, -1.0):
        centre = np.array([0.0, side * (0.5 * width + 0.5 * FINGER_THICKNESS), z_centre])
        boxes.append(Box(ee_pose @ pose(np.eye(3), centre),
                         np.array([FINGER_DEPTH, FINGER_THICKNESS, FINGER_LENGTH])))
    return boxes[0], boxes[1]


def gripper_primitives(ee_pose: np.ndarray, width: float) -> tuple:
    """Fingers, palm and wrist flange at an EE pose [4, 4] and opening (m)."""
    palm_z = FINGER_TIP_REACH - FINGER_LENGTH - 0.5 * PALM_SIZE[2]
    palm = Box(ee_pose @ pose(np.eye(3), [0.0, 0.0, palm_z]), np.asarray(PALM_SIZE))
    wrist_start = apply(ee_pose, np.array([[0.0, 0.0, palm_z - 0.5 * PALM_SIZE[2]]]))[0]
    wrist_end = wrist_start - WRIST_LENGTH * ee_pose[:3, 2]
    wrist = Cylinder(wrist_start, wrist_end, WRIST_RADIUS)
    return (*finger_boxes(ee_pose, width), palm, wrist)


def wrist_point(ee_pose: np.ndarray) -> np.ndarray:
    """[3] top of the wrist flange, where the forearm attaches."""
    return apply(ee_pose, np.array([[0.0, 0.0, FINGER_TIP_REACH - FINGER_LENGTH
                                     - PALM_SIZE[2] - WRIST_LENGTH]]))[0]


def elbow_point(wrist: np.ndarray) -> np.ndarray:
    """[3] the elbow of a two-link arm from SHOULDER to wrist [3], elbow up, in the
    vertical plane through both (stretched straight when out of reach)."""
    span = wrist - SHOULDER
    dist = np.linalg.norm(span)
    axis = span / max(dist, 1e-9)
    # Law of cosines for the shoulder angle; clipped = straight arm.
    cos_a = np.clip((UPPER_ARM ** 2 + dist ** 2 - FOREARM ** 2) / (2 * UPPER_ARM * dist),
                    -1.0, 1.0)
    up = np.array([0.0, 0.0, 1.0])
    perp = up - (up @ axis) * axis
    if np.linalg.norm(perp) < 1e-6:
        perp = np.array([-1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    return SHOULDER + UPPER_ARM * (cos_a * axis + np.sqrt(1.0 - cos_a ** 2) * perp)


def arm_primitives(ee_pose: np.ndarray) -> tuple:
    """Base column, upper arm and forearm reaching the wrist of an EE pose [4, 4]."""
    wrist = wrist_point(ee_pose)
    elbow = elbow_point(wrist)
    column = Cylinder(np.array([0.0, 0.0, 0.0]), SHOULDER, BASE_RADIUS)
    return (column, Cylinder(SHOULDER, elbow, LINK_RADIUS),
            Cylinder(elbow, wrist, 0.9 * LINK_RADIUS))


def robot_primitives(ee_pose: np.ndarray, width: float) -> tuple:
    """Everything the robot shows to the camera: gripper + arm."""
    return gripper_primitives(ee_pose, width) + arm_primitives(ee_pose)


# --------------------------------------------------------------------------- layout


@dataclasses.dataclass(frozen=True)
class Layout:
    """The static props of one demo's world (None = not on the table).

    Attributes:
      rack: the mug rack (hang tasks).
      block: the wooden block (serve_kettle).
      table: the table slab.
    """

    rack: Rack | None = None
    block: Block | None = None
    table: Box = dataclasses.field(default_factory=table_box)

    def props(self) -> dict[str, tuple]:
        """Prop name -> primitives, for rendering and contact tests."""
        out = {"table": (self.table,)}
        if self.rack is not None:
            out["rack"] = self.rack.primitives()
        if self.block is not None:
            out["block"] = self.block.primitives()
        return out

    def signed_distance(self, points_b: np.ndarray) -> dict[str, np.ndarray]:
        """Signed distance (m, negative inside) of base points [N, 3] to each prop ->
        {name: [N]}; the evaluation's collision test reads min over points."""
        return {name: union_sdf(prims, points_b) for name, prims in self.props().items()}

    def to_json(self) -> dict:
        out = {}
        if self.rack is not None:
            out["rack"] = {k: np.asarray(v).tolist()
                           for k, v in dataclasses.asdict(self.rack).items()}
        if self.block is not None:
            out["block"] = {k: np.asarray(v).tolist()
                            for k, v in dataclasses.asdict(self.block).items()}
        return out

    @classmethod
    def from_json(cls, data: dict) -> "Layout":
        rack = block = None
        if "rack" in data:
            rack = Rack(**{k: (np.asarray(v) if k == "position" else float(v))
                           for k, v in data["rack"].items()})
        if "block" in data:
            block = Block(position=np.asarray(data["block"]["position"], float),
                          yaw=float(data["block"]["yaw"]),
                          size=np.asarray(data["block"]["size"], float))
        return cls(rack=rack, block=block)
