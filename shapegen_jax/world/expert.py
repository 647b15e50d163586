"""The scripted expert: grasps, hangs, serves and pours, from the source shape's ground
truth (rim, handle loop, spout orifice, base), and the annotation a human would write.

An episode is a list of EE waypoints in the base frame joined by minimum-jerk moves
(se3.interpolate: lerp of translation, slerp of rotation, optionally about a pivot so
that e.g. a kettle tilts about its spout orifice). The gripped object follows the
gripper rigidly from the frame the fingers close to the frame they start opening:
O_t = E_t · G⁻¹, where G is the grasp (the EE pose in the object's canonical frame).

Tasks (paper appendix "Task Definition"):
  hang_mug       grasp the rim, lift, transport, slide the handle onto the rack's peg,
                 release, retreat;
  hang_mug_hard  the same from a start yaw 100-160° away, so transport rotates a lot;
  serve_kettle   grasp the handle, lift, rotate ~90° while transporting, set the kettle
                 on the block, release, retreat;
  pour_water     grasp the handle, transport the spout over a static mug, tilt about the
                 orifice until water would leave 30° below horizontal, hold, tilt back.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from shapegen_jax.errors import ConfigError, ShapeGenError
from shapegen_jax.geometry import transforms as T
from shapegen_jax.geometry import se3
from shapegen_jax.shapes.procedural import ProceduralShape
from shapegen_jax.world import scene as W

TASKS = ("hang_mug", "hang_mug_hard", "serve_kettle", "pour_water")
TASK_CATEGORY = {"hang_mug": "mug", "hang_mug_hard": "mug", "serve_kettle": "kettle",
                 "pour_water": "kettle"}
STATIC_MUG = "static_mug"           # the pour target's object name

UP = np.array([0.0, 0.0, 1.0])
HOME = T.pose(np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]),
              [0.40, 0.0, 0.38])     # above the workspace, pointing down
RIM_GRASP_DEPTH = 0.015             # TCP below the rim top (pads straddle the wall)
FINGER_CLEARANCE = 0.012            # open fingers this far from the surface on each side
HANG_CLEARANCE = 0.002              # peg surface to handle surface at the hang
HANG_DISTANCE = 0.11                # hang point, along the peg from its root (m)
PEG_EXIT_MARGIN = 0.035             # pre-hang: handle this far past the peg tip
MAX_STEP = 0.025                    # largest EE translation per frame (m at 10 fps)
POUR_HEIGHT = 0.05                  # orifice above the static mug's rim at full tilt
POUR_BELOW_HORIZONTAL = np.deg2rad(30.0)   # direction water leaves at full tilt


@dataclasses.dataclass
class Episode:
    """One expert execution, all in the base frame.

    Attributes:
      task: task name.
      layout: the static props.
      shapes: object name -> ProceduralShape (the gripped one and any static ones).
      gripped: name of the manipulated object.
      actions: [L, 4, 4] EE poses.
      gripper: [L] opening widths (m).
      object_poses: name -> [L, 4, 4] canonical object -> base.
      grasp: [4, 4] EE pose in the gripped object's canonical frame (G).
      events: frame indices: "attach" (fingers closed), "detach" (fingers start to open,
        len when never), and task phases ("lift", "prehang", "hang", "place", "prepour",
        "tilt_deepest", ...).
    """

    task: str
    layout: W.Layout
    shapes: dict[str, ProceduralShape]
    gripped: str
    actions: np.ndarray
    gripper: np.ndarray
    object_poses: dict[str, np.ndarray]
    grasp: np.ndarray
    events: dict[str, int]

    @property
    def num_frames(self) -> int:
        return len(self.actions)


# --------------------------------------------------------------------------- paths


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling: 0 -> 1 with zero velocity and acceleration at ends."""
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


