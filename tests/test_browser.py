"""The browser tools: the annotation draft's edits and undo, the annotation tool and the
viewer, in a real headless Chromium (browser/headless.py). A browser that cannot start
fails these tests with its one-line reason; they never skip."""

import json
from pathlib import Path
import shutil
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import open3d as o3d
from PIL import Image
import pytest

from shapegen_jax.browser.annotate import (TARGET_GRIPPER, TARGET_POINTS, AnnotationTool,
                                           Preview, grasp_frame)
from shapegen_jax.browser.draft import AnnotationDraft
from shapegen_jax.browser import headless as headless_module
from shapegen_jax.browser.headless import BrowserUnavailable, HeadlessBrowser, project
from shapegen_jax.browser.scene import depth_cloud, start_server
from shapegen_jax.browser.view import Viewer, open_episodes
from shapegen_jax.demo import load_demo, load_recording, write_annotation
from shapegen_jax.demo.annotation import read_json
from shapegen_jax.errors import ConfigError, DatasetError, DemoFormatError
from shapegen_jax.evaluation.closed_loop import write_rollouts
from shapegen_jax.generation.writer import EpisodeWriter
from shapegen_jax.geometry import transforms as T
from shapegen_jax.geometry.raycast import raycasting_scene
from shapegen_jax.runs import browser_tools, make_demo
from shapegen_jax.shapes import procedural
from shapegen_jax.world import expert as E
from shapegen_jax.world.recording import DEFAULT_SEEDS
from shapegen_jax.runs.workspace import Workspace

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    workspace = Workspace(root=str(tmp_path_factory.mktemp("browser")), quick=True)
    make_demo.make_demos("hang_mug", workspace, num_demos=1, progress=False)
    return workspace


@pytest.fixture
def demo_dir(workspace, tmp_path):
    """A fresh copy of the built-in quick hang_mug demo (tests write its annotation)."""
    return Path(shutil.copytree(workspace.demo("hang_mug"), tmp_path / "hang_mug_0"))


class Page:
    """One headless browser with one server's page open, for the whole module: a page
    load costs seconds of CPU WebGL, so each test gets the same page with the server's
    GUI and scene emptied (`fresh`), and builds its tool on `server`."""

    def __init__(self):
        self.browser = HeadlessBrowser(width=900, height=640)
        self.server = start_server("127.0.0.1", 0)
        self.browser.open(self.server)
        self.tools = []

    def fresh(self, build, heading: str):
        """build(server) on the emptied page, once the page shows `heading` (text of
        this test's GUI only, such as its demo folder)."""
        for tool in self.tools:
            tool.close()
        self.server.gui.reset()
        self.server.scene.reset()
        self.tools = [build(self.server)]
        assert self.browser.wait_for_text(heading), f"the page never showed {heading!r}"
        return self.tools[0]

    def close(self):
        for tool in self.tools:
            tool.close()
        self.server.stop()
        self.browser.close()


@pytest.fixture(scope="module")
def page():
    page = Page()
    yield page
    page.close()


@pytest.fixture
def tool(demo_dir):
    server = start_server("127.0.0.1", 0)
    tool = AnnotationTool(load_recording(demo_dir), server)
    try:
        yield tool
    finally:
        tool.close()
        server.stop()


