"""The synthetic tabletop world: camera, ray-cast depth and masks, the scripted expert's
grasps, hang, serve and pour geometry, and demo folders that load_demo accepts."""

import numpy as np
import pytest
import trimesh

from shapegen_jax.demo import load_demo
from shapegen_jax.geometry import transforms as T
from shapegen_jax.runs.make_demo import QUICK, MakeDemoConfig, run
from shapegen_jax.shapes import procedural
from shapegen_jax.world import expert as E
from shapegen_jax.world import scene as W
from shapegen_jax.world.recording import load_world
from shapegen_jax.world.render import World


@pytest.fixture(scope="module")
def mug():
    return procedural.make_shape("mug", 0)


@pytest.fixture(scope="module")
def kettle():
    return procedural.make_shape("kettle", 6)     # side handle (the default source)


@pytest.fixture(scope="module")
def static_mug():
    return procedural.make_shape("mug", 1)


def test_camera_projects_base_points_to_expected_pixels():
    camera = W.make_camera()
    k = camera.intrinsics
    # The look-at target lies on the optical axis: it projects to the principal point.
    uv, z = camera.project(np.array([[0.45, 0.0, 0.12]]))
    np.testing.assert_allclose(uv[0], [k[0, 2], k[1, 2]], atol=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm([0.5, 0.0, 0.43]))
    # A point 0.1 m right and 0.05 m down of the axis at 0.5 m depth.
    p_b = T.apply(camera.T_c2b, np.array([[0.1, 0.05, 0.5]]))
    uv, z = camera.project(p_b)
    np.testing.assert_allclose(uv[0], [k[0, 0] * 0.2 + k[0, 2], k[1, 1] * 0.1 + k[1, 2]],
                               atol=1e-9)
    # Camera: about 40° down, in front of the table, looking back toward -x; OpenCV axes.
    forward = camera.T_c2b[:3, 2]
    assert forward[0] < 0 and 35 < np.degrees(np.arcsin(-forward[2])) < 50
    assert camera.T_c2b[2, 1] < 0                         # image y points down in the world
    np.testing.assert_allclose(camera.T_c2b[:3, :3] @ camera.T_c2b[:3, :3].T, np.eye(3),
                               atol=1e-12)


def test_depth_of_a_box_at_known_distance():
    camera = W.make_camera(106, 60)
    world = World(camera, W.Layout())
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    pose_c = T.pose(np.eye(3), [0.0, 0.0, 0.5])           # box centre 0.5 m ahead
    frame = world.render({"box": (box, pose_c)}, props=False, frame="camera")
    k = camera.intrinsics
    uv, _ = camera.project(T.apply(camera.T_c2b, np.array([[0.0, 0.0, 0.45]])))
    u, v = np.round(uv[0]).astype(int)
    assert frame.depth[v, u] == pytest.approx(0.45, abs=1e-5)
    # The front face spans ±0.05 m at 0.45 m: its pixels, and only those, read 0.45.
    hit = frame.depth > 0
    cols = np.nonzero(hit.any(0))[0]
    assert cols.min() == pytest.approx(k[0, 2] - k[0, 0] * 0.05 / 0.45, abs=1.0)
    assert cols.max() == pytest.approx(k[0, 2] + k[0, 0] * 0.05 / 0.45, abs=1.0)
    np.testing.assert_allclose(frame.depth[hit], 0.45, atol=1e-5)
    assert frame.mask("box").sum() == hit.sum()


def test_masks_cover_the_object_and_match_a_full_image_cast(mug):
    camera = W.make_camera(212, 120)
    episode = E.run_expert("hang_mug", mug, np.random.default_rng(0), time_scale=0.2)
    world = World(camera, episode.layout)
    t = episode.events["lift"]
    objects = {"mug": (mug.mesh, episode.object_poses["mug"][t])}
    frame = world.render(objects, episode.actions[t], episode.gripper[t])
    alone = world.render(objects, props=False)
    mask = frame.mask("mug")
    assert mask.sum() > 50 and frame.mask("robot").sum() > 50
    # The mask is the object's own pixels minus what the robot or a prop occludes.
    assert not (mask & (alone.depth == 0)).any()
    np.testing.assert_allclose(frame.depth[mask], alone.depth[mask], atol=1e-6)
    # The mug's centre projects into its mask's bounding box.
    centre = T.apply(episode.object_poses["mug"][t], mug.mesh.bounds.mean(0)[None])
    uv, _ = camera.project(centre)
    u, v = uv[0]
    rows, cols = np.nonzero(mask)
    assert rows.min() <= v <= rows.max() and cols.min() <= u <= cols.max()
    # The region-of-interest casts give the same image as a cast of every pixel.
    scene = world._object_scene(mug.mesh)
    full, _ = world._cast(scene, episode.object_poses["mug"][t])
    full = np.where(np.isfinite(full), full, 0.0).reshape(alone.depth.shape)
    np.testing.assert_allclose(alone.depth, full, atol=1e-6)
    # Empty workspace: table and rack only, and the empty depth is the props' depth.
    empty = world.empty_depth()
    assert (empty > 0).mean() > 0.5
    np.testing.assert_array_equal(empty[~frame.mask("robot") & ~mask],
                                  frame.depth[~frame.mask("robot") & ~mask])