class _Path:
    """EE poses and widths built move by move, one entry per frame."""

    def __init__(self, start: np.ndarray, width: float, time_scale: float):
        self.poses = [np.asarray(start, float)]
        self.widths = [float(width)]
        self.events: dict[str, int] = {}
        self.time_scale = time_scale

    @property
    def pose(self) -> np.ndarray:
        return self.poses[-1]

    def _frames(self, frames: int) -> int:
        return max(1, int(round(frames * self.time_scale)))

    def move(self, target: np.ndarray, frames: int, width: float | None = None,
             pivot: np.ndarray | None = None) -> None:
        """Moves to target [4, 4] in `frames` frames (scaled); pivot [3] in the EE frame
        is the point whose path is straight (default the TCP)."""
        shift = T.pose(np.eye(3), np.zeros(3) if pivot is None else pivot)
        start = self.poses[-1] @ shift
        end = np.asarray(target, float) @ shift
        # Long moves get more frames: min-jerk peaks at 1.875x the mean speed, and the
        # TCP (and the pivot) stay under MAX_STEP per frame (at time_scale 1).
        reach = max(np.linalg.norm(end[:3, 3] - start[:3, 3]),
                    np.linalg.norm(np.asarray(target)[:3, 3] - self.poses[-1][:3, 3]))
        n = max(self._frames(frames),
                int(np.ceil(self.time_scale * 1.875 * reach / MAX_STEP)))
        weights = min_jerk(np.arange(1, n + 1) / n)
        moved = _interpolate(start, end, weights)
        moved = _orthonormalise(moved) @ T.invert(shift)
        moved[-1] = target
        w0 = self.widths[-1]
        w1 = w0 if width is None else float(width)
        self.poses += list(moved)
        self.widths += list(w0 + (w1 - w0) * weights)

    def hold(self, frames: int) -> None:
        n = self._frames(frames)
        self.poses += [self.poses[-1]] * n
        self.widths += [self.widths[-1]] * n

    def mark(self, name: str) -> None:
        """Names the current (last) frame."""
        self.events[name] = len(self.poses) - 1


_CHUNK = 64    # se3.interpolate runs on fixed-size batches: one trace for every move


