"""Function-aware generation: alignment, action correction, compositing, sampling, zarr."""

import copy
import dataclasses
import json
from pathlib import Path
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
import zarr

from shapegen_jax.demo import load_demo
from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation.closed_loop import stored_generation
from shapegen_jax.evaluation.replay_filter import ReplayFilter, library_shapes
from shapegen_jax.generation import (EpisodeWriter, align_rigid, align_simple,
                                     anchor_offsets, composite_frames, correct_actions,
                                     correct_actions_matrix, coverage, downsample,
                                     gripper_offsets, interpolate_alignments,
                                     keyframe_alignments, object_poses, pose_rows,
                                     rows_to_poses)
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import SourceFrames, composite_chunks
from shapegen_jax.generation.clearance import approach_window
from shapegen_jax.generation.planning import grasp_shift_of, plan_episode
from shapegen_jax.generation.shards import episode_count
from shapegen_jax.generation.source import write_source_zarr
from shapegen_jax.generation.substitution import Substitution, attach_anchor, mapped_point_sets
from shapegen_jax.geometry import se3
from shapegen_jax.geometry.raycast import ObjectRenderer
from shapegen_jax.policy.dataset import zarr_table_margin
from shapegen_jax.runs import generate, import_demo
from shapegen_jax.runs.make_demo import make_demos
from shapegen_jax.runs.policy_setup import _generated_current, data_key
from shapegen_jax.runs.workspace import Workspace, quick_config
from shapegen_jax.world import predicates
from shapegen_jax.world.replay import replay_demo, shape_of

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


# ---------------------------------------------------------------- hand-made source demo