def visible_vertex(tool, name, camera, size):
    """(vertex index, its pixel) of a vertex of `name`'s clickable mesh that the camera
    sees face-on (so a click one pixel off still lands on the same face), near the
    middle of the view."""
    mesh = tool.recording.objects[name].mesh
    frame = tool._mesh_frames[name]
    vertices = T.apply(frame, np.asarray(mesh.vertices))
    normals = np.asarray(mesh.vertex_normals) @ frame[:3, :3].T
    position = np.asarray(camera.position)
    rays = vertices - position
    distance = np.linalg.norm(rays, axis=1)
    rays /= distance[:, None]
    to_mesh = T.invert(frame)
    caster = raycasting_scene(mesh.vertices, mesh.faces)
    local = np.concatenate([T.apply(to_mesh, np.repeat(position[None], len(rays), 0)),
                            rays @ to_mesh[:3, :3].T], 1).astype(np.float32)
    hit = caster.cast_rays(o3d.core.Tensor(local))["t_hit"].numpy()
    visible = (np.abs(hit - distance) < 1e-4) & (np.sum(normals * -rays, 1) > 0.7)
    pixels = project(vertices, position, camera.wxyz, camera.fov, *size)
    score = np.where(visible, np.linalg.norm(pixels - np.array(size) / 2, axis=1), np.inf)
    k = int(np.argmin(score))
    assert np.isfinite(score[k]), "no vertex faces the camera"
    return k, pixels[k]


def wait_until(condition, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return False


# ------------------------------------------------------------------------------- draft


def test_draft_round_trip_of_pour_waters_annotation():
    """What the expert annotates for pour_water (two objects, an anchor on the static
    mug, an object without a gripper keypoint) comes back from a draft unchanged
    (hang_mug's: test_draft_round_trip_leaves_the_builtin_annotation_unchanged)."""
    task = "pour_water"
    category = E.TASK_CATEGORY[task]
    shape = procedural.make_shape(category, DEFAULT_SEEDS[category])
    static = procedural.make_shape("mug", 1) if task == "pour_water" else None
    episode = E.run_expert(task, shape, np.random.default_rng(0), static_mug=static,
                           time_scale=0.15)
    data = json.loads(json.dumps(E.annotation_for(episode)))
    assert AnnotationDraft.from_json(data).to_json() == data


def test_draft_round_trip_leaves_the_builtin_annotation_unchanged(demo_dir, tmp_path):
    path = demo_dir / "annotation.json"
    data = read_json(path)
    draft = AnnotationDraft.from_json(data)
    assert draft.to_json() == data
    out = write_annotation(tmp_path / "annotation.json", draft.to_json())
    assert out.read_bytes() == path.read_bytes()


def test_every_draft_edit_is_undone_in_order(demo_dir):
    data = read_json(demo_dir / "annotation.json")
    draft = AnnotationDraft.from_json(data)
    states = [draft.to_json()]
    draft.set_gripper_keypoint("mug", [0.01, 0.02, 0.03])
    states.append(draft.to_json())
    index = draft.add_functional("mug", 5, "rigid")
    states.append(draft.to_json())
    for point in ([0.0, 0.0, 0.1], [0.03, 0.0, 0.1], [0.0, 0.03, 0.1]):
        draft.add_point("mug", index, point)
        states.append(draft.to_json())
    draft.set_mode("mug", index, "simple")
    states.append(draft.to_json())
    draft.move_functional("mug", index, 30)
    states.append(draft.to_json())
    draft.remove_last_point("mug", 0)
    states.append(draft.to_json())
    draft.delete_functional("mug", 1)
    states.append(draft.to_json())
    assert len({json.dumps(s) for s in states}) == len(states)   # each edit changed it
    for expected in reversed(states[:-1]):
        assert draft.undo()
        assert draft.to_json() == expected
    assert not draft.undo()
    assert draft.to_json() == data


def test_draft_keeps_entries_in_frame_order(demo_dir):
    draft = AnnotationDraft.from_json(read_json(demo_dir / "annotation.json"))
    tstamps = [e.tstamp for e in draft.objects["mug"].functionals]
    index = draft.add_functional("mug", tstamps[1] + 1)
    assert index == 2
    assert ([e.tstamp for e in draft.objects["mug"].functionals]
            == sorted(tstamps + [tstamps[1] + 1]))
    with pytest.raises(DemoFormatError, match="mode 'twist' unknown"):
        draft.add_functional("mug", 3, "twist")
    with pytest.raises(DemoFormatError, match="no object 'kettle'"):
        draft.set_gripper_keypoint("kettle", [0, 0, 0])
    draft.add_object("kettle", "kettle")          # a demo object the file did not list
    draft.set_gripper_keypoint("kettle", [0, 0, 0.1])
    assert draft.objects["kettle"].gripped
    draft.undo(), draft.undo()
    assert "kettle" not in draft.objects


def test_a_file_that_is_not_the_schema_is_one_error_naming_the_object():
    with pytest.raises(DemoFormatError, match=r"objects\.mug: cannot be opened .*KeyError"):
        AnnotationDraft.from_json({"objects": {"mug": {"functionals": [{"tstamp": 0}]}}})
    with pytest.raises(DemoFormatError, match=r"objects\.mug: cannot be opened .*3 finite"):
        AnnotationDraft.from_json({"objects": {"mug": {"gripper_keypoint": [[0, 1, np.nan]]}}})


# -------------------------------------------------------------------- annotation tool


def test_a_missing_browser_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(headless_module.shutil, "which", lambda name: None)
    monkeypatch.setattr(headless_module, "DRIVER_PATHS", ())
    with pytest.raises(BrowserUnavailable, match="chromium and chromium-driver not found on "
                       "PATH; run launch/setup.sh"):
        HeadlessBrowser()


def test_depth_cloud_back_projects_through_the_intrinsics_into_the_base_frame():
    K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    depth = np.full((24, 32), 0.5)
    depth[0, 0] = 0.0                                     # no reading: dropped
    camera_to_base = T.pose(T.rot_z(0.3), [0.1, -0.2, 0.7])
    points, colors = depth_cloud(depth, K, camera_to_base, max_points=10_000)
    assert points.shape == (24 * 32 - 1, 3) and colors.dtype == np.uint8
    camera = T.apply(T.invert(camera_to_base), points)
    np.testing.assert_allclose(camera[:, 2], 0.5, atol=1e-6)
    # Pixel (u, v) = (31, 23), the last one, lies at ((u - cx) z / fx, (v - cy) z / fy).
    np.testing.assert_allclose(camera[-1], [15 * 0.5 / 50, 11 * 0.5 / 50, 0.5], atol=1e-6)
    box = (np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 0.0]))
    assert len(depth_cloud(depth, K, camera_to_base, box=box)[0]) == 0   # all above z = 0
    assert len(depth_cloud(depth, K, camera_to_base, max_points=100)[0]) <= 100


