"""Success predicates on hand-built cases: a mug on the peg and beside it, a kettle on
the block / half off / tilted / floating, a spout inside and outside the rim, fingers
closing on nothing or only at their tips, and an object pushed into the table."""

import numpy as np
import pytest

from shapegen_jax.geometry import transforms as T
from shapegen_jax.world import expert as E
from shapegen_jax.world import scene as W
from shapegen_jax.world import predicates as P
from shapegen_jax.world.recording import DEFAULT_SEEDS
from shapegen_jax.world.replay import ReplayObject, shape_of


@pytest.fixture(scope="module")
def mug():
    return ReplayObject(shape_of("mug", DEFAULT_SEEDS["mug"]))


@pytest.fixture(scope="module")
def kettle():
    return ReplayObject(shape_of("kettle", DEFAULT_SEEDS["kettle"]))


@pytest.fixture(scope="module")
def static_mug():
    return ReplayObject(shape_of("mug", 1))


def _shifted(pose, offset):
    out = np.array(pose, float)
    out[:3, 3] += offset
    return out


def test_replay_object_scales_about_the_origin(mug):
    small = ReplayObject(mug.shape, 0.8)
    points = np.random.default_rng(0).uniform(-0.08, 0.08, (200, 3))
    np.testing.assert_allclose(small.sdf(0.8 * points), 0.8 * mug.sdf(points), atol=1e-12)
    np.testing.assert_allclose(small.samples, 0.8 * mug.samples)
    np.testing.assert_allclose(small.handle_loop, 0.8 * mug.handle_loop)
    assert small.rim_inner_radius == pytest.approx(0.8 * mug.rim_inner_radius)
    assert np.abs(mug.sdf(mug.samples)).max() < 1e-3           # samples lie on the surface


def test_linking_number_of_a_circle_and_a_line():
    angle = np.linspace(0.0, 2.0 * np.pi, 50, endpoint=False)
    circle = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], 1)
    z = np.array([0.0, 0.0, 1.0])
    assert P.linking_number(circle, np.zeros(3), z) == 1
    assert P.linking_number(circle[::-1], np.zeros(3), z) == -1
    assert P.linking_number(circle, np.array([2.0, 0.0, 0.0]), z) == 0
    assert P.linking_number(circle, np.array([0.0, 2.0, 0.0]), np.array([1.0, 0.0, 0.0])) == 0
    assert P.thread_parameter(circle, np.array([0.1, 0.0, -3.0]), z) == pytest.approx(3.0)


def test_mug_on_the_peg_is_hung_and_beside_it_is_not(mug):
    rack = W.Rack(position=np.array([0.44, 0.26]))
    hang = E.hang_pose(mug.shape, rack)
    ok = P.check_hung(mug, hang, rack, frame=10)
    assert ok.ok and abs(ok.details["linking_number"]) == 1
    assert 0.0 < ok.details["thread_along_peg_mm"] < 1e3 * rack.peg_length
    # The handle clears the peg at the hang: no collision there.
    clear = P.clearances(mug, hang[None], W.Layout(rack=rack))
    assert P.check_collision(clear).ok
    # Beside the peg (10 cm sideways): the loop does not link the peg axis.
    side = np.cross(rack.peg_direction, [0.0, 0.0, 1.0])
    beside = P.check_hung(mug, _shifted(hang, 0.10 * side / np.linalg.norm(side)), rack, 10)
    assert beside.reason == "not_hung" and beside.details["linking_number"] == 0
    # Threaded on the peg's axis but past its tip: linked with the line, off the peg.
    off = P.check_hung(mug, _shifted(hang, 0.08 * rack.peg_direction), rack, 10)
    assert off.reason == "not_hung" and abs(off.details["linking_number"]) == 1
    assert off.details["thread_along_peg_mm"] > 1e3 * rack.peg_length
    assert P.check_hung(mug, None, rack, 10).reason == "not_hung"       # never released


def test_kettle_on_the_block_is_stable_and_half_off_tilted_or_floating_is_not(kettle):
    block = W.Block(position=np.array([0.46, 0.20]), yaw=0.1)
    on = E.standing_pose(block.position[0], block.position[1], 0.7, block.top_height)
    check = P.check_stable(kettle, on, block, 5)
    assert check.ok and abs(check.details["base_gap_mm"]) < 0.5
    assert P.check_collision(P.clearances(kettle, on[None], W.Layout(block=block))).ok
    # Half off: the centre of mass 3 cm beyond the block's +x edge (block frame).
    edge = T.rot_z(block.yaw)[:, 0] * (0.5 * block.size[0] + 0.03)
    half_off = P.check_stable(kettle, _shifted(on, edge), block, 5)
    assert half_off.reason == "unstable" and not half_off.details["com_inside_top"]
    # Tilted 15° about its y axis, resting on the block on its lowest point.
    tilted = on @ T.pose(T.rot_y(np.radians(15.0)), np.zeros(3))
    lowest = T.apply(tilted, kettle.samples)[:, 2].min()
    tilted = _shifted(tilted, [0.0, 0.0, block.top_height - lowest])
    check = P.check_stable(kettle, tilted, block, 5)
    assert check.reason == "unstable" and check.details["tilt_deg"] == pytest.approx(15.0)
    # Released 2 cm above the block: not resting on it.
    floating = P.check_stable(kettle, _shifted(on, [0.0, 0.0, 0.02]), block, 5)
    assert floating.reason == "unstable" and floating.details["base_gap_mm"] == pytest.approx(20.0)


