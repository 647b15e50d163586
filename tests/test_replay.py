"""Open-loop replay in the kinematic world: the expert's own episodes succeed on every
task and configuration, the same trajectories fail on other objects or when perturbed,
and a demo folder replays from its world.json."""

import numpy as np
import pytest

from shapegen_jax.evaluation.closed_loop import grasp_offset
from shapegen_jax.runs.make_demo import make_demos
from shapegen_jax.runs.workspace import Workspace
from shapegen_jax.world import expert as E
from shapegen_jax.world import recording as make
from shapegen_jax.world import scene as W
from shapegen_jax.world import predicates as P
from shapegen_jax.world.replay import (ReplayObject, replay, replay_demo, replay_episode,
                                            shape_of)
from shapegen_jax.world.rollout import RolloutCase, run_rollouts

TIME_SCALE = 0.3


@pytest.fixture(scope="module")
def shapes():
    return {"mug": shape_of("mug", make.DEFAULT_SEEDS["mug"]),
            "kettle": shape_of("kettle", make.DEFAULT_SEEDS["kettle"]),
            "static_mug": shape_of("mug", 1)}


@pytest.fixture(scope="module")
def episodes(shapes):
    """task -> the expert's episodes in configurations 0-4 (as make.py: seed 0 + i)."""
    return {task: [E.run_expert(task, shapes[E.TASK_CATEGORY[task]], np.random.default_rng(i),
                                static_mug=shapes["static_mug"], time_scale=TIME_SCALE)
                   for i in range(5)] for task in E.TASKS}


def _static(episode):
    return {n: (ReplayObject(s), episode.object_poses[n][0])
            for n, s in episode.shapes.items() if n != episode.gripped}


@pytest.mark.parametrize("task", E.TASKS)
def test_expert_episodes_replay_successfully(task, episodes):
    for episode in episodes[task]:
        result = replay_episode(episode)
        assert result.success, (task, result.details["failures"])
        assert result.reason is None and result.details["failures"] == []
        assert result.attach == episode.events["attach"]
        detach = episode.events["detach"]
        assert result.detach == (None if detach == episode.num_frames else detach)
        # The replayed object follows the expert's own object poses (to the expert's
        # 0.2 mm finger-closing resolution).
        np.testing.assert_allclose(result.object_poses, episode.object_poses[episode.gripped],
                                   atol=1e-4)
        assert result.details["collision"]["max_penetration_mm"] < 0.5
        assert result.details["seconds"] < 5.0


@pytest.mark.parametrize("task", ["hang_mug", "serve_kettle"])
def test_source_trajectory_fails_on_a_different_object(task, episodes, shapes):
    episode = episodes[task][0]
    shape = episode.shapes[episode.gripped]
    objects = [ReplayObject(shape, 0.8)]
    if task == "hang_mug":
        objects.append(ReplayObject(shapes["static_mug"]))       # another mug (seed 1)
    for obj in objects:
        result = replay(task, episode.layout, obj, episode.object_poses[episode.gripped][0],
                        episode.actions, episode.gripper, _static(episode))
        assert not result.success and result.reason in P.REASONS
        assert result.details["failures"][0]["reason"] == result.reason
        frames = [f["frame"] for f in result.details["failures"]]
        assert frames == sorted(frames)


def test_perturbed_trajectories_fail_for_the_right_reason(episodes):
    episode = episodes["hang_mug"][1]
    start = episode.object_poses["mug"][0]
    static = _static(episode)

    def run(actions, gripper=episode.gripper):
        return replay("hang_mug", episode.layout, ReplayObject(episode.shapes["mug"]), start,
                      actions, gripper, static)

    # 8 cm to the side: the fingers close on nothing, the mug never moves.
    sideways = episode.actions.copy()
    sideways[:, 1, 3] += 0.08
    result = run(sideways)
    assert result.reason == "not_grasped" and result.attach is None
    np.testing.assert_allclose(result.object_poses, np.broadcast_to(start, (len(sideways), 4, 4)))
    # Raised until only the fingertips' last millimetre reaches the rim: dropped.
    raised = episode.actions.copy()
    raised[:, 2, 3] += E.RIM_GRASP_DEPTH + W.FINGER_TIP_REACH - 1e-3
    result = run(raised)
    assert result.reason == "dropped" and result.attach == episode.events["attach"]
    # Carried 2 cm lower from the lift on: the handle's upper arm runs into the peg.
    lowered = episode.actions.copy()
    lowered[episode.events["lift"]:, 2, 3] -= 0.02
    result = run(lowered)
    assert result.reason == "collision" and result.details["collision"]["collision_with"] == "rack"
    # Opened right after the lift: the mug is let go in mid-air, never hung.
    gripper = episode.gripper.copy()
    gripper[episode.events["lift"]:] = gripper[0]
    result = run(episode.actions, gripper)
    assert result.reason == "not_hung" and result.detach == episode.events["lift"]