def test_grasp_frame_is_the_first_closed_frame():
    assert grasp_frame(np.array([0.08, 0.08, 0.05, 0.01, 0.0102, 0.08])) == 3
    assert grasp_frame(np.full(6, 0.08)) is None


def test_tool_click_places_the_ray_hit_in_the_mesh_file_frame(tool):
    mesh = tool.recording.objects["mug"].mesh
    frame = tool._mesh_frames["mug"]
    # A ray straight down onto the mug's top, through a vertex of its rim.
    top = int(np.argmax(mesh.vertices[:, 2]))
    target = T.apply(frame, mesh.vertices[top][None])[0]
    tool.target_dropdown.value = TARGET_GRIPPER
    point = tool.click("mug", target + [0, 0, 0.3], [0, 0, -1])
    assert np.linalg.norm(point - mesh.vertices[top]) < 1e-4   # file frame = canonical here
    assert tool.draft.objects["mug"].gripper_keypoint == pytest.approx(point.tolist())
    assert tool.click("mug", target + [0, 0, 0.3], [0, 0, 1]) is None   # pointing away
    # The rim is far from the handle the fingers hold.
    assert tool._check_gripper_keypoint() is not None
    tool.undo()
    assert tool._check_gripper_keypoint() is None


def test_tool_entry_points_go_to_the_selected_entry(tool):
    mesh = tool.recording.objects["mug"].mesh
    frame = tool._mesh_frames["mug"]
    tool.player.show(7)
    index = tool.add_entry()
    entry = tool.draft.objects["mug"].functionals[index]
    assert entry.tstamp == 7 and tool.target_dropdown.value == TARGET_POINTS
    top = T.apply(frame, mesh.vertices[int(np.argmax(mesh.vertices[:, 2]))][None])[0]
    tool.click("mug", top + [0, 0, 0.3], [0, 0, -1])
    assert len(tool.draft.objects["mug"].functionals[index].points) == 1
    # An earlier entry stays selected while its label (point count) changes.
    tool.entry_dropdown.value = tool.draft.labels("mug")[0]
    for _ in range(2):
        tool.click("mug", top + [0, 0, 0.3], [0, 0, -1])
        tool._sync_gui()
    assert len(tool.draft.objects["mug"].functionals[0].points) == 3
    assert tool.entry_index == 0
    # A cleared gripper keypoint's marker is redrawn empty.
    tool.draft.set_gripper_keypoint("mug", None)
    assert tool._keypoint_sets("mug")["gripper"][0].shape == (0, 3)
    tool._draw_keypoints()


