"""Open-loop replay of an action / gripper trajectory in the embedded kinematic world.

    from shapegen_jax.world import replay
    result = replay.replay("hang_mug", layout, replay.ReplayObject(mug, scale=0.8),
                           start_pose, actions, gripper)
    result.success, result.reason, result.details

The world is kinematic, as the scripted expert's is (no dynamics engine):

  * Gripper. Force-controlled parallel fingers. A closing segment (a run of frames
    whose commanded width decreases) that has object surface between the pads closes
    the fingers until both pads touch it, whatever width was commanded (a Robotiq
    2F-85 closing on its force limit); the linked fingers centre the object between
    them, so it slides along the closing axis by half the difference of the two pads'
    travels. Closing segments with nothing between the pads (pre-shaping in free
    space) just move the fingers. The first closing on the object is the grasp.
  * Attachment. From the last frame of the grasp's closing segment (`attach`, the
    expert's convention) the object keeps its pose relative to the EE. It detaches at
    the first frame the commanded width increases again (`detach`) and stays at its
    pose of frame detach - 1: nothing falls, slides or settles. Hence the predicates
    (predicates.py) ask geometric questions instead: is the handle linked with the peg,
    is the kettle's base on the block with its centre of mass over it and upright, did
    the spout hang over the rim, did anything interpenetrate, was the grasp one that
    holds. One grasp per episode, as in the paper's tasks: later closings are ignored.
  * Before the grasp the object stands at start_pose (on the table, z = 0 at its base,
    which is contact, not collision).

Not modelled: the gripper and arm against the props (only the fingers against the
object, before the grasp), the retreating gripper against the released object, and
anything a dynamics engine would add (sliding under the pads, settling after release).

Every check is evaluated, even after a failure (a dropped mug is still carried, so the
details say whether it would otherwise have hung); the verdict is the earliest failure
in time, ties broken in predicates.REASONS order. details["failures"] lists them all.

Per replay cost (~50-100 ms for a 200-frame episode on a 2-core CPU): one SDF batch
per closing segment (234 pad lines across the gap), finger penetration on the approach
frames near the object, and the collision clearances of SURFACE_SAMPLES object points
per frame that moves, culled by bounding spheres (numpy, vectorized over frames and
points). Shapes are built once per process (shape_of) and their samples cached.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
import time
import weakref

import numpy as np
import trimesh

from shapegen_jax.demo.schema import ACTIONS_FILE, GRIPPER_FILE
from shapegen_jax.errors import ConfigError
from shapegen_jax.geometry import transforms as T
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.procedural import ProceduralShape
from shapegen_jax.world import expert as E
from shapegen_jax.world import predicates as P
from shapegen_jax.world import scene as W
from shapegen_jax.world.recording import WORLD_FILE

SURFACE_SAMPLES = 1500      # object surface points for collision tests (~5 mm apart on a mug)

# Canonical (unscaled) per-shape caches, keyed by the shape object: replays run ~2000
# times on a few dozen shapes, and a ReplayObject is cheap to rebuild.
_CANONICAL: "weakref.WeakKeyDictionary[ProceduralShape, dict]" = weakref.WeakKeyDictionary()


def _canonical(shape: ProceduralShape) -> dict:
    cache = _CANONICAL.get(shape)
    if cache is None:
        cache = {}
        _CANONICAL[shape] = cache
    return cache


@functools.lru_cache(maxsize=64)
def shape_of(category: str, seed: int) -> ProceduralShape:
    """procedural.make_shape, cached: building a shape takes ~1.5 s, replaying ~0.1 s."""
    return procedural.make_shape(category, seed)


@dataclasses.dataclass(frozen=True)
class ReplayObject:
    """A test object: a procedural shape in its canonical frame (metres), uniformly
    scaled by `scale` about the canonical origin (on the base, on the body axis), as
    generation scales library shapes. Every length it returns is scaled; directions are
    not."""

    shape: ProceduralShape
    scale: float = 1.0

    def __post_init__(self):
        if not self.scale > 0.0:
            raise ConfigError(f"ReplayObject: scale must be > 0, got {self.scale}")

    @classmethod
    def from_seed(cls, category: str, seed: int, scale: float = 1.0) -> "ReplayObject":
        """The procedural shape of (category, seed) (built once per process, shape_of)."""
        return cls(shape_of(category, int(seed)), float(scale))

    @property
    def category(self) -> str:
        return self.shape.category

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m, negative inside) of local points [N, 3] -> [N]."""
        s = self.scale
        return s * self.shape.sdf(np.asarray(points, float).reshape(-1, 3) / s)

    @functools.cached_property
    def samples(self) -> np.ndarray:
        """[SURFACE_SAMPLES, 3] area-uniform surface points (fixed seed), local frame."""
        cache = _canonical(self.shape)
        if "samples" not in cache:
            cache["samples"] = np.asarray(trimesh.sample.sample_surface(
                self.shape.mesh, SURFACE_SAMPLES, seed=0)[0], float)
        return self.scale * cache["samples"]

    def _sphere(self) -> tuple[np.ndarray, float]:
        cache = _canonical(self.shape)
        if "sphere" not in cache:
            vertices = np.asarray(self.shape.mesh.vertices)
            centre = 0.5 * (vertices.min(0) + vertices.max(0))
            cache["sphere"] = (centre, float(np.linalg.norm(vertices - centre, axis=1).max()))
        return cache["sphere"]

    @property
    def centre(self) -> np.ndarray:
        """[3] centre of the bounding sphere (the bounding box's centre), local frame."""
        return self.scale * self._sphere()[0]

    @property
    def radius(self) -> float:
        """Radius (m) of the bounding sphere about `centre`."""
        return self.scale * self._sphere()[1]

    @functools.cached_property
    def center_of_mass(self) -> np.ndarray:
        """[3] volume centroid of the (uniform density, solid) mesh, local frame."""
        cache = _canonical(self.shape)
        if "com" not in cache:
            cache["com"] = np.asarray(self.shape.mesh.center_mass, float)
        return self.scale * cache["com"]

    @functools.cached_property
    def mesh(self) -> trimesh.Trimesh:
        """The scaled mesh (a copy), for rendering."""
        return trimesh.Trimesh(self.scale * np.asarray(self.shape.mesh.vertices),
                               np.asarray(self.shape.mesh.faces), process=False)

    def keypoint(self, name: str) -> np.ndarray:
        return self.scale * np.asarray(self.shape.keypoints[name], float)

    def metadata_points(self, name: str) -> np.ndarray:
        """A metadata point or point array (handle_loop, rim_center, ...), scaled."""
        return self.scale * np.asarray(self.shape.metadata[name], float)

    @property
    def handle_loop(self) -> np.ndarray:
        return self.metadata_points("handle_loop")

    @property
    def rim_center(self) -> np.ndarray:
        return self.metadata_points("rim_center")

    @property
    def rim_inner_radius(self) -> float:
        return self.scale * float(self.shape.metadata["rim_inner_radius"])

    @property
    def spout_orifice_center(self) -> np.ndarray:
        return self.metadata_points("spout_orifice_center")

    @property
    def spout_orifice_normal(self) -> np.ndarray:
        return np.asarray(self.shape.metadata["spout_orifice_normal"], float)


