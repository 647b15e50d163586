"""Open-loop replay in the kinematic world: the expert's own episodes succeed on every
task and configuration, the same trajectories fail on other objects or when perturbed,
and a demo folder replays from its world.json."""

import numpy as np
import pytest

from shapegen_jax.runs.make_demo import make_demos
from shapegen_jax.runs.workspace import Workspace
from shapegen_jax.world import expert as E
from shapegen_jax.world import recording as make
from shapegen_jax.world import scene as W
from shapegen_jax.world import predicates as P
from shapegen_jax.world.replay import (ReplayObject, replay, replay_demo, replay_episode,
                                            shape_of)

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
