"""The replay filter of generated episodes (`generate.py --replay_filter`).

ShapeGen itself is simulator-free: it writes every episode it plans. Where the source
demo was recorded in the embedded world (its folder has world.json) and the library's
shapes are procedural ones (which the world knows how to judge), each planned episode
can be replayed open loop before it is observed and written, and left out when it
fails, as MimicGen keeps only the generated episodes that succeed in simulation.

    judge = ReplayFilter.for_demo(demo, "mug", library_shapes(plugged.library))
    verdict = judge(substitution, plan)     # {"success", "reason", "message", ...}

The verdict is world/replay.py's, the one definition of success that the replay tables
use, on the episode as it is written: the substituted object at its planned first pose
T_j(0) (where the episode's observations show it), the plan's corrected actions and the
demo's gripper widths, among the recorded props, with a substituted anchor (the static
mug of pour_water) at its planned pose and an anchor left as recorded at its recorded
one. (The replay tables stand a test object where the source object stood instead, so
that they do not forgive a correspondence error; the filter asks whether an episode is
a consistent demonstration.)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.generation.planning import EpisodePlan
from shapegen_jax.generation.substitution import Substitution
from shapegen_jax.shapes.procedural import ProceduralShape
from shapegen_jax.shapes.sources import procedural_identity
from shapegen_jax.world import replay as R
from shapegen_jax.world import scene as W
from shapegen_jax.world.recording import WORLD_FILE, load_world


def library_shapes(library) -> dict[str, ProceduralShape]:
    """name -> ProceduralShape of every shape of a ShapeLibrary. The world judges a
    shape by its procedural ground truth (handle loop, rim, spout), so a shape made from
    a mesh file raises ConfigError naming it."""
    shapes = {}
    for record in library.records:
        identity = procedural_identity(record.source)
        if identity is None:
            raise ConfigError(
                f"replay_filter: library shape '{record.name}' comes from {record.source}, "
                "not from a procedural family; the embedded world judges procedural shapes "
                "only (leave --replay_filter off for libraries of meshes)")
        shapes[record.name] = R.shape_of(*identity)
    return shapes


@dataclasses.dataclass
class ReplayFilter:
    """Judges planned episodes of one demo in its recorded world (module docstring).

    Attributes:
      task: the world's task (world.json "task").
      layout: the recorded props.
      T_c2b: [4, 4] camera -> base of the demo.
      gripper: [L] the demo's commanded widths (m).
      shapes: name -> ProceduralShape of the library's (and the anchor library's) shapes.
      recorded: name -> (ReplayObject, start pose [4, 4] object -> base) of the world's
        objects as recorded (the anchor, where it is not substituted).
    """

    task: str
    layout: W.Layout
    T_c2b: np.ndarray
    gripper: np.ndarray
    shapes: dict
    recorded: dict

    @classmethod
    def for_demo(cls, demo, object_name: str, shapes: dict) -> "ReplayFilter":
        """The filter of a SourceDemo whose object `object_name` is substituted by shapes
        of `shapes` (name -> ProceduralShape: library_shapes of its library, and of its
        anchor's). A demo without world.json, or whose world grips another object,
        raises ConfigError."""
        root = Path(demo.root)
        if not (root / WORLD_FILE).is_file():
            raise ConfigError(
                f"replay_filter: {root / WORLD_FILE} is missing; the filter replays episodes "
                "in the embedded world, so it needs a demo recorded there (make_demo.py)")
        world, record = load_world(root)
        if record["gripped"] != object_name:
            raise ConfigError(f"replay_filter: {root / WORLD_FILE} grips '{record['gripped']}'"
                              f", but this run substitutes '{object_name}'")
        return cls(task=record["task"], layout=world.layout,
                   T_c2b=np.asarray(demo.camera.T_c2b, np.float64),
                   gripper=np.asarray(demo.gripper, np.float64), shapes=dict(shapes),
                   recorded=R.recorded_objects(record, leave_out=object_name))

    def _placed(self, substitution: Substitution, pose_camera: np.ndarray):
        return (R.ReplayObject(self.shapes[substitution.shape_name],
                               float(substitution.scale_factor)),
                self.T_c2b @ np.asarray(pose_camera, np.float64))

    def replay(self, substitution: Substitution, plan: EpisodePlan) -> R.ReplayResult:
        """The world's replay of one planned episode."""
        static = dict(self.recorded)
        if substitution.anchor is not None:
            static[substitution.anchor.object_name] = self._placed(substitution.anchor,
                                                                   plan.anchor_poses[0])
        obj, start = self._placed(substitution, plan.poses[0])
        return R.replay(self.task, self.layout, obj, start, np.asarray(plan.actions, np.float64),
                        self.gripper, static)

    def __call__(self, substitution: Substitution, plan: EpisodePlan) -> dict:
        """{"success", "reason", "message", "failure_frame"} of one planned episode."""
        result = self.replay(substitution, plan)
        details = result.details or {}
        return {"success": bool(result.success), "reason": result.reason,
                "message": details.get("message"),
                "failure_frame": details.get("failure_frame")}