@dataclasses.dataclass
class ReplayResult:
    """The outcome of one replay.

    Attributes:
      success: every check passed.
      reason: None on success, else the earliest failure, one of predicates.REASONS.
      object_poses: [L, 4, 4] canonical object -> base, per frame.
      attach: frame the object attaches (None: never grasped).
      detach: frame the fingers start opening after the grasp (None: never).
      details: numbers that explain the verdict: "failures" (all, in time order),
        "grasp" (closed width, patch, centring shift), "finger_penetration_mm",
        "collision" (max penetration mm and with what), "task" (the task check's
        numbers: linking number, tilt, base gap, spout offset, ...), "seconds"; their
        scalars are repeated flat at the top level, with "message" and
        "failure_frame" of the verdict.
    """

    success: bool
    reason: str | None
    object_poses: np.ndarray
    attach: int | None
    detach: int | None
    details: dict


def _closing_segments(gripper: np.ndarray) -> list[tuple[int, int]]:
    """Runs of decreasing width: (first frame lower than its predecessor, last frame of
    the run)."""
    dec = np.concatenate([[False], np.diff(gripper) < -P.WIDTH_EPS])
    out, t = [], 0
    while t < len(gripper):
        if dec[t]:
            start = t
            while t + 1 < len(gripper) and dec[t + 1]:
                t += 1
            out.append((start, t))
        t += 1
    return out


@dataclasses.dataclass
class Attachment:
    """Where the object is in every frame of a trajectory (the module docstring's rules).

    Attributes:
      poses: [L, 4, 4] canonical object -> base.
      attach, detach: frames (None: never grasped / never released).
      contact: the grasp's predicates.GraspContact, or None.
      grasp_segment: (first, last) frame of the grasp's closing segment, or None.
      grasp: [4, 4] EE pose in the object frame while held, or None.
      segments: every closing segment.
    """

    poses: np.ndarray
    attach: int | None
    detach: int | None
    contact: object
    grasp_segment: tuple[int, int] | None
    grasp: np.ndarray | None
    segments: list[tuple[int, int]]