def _finger_samples(ee_in_obj: np.ndarray, width: float) -> np.ndarray:
    """Points filling both finger boxes, in the frame ee_in_obj maps into. [N, 3]."""
    grid = np.stack(np.meshgrid(*[np.linspace(-0.5, 0.5, 7)] * 3, indexing="ij"), -1)
    grid = grid.reshape(-1, 3)
    return np.concatenate([T.apply(b.pose, grid * b.size)
                           for b in W.finger_boxes(ee_in_obj, width)])


def test_rim_grasp_puts_the_wall_between_the_fingertips(mug):
    grasp, open_width, closed = E.mug_rim_grasp(mug)
    assert mug.metadata["wall_thickness"] <= closed < open_width <= W.MAX_WIDTH
    tcp, y = grasp[:3, 3], grasp[:3, 1]
    assert mug.sdf(tcp[None])[0] < 0.0                     # the TCP is inside the wall
    for side in (1.0, -1.0):
        assert mug.sdf((tcp + side * (0.5 * closed + 1e-3) * y)[None])[0] > 0.0
    # The rim top lies between the pads, and the fingertips reach past it.
    rim_ee = T.apply(T.invert(grasp), mug.keypoints["rim_grasp"][None])[0]
    assert abs(rim_ee[1]) < 0.5 * closed and rim_ee[2] < W.FINGER_TIP_REACH
    # Open fingers do not touch the mug; closed ones touch it but do not sink in > 0.5 mm.
    assert mug.sdf(_finger_samples(grasp, open_width)).min() > 0.0
    assert -5e-4 < mug.sdf(_finger_samples(grasp, closed)).min() < 5e-4


@pytest.mark.parametrize("seed", [0, 6])          # top and side handle
def test_kettle_handle_grasp(seed, kettle):
    shape = kettle if seed == 6 else procedural.make_shape("kettle", seed)
    grasp, open_width, closed = E.kettle_handle_grasp(shape)
    assert 0.0 < closed < open_width
    assert shape.sdf(_finger_samples(grasp, open_width)).min() > 0.0
    assert -5e-4 < shape.sdf(_finger_samples(grasp, closed)).min() < 5e-4
    grip = T.apply(T.invert(grasp), shape.keypoints["handle_grasp"][None])[0]
    assert abs(grip[1]) <= 0.5 * closed + 1e-3


