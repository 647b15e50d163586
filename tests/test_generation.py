"""Function-aware generation: alignment, action correction, compositing, sampling, zarr."""

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
import zarr

from shapegen_jax.generation import (EpisodeWriter, ObjectRenderer, align_rigid, align_simple,
                                     anchor_offsets, composite_frames, correct_actions,
                                     correct_actions_matrix, coverage, downsample,
                                     gripper_offsets, interpolate_alignments,
                                     keyframe_alignments, object_poses, pose_rows,
                                     rows_to_poses)
from shapegen_jax.geometry import se3

K = np.array([[300.0, 0.0, 80.0], [0.0, 300.0, 60.0], [0.0, 0.0, 1.0]])
W, H = 160, 120


def random_pose(rng, scale=0.3):
    axis = rng.normal(size=3)
    rotation = np.asarray(se3.rotation_about_axis(axis, rng.uniform(-np.pi, np.pi)))
    return np.asarray(se3.from_rotation_translation(rotation, rng.normal(size=3) * scale))


def apply(transform, points):
    return points @ transform[:3, :3].T + transform[:3, 3]


# ---------------------------------------------------------------- alignment

def test_align_simple_is_the_centroid_translation():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(4, 3)) * 0.05
    shift = np.array([0.01, -0.02, 0.03])
    mapped = points - shift + rng.normal(size=(4, 3)) * 0.002
    t = np.asarray(align_simple(jnp.asarray(points), jnp.asarray(mapped)))
    np.testing.assert_allclose(t[:3, :3], np.eye(3), atol=1e-7)
    np.testing.assert_allclose(t[:3, 3], points.mean(0) - mapped.mean(0), atol=1e-6)
    # A singleton (the paper's usual case) lands exactly on the keypoint.
    one = np.asarray(align_simple(jnp.asarray(points[:1]), jnp.asarray(mapped[:1])))
    np.testing.assert_allclose(apply(one, mapped[:1]), points[:1], atol=1e-6)


def test_align_rigid_recovers_a_known_transform_and_ignores_padding():
    rng = np.random.default_rng(1)
    mapped = rng.normal(size=(5, 3)) * 0.05
    truth = random_pose(rng, 0.1)
    points = apply(truth, mapped)
    out = np.asarray(align_rigid(jnp.asarray(points), jnp.asarray(mapped)))
    np.testing.assert_allclose(out, truth, atol=1e-5)
    # Padding rows with weight 0 do not change the answer.
    pad_p = np.concatenate([points, rng.normal(size=(2, 3))])
    pad_m = np.concatenate([mapped, rng.normal(size=(2, 3))])
    weights = np.array([1, 1, 1, 1, 1, 0, 0], np.float32)
    out = np.asarray(align_rigid(jnp.asarray(pad_p), jnp.asarray(pad_m), jnp.asarray(weights)))
    np.testing.assert_allclose(out, truth, atol=1e-5)
    # Mirrored data: still a proper rotation (det +1), never a reflection.
    mirrored = points * np.array([-1.0, 1.0, 1.0])
    out = np.asarray(align_rigid(jnp.asarray(mirrored), jnp.asarray(mapped)))
    assert np.linalg.det(out[:3, :3]) == pytest.approx(1.0, abs=1e-5)


def test_keyframe_alignments_dispatch_by_mode():
    rng = np.random.default_rng(2)
    mapped = rng.normal(size=(2, 3, 3)) * 0.05
    truth = random_pose(rng, 0.1)
    points = np.stack([mapped[0] + 0.02, apply(truth, mapped[1])])
    weights = np.array([[1, 0, 0], [1, 1, 1]], np.float32)  # simple singleton, rigid triple
    out = np.asarray(keyframe_alignments(jnp.asarray(points), jnp.asarray(mapped),
                                         jnp.asarray(weights), jnp.asarray([False, True])))
    np.testing.assert_allclose(out[0], np.asarray(se3.translation(jnp.full(3, 0.02))), atol=1e-6)
    np.testing.assert_allclose(out[1], truth, atol=1e-5)