def look_at(eye, target):
    """Camera -> base, OpenCV axes (z forward, y down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z], 1)
    out[:3, 3] = eye
    return out


def translation(xyz):
    out = np.eye(4)
    out[:3, 3] = xyz
    return out


def make_hand_demo(path, length=6):
    """A mug on a table, a box-shaped "arm" that descends onto its rim and lifts it.
    Depth by ray casting (ObjectRenderer), written with write_demo."""
    from shapegen_jax.demo import CameraMeta, write_demo
    from shapegen_jax.shapes.procedural import make_shape

    width, height = 212, 120
    k = np.array([[106.8, 0.0, 105.9], [0.0, 106.8, 59.8], [0.0, 0.0, 1.0]])
    c2b = look_at([0.95, 0.0, 0.5], [0.48, 0.0, 0.05])
    b2c = np.linalg.inv(c2b)
    camera = CameraMeta(intrinsics=k, width=width, height=height, depth_scale=0.001,
                        T_c2b=c2b, fps=10)
    shape = make_shape("mug", 0)
    mug = shape.mesh
    grasp = shape.keypoints["rim_grasp"]
    table = trimesh.creation.box(extents=[1.2, 1.2, 0.03])
    table.apply_translation([0.5, 0.0, -0.015])
    arm = trimesh.creation.box(extents=[0.03, 0.03, 0.2])
    arm.apply_translation([0.0, 0.0, 0.11])  # bottom 1 cm above the EE point
    renderers = [ObjectRenderer(m, k, width, height) for m in (table, mug, arm)]
    down = np.diag([1.0, -1.0, -1.0])  # EE z pointing down
    mug_poses, actions, depth, masks = [], [], [], []
    for t in range(length):
        lift = max(0, t - 2)
        mug_base = translation([0.5 + 0.02 * lift, 0.0, 0.03 * lift])
        ee = np.eye(4)
        ee[:3, :3] = down
        ee[:3, 3] = mug_base[:3, :3] @ grasp + mug_base[:3, 3] + [0, 0, 0.02 * max(0, 2 - t)]
        arm_pose = translation(ee[:3, 3])
        layers = [renderers[0].render(b2c), renderers[1].render(b2c @ mug_base),
                  renderers[2].render(b2c @ arm_pose)]
        stack = np.stack(layers)
        depth.append(np.where(np.isfinite(stack.min(0)), stack.min(0), 0.0))
        masks.append((np.argmin(stack, 0) == 1) & np.isfinite(layers[1]))
        mug_poses.append(b2c @ mug_base)
        actions.append(ee)
    empty = renderers[0].render(b2c)
    annotation = {"objects": {"mug": {
        "category": "mug", "gripped": True, "gripper_keypoint": grasp.tolist(),
        "functionals": [
            {"tstamp": 0, "keypoints": {"mode": "simple", "points": [[0.0, 0.0, 0.0]]}},
            {"tstamp": length - 2, "keypoints": {"mode": "simple", "points": [
                shape.keypoints["handle_inner_upper"].tolist()]}}]}},
        "other_foreground_objects": []}
    write_demo(path, camera, np.stack(depth), {"mug": np.stack(masks)},
               {"mug": ("mug", mug, np.stack(mug_poses))}, np.stack(actions),
               np.full(length, 0.05), np.where(np.isfinite(empty), empty, 0.0), annotation,
               task="hang_mug")
    return shape


@pytest.fixture(scope="module")
def hand_demo(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "hand_demo"
    shape = make_hand_demo(path)
    return load_demo(path), shape


def identity_substitution(demo, mesh=None, shift=np.zeros(3), factor=1.0):
    """S_a itself (optionally shifted in its frame or scaled), with exact keypoints."""
    annotation = demo.annotation.objects["mug"]
    mesh = (mesh or demo.objects["mug"].mesh).copy()
    mesh.apply_scale(factor)
    mesh.apply_translation(shift)
    return Substitution(object_name="mug", shape_name="self", mesh=mesh,
                        functional_points=tuple(f.points * factor + shift
                                                for f in annotation.functionals),
                        gripper_keypoint=annotation.gripper_keypoint * factor + shift,
                        scale=factor, scale_factor=factor)


def composite_all(demo, sub, plan, config):
    frames = SourceFrames(demo, "mug")
    renderer = ObjectRenderer(sub.mesh, demo.camera.intrinsics, demo.camera.width,
                              demo.camera.height)
    chunks = list(composite_chunks(frames, [(renderer, plan.poses)], plan.offsets, config))
    return (np.concatenate([c[1] for c in chunks]), np.concatenate([c[2] for c in chunks]),
            np.concatenate([c[3] for c in chunks]))


@pytest.mark.parametrize("shift", [np.zeros(3), np.array([0.01, -0.02, 0.005])])
def test_self_substitution_reproduces_source_within_2mm(hand_demo, shift):
    demo, _ = hand_demo
    config = GenerationConfig(chunk_frames=4)
    sub = identity_substitution(demo, shift=shift)
    plan = plan_episode(demo, sub)
    # Actions: unchanged (the gripper offset is zero).
    np.testing.assert_allclose(plan.offsets, 0.0, atol=1e-5)
    np.testing.assert_allclose(plan.actions, demo.actions, atol=1e-5)
    composite, points, keep = composite_all(demo, sub, plan, config)
    source = np.stack([demo.depth(t) for t in range(demo.num_frames)])
    source = np.where(source > 0, source, np.inf)
    both = np.isfinite(source) & np.isfinite(composite)
    assert np.array_equal(np.isfinite(source), np.isfinite(composite))
    error = np.abs(source[both] - composite[both])
    assert np.mean(error < 0.002) > 0.998, np.sort(error)[-20:]
    # The same holds for the back-projected base-frame points, pixel by pixel.
    k = demo.camera.intrinsics
    v, u = np.mgrid[:demo.camera.height, :demo.camera.width]
    z = np.where(np.isfinite(source), source, 0.0)
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], -1)
    base = cam.reshape(len(z), -1, 3) @ demo.camera.T_c2b[:3, :3].T + demo.camera.T_c2b[:3, 3]
    distance = np.linalg.norm(base - points, axis=-1)[keep]
    assert np.mean(distance < 0.002) > 0.998


def test_gripper_correction_moves_the_arm_pixels(hand_demo):
    demo, _ = hand_demo
    config = GenerationConfig(chunk_frames=4)
    sub = identity_substitution(demo, factor=1.25)  # bigger mug: the rim point moves out
    plan = plan_episode(demo, sub)
    assert np.linalg.norm(plan.offsets, axis=1).min() > 0.003
    np.testing.assert_allclose(plan.actions[:, :3, 3] - demo.actions[:, :3, 3],
                               plan.offsets @ demo.camera.T_c2b[:3, :3].T, atol=1e-5)
    nogac = plan_episode(demo, sub, GenerationConfig(nogac=True))
    np.testing.assert_allclose(nogac.actions, demo.actions, atol=1e-5)
    np.testing.assert_array_equal(nogac.pushes, 0.0)
    # The approach clearance only adds its pushes to the paper's offsets.
    paper = plan_episode(demo, sub, GenerationConfig(approach_clearance=0.0))
    np.testing.assert_array_equal(paper.pushes, 0.0)
    np.testing.assert_allclose(plan.offsets - plan.pushes, paper.offsets, atol=1e-6)
    # The arm's 3D points move by the offset: compare the centroid of the arm above the
    # mug in the source and the composite, frame 0.
    composite, points, keep = composite_all(demo, sub, plan, config)
    t = 0
    frames = SourceFrames(demo, "mug")
    _, _, src_points, src_keep = next(composite_chunks(
        frames, [], np.zeros((demo.num_frames, 3)), config))
    high = lambda p, k: p[k & (p[:, 2] > 0.15)]  # the arm: above the (scaled) mug
    moved = high(points[t], keep[t]).mean(0) - high(src_points[t], src_keep[t]).mean(0)
    expected = demo.camera.T_c2b[:3, :3] @ plan.offsets[t]
    np.testing.assert_allclose(moved, expected, atol=0.003)


def test_grasp_shift_moves_the_hand_about_the_held_object(hand_demo):
    """A shifted grasp moves the hand along the approach axis at the grasp, and with the
    object's rotation after it, while the object's path stays the task's."""
    demo = copy.copy(hand_demo[0])
    # The fingers close over frames 1-3, and the lifted mug turns about its x axis.
    demo.gripper = np.array([0.05, 0.05, 0.04, 0.03, 0.03, 0.03])
    turns = np.tile(np.eye(4), (demo.num_frames, 1, 1))
    turns[:, :3, :3] = se3.rotation_about_axis(
        np.array([1.0, 0.0, 0.0]), 0.2 * np.maximum(0, np.arange(demo.num_frames) - 2))
    held = demo.objects["mug"]
    demo.objects = {**demo.objects, "mug": dataclasses.replace(held, poses=held.poses @ turns)}
    sub = identity_substitution(demo, factor=1.25)
    config = GenerationConfig(approach_clearance=0.0)
    plain = plan_episode(demo, sub, config)
    shifted = plan_episode(demo, sub, config, grasp_shift=0.01)
    assert plain.grasp_shift == 0.0 and shifted.grasp_shift == 0.01
    np.testing.assert_array_equal(shifted.poses, plain.poses)
    frame = approach_window(demo.gripper, demo.objects["mug"].poses)
    assert frame == 1
    moved = shifted.actions[:, :3, 3] - plain.actions[:, :3, 3]
    np.testing.assert_allclose(moved[frame], 0.01 * demo.actions[frame][:3, 2], atol=1e-5)
    c2b = demo.camera.T_c2b[:3, :3]
    turned = plain.poses[:, :3, :3] @ plain.poses[frame, :3, :3].T  # [L, 3, 3] camera frame
    expected = 0.01 * np.einsum("ij,fjk,k->fi", c2b, turned, c2b.T @ demo.actions[frame][:3, 2])
    np.testing.assert_allclose(moved, expected, atol=1e-5)
    assert np.ptp(moved, axis=0).max() > 1e-3  # the hand demo turns the mug after the grasp
    with pytest.raises(ConfigError, match="grasp_shift.*correction"):
        plan_episode(demo, sub, GenerationConfig(nogac=True), grasp_shift=0.01)


