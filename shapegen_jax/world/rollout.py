"""Closed-loop rollouts in the embedded world: a controller sees rendered frames, commands
chunks of end-effector poses and gripper widths, and the world executes them.

    results = run_rollouts(cases, controller, obs_horizon=2, n_action_steps=8)

Each rollout starts from a layout and a test object at a start pose, as a replay-table
episode does, with the end effector at the source demo's first pose. Then, for all
rollouts in lockstep (so the controller is called once per chunk for the whole batch):

  1. the world renders the frames the controller will see (depth, with the arm and
     gripper), the object where the kinematic rules of replay.py put it;
  2. `controller.observe(index, frame, ee_pose, width)` turns a frame into an observation
     (the caller's processing: back-projection, crop, sampling);
  3. each rollout keeps its last obs_horizon observations (padded at the start by
     repeating the first, as DP3 does);
  4. `controller.act(histories)` returns a chunk per rollout, of which n_action_steps
     are executed: the end effector moves kinematically to each commanded pose; the
     fingers are force-controlled as in replay (they stop on the object);
  5. at max_steps the rollout ends.

The verdict is replay.replay on the executed trajectory: the same predicates as the
replay tables, so there is one definition of success, with the failure reason.
Only the frames the controller sees are rendered (the last obs_horizon of each chunk).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Protocol, Sequence

import numpy as np

from shapegen_jax.world import scene as W
from shapegen_jax.world.render import Frame, World
from shapegen_jax.world.replay import ReplayObject, ReplayResult, attachment, replay


@dataclasses.dataclass(frozen=True)
class RolloutCase:
    """One rollout's world.

    Attributes:
      task: a task of expert.TASKS.
      camera: the world's camera.
      layout: the props.
      obj: the test object (the one to grasp).
      start_pose: [4, 4] its canonical frame -> base at t = 0.
      static: name -> (ReplayObject, pose [4, 4]) of the other objects (pour_water's mug).
      start_action: [4, 4] EE pose at t = 0 (the source demo's first).
      start_width: gripper width at t = 0 (m).
      max_steps: frames executed before the rollout ends.
    """

    task: str
    camera: W.Camera
    layout: W.Layout
    obj: ReplayObject
    start_pose: np.ndarray
    static: dict
    start_action: np.ndarray
    start_width: float
    max_steps: int


class Controller(Protocol):
    def observe(self, index: int, frame: Frame, ee_pose: np.ndarray, width: float) -> Any:
        """Rollout `index`'s observation of one frame (whatever act consumes)."""

    def act(self, histories: Sequence[Sequence[Any]]) -> tuple[np.ndarray, np.ndarray]:
        """histories: per rollout, its last obs_horizon observations (oldest first).
        Returns (poses [B, K, 4, 4], widths [B, K]), K >= n_action_steps: the chunk
        whose first n_action_steps are executed next."""


@dataclasses.dataclass
class RolloutResult:
    """A rollout's executed trajectory and its verdict.

    Attributes:
      verdict: replay.replay on the executed trajectory.
      actions: [L, 4, 4] executed EE poses (frame 0 is the start pose).
      gripper: [L] executed commanded widths.
      seconds: wall time of this rollout's share (rendering, observing, judging).
    """

    verdict: ReplayResult
    actions: np.ndarray
    gripper: np.ndarray
    seconds: float

    @property
    def success(self) -> bool:
        return self.verdict.success


def _render(world: World, case: RolloutCase, actions: np.ndarray, gripper: np.ndarray,
            frames: Sequence[int]) -> list[tuple[Frame, np.ndarray, float]]:
    """(frame, EE pose, commanded width) at the given indices of the executed trajectory
    so far, with the object where the kinematic rules put it and the fingers drawn
    stopped on it while it is held."""
    held = attachment(case.obj, case.start_pose, actions, gripper)
    out = []
    for t in frames:
        commanded = width = float(gripper[t])
        if held.attach is not None and held.attach <= t < (held.detach or len(actions)):
            width = max(width, float(held.contact.closed_width))
        objects = {"object": (case.obj.mesh, held.poses[t])}
        objects.update({name: (o.mesh, pose) for name, (o, pose) in case.static.items()})
        # The controller's state is the commanded width, as the demos record it.
        out.append((world.render(objects, actions[t], width), actions[t], commanded))
    return out


def run_rollouts(cases: Sequence[RolloutCase], controller: Controller, obs_horizon: int,
                 n_action_steps: int) -> list[RolloutResult]:
    """Runs every case closed-loop (module docstring), in lockstep."""
    worlds = [World(c.camera, c.layout) for c in cases]
    actions = [[np.asarray(c.start_action, float)] for c in cases]
    widths = [[float(c.start_width)] for c in cases]
    seconds = np.zeros(len(cases))
    histories: list[list[Any]] = []
    for b, (world, case) in enumerate(zip(worlds, cases)):
        began = time.perf_counter()
        frame, pose, width = _render(world, case, np.stack(actions[b]), np.asarray(widths[b]),
                                     [0])[0]
        histories.append([controller.observe(b, frame, pose, width)] * obs_horizon)
        seconds[b] += time.perf_counter() - began
    active = [len(actions[b]) < c.max_steps for b, c in enumerate(cases)]
    while any(active):
        poses, chunk_widths = controller.act(histories)
        for b, case in enumerate(cases):
            if not active[b]:
                continue
            began = time.perf_counter()
            take = min(n_action_steps, case.max_steps - len(actions[b]))
            actions[b].extend(np.asarray(poses[b, :take], float))
            widths[b].extend(np.maximum(np.asarray(chunk_widths[b, :take], float), 0.0))
            executed = np.stack(actions[b])
            last = range(max(len(executed) - obs_horizon, 0), len(executed))
            for frame, pose, width in _render(worlds[b], case, executed,
                                              np.asarray(widths[b]), list(last)):
                histories[b] = (histories[b] + [controller.observe(b, frame, pose, width)])[
                    -obs_horizon:]
            active[b] = len(actions[b]) < case.max_steps
            seconds[b] += time.perf_counter() - began
    results = []
    for b, case in enumerate(cases):
        began = time.perf_counter()
        executed, executed_widths = np.stack(actions[b]), np.asarray(widths[b])
        verdict = replay(case.task, case.layout, case.obj, case.start_pose, executed,
                         executed_widths, case.static)
        results.append(RolloutResult(verdict, executed, executed_widths,
                                     seconds[b] + time.perf_counter() - began))
    return results