def test_tool_saves_a_valid_annotation_and_refuses_an_invalid_one(tool, demo_dir):
    path = demo_dir / "annotation.json"
    before = path.read_bytes()
    tool.draft.set_mode("mug", 0, "ditto")
    assert not tool.save()
    assert '"ditto" in the first entry' in tool.messages[-1]
    assert path.read_bytes() == before
    tool.undo()
    tool.draft.move_functional("mug", 1, 9)
    assert tool.save()
    assert [f.tstamp for f in load_demo(demo_dir).annotation.objects["mug"].functionals][1] == 9


class IdentityMapper:
    """A PointMapper whose one library shape is the demo's own mug, mapped onto itself."""

    def __init__(self, mesh):
        self.record = SimpleNamespace(mesh=mesh, name="itself")
        self.library = SimpleNamespace(records=[self.record])

    def map_points(self, points_a, j):
        return np.asarray(points_a)[None].repeat(len(j), 0)


def test_preview_of_the_object_itself_is_drawn_where_it_was_recorded(demo_dir):
    recording = load_recording(demo_dir)
    plugged = []
    preview = Preview(names=["itself"], category="mug",
                      plug=lambda name: plugged.append(name) or IdentityMapper(
                          recording.objects[name].mesh))
    server = start_server("127.0.0.1", 0)
    try:
        tool = AnnotationTool(recording, server, preview=preview)
        tool.show_preview("itself", 1.0)
        # Identity correspondence at scale 1: every alignment is the identity.
        np.testing.assert_allclose(tool._preview_poses, recording.objects["mug"].poses,
                                   atol=1e-5)
        tool.player.show(5)
        expected = recording.camera.T_c2b @ recording.objects["mug"].poses[5]
        np.testing.assert_allclose(tool.preview_frame.position, expected[:3, 3], atol=1e-5)
        tool.show_preview("itself", 1.2)     # a new scale is a new preview; no new plug
        assert plugged == ["mug"]
        tool.draft.set_mode("mug", 0, "ditto")   # an invalid draft has no preview
        tool.show_preview("itself", 1.0)
        assert "no preview" in tool.messages[-1] and not tool.preview_box.value
    finally:
        server.stop()


# ------------------------------------------------------------------ in a real browser