def test_grasp_shift_draws_per_episode(hand_demo):
    demo = hand_demo[0]
    other = copy.copy(demo)
    other.actions = demo.actions @ se3.translation(np.array([0.0, 0.0, 0.01]))
    config = GenerationConfig(grasp_shift=(-0.005, 0.025), seed=3)
    draws = [grasp_shift_of(config, demo, k) for k in range(40)]
    assert draws == [grasp_shift_of(config, demo, k) for k in range(40)]
    assert min(draws) >= -0.005 and max(draws) <= 0.025 and len(set(draws)) == 40
    assert grasp_shift_of(dataclasses.replace(config, seed=4), demo, 0) != draws[0]
    assert grasp_shift_of(config, other, 0) != draws[0]  # another demo draws apart
    assert grasp_shift_of(GenerationConfig(), demo, 7) == 0.0
    assert grasp_shift_of(GenerationConfig(grasp_shift=(0.01, 0.01)), demo, 7) == 0.01
    with pytest.raises(ConfigError, match="grasp_shift.*lo <= hi"):
        GenerationConfig(grasp_shift=(0.02, 0.01))
    with pytest.raises(ConfigError, match="grasp_shift.*nogac"):
        GenerationConfig(nogac=True, grasp_shift=(0.0, 0.01))


