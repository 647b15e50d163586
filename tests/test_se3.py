"""SE(3) identities: inverse, quaternion round trip, slerp endpoints and midpoint."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shapegen_jax.geometry import se3, transforms


def _random_poses(num, seed=0):
    rng = np.random.default_rng(seed)
    rotations = Rotation.random(num, random_state=seed).as_matrix()
    return np.asarray(se3.from_rotation_translation(rotations, rng.normal(size=(num, 3))))


def test_invert_composes_to_identity():
    poses = _random_poses(8)
    np.testing.assert_allclose(se3.compose(poses, se3.invert(poses)),
                               np.broadcast_to(np.eye(4), poses.shape), atol=1e-5)


def test_transform_points_matches_homogeneous_product():
    poses = _random_poses(3)
    points = np.random.default_rng(1).normal(size=(3, 5, 3))
    homogeneous = np.concatenate([points, np.ones((3, 5, 1))], axis=-1)
    expected = np.einsum("kij,knj->kni", poses, homogeneous)[..., :3]
    np.testing.assert_allclose(se3.transform_points(poses, points), expected, atol=1e-5)


def test_quaternion_round_trip_including_half_turns():
    rotations = np.concatenate([Rotation.random(20, random_state=2).as_matrix(),
                                Rotation.from_rotvec([[np.pi, 0, 0], [0, np.pi, 0],
                                                      [0, 0, np.pi]]).as_matrix()])
    q = se3.matrix_to_quaternion(rotations)
    np.testing.assert_allclose(se3.quaternion_to_matrix(q), rotations, atol=1e-5)
    # wxyz order: scipy gives xyzw.
    scipy_q = Rotation.from_matrix(rotations[:20]).as_quat()
    scipy_wxyz = np.concatenate([scipy_q[:, 3:], scipy_q[:, :3]], axis=1)
    scipy_wxyz *= np.sign(scipy_wxyz[:, :1])
    np.testing.assert_allclose(q[:20], scipy_wxyz, atol=1e-5)


def test_interpolate_endpoints_and_midpoint_angle():
    a = np.eye(4)
    b = np.asarray(se3.from_rotation_translation(
        se3.rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.pi / 2), np.array([1.0, 2, 3])))
    np.testing.assert_allclose(se3.interpolate(a, b, 0.0), a, atol=1e-6)
    np.testing.assert_allclose(se3.interpolate(a, b, 1.0), b, atol=1e-6)
    mid = np.asarray(se3.interpolate(a, b, 0.5))
    angle = Rotation.from_matrix(mid[:3, :3]).magnitude()
    assert angle == pytest.approx(np.pi / 4, abs=1e-5)
    np.testing.assert_allclose(mid[:3, 3], [0.5, 1.0, 1.5], atol=1e-6)


def test_rigidity_error_flags_scaled_and_nan_matrices():
    poses = _random_poses(2)
    assert np.all(np.asarray(se3.rigidity_error(poses)) < 1e-5)
    scaled = poses.copy()
    scaled[0, :3, :3] *= 1.1
    scaled[1, 0, 0] = np.nan
    error = np.asarray(se3.rigidity_error(scaled))
    assert error[0] > 0.1 and not np.isfinite(error[1])


def test_numpy_twins_equal_the_jnp_functions():
    """geometry/transforms.py's float64 quaternion, slerp and interpolate (host code:
    the recording importer) agree with se3's jnp versions to float32 precision."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 4))
    q[0] = [0.0, 1.0, 0.0, 0.0]                                # a half turn
    rotations = transforms.quaternion_to_matrix(q)
    np.testing.assert_allclose(rotations, np.asarray(se3.quaternion_to_matrix(q)), atol=1e-6)
    np.testing.assert_allclose(transforms.matrix_to_quaternion(rotations),
                               np.asarray(se3.matrix_to_quaternion(rotations)), atol=1e-5)
    a, b = np.tile(np.eye(4), (50, 1, 1)), np.tile(np.eye(4), (50, 1, 1))
    a[:, :3, :3], b[:, :3, :3] = rotations, rotations[::-1]
    a[:, :3, 3], b[:, :3, 3] = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    weight = rng.uniform(size=50)
    np.testing.assert_allclose(transforms.interpolate(a, b, weight),
                               np.asarray(se3.interpolate(a, b, weight)), atol=1e-5)
    np.testing.assert_allclose(transforms.interpolate(a, b, np.zeros(50)), a, atol=1e-12)
