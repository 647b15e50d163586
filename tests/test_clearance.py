"""The approach clearance (generation/clearance.py): its distances against the world's
finger boxes, its window, and that its pushes clear what they must and nothing else."""

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from shapegen_jax.errors import ConfigError
from shapegen_jax.generation import clearance
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.world import scene as W

FINGERS = clearance.FingerGeometry(tuple(GenerationConfig().finger_size),
                                   GenerationConfig().finger_tip_reach)


def test_default_fingers_are_the_embedded_world_gripper():
    assert FINGERS.size == (W.FINGER_DEPTH, W.FINGER_THICKNESS, W.FINGER_LENGTH)
    assert FINGERS.tip_reach == W.FINGER_TIP_REACH


def test_finger_clearance_is_the_distance_to_the_world_finger_boxes():
    rng = np.random.default_rng(0)
    rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    rotation[:, 2] *= np.sign(np.linalg.det(rotation))      # a proper rotation
    action = W.pose(rotation, [0.4, -0.1, 0.2])
    width = 0.037
    points = action[:3, 3] + rng.normal(scale=0.04, size=(2000, 3))
    expected = np.minimum(*[box.sdf(points) for box in W.finger_boxes(action, width)]).min()
    got = clearance.finger_clearance(jnp.asarray(action, jnp.float32), jnp.float32(width),
                                     jnp.asarray(points, jnp.float32),
                                     jnp.asarray(FINGERS.size, jnp.float32),
                                     FINGERS.tip_reach)
    assert abs(float(got) - expected) < 1e-6


def test_generation_config_rejects_bad_fingers_and_clearance():
    with pytest.raises(ConfigError, match="finger_size: .* must be 3 positive"):
        GenerationConfig(finger_size=(0.02, 0.0, 0.05))
    with pytest.raises(ConfigError, match="finger_size"):
        GenerationConfig(finger_size=(0.02, 0.05))
    with pytest.raises(ConfigError, match="approach_clearance"):
        GenerationConfig(approach_clearance=-0.001)


def _still(length):
    return np.tile(np.eye(4), (length, 1, 1))


def test_approach_window_ends_where_the_closing_starts():
    # 85 mm, narrowing to 45 mm (pre-shaping), a plateau, the closing to 20 mm, the lift.
    widths = np.concatenate([np.full(5, 0.085), np.linspace(0.085, 0.045, 10),
                             np.full(10, 0.045), np.linspace(0.044, 0.020, 6),
                             np.full(20, 0.020)])
    poses = _still(len(widths))
    poses[40:, 2, 3] += np.linspace(0.005, 0.1, len(widths) - 40)
    # The closing run starts at the plateau's last frame (24), not at the pre-shaping.
    assert clearance.approach_window(widths, poses) == 24
    assert clearance.approach_window(widths, _still(len(widths))) == len(widths)


def _descent(length=30, depth=0.001):
    """A top-down approach onto a flat slab whose top is z = 0: the fingertips go from
    5 cm above it to `depth` into it, then stay."""
    tip_z = np.concatenate([np.linspace(0.05, -depth, length - 10), np.full(10, -depth)])
    actions = _still(length)
    actions[:, :3, :3] = np.diag([1.0, -1.0, -1.0])       # EE z points down
    actions[:, 2, 3] = tip_z + FINGERS.tip_reach
    grid = np.stack(np.meshgrid(np.linspace(-0.06, 0.06, 61), np.linspace(-0.06, 0.06, 61),
                                indexing="ij"), -1).reshape(-1, 2)
    slab = np.concatenate([grid, np.zeros((len(grid), 1))], 1)
    return actions, np.full(length, 0.06), slab


def test_pushes_clear_the_margin_in_the_approach_only():
    actions, widths, points = _descent()
    margin, window = 0.003, 25
    push = clearance.approach_push(actions, widths, _still(len(actions)), points, margin,
                                   FINGERS, window, fade=5)
    assert np.isfinite(push).all()
    assert np.all(push[window:] == 0)
    moved = actions.copy()
    moved[:, :3, 3] += push
    size = jnp.asarray(FINGERS.size, jnp.float32)
    after = np.array([float(clearance.finger_clearance(
        jnp.asarray(a, jnp.float32), jnp.float32(w), jnp.asarray(points, jnp.float32), size,
        FINGERS.tip_reach)) for a, w in zip(moved, widths)])
    before = np.array([float(clearance.finger_clearance(
        jnp.asarray(a, jnp.float32), jnp.float32(w), jnp.asarray(points, jnp.float32), size,
        FINGERS.tip_reach)) for a, w in zip(actions, widths)])
    # Before the fade, every frame is at least margin clear (the slab is flat: the push
    # is straight up), frames already clear by far are not moved.
    full = np.arange(len(actions)) < window - 5
    assert np.all(after[full] > margin - 1e-4), after[full]
    far = before > margin + 0.01
    assert np.abs(push[far & full]).max() < 1e-3
    np.testing.assert_allclose(push[full][:, :2], 0.0, atol=1e-5)


def test_no_margin_or_no_window_pushes_nothing():
    actions, widths, points = _descent()
    for margin, window in ((0.0, 25), (0.003, 0)):
        push = clearance.approach_push(actions, widths, _still(len(actions)), points, margin,
                                       FINGERS, window)
        assert np.all(push == 0)


def test_surface_points_keep_the_surface_near_the_approach():
    mesh = trimesh.creation.box((0.4, 0.4, 0.02))    # 40 cm across, a finger spans ~12 cm
    actions = _still(3)
    actions[:, :3, 3] = [0.15, 0.15, 0.05]
    points = clearance.surface_points(mesh, actions, _still(3), window=3, count=512)
    assert points.shape == (512, 3)
    assert np.linalg.norm(points - [0.15, 0.15, 0.05], axis=1).max() < 0.12 + 1e-6
    again = clearance.surface_points(mesh, actions, _still(3), window=3, count=512)
    np.testing.assert_array_equal(points, again)


def test_pushes_never_go_down():
    """A finger under an overhang (a slab above the fingertips, its underside 1 mm into
    the finger boxes) is not pushed down into the table: the push's z is never < 0."""
    actions, widths, points = _descent(depth=0.0)
    actions[:, 2, 3] = 0.03 + FINGERS.tip_reach         # fingertips 3 cm up, held
    overhang = points + [0.0, 0.0, 0.03 + FINGERS.size[2] - 0.001]  # 1 mm below the tops
    # The finger tops are 1 mm above the overhang's underside: the nearest way out is down.
    top = clearance.finger_clearance(jnp.asarray(actions[0], jnp.float32),
                                     jnp.float32(widths[0]), jnp.asarray(overhang, jnp.float32),
                                     jnp.asarray(FINGERS.size, jnp.float32), FINGERS.tip_reach)
    assert abs(float(top) + 0.001) < 1e-5
    push = clearance.approach_push(actions, widths, _still(len(actions)), overhang, 0.003,
                                   FINGERS, 25, fade=5)
    assert np.isfinite(push).all()
    assert push[:, 2].min() >= 0.0