def test_interpolation_endpoints_holds_and_midpoint():
    rng = np.random.default_rng(3)
    a, b = random_pose(rng), random_pose(rng)
    keyframes = np.stack([a, a, b])  # paper's example: hold 0..100, interpolate 100..115
    out = np.asarray(interpolate_alignments([10, 100, 115], keyframes, 130))
    assert out.shape == (130, 4, 4)
    for t in (0, 5, 10, 50, 100):  # before the first tstamp and between identical ones
        np.testing.assert_allclose(out[t], a, atol=1e-5)
    for t in (115, 120, 129):  # at and after the last tstamp
        np.testing.assert_allclose(out[t], b, atol=1e-5)
    mid = np.asarray(se3.interpolate(jnp.asarray(a), jnp.asarray(b), 7 / 15))
    np.testing.assert_allclose(out[107], mid, atol=1e-5)
    # Lerp of the translation is linear in t.
    np.testing.assert_allclose(out[110, :3, 3], a[:3, 3] + (b[:3, 3] - a[:3, 3]) * 10 / 15,
                               atol=1e-5)
    # A single functional holds everywhere.
    single = np.asarray(interpolate_alignments([40], a[None], 60))
    np.testing.assert_allclose(single, np.broadcast_to(a, (60, 4, 4)), atol=1e-6)


def test_anchor_offset_restores_the_source_offset_to_a_moved_anchor():
    source_cam = np.array([[[0.0, 0.0, 0.5]]])  # spout in the source
    anchor_source = np.array([[[0.0, 0.05, 0.5]]])  # rim point 5 cm away
    new_cam = np.array([[[0.01, 0.0, 0.52]]])  # new spout after T_t T~
    anchor_new = np.array([[[0.03, 0.05, 0.5]]])  # substituted mug's rim point
    ones = np.ones((1, 1), np.float32)
    out = np.asarray(anchor_offsets(source_cam, new_cam, anchor_source, anchor_new, ones, ones,
                                    jnp.asarray([True])))
    moved = apply(out[0], new_cam[0])
    np.testing.assert_allclose(moved - anchor_new[0], source_cam[0] - anchor_source[0],
                               atol=1e-6)
    off = np.asarray(anchor_offsets(source_cam, new_cam, anchor_source, anchor_new, ones, ones,
                                    jnp.asarray([False])))
    np.testing.assert_allclose(off[0], np.eye(4), atol=1e-7)


def test_object_poses_compose_in_the_papers_order():
    rng = np.random.default_rng(4)
    poses = np.stack([random_pose(rng) for _ in range(3)])
    align = np.stack([random_pose(rng) for _ in range(3)])
    anchor = np.stack([np.asarray(se3.translation(jnp.asarray(rng.normal(size=3))))
                       for _ in range(3)])
    out = np.asarray(object_poses(poses, align, anchor))
    for t in range(3):
        np.testing.assert_allclose(out[t], anchor[t] @ poses[t] @ align[t], atol=1e-5)


# ---------------------------------------------------------------- gripper correction

def test_action_correction_matches_the_appendix_closed_form():
    rng = np.random.default_rng(5)
    c2b = random_pose(rng, 1.0)
    actions = np.stack([random_pose(rng) for _ in range(6)])
    offsets = rng.normal(size=(6, 3)) * 0.05
    closed = np.asarray(correct_actions(actions, offsets, c2b))
    full = np.asarray(correct_actions_matrix(jnp.asarray(actions), jnp.asarray(offsets),
                                             jnp.asarray(c2b)))
    np.testing.assert_allclose(closed, full, atol=1e-5)
    # Only the translation changes, by R_c2b t; the rotation is untouched.
    np.testing.assert_allclose(closed[:, :3, :3], actions[:, :3, :3], atol=1e-7)
    np.testing.assert_allclose(closed[:, :3, 3] - actions[:, :3, 3], offsets @ c2b[:3, :3].T,
                               atol=1e-6)
    # t_c2b plays no part (the appendix's point about imprecise calibration).
    c2b_shifted = c2b.copy()
    c2b_shifted[:3, 3] += 1.0
    np.testing.assert_allclose(np.asarray(correct_actions(actions, offsets, c2b_shifted)),
                               closed, atol=1e-6)


