"""A trained policy as the controller of world/rollout.py: its observations are made by
the code that made its training data, and its chunks are re-orthonormalised poses.

    controller = PolicyController(policy, observation, GenerationConfig(), views, key)
    results = run_rollouts(cases, controller, policy.obs_horizon, policy.n_action_steps)

Observation of a rendered frame (the same path as a generated frame):
  1. generation/observation.cropped_clouds: back-projection to the base frame and the
     workspace box, as generation crops its composites;
  2. generation/sampling.downsample to the zarr's point count (GenerationConfig), as the
     writer stored it;
  3. policy/dataset.policy_points and in_points_frame: the crop above the table, FPS to
     N_pol and the points' frame, as the policy's dataset processed the stored cloud.
The state is the zarr's pose row (writer.pose_rows) of the EE pose and width.

Acting: one jitted call for the whole batch (policy/inference.predict_chunks); the
executed actions are the predicted rows To-1 .. To-2+n_action_steps (the row at To-1 is
the action of the current frame: the zarr's action[t] is the pose at t+1), turned into
poses by Gram-Schmidt on the two rotation columns (writer.rows_to_poses).

Gripper driver (policy/gripper.py, band `gripper_deadband`): a creep of the learnt
width during the last centimetres of the descent would be a grasp there, and the arm
would then drive the mug into the table; a wander would be a release. So the executed
width narrows only once the command is past the band and half-way to the narrowest
width of the predicted chunk, and widens only past the band. The demos' openings span
20-75 mm, far beyond it. gripper_deadband 0: the commands are executed as predicted.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time
from typing import Sequence

import jax
import numpy as np

from shapegen_jax.demo.load import load_demo
from shapegen_jax.demo.schema import CameraMeta
from shapegen_jax.generation import sampling
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import cropped_clouds
from shapegen_jax.generation.writer import EpisodeWriter, pose_rows, rows_to_poses
from shapegen_jax.policy.dataset import ObservationConfig, in_points_frame, policy_points
from shapegen_jax.policy.gripper import driven_widths
from shapegen_jax.policy.inference import Policy, predict_chunks
from shapegen_jax.visualization.figures import point_sets_figure
from shapegen_jax.world import expert as E
from shapegen_jax.world.recording import load_world
from shapegen_jax.world.replay import ReplayObject, recorded_objects
from shapegen_jax.world.rollout import RolloutCase, run_rollouts


@dataclasses.dataclass(frozen=True)
class CameraView:
    """What cropped_clouds reads of a demo: the camera and the empty workspace."""

    camera: CameraMeta
    empty_depth: np.ndarray


def camera_view(world) -> CameraView:
    """The CameraView of a world/render.World."""
    camera = world.camera
    meta = CameraMeta(intrinsics=camera.intrinsics, width=camera.width, height=camera.height,
                      depth_scale=0.001, T_c2b=camera.T_c2b, fps=10)
    return CameraView(meta, world.empty_depth())


class PolicyController:
    """world.rollout.Controller of a trained policy (module docstring)."""

    def __init__(self, policy: Policy, observation: ObservationConfig,
                 generation: GenerationConfig, views: Sequence[CameraView], key: jax.Array,
                 depth_noise: float = 0.0, gripper_deadband: float = 0.0):
        self.policy, self.observation, self.generation = policy, observation, generation
        self.gripper_deadband = float(gripper_deadband)
        self.views = list(views)
        self.key = key
        # Sensor noise (m, std of each valid pixel's depth): the SR-variance table's
        # "small variations" between resets.
        self.depth_noise = float(depth_noise)
        self.noise = np.random.default_rng(int(jax.random.randint(key, (), 0, 2 ** 30)))
        self.frames = 0
        self.inference_seconds: list[float] = []   # per act call (one chunk for the batch)
        # Per rollout, what it observed: (stored cloud [N, 3] base frame, state row [S]),
        # for figures and for the viewer's rollout files (write_rollouts).
        self.observed: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in self.views]

    def observe(self, index: int, frame, ee_pose: np.ndarray, width: float):
        depth = frame.depth
        if self.depth_noise > 0:
            depth = np.where(depth > 0, depth + self.noise.normal(0.0, self.depth_noise,
                                                                  depth.shape), depth)
        cloud = cropped_clouds(depth[None], self.views[index], self.generation)[0]
        cfg = self.generation
        stored = sampling.downsample(cloud, cfg.num_points, cfg.sampling, cfg.oversample,
                                     seed=self.frames)
        points = in_points_frame(policy_points(stored[None], self.observation, seed=self.frames,
                                               ee_positions=ee_pose[None, :3, 3]),
                                 ee_pose[None, :3, 3], self.observation)[0]
        self.frames += 1
        state = pose_rows(ee_pose[None], np.array([width]))[0]
        self.observed[index].append((stored, state))
        return points, state

    def act(self, histories):
        points = np.stack([[h[0] for h in history] for history in histories])  # [B, To, N, 3]
        state = np.stack([[h[1] for h in history] for history in histories])   # [B, To, S]
        self.key, key = jax.random.split(self.key)
        began = time.perf_counter()
        rows = np.asarray(predict_chunks(self.policy, points, state, key))    # [B, Tp, A]
        self.inference_seconds.append(time.perf_counter() - began)
        To, n = self.policy.obs_horizon, self.policy.n_action_steps
        executed = rows[:, To - 1:To - 1 + n]
        poses = np.stack([rows_to_poses(chunk) for chunk in executed])        # [B, n, 4, 4]
        # The state's last column is the width commanded last (pose_rows).
        return poses, driven_widths(executed[..., -1], state[:, -1, -1],
                                    rows[:, To - 1:, -1].min(1), self.gripper_deadband)


def rollout_cases(task: str, demo_paths: Sequence, shapes: Sequence, scale: float = 1.0,
                  max_steps_factor: float = 1.5) -> tuple[list[RolloutCase], list[CameraView]]:
    """A policy table cell's rollouts: every test shape (uniformly scaled by `scale`) at
    every source demo's layout, standing where the demo's object stood, with the end
    effector at the demo's first pose and the demo's other objects where they stood.
    Each runs for max_steps_factor x the demo's length. Returns (cases, their views),
    shape-major (all layouts of shape 0 first)."""
    cases, views = [], []
    worlds = [load_world(path) for path in demo_paths]
    demos = [load_demo(path) for path in demo_paths]
    for shape in shapes:
        for demo, (world, record) in zip(demos, worlds):
            gripped = record["gripped"]
            static = recorded_objects(record, leave_out=gripped)
            start = np.asarray(demo.camera.T_c2b, float) @ demo.objects[gripped].poses[0]
            cases.append(RolloutCase(task=task, camera=world.camera, layout=world.layout,
                                     obj=ReplayObject(shape, float(scale)), start_pose=start,
                                     static=static, start_action=demo.actions[0],
                                     start_width=float(demo.gripper[0]),
                                     max_steps=int(round(max_steps_factor * demo.num_frames))))
            views.append(camera_view(world))
    return cases, views


def grasp_offset(case: RolloutCase, result) -> np.ndarray | None:
    """Where a rollout grasped, against the scripted expert: the EE position at the grasp
    (replay's attach frame) minus the expert's grasp of the same object where it stood,
    [3] m in the base frame. None when the object was never grasped, or is scaled (the
    expert grasps a shape at fixed depths, so a scaled shape's grasp is not its grasp
    scaled). A continuous measure of the precision that success alone hides: measured
    on hang_mug, the tables' policies closed on the mug a median 19-29 mm below the
    expert's grasp height (README, "Policies")."""
    attach = result.verdict.attach
    if attach is None or case.obj.scale != 1.0:
        return None
    expert = case.start_pose @ E.task_grasp(case.task, case.obj.shape)[0]
    return np.asarray(result.actions[attach, :3, 3] - expert[:3, 3], float)


def grasp_offset_summary(offsets_mm: Sequence) -> dict:
    """Medians over the rollouts that grasped of grasp_offset (mm, each [3] or None):
    {grasped, height_median (signed: negative = below the expert's), horizontal_median}."""
    found = np.array([o for o in offsets_mm if o is not None], float).reshape(-1, 3)
    if not len(found):
        return {"grasped": 0, "height_median": None, "horizontal_median": None}
    return {"grasped": int(len(found)), "height_median": float(np.median(found[:, 2])),
            "horizontal_median": float(np.median(np.linalg.norm(found[:, :2], axis=1)))}


def stored_generation(record: dict) -> GenerationConfig:
    """How the zarrs a policy trained on sampled their clouds, from its policy.json:
    the rollouts must sample rendered frames the same way (the point count, and the
    crop above the table before sampling). Records without them: 8192 points, the
    table kept (generate.py's defaults)."""
    return GenerationConfig(num_points=int(record.get("stored_points", 8192)),
                            table_margin=float(record.get("table_margin", 0.0)))


def evaluate_policy(policy: Policy, observation: ObservationConfig, stored: GenerationConfig,
                    cases: Sequence[RolloutCase], views: Sequence[CameraView],
                    shape_names: Sequence, layout_names: Sequence, key: jax.Array,
                    depth_noise: float = 0.0, gripper_deadband: float = 0.0
                    ) -> tuple[dict, list]:
    """One policy on a table cell (rollout_cases' shape-major cases): (its entry, what
    each rollout observed: PolicyController.observed). The entry has success and
    total, per_instance and per_layout successes, failure reasons, every rollout's
    verdict, rollouts per second and the median inference ms per chunk (the first
    call, which compiles, left out). stored: how the training zarrs sampled their
    clouds (stored_generation)."""
    controller = PolicyController(policy, observation, stored, views, key, depth_noise,
                                  gripper_deadband)
    began = time.perf_counter()
    results = run_rollouts(cases, controller, policy.obs_horizon, policy.n_action_steps)
    seconds = time.perf_counter() - began
    success = np.array([r.success for r in results]).reshape(len(shape_names),
                                                             len(layout_names))
    reasons = [r.verdict.reason for r in results if not r.success]
    pairs = [(s, d) for s in shape_names for d in layout_names]
    offsets = [grasp_offset(c, r) for c, r in zip(cases, results)]
    offsets_mm = [None if o is None else np.round(1e3 * o, 2).tolist() for o in offsets]
    entry = {"success": int(success.sum()), "total": int(success.size),
             "per_instance": success.sum(1).tolist(), "per_layout": success.sum(0).tolist(),
             "reasons": {k: reasons.count(k) for k in sorted(set(reasons), key=str)},
             "rollouts": [{"shape": s, "layout": d, "success": bool(r.success),
                           "reason": r.verdict.reason, "steps": len(r.actions),
                           "message": r.verdict.details.get("message", ""),
                           "grasp_offset_mm": o}
                          for (s, d), r, o in zip(pairs, results, offsets_mm)],
             "grasp_offset_mm": grasp_offset_summary(offsets_mm),
             "seconds": seconds, "rollouts_per_second": len(results) / seconds,
             "inference_ms_per_chunk": 1000 * float(np.median(
                 controller.inference_seconds[1:] or controller.inference_seconds))}
    return entry, controller.observed


def write_rollouts(path, observed: Sequence, entry: dict, policy_name: str = "") -> Path:
    """The rollouts of a cell as a zarr of the generated datasets' layout, one episode
    per rollout, whose frames are the frames the policy observed (the stored cloud, base
    frame, and the EE pose and width then); each episode's metadata is its verdict
    (shape, layout, success, reason, steps) with "rollout": true. experiments/view.py
    plays it."""
    writer = EpisodeWriter(path, num_points=len(observed[0][0][0]))
    for seen, verdict in zip(observed, entry["rollouts"]):
        states = np.stack([state for _, state in seen])
        writer.add_episode(np.stack([cloud for cloud, _ in seen]), rows_to_poses(states),
                           states[:, -1], {**verdict, "rollout": True, "policy": policy_name})
    return Path(path)


def rollout_figure(clouds: Sequence[np.ndarray], path) -> None:
    """Four of a rollout's observed clouds [N, 3] (evenly spaced in time) as a PNG,
    coloured by height above the table, so the gripper and the lifted object stand out."""
    picks = np.unique(np.linspace(0, len(clouds) - 1, 4).round().astype(int))
    chosen = [clouds[i] for i in picks]
    colors = [np.stack([h, 0.3 + 0.0 * h, 1.0 - h], -1) for h in
              (np.clip(c[:, 2] / max(float(c[:, 2].max()), 1e-6), 0, 1) for c in chosen)]
    point_sets_figure(chosen, colors, [f"rollout 0, observation {i}" for i in picks], path,
                      size=6.0)


def jittered(case: RolloutCase, rng: np.random.Generator, shift: float = 0.002,
             yaw_deg: float = 1.0) -> RolloutCase:
    """The case after a "full reset": the object's start pose moved by up to `shift`
    (m) along x and y and turned by up to yaw_deg about the vertical through its origin
    (uniform), as a person putting it back on its mark would."""
    angle = np.deg2rad(rng.uniform(-yaw_deg, yaw_deg))
    c, s = np.cos(angle), np.sin(angle)
    turn = np.eye(4)
    turn[:2, :2] = [[c, -s], [s, c]]
    pose = np.asarray(case.start_pose, float).copy()
    pose[:3, :3] = turn[:3, :3] @ pose[:3, :3]
    pose[:2, 3] += rng.uniform(-shift, shift, 2)
    return dataclasses.replace(case, start_pose=pose)