def attachment(obj: ReplayObject, start_pose: np.ndarray, actions: np.ndarray,
               gripper: np.ndarray) -> Attachment:
    """The object's kinematic path under actions [L, 4, 4] and gripper [L]: replay's
    grasp and attachment, which a closed-loop rollout also needs to render each frame."""
    num = len(actions)
    segments = _closing_segments(gripper)
    attach = contact = grasp_segment = grasp = None
    for seg in segments:
        c = P.grasp_contact(obj, start_pose, actions[seg[1]], gripper[seg[0] - 1])
        if c.between:
            attach, contact, grasp_segment = seg[1], c, seg
            break
    poses = np.broadcast_to(start_pose, (num, 4, 4)).copy()
    detach = None
    if attach is not None:
        held = start_pose.copy()
        held[:3, 3] += contact.shift
        grasp = T.invert(held) @ actions[attach]            # EE in the object frame
        opens = np.nonzero(np.diff(gripper[attach:]) > P.WIDTH_EPS)[0]
        detach = attach + int(opens[0]) + 1 if len(opens) else None
        end = num if detach is None else detach
        poses[attach:end] = actions[attach:end] @ T.invert(grasp)
        if detach is not None:
            poses[detach:] = poses[detach - 1]
    return Attachment(poses, attach, detach, contact, grasp_segment, grasp, segments)


def replay(task: str, layout: W.Layout, obj: ReplayObject, start_pose: np.ndarray,
           actions: np.ndarray, gripper: np.ndarray,
           static: dict[str, tuple[ReplayObject, np.ndarray]] | None = None) -> ReplayResult:
    """Executes actions [L, 4, 4] (EE poses, base frame) and gripper [L] (widths, m)
    open-loop on obj, standing at start_pose [4, 4] (object -> base) at t = 0, among
    layout's props and the static objects (name -> (object, pose [4, 4]); pour_water
    needs expert.STATIC_MUG). See the module docstring for the world's rules."""
    clock = time.perf_counter()
    if task not in E.TASKS:
        raise ConfigError(f"unknown task '{task}'; known: " + ", ".join(E.TASKS))
    actions = np.asarray(actions, float)
    gripper = np.asarray(gripper, float).reshape(-1)
    start_pose = np.asarray(start_pose, float)
    num = len(actions)
    if actions.shape != (num, 4, 4) or len(gripper) != num or num < 2:
        raise ConfigError(f"replay: actions {actions.shape} and gripper {gripper.shape} must "
                          "be [L, 4, 4] and [L] with L >= 2")
    static = dict(static or {})
    if task == "pour_water" and E.STATIC_MUG not in static:
        raise ConfigError(f"replay: pour_water needs static['{E.STATIC_MUG}']")
    if task in ("hang_mug", "hang_mug_hard") and layout.rack is None:
        raise ConfigError(f"replay: {task} needs a layout with a rack")
    if task == "serve_kettle" and layout.block is None:
        raise ConfigError("replay: serve_kettle needs a layout with a block")

    checks: list[P.Check] = []
    details: dict = {}

    held = attachment(obj, start_pose, actions, gripper)
    poses, attach, detach, contact = held.poses, held.attach, held.detach, held.contact
    segments = held.segments
    last_close = segments[-1][1] if segments else num - 1
    torque = None
    if contact is not None and contact.between:
        centred = start_pose.copy()
        centred[:3, 3] += contact.shift
        torque = P.weight_torque(obj, centred, actions[attach])
    grasp_check = P.check_grasp(contact, attach if attach is not None else last_close,
                                torque)
    checks.append(grasp_check)
    details["grasp"] = grasp_check.details

    # Open fingers must not sink into the object on the way in.
    approach = num if held.grasp_segment is None else held.grasp_segment[0]
    depth = _approach_penetration(obj, start_pose, actions[:approach], gripper[:approach])
    details["finger_penetration_mm"] = 1e3 * float(depth.max(initial=0.0))
    bad = np.nonzero(depth > P.FINGER_PENETRATION_TOL)[0]
    if len(bad):
        checks.append(P.fail("not_grasped", int(bad[0]), message=(
            f"an open finger sinks {1e3 * depth[bad[0]]:.1f} mm into the object at frame "
            f"{int(bad[0])}, before the fingers close")))
    if held.grasp is not None:
        details["grasp_pose"] = held.grasp.tolist()

    # Collisions with props and static objects.
    collision = P.check_collision(P.clearances(obj, poses, layout, static))
    checks.append(collision)
    details["collision"] = collision.details

    # The task's own requirement.
    end_frame = num - 1 if detach is None else detach
    released = None if detach is None else poses[detach]
    if task in ("hang_mug", "hang_mug_hard"):
        task_check = P.check_hung(obj, released, layout.rack, end_frame)
    elif task == "serve_kettle":
        task_check = P.check_stable(obj, released, layout.block, end_frame)
    else:
        mug, mug_pose = static[E.STATIC_MUG]
        if attach is None:      # never lifted, never tilted: nothing poured
            task_check = P.fail("missed_mug", num - 1, message="the kettle is never grasped")
        else:
            task_check = P.check_pour(obj, poses, attach, mug, mug_pose,
                                      last=num if detach is None else detach, frame=end_frame)
        if detach is not None:
            checks.append(P.check_resting_on_table(obj, poses[detach], detach))
    checks.append(task_check)
    details["task"] = task_check.details

    failures = sorted((c for c in checks if not c.ok),
                      key=lambda c: (c.frame, P.REASONS.index(c.reason)))
    details["failures"] = [{"frame": c.frame, "reason": c.reason,
                            "message": c.details.get("message", "")} for c in failures]
    # Flat scalars beside the nested dicts, for summaries that keep only scalars.
    for part in ("grasp", "collision", "task"):
        details.update({k: v for k, v in details[part].items()
                        if isinstance(v, (bool, int, float, str)) and k != "message"})
    details["failure_frame"] = failures[0].frame if failures else None
    details["message"] = failures[0].details.get("message", "") if failures else ""
    details["seconds"] = time.perf_counter() - clock
    reason = failures[0].reason if failures else None
    return ReplayResult(success=not failures, reason=reason, object_poses=poses,
                        attach=attach, detach=detach, details=details)