def test_gripper_offsets_move_the_source_grip_point_onto_the_new_one():
    rng = np.random.default_rng(6)
    poses_a = np.stack([random_pose(rng) for _ in range(4)])
    poses_j = np.stack([random_pose(rng) for _ in range(4)])
    x_g, w_x_g = np.array([0.03, 0.0, 0.08]), np.array([0.04, 0.01, 0.07])
    offsets = np.asarray(gripper_offsets(poses_a, poses_j, x_g, w_x_g))
    for t in range(4):
        np.testing.assert_allclose(apply(poses_a[t], x_g[None])[0] + offsets[t],
                                   apply(poses_j[t], w_x_g[None])[0], atol=1e-6)


# ---------------------------------------------------------------- observation

def box_mesh(extents, centre):
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(centre)
    return mesh


def test_renderer_depth_matches_a_plane_and_only_casts_its_box():
    mesh = box_mesh([0.1, 0.1, 0.02], [0, 0, 0])
    renderer = ObjectRenderer(mesh, K, W, H)
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 0.51]  # front face at z = 0.5
    depth = renderer.render(pose)
    assert depth.shape == (H, W)
    centre = depth[55:65, 75:85]
    np.testing.assert_allclose(centre, 0.5, atol=1e-5)  # z-depth, not ray length
    assert np.isinf(depth[0, 0]) and np.isfinite(depth).sum() > 0
    behind = pose.copy()
    behind[2, 3] = -1.0
    assert np.isinf(renderer.render(behind)).all()


def constructed_scene():
    """Table at 1 m, a source object (a patch at 0.8 m), an arm patch at 0.6 m and
    another object (static, 0.7 m)."""
    depth = np.full((1, H, W), 1.0, np.float32)
    empty = np.full((H, W), 1.0, np.float32)
    remove = np.zeros((1, H, W), bool)
    keep = np.zeros((1, H, W), bool)
    depth[0, 40:60, 40:60] = 0.8
    remove[0, 40:60, 40:60] = True
    depth[0, 10:20, 100:110] = 0.6  # arm
    depth[0, 80:100, 120:140] = 0.7
    keep[0, 80:100, 120:140] = True
    return depth, empty, remove, keep


def run_composite(depth, empty, remove, keep, obj, offset, box=(-10, 10)):
    return composite_frames(jnp.asarray(depth), jnp.asarray(empty), jnp.asarray(remove),
                            jnp.asarray(keep), jnp.asarray(obj), jnp.asarray(offset),
                            jnp.asarray(K, jnp.float32), jnp.eye(4), jnp.full(3, box[0]),
                            jnp.full(3, box[1]), 0.005)


def test_zbuffer_composite_occlusions():
    depth, empty, remove, keep = constructed_scene()
    obj = np.full((1, H, W), np.inf, np.float32)
    obj[0, 30:70, 90:130] = 0.65  # new object, behind the arm, in front of the table
    # Move the arm by +2 cm in x at 0.6 m: 300 * 0.02 / 0.6 = 10 pixels to the right.
    composite, points, keep_out = run_composite(depth, empty, remove, keep, obj,
                                                np.array([[0.02, 0.0, 0.0]], np.float32))
    c = np.asarray(composite)[0]
    np.testing.assert_allclose(c[45:55, 45:55], 1.0)  # source object removed -> table
    np.testing.assert_allclose(c[12:18, 112:118], 0.6)  # arm at its new place
    np.testing.assert_allclose(c[12:18, 101:108], 1.0)  # its old place is table again
    np.testing.assert_allclose(c[85:95, 125:135], 0.7)  # static object kept
    np.testing.assert_allclose(c[40:60, 95:105], 0.65)  # new object over the table
    # Arm in front of the new object where they overlap.
    depth2, empty2, remove2, keep2 = constructed_scene()
    depth2[0, 40:50, 100:110] = 0.6
    c2 = np.asarray(run_composite(depth2, empty2, remove2, keep2, obj,
                                  np.zeros((1, 3), np.float32))[0])[0]
    np.testing.assert_allclose(c2[42:48, 102:108], 0.6)
    # Object in front of the arm when it is nearer.
    obj_near = obj.copy()
    obj_near[0, 30:70, 90:130] = 0.5
    c3 = np.asarray(run_composite(depth2, empty2, remove2, keep2, obj_near,
                                  np.zeros((1, 3), np.float32))[0])[0]
    np.testing.assert_allclose(c3[42:48, 102:108], 0.5)
    # Back-projection: every finite pixel becomes a point, with its depth as z.
    pts, kept = np.asarray(points)[0], np.asarray(keep_out)[0]
    assert kept.sum() == np.isfinite(c).sum()
    np.testing.assert_allclose(pts[kept][:, 2], c[np.isfinite(c)].ravel(), atol=1e-6)