def test_spout_inside_and_outside_the_rim(kettle, static_mug):
    episode = E.run_expert("pour_water", kettle.shape, np.random.default_rng(0),
                           static_mug=static_mug.shape, time_scale=0.3)
    poses = episode.object_poses["kettle"]
    mug_pose = episode.object_poses[E.STATIC_MUG][0]
    attach = episode.events["attach"]
    inside = P.check_pour(kettle, poses, attach, static_mug, mug_pose)
    assert inside.ok and inside.details["spout_offset_mm"] < 1.0
    assert inside.details["deepest_frame"] == pytest.approx(episode.events["tilt_deepest"], abs=1)
    assert inside.details["water_leaves"]
    # 5 cm off in x: the orifice's vertical projection misses the 42 mm rim circle.
    moved = poses.copy()
    moved[:, 0, 3] += 0.05
    outside = P.check_pour(kettle, moved, attach, static_mug, mug_pose)
    assert outside.reason == "missed_mug" and outside.details["spout_offset_mm"] > 45.0
    # A kettle lowered into the mug collides with it.
    into = _shifted(poses[episode.events["tilt_deepest"]], [0.0, 0.0, -0.08])
    clear = P.clearances(kettle, into[None], W.Layout(), {E.STATIC_MUG: (static_mug, mug_pose)})
    check = P.check_collision(clear)
    assert check.reason == "collision" and check.details["collision_with"] == E.STATIC_MUG


def test_standing_on_the_table_is_contact_and_pushed_in_is_collision(mug):
    standing = E.standing_pose(0.5, -0.1, 0.3)
    clear = P.clearances(mug, np.stack([standing, _shifted(standing, [0.0, 0.0, -0.01])]),
                         W.Layout())
    assert clear["table"][0] > -1e-4
    check = P.check_collision(clear)
    assert check.reason == "collision" and check.frame == 1
    assert check.details["collision_with"] == "table"
    assert check.details["max_penetration_mm"] == pytest.approx(10.0, abs=0.5)


def test_rim_grasp_holds_and_fingers_on_nothing_or_at_the_tip_do_not(mug):
    grasp, open_width, closed = E.mug_rim_grasp(mug.shape)
    start = E.standing_pose(0.5, -0.1, 0.3)
    ee = start @ grasp
    contact = P.grasp_contact(mug, start, ee, open_width)
    assert P.check_grasp(contact, 7).ok
    assert contact.closed_width == pytest.approx(closed, abs=3e-4)
    assert np.linalg.norm(contact.shift) < 3e-4             # the expert centres its TCP
    # Off-centre by 3 mm along the closing axis: the fingers push the mug back 3 mm.
    off = P.grasp_contact(mug, start, _shifted(ee, 0.003 * ee[:3, 1]), open_width)
    np.testing.assert_allclose(off.shift, 0.003 * ee[:3, 1], atol=3e-4)
    # 10 cm to the side of the wall: nothing between the pads.
    nothing = P.grasp_contact(mug, start, _shifted(ee, [0.0, 0.0, 0.10]), open_width)
    assert not nothing.between and P.check_grasp(nothing, 7).reason == "not_grasped"
    assert P.check_grasp(None, 7).reason == "not_grasped"
    # Raised until only the fingertips' last millimetre overlaps the rim: it slips out.
    tip = ee @ T.pose(np.eye(3), [0.0, 0.0, -(E.RIM_GRASP_DEPTH + W.FINGER_TIP_REACH - 1e-3)])
    marginal = P.grasp_contact(mug, start, tip, open_width)
    assert marginal.between and marginal.min_patch < P.MIN_PATCH
    assert P.check_grasp(marginal, 7).reason == "dropped"
    # Open fingers pushed 1.5 cm sideways sink into the wall.
    sunk = P.finger_penetration(mug, start, np.stack([ee, _shifted(ee, 0.015 * ee[:3, 1])]),
                                np.full(2, open_width))
    assert sunk[0] == 0.0 and sunk[1] > P.FINGER_PENETRATION_TOL


def test_holding_extent_counts_the_patch_across_the_torque_axis():
    line_along_z, line_across_x = (0.025, 0.0025), (0.002, 0.020)
    about_x = np.array([1.0, 0.0, 0.0])   # a rim-pinched mug hanging below the pads
    assert P.holding_extent(line_along_z, about_x) == pytest.approx(0.025)
    assert P.holding_extent(line_across_x, about_x) == pytest.approx(0.002)  # fingertip edge
    about_z = np.array([0.0, 0.0, 1.0])
    assert P.holding_extent(line_across_x, about_z) == pytest.approx(0.020)
    torsion = np.array([0.1, 1.0, 0.0])   # about the pad normal: friction, smaller extent
    assert P.holding_extent(line_along_z, torsion) == pytest.approx(0.0025)
    assert P.holding_extent(line_along_z, None) == pytest.approx(0.0025)