def _approach_penetration(obj, obj_pose: np.ndarray, actions: np.ndarray,
                          widths: np.ndarray) -> np.ndarray:
    """finger_penetration [F] on the frames whose fingers come within the object's
    bounding sphere (0 elsewhere)."""
    depth = np.zeros(len(actions))
    if not len(actions):
        return depth
    centre = T.apply(obj_pose, obj.centre[None])[0]
    reach = obj.radius + 0.5 * np.hypot(np.hypot(W.FINGER_DEPTH, W.FINGER_LENGTH),
                                        W.MAX_WIDTH + 2 * W.FINGER_THICKNESS)
    fingers = actions[:, :3, 3] + (W.FINGER_TIP_REACH - 0.5 * W.FINGER_LENGTH) * actions[:, :3, 2]
    near = np.nonzero(np.linalg.norm(fingers - centre, axis=1) < reach)[0]
    if len(near):
        depth[near] = P.finger_penetration(obj, obj_pose, actions[near], widths[near])
    return depth


def replay_episode(episode: E.Episode) -> ReplayResult:
    """Replays an expert episode on its own shapes, start poses and props."""
    gripped = episode.gripped
    static = {name: (ReplayObject(shape), episode.object_poses[name][0])
              for name, shape in episode.shapes.items() if name != gripped}
    return replay(episode.task, episode.layout, ReplayObject(episode.shapes[gripped]),
                  episode.object_poses[gripped][0], episode.actions, episode.gripper, static)


def recorded_objects(record: dict, leave_out: str | None = None
                     ) -> dict[str, tuple[ReplayObject, np.ndarray]]:
    """name -> (ReplayObject, start pose [4, 4] object -> base) of every object of a
    world.json record (make.py: category, seed, optional "scale", start_pose_base) but
    `leave_out` (whose shape is then not built)."""
    return {name: (ReplayObject.from_seed(o["category"], o["seed"], o.get("scale", 1.0)),
                   np.asarray(o["start_pose_base"], float))
            for name, o in record["objects"].items() if name != leave_out}


def replay_demo(demo_dir: str | Path) -> ReplayResult:
    """Replays a demo folder written by make.py: world.json gives the task, the props,
    each object's (category, seed, optional "scale" (default 1), start_pose_base) and
    which one is gripped; actions.npy and gripper.npy the trajectory."""

    root = Path(demo_dir)
    record = json.loads((root / WORLD_FILE).read_text())
    layout = W.Layout.from_json(record["layout"])
    objects = recorded_objects(record)
    gripped = record["gripped"]
    obj, start = objects.pop(gripped)
    return replay(record["task"], layout, obj, start, np.load(root / ACTIONS_FILE),
                  np.load(root / GRIPPER_FILE), objects)