def test_click_in_the_browser_records_the_vertex_under_the_pointer(demo_dir, page):
    tool = page.fresh(lambda server: AnnotationTool(load_recording(demo_dir), server),
                      heading=str(demo_dir))
    browser = page.browser
    client = list(tool.server.get_clients().values())[-1]
    frame = tool._mesh_frames["mug"]
    centre = T.apply(frame, tool.recording.objects["mug"].mesh.bounds.mean(0)[None])[0]
    # The page applies a camera set here some time later (seconds under load) and then
    # reports its own camera back: wait for a report of the new view, so that the click
    # below casts its ray from it.
    reported = []
    client.camera.on_update(lambda camera: reported.append(
        (np.array(camera.position), np.array(camera.look_at))))
    position = centre + np.array([-0.35, -0.05, 0.12])
    client.camera.fov = np.deg2rad(40.0)
    client.camera.up_direction = (0.0, 0.0, 1.0)
    client.camera.position = position
    client.camera.look_at = centre   # after position: viser moves look_at with it
    assert wait_until(lambda: any(np.allclose(p, position, atol=1e-4)
                                  and np.allclose(q, centre, atol=1e-4)
                                  for p, q in list(reported)), timeout=90.0), (
        "the page never reported the camera it was given")
    time.sleep(0.5)
    k, pixel = visible_vertex(tool, "mug", client.camera, browser.canvas_size())
    vertex = tool.recording.objects["mug"].mesh.vertices[k]
    tool.target_dropdown.value = TARGET_GRIPPER
    recorded = []
    # A click the page handles while it still draws the old view casts the old ray:
    # click again (on a cleared keypoint) until a click lands, and judge the click that
    # did.
    deadline = time.monotonic() + 90.0
    while time.monotonic() < deadline:
        tool.draft.set_gripper_keypoint("mug", None)
        browser.click_canvas(*pixel)
        if wait_until(lambda: tool.draft.objects["mug"].gripper_keypoint is not None,
                      timeout=4.0):
            recorded.append(np.asarray(tool.draft.objects["mug"].gripper_keypoint))
            if np.linalg.norm(recorded[-1] - vertex) < 0.002:
                break
        time.sleep(1.0)
    assert recorded, "no click recorded a gripper keypoint"
    assert np.linalg.norm(recorded[-1] - vertex) < 0.002, (
        f"clicks recorded {[np.round(r, 4).tolist() for r in recorded]}, the vertex under "
        f"the pointer is {np.round(vertex, 4).tolist()}")


def test_save_through_the_page_writes_what_load_demo_reads(demo_dir, page):
    tool = page.fresh(lambda server: AnnotationTool(load_recording(demo_dir), server),
                      heading=str(demo_dir))
    tool.draft.move_functional("mug", 1, 10)
    page.browser.click_button("Save")
    assert page.browser.wait_for_text("saved ")
    demo = load_demo(demo_dir)
    assert [f.tstamp for f in demo.annotation.objects["mug"].functionals][1] == 10


def test_invalid_save_shows_the_error_and_writes_nothing(demo_dir, page):
    (demo_dir / "annotation.json").unlink()
    tool = page.fresh(lambda server: AnnotationTool(load_recording(demo_dir), server),
                      heading=str(demo_dir))
    tool.draft.set_gripped("mug", True)   # gripped, but no gripper keypoint yet
    page.browser.click_button("Save")
    assert page.browser.wait_for_text("not saved")
    assert "gripper_keypoint: missing, but the object is gripped" in page.browser.page_text()
    assert not (demo_dir / "annotation.json").exists()
    assert not list(demo_dir.glob(".*.tmp"))


# ---------------------------------------------------------------------------- viewer


def tiny_zarr(path, lengths=(4, 6)):
    writer = EpisodeWriter(path, num_points=16)
    rng = np.random.default_rng(0)
    for i, length in enumerate(lengths):
        poses = np.tile(np.eye(4), (length, 1, 1))
        poses[:, :3, 3] = rng.uniform(-0.2, 0.2, (length, 3))
        writer.add_episode(rng.uniform(-0.3, 0.3, (length, 16, 3)), poses,
                           np.linspace(0.08, 0.01, length),
                           {"source_demo": "demos/hang_mug_0", "shape": f"mug_{i:05d}",
                            "scale": 1.2, "plug_losses": {"sdf": 1e-4}})
    return path, poses