def test_pour_released_in_mid_air_is_dropped(episodes):
    episode = episodes["pour_water"][0]
    gripper = episode.gripper.copy()
    gripper[episode.events["prepour"]:] += 0.01
    result = replay("pour_water", episode.layout, ReplayObject(episode.shapes["kettle"]),
                    episode.object_poses["kettle"][0], episode.actions, gripper,
                    _static(episode))
    assert result.reason == "dropped" and result.detach == episode.events["prepour"]


def test_pour_needs_the_static_mug(episodes):
    episode = episodes["pour_water"][0]
    with pytest.raises(ValueError, match="static_mug"):
        replay("pour_water", episode.layout, ReplayObject(episode.shapes["kettle"]),
               episode.object_poses["kettle"][0], episode.actions, episode.gripper)


def test_replay_demo_folder(tmp_path):
    path = make_demos("hang_mug", Workspace(str(tmp_path), quick=True), progress=False)[0]
    result = replay_demo(path)
    assert result.success, result.details["failures"]
    assert result.attach is not None and result.detach is not None


class _ExpertController:
    """Plays back each rollout's expert actions, chunk by chunk, and records what the
    world showed it: a closed-loop rollout of a perfect open-loop policy."""

    def __init__(self, episodes, chunk):
        self.episodes, self.chunk, self.calls = episodes, chunk, 0
        self.seen = []

    def observe(self, index, frame, ee_pose, width):
        self.seen.append((frame.depth.copy(), ee_pose.copy(), width))
        return len(self.seen)

    def act(self, histories):
        start = 1 + self.calls * self.chunk
        self.calls += 1
        poses, widths = [], []
        for episode in self.episodes:
            idx = np.clip(np.arange(start, start + self.chunk), 0, episode.num_frames - 1)
            poses.append(episode.actions[idx])
            widths.append(episode.gripper[idx])
        return np.stack(poses), np.stack(widths)


@pytest.mark.parametrize("task", ["hang_mug", "pour_water"])
def test_rollout_of_expert_actions_gives_the_replay_verdict(task, episodes):
    """Closed-loop, executing the expert's own actions: every verdict is replay's, for
    the unchanged episode (a success) and for one whose object is swapped for a bigger
    copy (the expert's grasp now fails the same way in both)."""
    chosen = episodes[task][:2]
    camera = W.make_camera(64, 36)
    cases, expected = [], []
    for k, episode in enumerate(chosen):
        obj = ReplayObject(episode.shapes[episode.gripped], scale=1.0 if k == 0 else 1.4)
        start = episode.object_poses[episode.gripped][0]
        cases.append(RolloutCase(task=task, camera=camera, layout=episode.layout, obj=obj,
                                 start_pose=start, static=_static(episode),
                                 start_action=episode.actions[0],
                                 start_width=float(episode.gripper[0]),
                                 max_steps=episode.num_frames))
        expected.append(replay(task, episode.layout, obj, start, episode.actions,
                               episode.gripper, _static(episode)))
    controller = _ExpertController(chosen, chunk=8)
    results = run_rollouts(cases, controller, obs_horizon=2, n_action_steps=8)
    for result, reference, episode in zip(results, expected, chosen):
        np.testing.assert_allclose(result.actions, episode.actions)
        assert result.success == reference.success and result.verdict.reason == reference.reason
        np.testing.assert_allclose(result.verdict.object_poses, reference.object_poses)
    assert results[0].success and not results[1].success
    # The expert's own grasp is what grasp_offset measures from; a scaled copy has none.
    np.testing.assert_allclose(grasp_offset(cases[0], results[0]), 0.0, atol=1e-6)
    assert grasp_offset(cases[1], results[1]) is None
    # The controller saw frames with the robot in them (depth changes between chunks).
    assert len(controller.seen) > 4 and not np.array_equal(controller.seen[0][0],
                                                           controller.seen[-1][0])