def _interpolate(start: np.ndarray, end: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """se3.interpolate(start, end, w) for weights [n] -> [n, 4, 4] float64."""
    pad = -len(weights) % _CHUNK
    padded = np.concatenate([weights, np.ones(pad)])
    out = []
    for chunk in padded.reshape(-1, _CHUNK):
        out.append(np.asarray(se3.interpolate(
            jnp.asarray(np.broadcast_to(start, (_CHUNK, 4, 4))),
            jnp.asarray(np.broadcast_to(end, (_CHUNK, 4, 4))), jnp.asarray(chunk)), float))
    # se3 runs in float32 under JAX's defaults; re-orthonormalise in float64.
    return _orthonormalise(np.concatenate(out)[:len(weights)])


def _orthonormalise(transforms: np.ndarray) -> np.ndarray:
    """Nearest rotations (SVD) in [..., 4, 4] rigid transforms."""
    u, _, vt = np.linalg.svd(transforms[..., :3, :3])
    out = transforms.copy()
    out[..., :3, :3] = u @ vt
    return out


def _translate(transform: np.ndarray, offset) -> np.ndarray:
    """The pose moved by offset [3] in the base frame."""
    out = np.array(transform, float)
    out[:3, 3] += offset
    return out


# --------------------------------------------------------------------------- grasps


def _line_contact(shape: ProceduralShape, pads: np.ndarray, direction: np.ndarray,
                  travel: float, step: float = 2.0e-4) -> float:
    """How far pad points [P, 3] (object frame) move along direction [3] before any of
    them enters the shape (its analytic SDF). Raises if they start inside."""
    steps = np.arange(0.0, travel + step, step)
    samples = pads[:, None, :] + steps[None, :, None] * direction
    inside = (shape.sdf(samples.reshape(-1, 3)) < 0.0).reshape(len(pads), len(steps))
    if inside[:, 0].any():
        raise ShapeGenError(f"{shape.name}: an open finger starts inside the object")
    first = np.where(inside.any(1), inside.argmax(1), len(steps))
    if first.min() >= len(steps):
        raise ShapeGenError(f"{shape.name}: the fingers close on nothing")
    return float(steps[first.min()])


def close_fingers(shape: ProceduralShape, grasp: np.ndarray, open_width: float,
                  ) -> tuple[np.ndarray, float]:
    """Closes a parallel gripper at grasp [4, 4] (EE in the object frame) until both pads
    touch: the TCP is re-centred along y so that they touch together, as a compliant
    wrist would. Returns (grasp [4, 4], closed width)."""
    xs = np.linspace(-0.5, 0.5, 5) * W.FINGER_DEPTH
    zs = np.linspace(W.FINGER_TIP_REACH - W.FINGER_LENGTH, W.FINGER_TIP_REACH, 11)
    grid = np.stack(np.meshgrid(xs, zs, indexing="ij"), -1).reshape(-1, 2)
    y_axis = grasp[:3, 1]
    travel = {}
    for side in (1.0, -1.0):
        pads_ee = np.stack([grid[:, 0], np.full(len(grid), side * 0.5 * open_width),
                            grid[:, 1]], 1)
        travel[side] = _line_contact(shape, T.apply(grasp, pads_ee), -side * y_axis,
                                     0.5 * open_width)
    centre = 0.5 * (travel[-1.0] - travel[1.0])
    out = _translate(grasp, centre * y_axis)
    return out, open_width - travel[1.0] - travel[-1.0]


def mug_rim_grasp(shape: ProceduralShape) -> tuple[np.ndarray, float, float]:
    """Grasp of a mug's rim at the `rim_grasp` keypoint (azimuth -90°, away from the
    handle): approach straight down, fingers across the wall. Returns (G [4, 4] EE in
    the mug frame, open width, closed width)."""
    top = shape.keypoints["rim_grasp"]
    rot = np.stack([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], 1)
    wall = float(shape.metadata["wall_thickness"])
    open_width = min(W.MAX_WIDTH, wall + 2.0 * FINGER_CLEARANCE)
    grasp = T.pose(rot, top - np.array([0.0, 0.0, RIM_GRASP_DEPTH]))
    grasp, closed = close_fingers(shape, grasp, open_width)
    return grasp, open_width, closed


def kettle_handle_grasp(shape: ProceduralShape) -> tuple[np.ndarray, float, float]:
    """Grasp of a kettle's handle at mid-grip, fingers closing along y: from behind
    (+x approach) for a side handle, from above for a top handle. The fingertips reach
    3 mm past the handle tube. Returns (G [4, 4], open width, closed width)."""
    centre = shape.keypoints["handle_grasp_center"]
    if shape.metadata["handle_style"] == "side":
        approach = np.array([1.0, 0.0, 0.0])
    else:
        approach = np.array([0.0, 0.0, -1.0])
    y_axis = np.array([0.0, 1.0, 0.0])
    rot = np.stack([np.cross(y_axis, approach), y_axis, approach], 1)
    semi = float(shape.params["handle_thickness"])
    tcp = centre + approach * (semi + 0.003 - W.FINGER_TIP_REACH)
    open_width = min(W.MAX_WIDTH, float(shape.params["handle_width"]) * 2.0
                     + 2.0 * FINGER_CLEARANCE)
    grasp, closed = close_fingers(shape, T.pose(rot, tcp), open_width)
    return grasp, open_width, closed


def task_grasp(task: str, shape: ProceduralShape) -> tuple[np.ndarray, float, float]:
    """The expert's grasp for `task` on shape: the mug's rim for the hang tasks, the
    kettle's handle otherwise. Returns (G [4, 4], open width, closed width)."""
    return (mug_rim_grasp if task in ("hang_mug", "hang_mug_hard") else kettle_handle_grasp)(shape)


# --------------------------------------------------------------------------- goals


def peg_crossing(shape: ProceduralShape, rack: W.Rack) -> np.ndarray:
    """Where the peg axis crosses the handle plane y = 0 (mug frame) at the hang: on the
    segment from the hole centre to the upper inner corner, as close to the corner as
    the peg fits with HANG_CLEARANCE (so the handle rests on the peg). Returns [3]."""
    centre = np.asarray(shape.metadata["handle_hole_center"], float)
    corner = np.asarray(shape.keypoints["handle_inner_upper"], float)
    s = np.linspace(-0.1, 0.1, 401)
    need = rack.peg_radius + HANG_CLEARANCE

    def fits(lam: float) -> bool:
        q = centre + lam * (corner - centre)
        line = q[None] + s[:, None] * np.array([0.0, 1.0, 0.0])
        return float(shape.sdf(line).min()) >= need

    if not fits(0.0):
        raise ConfigError(f"{shape.name}: the rack peg (radius {rack.peg_radius} m) does not "
                          f"fit through the handle hole (radius "
                          f"{shape.metadata['handle_hole_radius']:.4f} m)")
    lo, hi = 0.0, 1.0
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return centre + lo * (corner - centre)


def hang_pose(shape: ProceduralShape, rack: W.Rack) -> np.ndarray:
    """The mug's pose [4, 4] (canonical -> base) hanging on the peg: the hole axis (y)
    along the peg, the mug's z as upright as that allows (it leans by the peg tilt),
    the handle facing +x, and the peg through `peg_crossing` at HANG_DISTANCE."""
    d = rack.peg_direction
    y = -d
    z = UP - (UP @ y) * y
    z /= np.linalg.norm(z)
    rot = np.stack([np.cross(y, z), y, z], 1)
    point = rack.peg_root + HANG_DISTANCE * d
    return T.pose(rot, point - rot @ peg_crossing(shape, rack))


def standing_pose(x: float, y: float, yaw: float, height: float = 0.0) -> np.ndarray:
    """An object standing upright on a surface at height, canonical -> base [4, 4]."""
    return T.pose(T.rot_z(yaw), [x, y, height])


# --------------------------------------------------------------------------- layouts


def sample_layout(task: str, rng: np.random.Generator, jitter: float) -> W.Layout:
    """The props of a task, their positions jittered by up to `jitter` metres."""
    shift = rng.uniform(-jitter, jitter, 2)
    if task in ("hang_mug", "hang_mug_hard"):
        return W.Layout(rack=W.Rack(position=np.array([0.44, 0.26]) + shift))
    if task == "serve_kettle":
        return W.Layout(block=W.Block(position=np.array([0.46, 0.20]) + shift,
                                      yaw=float(rng.uniform(-0.2, 0.2))))
    if task == "pour_water":
        return W.Layout()
    raise ConfigError(f"unknown task '{task}'; known: " + ", ".join(TASKS))


# --------------------------------------------------------------------------- experts


def _finish(task, layout, shapes, gripped, path: _Path, grasp, start_poses,
            attach: int, detach: int | None) -> Episode:
    actions = np.stack(path.poses)
    num = len(actions)
    detach = num if detach is None else detach
    poses = {name: np.broadcast_to(p, (num, 4, 4)).copy() for name, p in start_poses.items()}
    carried = actions @ T.invert(grasp)
    poses[gripped][attach:detach] = carried[attach:detach]
    if detach < num:
        # The EE holds still while the fingers open, so the object stays where it was let go.
        poses[gripped][detach:] = carried[detach - 1]
    events = dict(path.events, attach=attach, detach=detach)
    return Episode(task=task, layout=layout, shapes=shapes, gripped=gripped, actions=actions,
                   gripper=np.asarray(path.widths, float), object_poses=poses, grasp=grasp,
                   events=events)


def _grasp_and_lift(path: _Path, start: np.ndarray, grasp: np.ndarray, open_width: float,
                    closed: float, back_off: float = 0.10) -> int:
    """Home -> pre-grasp -> grasp -> close -> lift. Returns the attach frame."""
    target = start @ grasp
    path.hold(5)
    path.move(_translate(target, -back_off * target[:3, 2]), 25, width=open_width)
    path.mark("pregrasp")
    path.move(target, 15)
    path.mark("reach")
    path.move(target, 8, width=closed)
    attach = len(path.poses) - 1
    path.hold(2)
    path.move(_translate(path.pose, 0.15 * UP), 15)
    path.mark("lift")
    return attach


def _release_and_retreat(path: _Path, open_width: float) -> int:
    """Open, back out along the approach, rise. Returns the detach frame."""
    detach = len(path.poses)
    path.move(path.pose, 8, width=open_width)
    path.move(_translate(path.pose, -0.08 * path.pose[:3, 2]), 15)
    path.move(_translate(path.pose, 0.08 * UP), 10)
    path.hold(5)
    return detach


def expert_hang(task: str, mug: ProceduralShape, rng: np.random.Generator,
                time_scale: float = 1.0, jitter: float = 0.02) -> Episode:
    """hang_mug / hang_mug_hard on a mug placed at a random position and yaw."""
    layout = sample_layout(task, rng, jitter)
    rack = layout.rack
    if task == "hang_mug":
        yaw = rng.uniform(-0.45, 0.45)
    else:
        yaw = rng.choice([-1.0, 1.0]) * rng.uniform(np.deg2rad(100), np.deg2rad(160))
    start = standing_pose(rng.uniform(0.42, 0.60), rng.uniform(-0.18, 0.0), yaw)
    grasp, open_width, closed = task_grasp(task, mug)
    hang = hang_pose(mug, rack)
    exit_distance = rack.peg_length - HANG_DISTANCE + PEG_EXIT_MARGIN
    prehang = _translate(hang, exit_distance * rack.peg_direction)

    path = _Path(HOME, W.MAX_WIDTH, time_scale)
    attach = _grasp_and_lift(path, start, grasp, open_width, closed)
    # Above the pre-hang first, so the mug comes down beside the peg tip, not through it.
    path.move(_translate(prehang @ grasp, 0.04 * UP), 60 if task == "hang_mug" else 80)
    path.move(prehang @ grasp, 10)
    path.mark("prehang")
    path.move(hang @ grasp, 20)
    path.mark("hang")
    detach = _release_and_retreat(path, open_width)
    return _finish(task, layout, {"mug": mug}, "mug", path, grasp, {"mug": start},
                   attach, detach)


def expert_serve(kettle: ProceduralShape, rng: np.random.Generator, time_scale: float = 1.0,
                 jitter: float = 0.02) -> Episode:
    """serve_kettle: grasp the handle, rotate ~90° while transporting, set on the block."""
    layout = sample_layout("serve_kettle", rng, jitter)
    block = layout.block
    yaw = rng.uniform(-0.4, 0.4)
    start = standing_pose(rng.uniform(0.46, 0.60), rng.uniform(-0.24, -0.14), yaw)
    goal_yaw = yaw + np.deg2rad(90.0) + rng.uniform(-0.25, 0.25)
    goal = standing_pose(block.position[0], block.position[1], goal_yaw, block.top_height)
    grasp, open_width, closed = task_grasp("serve_kettle", kettle)

    path = _Path(HOME, W.MAX_WIDTH, time_scale)
    attach = _grasp_and_lift(path, start, grasp, open_width, closed)
    path.move(_translate(goal @ grasp, 0.06 * UP), 60)
    path.mark("preplace")
    path.move(goal @ grasp, 15)
    path.mark("place")
    detach = _release_and_retreat(path, open_width)
    return _finish("serve_kettle", layout, {"kettle": kettle}, "kettle", path, grasp,
                   {"kettle": start}, attach, detach)


def pour_tilt(kettle: ProceduralShape) -> float:
    """Tilt (rad, about the kettle's y) at which water leaves the orifice
    POUR_BELOW_HORIZONTAL below horizontal."""
    normal = kettle.metadata["spout_orifice_normal"]
    elevation = np.arctan2(normal[2], normal[0])
    return float(min(elevation + POUR_BELOW_HORIZONTAL, np.deg2rad(100.0)))


def expert_pour(kettle: ProceduralShape, mug: ProceduralShape, rng: np.random.Generator,
                time_scale: float = 1.0, jitter: float = 0.02) -> Episode:
    """pour_water: grasp the handle, bring the spout over the static mug, tilt about the
    orifice, hold, tilt back."""
    layout = sample_layout("pour_water", rng, jitter)
    mug_pose = standing_pose(*(np.array([0.46, 0.16]) + rng.uniform(-jitter, jitter, 2)),
                             rng.uniform(-np.pi, np.pi))
    yaw = 0.5 * np.pi + rng.uniform(-0.35, 0.35)       # spout toward +y, the mug's side
    start = standing_pose(rng.uniform(0.46, 0.58), rng.uniform(-0.20, -0.10), yaw)
    grasp, open_width, closed = task_grasp("pour_water", kettle)

    orifice = np.asarray(kettle.metadata["spout_orifice_center"], float)
    rim = T.apply(mug_pose, np.asarray(mug.metadata["rim_center"], float)[None])[0]
    pour_rot = T.rot_z(yaw) @ T.rot_y(pour_tilt(kettle))
    pour = T.pose(pour_rot, rim + POUR_HEIGHT * UP - pour_rot @ orifice)
    # Untilted, the whole kettle must clear the mug: the orifice rides high enough that
    # the base is above the rim.
    above = max(0.08, orifice[2] + 0.03)
    prepour = T.pose(T.rot_z(yaw), rim + above * UP - T.rot_z(yaw) @ orifice)
    pivot = T.invert(grasp)[:3, :3] @ orifice + T.invert(grasp)[:3, 3]

    path = _Path(HOME, W.MAX_WIDTH, time_scale)
    attach = _grasp_and_lift(path, start, grasp, open_width, closed)
    path.move(prepour @ grasp, 50)
    path.mark("prepour")
    path.move(pour @ grasp, 40, pivot=pivot)
    path.mark("tilt_deepest")
    path.hold(15)
    path.move(prepour @ grasp, 30, pivot=pivot)
    path.hold(5)
    return _finish("pour_water", layout, {"kettle": kettle, STATIC_MUG: mug}, "kettle", path,
                   grasp, {"kettle": start, STATIC_MUG: mug_pose}, attach, None)


def run_expert(task: str, shape: ProceduralShape, rng: np.random.Generator,
               static_mug: ProceduralShape | None = None, time_scale: float = 1.0,
               jitter: float = 0.02) -> Episode:
    """The expert of a task on a source shape (and the static mug for pour_water)."""
    if task not in TASKS:
        raise ConfigError(f"unknown task '{task}'; known: " + ", ".join(TASKS))
    if shape.category != TASK_CATEGORY[task]:
        raise ConfigError(f"task {task} needs a {TASK_CATEGORY[task]}, got {shape.category}")
    if task in ("hang_mug", "hang_mug_hard"):
        return expert_hang(task, shape, rng, time_scale, jitter)
    if task == "serve_kettle":
        return expert_serve(shape, rng, time_scale, jitter)
    if static_mug is None:
        raise ConfigError("pour_water needs a static mug shape")
    return expert_pour(shape, static_mug, rng, time_scale, jitter)


# --------------------------------------------------------------------------- annotation


def _points(*points) -> list:
    return [[float(v) for v in p] for p in points]


def annotation_for(episode: Episode) -> dict:
    """annotation.json (paper schema) as an annotator would write it for the episode:
    keypoints in each object's canonical (= mesh) frame, one functional per phase.

      hang_*        bottom centre from t = 0 until the grasp (table contact), then the
                    handle's upper inner corner from the pre-hang on (peg contact);
      serve_kettle  the base centre throughout (table, then block);
      pour_water    base centre until the grasp, then the spout orifice from the
                    pre-pour on, anchored to the static mug's rim (4 rim points whose
                    centroid is the rim centre); the static mug by its bottom.
    """
    ev = episode.events
    shape = episode.shapes[episode.gripped]
    kp = shape.keypoints
    objects = {}
    others: list[str] = []
    if episode.task in ("hang_mug", "hang_mug_hard"):
        functionals = [
            {"tstamp": 0, "keypoints": {"mode": "simple", "points": _points(kp["bottom_center"])}},
            {"tstamp": ev["attach"], "keypoints": "ditto"},
            {"tstamp": ev["prehang"],
             "keypoints": {"mode": "simple", "points": _points(kp["handle_inner_upper"])}},
        ]
        grip = kp["rim_grasp"]
        others = ["rack"]
    elif episode.task == "serve_kettle":
        functionals = [
            {"tstamp": 0, "keypoints": {"mode": "simple", "points": _points(kp["base_center"])}},
            {"tstamp": ev["attach"], "keypoints": "ditto"},
        ]
        grip = kp["handle_grasp"]
        others = ["block"]
    else:
        mug_kp = episode.shapes[STATIC_MUG].keypoints
        side = mug_kp["rim_grasp"] * np.array([1.0, -1.0, 1.0])
        functionals = [
            {"tstamp": 0, "keypoints": {"mode": "simple", "points": _points(kp["base_center"])}},
            {"tstamp": ev["attach"], "keypoints": "ditto"},
            {"tstamp": ev["prepour"],
             "keypoints": {"mode": "simple", "points": _points(kp["spout_orifice"])},
             "anchor": {"object": STATIC_MUG,
                        "points": _points(mug_kp["rim_handle_side"], mug_kp["rim_grasp"],
                                          mug_kp["rim_opposite_handle"], side)}},
        ]
        grip = kp["handle_grasp"]
        objects[STATIC_MUG] = {
            "category": "mug", "gripped": False,
            "functionals": [{"tstamp": 0, "keypoints": {
                "mode": "simple", "points": _points(mug_kp["bottom_center"])}}],
        }
    objects = {episode.gripped: {"category": shape.category, "gripped": True,
                                 "gripper_keypoint": _points(grip),
                                 "functionals": functionals}, **objects}
    return {"objects": objects, "other_foreground_objects": others}