def test_viewer_plays_zarr_frames_and_shows_episode_metadata(tmp_path, page):
    path, last_poses = tiny_zarr(tmp_path / "tiny.zarr")
    episodes = open_episodes(path)
    assert [episodes.length(e) for e in range(2)] == [4, 6]
    cloud, pose, width = episodes.frame(1, 5)
    assert cloud.shape == (16, 3)
    assert np.allclose(pose, last_poses[5], atol=1e-5) and width == pytest.approx(0.01)
    viewer = page.fresh(lambda server: Viewer([episodes], server), heading=str(path))
    labels = list(viewer.choices)
    assert labels == ["tiny.zarr #0: mug_00000 x1.2", "tiny.zarr #1: mug_00001 x1.2"]
    viewer.select(labels[0], labels[1])
    assert viewer.player.num_frames == 6   # the longer of the two
    assert page.browser.wait_for_text("mug_00001")
    assert "plug_losses" in page.browser.page_text()


def test_viewer_labels_rollouts_with_their_verdicts(tmp_path):
    observed = [[(np.zeros((8, 3)), np.r_[0.4, 0, 0.2, 1, 0, 0, 0, 1, 0, 0.05])] * 3] * 2
    entry = {"rollouts": [{"shape": 13000, "layout": "hang_mug_0", "success": True,
                           "reason": None, "steps": 30},
                          {"shape": 13001, "layout": "hang_mug_0", "success": False,
                           "reason": "not_grasped", "steps": 30}]}
    episodes = open_episodes(write_rollouts(tmp_path / "rollouts_seed_0.zarr", observed, entry))
    assert [episodes.label(e) for e in range(2)] == [
        "rollouts_seed_0.zarr #0: shape 13000 at hang_mug_0, success",
        "rollouts_seed_0.zarr #1: shape 13001 at hang_mug_0, fail (not_grasped)"]
    with pytest.raises(DatasetError, match="neither a zarr"):
        open_episodes(tmp_path)


def test_demo_folder_plays_as_one_episode(demo_dir):
    episodes = open_episodes(demo_dir)
    recording = load_recording(demo_dir)
    assert episodes.num_episodes == 1 and episodes.length(0) == recording.num_frames
    cloud, pose, width = episodes.frame(0, 3)
    assert np.allclose(pose, recording.actions[3], atol=1e-6)
    assert width == pytest.approx(recording.gripper[3])
    assert len(cloud) > 0


# ----------------------------------------------------------------------- the scripts


def screenshot_has_a_scene(path: Path) -> bool:
    image = np.asarray(Image.open(path).convert("RGB"))
    return image.shape[0] > 100 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50


def test_view_script_writes_a_screenshot_of_its_page(workspace, tmp_path):
    """The real entry script, PATH as its argument: the page draws in headless Chromium."""
    out = tmp_path / "view.png"
    result = subprocess.run([sys.executable, str(ROOT / "experiments" / "view.py"),
                             str(workspace.demo("hang_mug")), "--port", "0",
                             "--screenshot", str(out)],
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-2000:]
    assert screenshot_has_a_scene(out)


def test_annotate_run_refuses_a_preview_shape_without_a_library(workspace):
    config = browser_tools.AnnotateConfig(demo=str(workspace.demo("hang_mug")), port=0,
                                          preview_shape="mug_00003")
    with pytest.raises(ConfigError, match="preview_shape: 'mug_00003' is not a library "
                       "shape \\(none without --library\\)"):
        browser_tools.annotate_tool(config, workspace, progress=False)


def test_view_run_bad_inputs_are_one_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="neither a zarr"):
        browser_tools.viewer(browser_tools.ViewConfig(path=str(tmp_path), port=0))
    with pytest.raises(ConfigError, match="path: give a zarr or a demo folder"):
        browser_tools.viewer(browser_tools.ViewConfig(port=0))
    with pytest.raises(ConfigError, match="rollouts: .*no rollouts zarr"):
        browser_tools.viewer(browser_tools.ViewConfig(rollouts=str(tmp_path), port=0))