def _inside_polygon(point: np.ndarray, polygon: np.ndarray) -> bool:
    """Even-odd test of a 2D point [2] against a closed polygon [M, 2]."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    crosses = (a[:, 1] > point[1]) != (b[:, 1] > point[1])
    x_at = a[:, 0] + (point[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(
        crosses, b[:, 1] - a[:, 1], 1.0)
    return bool(np.sum(crosses & (x_at > point[0])) % 2)


@pytest.mark.parametrize("task", ["hang_mug", "hang_mug_hard"])
def test_peg_threads_the_handle_after_the_hang(task, mug):
    episode = E.run_expert(task, mug, np.random.default_rng(3), time_scale=0.3)
    rack = episode.layout.rack
    final = episode.object_poses["mug"][-1]
    to_mug = T.invert(final)
    root, tip = T.apply(to_mug, np.stack([rack.peg_root, rack.peg_tip]))
    # The peg crosses the handle plane y = 0 inside the handle loop.
    s = root[1] / (root[1] - tip[1])
    assert 0.0 < s < 1.0
    crossing = root + s * (tip - root)
    loop = np.asarray(mug.metadata["handle_loop"])
    assert _inside_polygon(crossing[[0, 2]], loop[:, [0, 2]])
    # ... without touching the mug: the peg axis stays a radius + clearance away.
    axis = root + np.linspace(0.0, 1.0, 400)[:, None] * (tip - root)
    assert mug.sdf(axis).min() > rack.peg_radius + 0.5 * E.HANG_CLEARANCE
    # Released after the hang; the mug stays there while the gripper retreats.
    assert episode.events["attach"] < episode.events["hang"] < episode.events["detach"]
    after = episode.object_poses["mug"][episode.events["detach"]:]
    np.testing.assert_allclose(after, np.broadcast_to(final, after.shape))
    assert episode.gripper[-1] > episode.gripper[episode.events["hang"]]
    if task == "hang_mug_hard":
        start, hang = episode.object_poses["mug"][0], final
        angle = np.arccos(np.clip((np.trace(start[:3, :3].T @ hang[:3, :3]) - 1) / 2, -1, 1))
        assert np.degrees(angle) > 90.0


@pytest.mark.parametrize("task", E.TASKS)
def test_expert_trajectories_are_smooth_and_collision_free(task, mug, kettle, static_mug):
    shape = mug if E.TASK_CATEGORY[task] == "mug" else kettle
    episode = E.run_expert(task, shape, np.random.default_rng(1), static_mug=static_mug)
    assert 150 <= episode.num_frames <= 300
    # Rigid attachment: the object keeps the grasp relative to the EE while held.
    ev = episode.events
    held = episode.object_poses[episode.gripped][ev["attach"]:ev["detach"]]
    rel = T.invert(held) @ episode.actions[ev["attach"]:ev["detach"]]
    np.testing.assert_allclose(rel, np.broadcast_to(episode.grasp, rel.shape), atol=1e-9)
    # Smooth: no EE jump above 3 cm per frame (10 fps).
    steps = np.linalg.norm(np.diff(episode.actions[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.03
    verts = shape.mesh.vertices[::10]
    worst = np.inf
    for t in range(0, episode.num_frames, 3):
        points = T.apply(episode.object_poses[episode.gripped][t], verts)
        worst = min(worst, min(d.min() for d in episode.layout.signed_distance(points).values()))
        if task == "pour_water":
            local = T.apply(T.invert(episode.object_poses[E.STATIC_MUG][t]), points)
            worst = min(worst, static_mug.sdf(local).min())
    assert worst > -2e-3
    if task == "serve_kettle":
        final = episode.object_poses["kettle"][-1]
        block = episode.layout.block
        assert final[2, 3] == pytest.approx(block.top_height)
        assert block.top_contains(T.apply(final, np.zeros((1, 3)))[:, :2], margin=0.02).all()
        assert final[2, 2] > np.cos(np.radians(1.0))                  # upright
    if task == "pour_water":
        deepest = episode.object_poses["kettle"][ev["tilt_deepest"]]
        orifice = T.apply(deepest, kettle.metadata["spout_orifice_center"][None])[0]
        rim = T.apply(episode.object_poses[E.STATIC_MUG][0],
                      static_mug.metadata["rim_center"][None])[0]
        assert np.linalg.norm(orifice[:2] - rim[:2]) < 1e-6
        assert orifice[2] > rim[2]
        water = deepest[:3, :3] @ kettle.metadata["spout_orifice_normal"]
        assert water[2] < 0.0                                       # pointing downward


def test_quick_demos_load(quick_workspace):
    # In the shared workspace's demos/quick, where the quick table runs look for them.
    for task in ("hang_mug", "pour_water"):
        config = MakeDemoConfig(task=task, out_dir=str(quick_workspace / "demos" / "quick"),
                                **QUICK)
        metrics = run(config, progress=False)
        demo = load_demo(metrics["demos"][0], library_categories=["mug", "kettle"])
        assert demo.num_frames == metrics["frames"][0] > 10
        assert (demo.camera.width, demo.camera.height) == (QUICK["width"], QUICK["height"])
        gripped = "mug" if task == "hang_mug" else "kettle"
        assert demo.annotation.objects[gripped].gripped
        assert demo.mask(gripped, 0).any()
        world, record = load_world(metrics["demos"][0])
        assert record["task"] == task and record["gripped"] == gripped
        # The world rebuilt from world.json re-renders the recorded frame.
        t = record["events"]["attach"]
        objects = {n: (o.mesh, demo.camera.T_c2b @ o.poses[t]) for n, o in demo.objects.items()}
        frame = world.render(objects, demo.actions[t], float(demo.gripper[t]))
        np.testing.assert_allclose(frame.depth, demo.depth(t), atol=1.5e-3)
    functional = demo.annotation.objects["kettle"].functionals[-1]
    assert functional.anchor_object == E.STATIC_MUG and len(functional.anchor_points) == 4
    assert not demo.annotation.objects[E.STATIC_MUG].gripped