def test_nofwa_keeps_identity_alignments(hand_demo):
    demo, _ = hand_demo
    sub = identity_substitution(demo, shift=np.array([0.02, 0.0, 0.0]))
    plan = plan_episode(demo, sub, GenerationConfig(nofwa=True))
    np.testing.assert_allclose(plan.alignments, np.tile(np.eye(4), (demo.num_frames, 1, 1)),
                               atol=1e-6)
    np.testing.assert_allclose(plan.poses, demo.objects["mug"].poses, atol=1e-5)
    fwa = plan_episode(demo, sub)
    np.testing.assert_allclose(fwa.alignments[:, :3, 3], -0.02 * np.eye(3)[0][None].repeat(
        demo.num_frames, 0), atol=1e-6)


def test_generate_quick_end_to_end(tmp_path, quick_workspace):
    """experiments/generate.py --quick with no other flags: builds a tiny library and the
    built-in demo itself, writes a DP3-readable zarr, metrics and a figure."""
    script = Path(__file__).resolve().parents[1] / "experiments" / "generate.py"
    out, out_dir = tmp_path / "q.zarr", tmp_path / "results"
    result = subprocess.run([sys.executable, str(script), "--quick", "--out", str(out),
                             "--out_dir", str(out_dir)], cwd=quick_workspace,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics["episodes"] == 4  # 2 library shapes x 2 quick scales
    root = zarr.open(str(out), mode="r")
    ends = root["meta/episode_ends"][:]
    assert len(ends) == 4 and ends[-1] == root["data/point_cloud"].shape[0]
    assert root["data/point_cloud"].shape[1:] == (1024, 3)
    assert [e["scale"] for e in root.attrs["episodes"]] == [0.8, 1.2, 0.8, 1.2]
    # Every episode records W_a0's last losses (the viewer shows them).
    assert all(set(e["plug_losses"]) == {"sdf", "pw", "pp", "cov"}
               for e in root.attrs["episodes"])
    assert (out_dir / "generated.png").is_file() and (out_dir / "generated.gif").is_file()
    # A missing demo given by path is one line on stderr, exit 1.
    bad = subprocess.run([sys.executable, str(script), "--demo", str(tmp_path / "nope")],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1 and "MissingInputError" in bad.stderr.strip().splitlines()[-1]


def test_generate_on_an_imported_demo(tmp_path, quick_workspace):
    """The built-in demo exported in the lab layout and brought back by import_demo's
    round trip is a demo generate.py runs on, with the tiny library the test above left
    in the workspace."""
    workspace = Workspace(str(quick_workspace), quick=True)
    imported = tmp_path / "imported_hang_mug_0"
    metrics = import_demo.run(import_demo.ImportDemoConfig(
        roundtrip=("hang_mug",), roundtrip_settings=("exact",), out=str(imported),
        out_dir=str(tmp_path / "import")), workspace, progress=False)
    assert metrics["imports"]["hang_mug_0"]["exact"]["roundtrip"]["action_error_mm_max"] < 1.0
    config = quick_config(generate.GenerateConfig(demo=str(imported), out=str(tmp_path / "q.zarr"),
                                                  out_dir=str(tmp_path / "results"),
                                                  figure=False), generate.QUICK)
    metrics = generate.run(config, workspace)
    assert metrics["episodes"] == 4 and metrics["demo"] == str(imported)
    out = tmp_path / "q.zarr"
    assert len(zarr.open(str(out), mode="r")["meta/episode_ends"][:]) == 4
    # The zarr records the code that made it; the policy tables take it as current only
    # while that code is today's.
    assert generate.recorded_generation_code(out) == generate.generation_code()
    assert _generated_current(out, config)
    zarr.open_group(str(out), mode="a").attrs["generation_code"] = "older code"
    assert not _generated_current(out, config)
    # Episodes of today's code appended to those of older code: the zarr is of no one code.
    # They are appended with their grasps shifted, which each episode's metadata records.
    generate.run(dataclasses.replace(config, append=True, grasp_shift=(0.004, 0.008)),
                 workspace)
    assert episode_count(out) == 8 and generate.recorded_generation_code(out) == "mixed"
    shifts = [e["grasp_shift_m"] for e in zarr.open(str(out), mode="r").attrs["episodes"]]
    assert shifts[:4] == [0.0] * 4 and all(0.004 <= s <= 0.008 for s in shifts[4:])
    assert len(set(shifts[4:])) == 4
    # The replay filter needs the world the demo was recorded in, which an import lacks.
    with pytest.raises(ConfigError, match="imported_hang_mug_0/world.json is missing"):
        generate.run(dataclasses.replace(config, replay_filter=True,
                                         out=str(tmp_path / "f.zarr")), workspace)
    assert not (tmp_path / "f.zarr.parts").exists()


def test_generate_with_the_replay_filter(tmp_path, quick_workspace):
    """--replay_filter on the built-in demo: every planned episode is judged; the zarr
    holds the ones that succeed (each with its verdict), and metrics list the others."""
    workspace = Workspace(str(quick_workspace), quick=True)
    config = quick_config(generate.GenerateConfig(out=str(tmp_path / "f.zarr"),
                                                  out_dir=str(tmp_path / "results"),
                                                  replay_filter=True), generate.QUICK)
    metrics = generate.run(config, workspace, progress=False)
    verdicts = [e["verdict"] for e in metrics["per_episode"]]
    kept = [v["success"] for v in verdicts]
    assert len(verdicts) == 4 and metrics["episodes"] == sum(kept)
    assert metrics["episodes_rejected"] == 4 - sum(kept) == len(metrics["rejected"])
    assert all(r["reason"] in predicates.REASONS for r in metrics["rejected"])
    assert episode_count(tmp_path / "f.zarr") == sum(kept)
    if sum(kept):
        episodes = zarr.open(str(tmp_path / "f.zarr"), mode="r").attrs["episodes"]
        assert all(e["verdict"]["success"] for e in episodes)


# ---------------------------------------------------------------- pour_water's anchor


@pytest.fixture(scope="module")
def pour_demo(tmp_path_factory):
    root = tmp_path_factory.mktemp("pour")
    return load_demo(make_demos("pour_water", Workspace(str(root), quick=True),
                                progress=False)[0])


def exact_substitution(demo, name, factor, anchored_by=None):
    """demo object `name` itself scaled by factor, its keypoints mapped exactly."""
    mesh = demo.objects[name].mesh.copy()
    mesh.apply_scale(factor)
    sets = [s * factor for s in mapped_point_sets(demo, name, anchored_by)]
    count = len(demo.annotation.objects[name].functionals)
    grip = demo.annotation.objects[name].gripper_keypoint
    return Substitution(object_name=name, shape_name=f"{name}x{factor}", mesh=mesh,
                        functional_points=tuple(sets[:count]),
                        gripper_keypoint=None if grip is None or anchored_by else sets[count][0],
                        scale=factor, scale_factor=factor,
                        anchor_points=tuple(sets[count:]) if anchored_by else ())


def test_substituted_anchor_moves_the_spout_with_the_rim(pour_demo):
    """A 1.3x static mug stands where the source one stood (bottom centre aligned) and
    its rim is higher: T^ carries the spout so that its offset from the substituted rim
    is the source's offset from the source rim."""
    demo = pour_demo
    kettle = exact_substitution(demo, "kettle", 1.0)
    mug = exact_substitution(demo, "static_mug", 1.3, anchored_by="kettle")
    plan = plan_episode(demo, attach_anchor(demo, kettle, mug))
    source = demo.objects["static_mug"].poses
    bottom = demo.annotation.objects["static_mug"].functionals[0].points[0]
    np.testing.assert_allclose(_apply(plan.anchor_poses, bottom * 1.3),
                               _apply(source, bottom), atol=1e-5)
    functional = demo.annotation.objects["kettle"].functionals[-1]
    t = functional.tstamp
    rim_source = _apply(source[t], functional.anchor_points).mean(0)
    rim_new = _apply(plan.anchor_poses[t], functional.anchor_points * 1.3).mean(0)
    assert np.linalg.norm(rim_new - rim_source) > 0.01  # the taller mug's rim is higher
    spout = functional.points.mean(0)
    np.testing.assert_allclose(_apply(plan.poses[t], spout) - rim_new,
                               _apply(demo.objects["kettle"].poses[t], spout) - rim_source,
                               atol=1e-5)
    # Not substituted, the anchor stays: with S_j = S_a, T^ is the identity.
    plain = plan_episode(demo, kettle)
    assert plain.anchor_poses is None
    np.testing.assert_allclose(plain.anchors, np.tile(np.eye(4), (demo.num_frames, 1, 1)),
                               atol=1e-5)
    # nofwa: no alignment of either object.
    nofwa = plan_episode(demo, attach_anchor(demo, kettle, mug),
                         GenerationConfig(nofwa=True))
    np.testing.assert_allclose(nofwa.anchor_poses, source, atol=1e-5)
    assert [m for m, _ in plan.objects(attach_anchor(demo, kettle, mug))] == [kettle.mesh,
                                                                              mug.mesh]


def test_replay_filter_judges_planned_episodes_in_the_recorded_world(pour_demo, tmp_path):
    """The filter replays a plan in the demo's world: the source kettle, planned onto
    itself, succeeds as the demo does, also with the static mug substituted by itself
    (at its planned pose); the arm moved 4 cm sideways fails, with a reason."""
    demo = pour_demo
    world = json.loads((Path(demo.root) / "world.json").read_text())
    shapes = {f"{name}x1.0": shape_of(o["category"], o["seed"])
              for name, o in world["objects"].items()}
    judge = ReplayFilter.for_demo(demo, "kettle", shapes)
    kettle = exact_substitution(demo, "kettle", 1.0)
    plan = plan_episode(demo, kettle)
    assert replay_demo(demo.root).success
    assert judge(kettle, plan)["success"]
    mug = exact_substitution(demo, "static_mug", 1.0, anchored_by="kettle")
    both = attach_anchor(demo, kettle, mug)
    assert judge(both, plan_episode(demo, both))["success"]
    moved = plan.actions.copy()
    moved[:, 1, 3] += 0.04
    verdict = judge(kettle, dataclasses.replace(plan, actions=moved))
    assert not verdict["success"] and verdict["reason"] in predicates.REASONS
    assert verdict["message"]
    # What it cannot judge is one clear error: a demo not recorded in the world, a
    # library shape made from a mesh file.
    bare = tmp_path / "bare"
    bare.mkdir()
    with pytest.raises(ConfigError, match="bare/world.json is missing"):
        ReplayFilter.for_demo(dataclasses.replace(demo, root=bare), "kettle", shapes)
    with pytest.raises(ConfigError, match="grips 'kettle', but this run substitutes"):
        ReplayFilter.for_demo(demo, "static_mug", shapes)
    scan = type("Record", (), {"name": "scan", "source": "/data/scan.obj"})
    with pytest.raises(ConfigError, match="'scan' comes from /data/scan.obj"):
        library_shapes(type("Library", (), {"records": [scan]}))


def test_source_frames_remove_every_substituted_object(pour_demo):
    demo = pour_demo
    both = SourceFrames(demo, ["kettle", "static_mug"])
    one = SourceFrames(demo, "kettle")
    t = 0
    mug = demo.mask("static_mug", t)
    assert mug.any() and both.remove[t][mug].all() and not one.remove[t][mug].any()
    assert one.keep[t][mug].all() and not both.keep[t].any()


def _apply(transform, points):
    """transform [..., 4, 4] on one point [3] -> [..., 3], or [4, 4] on points [P, 3]."""
    points = np.asarray(points)
    if points.ndim == 1:
        return np.einsum("...ij,j->...i", transform[..., :3, :3], points) + transform[..., :3, 3]
    return points @ transform[:3, :3].T + transform[:3, 3]


def test_source_demos_as_a_zarr(pour_demo, tmp_path):
    """The source demo written as an episode: its recorded actions as pose rows, its
    clouds cropped to the workspace and sampled like generated frames."""
    config = GenerationConfig(num_points=128)
    path = write_source_zarr([pour_demo], tmp_path / "source.zarr", config)
    root = zarr.open(str(path), mode="r")
    assert root["meta/episode_ends"][:].tolist() == [pour_demo.num_frames]
    np.testing.assert_allclose(root["data/state"][:], pose_rows(pour_demo.actions,
                                                               pour_demo.gripper))
    clouds = root["data/point_cloud"][:]
    lo, hi = np.array(config.workspace[0::2]), np.array(config.workspace[1::2])
    assert clouds.shape == (pour_demo.num_frames, 128, 3)
    assert np.all((clouds >= lo - 1e-6) & (clouds <= hi + 1e-6))
    assert root.attrs["episodes"][0]["source"] is True


def test_table_margin_crops_the_table(pour_demo, tmp_path):
    """table_margin drops the table top's points before sampling (the workspace floor is
    raised), so every sampled point stands above it; 0 keeps them."""
    kept = write_source_zarr([pour_demo], tmp_path / "kept.zarr", GenerationConfig(num_points=64))
    cropped = write_source_zarr([pour_demo], tmp_path / "cropped.zarr",
                                GenerationConfig(num_points=64, table_margin=0.005))
    low = zarr.open(str(kept), mode="r")["data/point_cloud"][:][..., 2]
    high = zarr.open(str(cropped), mode="r")["data/point_cloud"][:][..., 2]
    assert np.mean(low < 0.005) > 0.3 and np.all(high > 0.005 - 1e-6)
    # The zarr records its crop, so a policy's rollouts sample their frames the same way.
    assert zarr_table_margin(kept) == 0.0 and zarr_table_margin(cropped) == 0.005
    assert stored_generation({"stored_points": 64, "table_margin": zarr_table_margin(
        cropped)}) == GenerationConfig(num_points=64, table_margin=0.005)
    # Same states and actions, other clouds: other training data (policies are retrained).
    assert data_key([kept]) != data_key([cropped])