def test_workspace_crop():
    depth, empty, remove, keep = constructed_scene()
    obj = np.full((1, H, W), np.inf, np.float32)
    _, points, kept = run_composite(depth, empty, remove, keep, obj,
                                    np.zeros((1, 3), np.float32), box=(-10, 0.9))
    z = np.asarray(points)[0][np.asarray(kept)[0]][:, 2]
    assert z.max() <= 0.9 and len(z) > 0  # the table at 1 m is cropped away


# ---------------------------------------------------------------- sampling

@pytest.mark.parametrize("method", ["fps", "voxel_fps", "random"])
def test_downsample_count_and_coverage(method):
    rng = np.random.default_rng(7)
    plane = np.c_[rng.uniform(-0.3, 0.3, (20000, 2)), np.zeros(20000)].astype(np.float32)
    out = downsample(plane, 2048, method=method)
    assert out.shape == (2048, 3) and out.dtype == np.float32
    cov = coverage(plane, out)
    assert cov["max_mm"] < (40 if method == "random" else 20)
    small = downsample(plane[:100], 256, method=method)  # padding when there are fewer
    assert small.shape == (256, 3)


# ---------------------------------------------------------------- zarr

def test_zarr_layout_is_dp3_readable(tmp_path):
    rng = np.random.default_rng(8)
    path = tmp_path / "out.zarr"
    writer = EpisodeWriter(path, num_points=64)
    lengths = [5, 7]
    all_actions = []
    for i, length in enumerate(lengths):
        actions = np.stack([random_pose(rng) for _ in range(length)])
        all_actions.append(actions)
        writer.add_episode(rng.normal(size=(length, 64, 3)), actions,
                           np.linspace(0.0, 0.08, length),
                           {"shape": f"s{i}", "scale": 1.0, "alignments": np.eye(4)})
    root = zarr.open(str(path), mode="r")
    assert set(root.keys()) == {"data", "meta"}
    assert set(root["data"].keys()) == {"point_cloud", "state", "action"}
    assert root["data/point_cloud"].shape == (12, 64, 3)
    assert root["data/point_cloud"].dtype == np.float32
    assert root["data/state"].shape == (12, 10) and root["data/action"].dtype == np.float32
    assert root["meta/episode_ends"].dtype == np.int64
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [5, 12])
    assert root["data/point_cloud"].compressor.codec_id == "blosc"
    episodes = root.attrs["episodes"]
    assert [e["shape"] for e in episodes] == ["s0", "s1"]
    # state = pose at t, action = pose at t+1 within the episode (last repeats).
    state, action = root["data/state"][:], root["data/action"][:]
    np.testing.assert_allclose(rows_to_poses(state[:5]), all_actions[0], atol=1e-5)
    np.testing.assert_allclose(action[:4], state[1:5])
    np.testing.assert_allclose(action[4], state[4])
    np.testing.assert_allclose(state[4, 9], 0.08, atol=1e-6)
    # Appending keeps earlier episodes; a partial episode (frames past the last end) is cut.
    root_rw = zarr.open(str(path), mode="a")
    root_rw["data/point_cloud"].append(np.zeros((3, 64, 3), np.float32))
    writer = EpisodeWriter(path, num_points=64, append=True)
    assert writer.num_frames == 12 and writer.num_episodes == 2
    writer.add_episode(np.zeros((2, 64, 3)), np.tile(np.eye(4), (2, 1, 1)), np.zeros(2))
    np.testing.assert_array_equal(zarr.open(str(path))["meta/episode_ends"][:], [5, 12, 14])


def test_pose_rows_roundtrip():
    rng = np.random.default_rng(9)
    poses = np.stack([random_pose(rng) for _ in range(4)])
    rows = pose_rows(poses, np.full(4, 0.05))
    assert rows.shape == (4, 10)
    np.testing.assert_allclose(rows_to_poses(rows), poses, atol=1e-5)
