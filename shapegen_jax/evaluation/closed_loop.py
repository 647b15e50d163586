"""A trained policy as the controller of world/rollout.py: its observations are made by
the code that made its training data, and its chunks are re-orthonormalised poses.

    controller = PolicyController(policy, observation, GenerationConfig(), views, key)
    results = run_rollouts(cases, controller, policy.obs_horizon, policy.n_action_steps)

Observation of a rendered frame (the same path as a generated frame):
  1. generation/observation.cropped_clouds: back-projection to the base frame and the
     workspace box, as generation crops its composites;
  2. generation/sampling.downsample to the zarr's point count (GenerationConfig), as the
     writer stored it;
  3. policy/dataset.policy_points: the crop above the table and FPS to N_pol, as the
     policy's dataset processed the stored cloud.
The state is the zarr's pose row (writer.pose_rows) of the EE pose and width.

Acting: one jitted call for the whole batch (policy/inference.predict_chunks); the
executed actions are the predicted rows To-1 .. To-2+n_action_steps (the row at To-1 is
the action of the current frame: the zarr's action[t] is the pose at t+1), turned into
poses by Gram-Schmidt on the two rotation columns (writer.rows_to_poses).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax
import numpy as np

from shapegen_jax.demo.load import load_demo
from shapegen_jax.demo.schema import CameraMeta
from shapegen_jax.generation import sampling
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import cropped_clouds
from shapegen_jax.generation.writer import pose_rows, rows_to_poses
from shapegen_jax.policy.dataset import ObservationConfig, policy_points
from shapegen_jax.policy.inference import Policy, predict_chunks
from shapegen_jax.world.recording import load_world
from shapegen_jax.world.replay import ReplayObject
from shapegen_jax.world.rollout import RolloutCase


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
                 generation: GenerationConfig, views: Sequence[CameraView], key: jax.Array):
        self.policy, self.observation, self.generation = policy, observation, generation
        self.views = list(views)
        self.key = key
        self.frames = 0
        self.inference_seconds: list[float] = []   # per act call (one chunk for the batch)
        self.first_clouds: list[np.ndarray] = []   # rollout 0's observations, for figures

    def observe(self, index: int, frame, ee_pose: np.ndarray, width: float):
        cloud = cropped_clouds(frame.depth[None], self.views[index], self.generation)[0]
        cfg = self.generation
        stored = sampling.downsample(cloud, cfg.num_points, cfg.sampling, cfg.oversample,
                                     seed=self.frames)
        points = policy_points(stored[None], self.observation, seed=self.frames)[0]
        self.frames += 1
        if index == 0:
            self.first_clouds.append(points)
        return points, pose_rows(ee_pose[None], np.array([width]))[0]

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
        return poses, executed[..., -1]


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
            static = {name: (ReplayObject.from_seed(o["category"], o["seed"], o.get("scale", 1.0)),
                             np.asarray(o["start_pose_base"], float))
                      for name, o in record["objects"].items() if name != gripped}
            start = np.asarray(demo.camera.T_c2b, float) @ demo.objects[gripped].poses[0]
            cases.append(RolloutCase(task=task, camera=world.camera, layout=world.layout,
                                     obj=ReplayObject(shape, float(scale)), start_pose=start,
                                     static=static, start_action=demo.actions[0],
                                     start_width=float(demo.gripper[0]),
                                     max_steps=int(round(max_steps_factor * demo.num_frames))))
            views.append(camera_view(world))
    return cases, views
