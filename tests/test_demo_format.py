"""Source-demo folder: write -> load round trip, "ditto" resolution, canonical-frame
conversion of a y-up scan, and every validation error naming its file and field."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from shapegen_jax.demo import (CameraMeta, load_annotation, load_demo, parse_annotation,
                               write_demo)
from shapegen_jax.errors import DemoFormatError
from shapegen_jax.shapes import mesh_io
from shapegen_jax.shapes.procedural import mug as mug_family

L, H, W = 5, 48, 64
SEED = 1000  # procedural TEST_SEEDS are 1000-1999


@pytest.fixture(scope="module")
def mug():
    """A procedural test mug, coarsely meshed (4 mm voxels, ~9k faces) so every load in
    this file stays fast; the keypoints are the family's exact surface points."""
    return mug_family.build(mug_family.sample_params(SEED), seed=SEED, voxel=0.004)


def rigid(rotation_axis, angle, translation):
    axis = np.asarray(rotation_axis, float) / np.linalg.norm(rotation_axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    transform = np.eye(4)
    transform[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    transform[:3, 3] = translation
    return transform


def camera():
    return CameraMeta(intrinsics=[[60.0, 0, 32.0], [0, 60.0, 24.0], [0, 0, 1]], width=W,
                      height=H, depth_scale=0.001,
                      T_c2b=rigid([1, 0, 0], -2.2, [0.5, 0.0, 0.6]), fps=10)


def annotation_dict(mug):
    k = mug.keypoints
    return {
        "objects": {
            "mug": {
                "category": "mug", "gripped": True,
                "gripper_keypoint": [k["rim_grasp"].tolist()],
                "functionals": [
                    {"tstamp": 0, "keypoints": {"mode": "simple",
                                                "points": [k["bottom_center"].tolist()]}},
                    {"tstamp": 2, "keypoints": "ditto"},
                    {"tstamp": 4, "keypoints": {"mode": "rigid", "points": [
                        k["handle_outer_apex"].tolist(), k["handle_top_junction"].tolist(),
                        k["handle_bottom_junction"].tolist()]},
                     "anchor": {"object": "cup", "points": [k["rim_handle_side"].tolist()]}},
                ]},
            "cup": {"category": "mug", "gripped": False, "gripper_keypoint": None,
                    "functionals": []},
        },
        "other_foreground_objects": ["tree"],
    }


def demo_arrays(mug):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.2, size=(L, H, W)).astype(np.float32)
    depth[:, :3, :3] = 0.0  # no reading
    masks = {"mug": np.zeros((L, H, W), bool), "cup": np.zeros((L, H, W), bool)}
    for t in range(L):
        masks["mug"][t, 10:20, 5 + 3 * t:20 + 3 * t] = True
        masks["cup"][t, 30:40, 40:55] = True
    poses = {"mug": np.stack([rigid([0, 1, 1], 0.2 * t, [0.02 * t, -0.05, 0.6]) for t in range(L)]),
             "cup": np.stack([rigid([1, 0, 0], 0.4, [0.1, 0.05, 0.7])] * L)}
    actions = np.stack([rigid([0, 0, 1], 0.1 * t, [0.4, 0.01 * t, 0.2]) for t in range(L)])
    gripper = np.linspace(0.08, 0.02, L)
    empty = np.full((H, W), 0.95, np.float32)
    rgb = rng.integers(0, 255, size=(L, H, W, 3), dtype=np.uint8)
    return dict(depth=depth, masks=masks, poses=poses, actions=actions, gripper=gripper,
                empty_depth=empty, rgb=rgb)


def write(path, mug, arrays, annotation, **kwargs):
    objects = {name: ("mug", mug.mesh, arrays["poses"][name]) for name in ("mug", "cup")}
    return write_demo(path, camera(), arrays["depth"], arrays["masks"], objects,
                      arrays["actions"], arrays["gripper"], arrays["empty_depth"], annotation,
                      rgb=arrays["rgb"], task="hang_mug", **kwargs)


@pytest.fixture(scope="module")
def arrays(mug):
    return demo_arrays(mug)


@pytest.fixture(scope="module")
def good_demo(tmp_path_factory, mug, arrays):
    return write(tmp_path_factory.mktemp("demo") / "hang_mug_0", mug, arrays,
                 annotation_dict(mug))


@pytest.fixture
def demo(tmp_path, good_demo):
    """A fresh copy of the good demo to break."""
    return Path(shutil.copytree(good_demo, tmp_path / "demo"))


def edit_json(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def functionals(data):
    return data["objects"]["mug"]["functionals"]


# ----------------------------------------------------------------------------- round trip


def test_round_trip(good_demo, mug, arrays):
    source = load_demo(good_demo, library_categories=["mug"])
    assert source.num_frames == L and source.task == "hang_mug"
    np.testing.assert_allclose(source.camera.intrinsics, camera().intrinsics)
    np.testing.assert_allclose(source.camera.T_c2b, camera().T_c2b)
    assert (source.camera.width, source.camera.height, source.camera.fps) == (W, H, 10)
    for name in ("mug", "cup"):
        obj = source.objects[name]
        # An already-canonical mesh with the default z/x gets exactly the identity.
        np.testing.assert_array_equal(obj.file_to_canonical, np.eye(4))
        np.testing.assert_array_equal(obj.poses, arrays["poses"][name])
        np.testing.assert_allclose(obj.mesh.bounds, mug.mesh.bounds, atol=1e-7)
        np.testing.assert_array_equal(source.masks_stack(name), arrays["masks"][name])
    np.testing.assert_array_equal(source.actions, arrays["actions"])
    np.testing.assert_array_equal(source.gripper, arrays["gripper"])
    depth = source.depth_stack()
    assert depth.shape == (L, H, W) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, arrays["depth"], atol=5e-4)  # millimetre PNG
    assert np.all(depth[:, :3, :3] == 0.0)
    np.testing.assert_allclose(source.empty_depth, arrays["empty_depth"], atol=5e-4)
    np.testing.assert_array_equal(source.rgb(3), arrays["rgb"][3])
    assert source.mask("mug", 1).dtype == bool
    with pytest.raises(IndexError):
        source.depth(L)

    annotation = source.annotation
    assert annotation.other_foreground_objects == ("tree",)
    written = annotation_dict(mug)
    assert parse_annotation(annotation.to_json()).to_json() == annotation.to_json()
    assert annotation.to_json() == parse_annotation(written).to_json()
    entry = annotation.objects["mug"]
    assert entry.gripped and entry.category == "mug"
    np.testing.assert_array_equal(entry.gripper_keypoint, mug.keypoints["rim_grasp"])
    assert entry.functionals[2].anchor_object == "cup"
    assert annotation.objects["cup"].functionals == ()


def test_ditto_takes_the_previous_entry(good_demo, mug):
    annotation = load_annotation(good_demo / "annotation.json", num_frames=L)
    entries = annotation.objects["mug"].functionals
    assert [f.tstamp for f in entries] == [0, 2, 4]
    assert [f.ditto for f in entries] == [False, True, False]
    assert entries[1].mode == "simple"
    np.testing.assert_array_equal(entries[1].points, entries[0].points)
    np.testing.assert_array_equal(entries[0].points, mug.keypoints["bottom_center"][None])
    assert entries[2].mode == "rigid" and entries[2].points.shape == (3, 3)
    # The file keeps "ditto" on the way back out.
    assert entries[1].to_json() == {"tstamp": 2, "keypoints": "ditto"}


def test_no_rgb_folder(tmp_path, mug, arrays):
    objects = {name: ("mug", mug.mesh, arrays["poses"][name]) for name in ("mug", "cup")}
    root = write_demo(tmp_path / "d", camera(), arrays["depth"], arrays["masks"], objects,
                      arrays["actions"], arrays["gripper"], arrays["empty_depth"],
                      annotation_dict(mug), validate=False)
    source = load_demo(root)
    assert source.rgb(0) is None and source.task is None


def test_rewrite_replaces_stale_frames(tmp_path, mug, arrays):
    root = write(tmp_path / "d", mug, arrays, annotation_dict(mug), validate=False)
    short = {k: (v[:3] if k in ("depth", "actions", "gripper", "rgb") else v)
             for k, v in arrays.items()}
    short["masks"] = {n: m[:3] for n, m in arrays["masks"].items()}
    short["poses"] = {n: p[:3] for n, p in arrays["poses"].items()}
    annotation = annotation_dict(mug)
    functionals(annotation)[2]["tstamp"] = 2
    functionals(annotation)[1]["tstamp"] = 1
    assert load_demo(write(root, mug, short, annotation)).num_frames == 3
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "depth").mkdir()
    with pytest.raises(DemoFormatError, match="not a demo"):
        write(tmp_path / "other", mug, arrays, annotation_dict(mug))


def write_y_up_copy(demo, mug, center):
    """Rewrites the demo's mug as a y-up, front -z, off-centre scan, with its poses and
    clicks in that file frame. Returns canonical_to_file [4, 4]."""
    rotation = mesh_io.canonical_rotation("y", "-z")  # file -> canonical
    canonical_to_file = np.eye(4)
    canonical_to_file[:3, :3] = rotation.T
    canonical_to_file[:3, 3] = [0.1, -0.2, 0.05]
    scan = mug.mesh.copy()
    scan.apply_transform(canonical_to_file)
    scan.export(demo / "meshes" / "mug.obj")
    poses = np.load(demo / "poses" / "mug.npy")
    np.save(demo / "poses" / "mug.npy", poses @ np.linalg.inv(canonical_to_file))

    def to_file(points):
        points = np.asarray(points)
        return (points @ canonical_to_file[:3, :3].T + canonical_to_file[:3, 3]).tolist()

    def convert(data):
        data["objects"]["mug"]["gripper_keypoint"] = to_file(
            data["objects"]["mug"]["gripper_keypoint"])
        for entry in functionals(data):
            if entry["keypoints"] != "ditto":
                entry["keypoints"]["points"] = to_file(entry["keypoints"]["points"])

    edit_json(demo / "annotation.json", convert)
    edit_json(demo / "meta.json", lambda m: m["objects"]["mug"].update(
        up_axis="y", front_axis="-z", center=center))
    return canonical_to_file


def in_camera(source, t):
    """Every annotated mug point of `source` at frame t in the camera frame, [N, 3]."""
    entry, pose = source.annotation.objects["mug"], source.objects["mug"].poses[t]
    points = np.concatenate([entry.gripper_keypoint[None]] + [f.points for f in entry.functionals])
    return points @ pose[:3, :3].T + pose[:3, 3]


@pytest.mark.parametrize("center", ["base", "none"])
def test_y_up_scan_is_converted_to_canonical(demo, good_demo, mug, center):
    """The y-up copy loads to the same camera-frame geometry as the canonical original;
    with "base" it also lands on the same canonical frame (the mug is centred)."""
    canonical_to_file = write_y_up_copy(demo, mug, center)
    y_up, z_up = load_demo(demo), load_demo(good_demo)
    F = y_up.objects["mug"].file_to_canonical
    np.testing.assert_array_equal(F[:3, :3], np.linalg.inv(canonical_to_file)[:3, :3])
    if center == "base":
        np.testing.assert_allclose(F, np.linalg.inv(canonical_to_file), atol=1e-5)
        np.testing.assert_allclose(y_up.objects["mug"].mesh.bounds, mug.mesh.bounds, atol=1e-5)
    else:  # rotation only: the file's origin offset stays in the canonical frame
        np.testing.assert_array_equal(F[:3, 3], 0.0)
    for t in range(L):
        np.testing.assert_allclose(in_camera(y_up, t), in_camera(z_up, t), atol=1e-6)
    # The anchor lies on the cup, whose frame did not change.
    np.testing.assert_array_equal(y_up.annotation.objects["mug"].functionals[2].anchor_points,
                                  z_up.annotation.objects["mug"].functionals[2].anchor_points)


def test_default_center_keeps_a_canonical_mesh(demo, arrays):
    """Without "center" (load_shape's body-axis rule) a mesh that is canonical already
    still gets F = identity: the sub-micron section offset is snapped away."""
    edit_json(demo / "meta.json", lambda m: [o.pop("center") for o in m["objects"].values()])
    source = load_demo(demo)
    assert source.objects["mug"].center == "base"
    np.testing.assert_array_equal(source.objects["mug"].file_to_canonical, np.eye(4))
    np.testing.assert_array_equal(source.objects["mug"].poses, arrays["poses"]["mug"])


# ----------------------------------------------------------------------------- frame counts


def test_mask_frame_count_disagrees(demo):
    (demo / "masks" / "mug" / "000004.png").unlink()
    with pytest.raises(DemoFormatError, match=r"masks/mug: 4 frames, but .*depth/ has 5"):
        load_demo(demo)


def test_rgb_frame_count_disagrees(demo):
    (demo / "rgb" / "000004.png").unlink()
    with pytest.raises(DemoFormatError, match=r"rgb: 4 frames"):
        load_demo(demo)


def test_missing_depth_frame(demo):
    (demo / "depth" / "000002.png").unlink()
    with pytest.raises(DemoFormatError, match=r"depth: missing frame\(s\) 000002.png"):
        load_demo(demo)


def test_bad_frame_name(demo):
    shutil.copy(demo / "depth" / "000000.png", demo / "depth" / "frame7.png")
    with pytest.raises(DemoFormatError, match=r"depth/frame7.png: frame name"):
        load_demo(demo)


@pytest.mark.parametrize("file", ["poses/mug.npy", "actions.npy", "gripper.npy"])
def test_array_frame_count_disagrees(demo, file):
    np.save(demo / file, np.load(demo / file)[:4])
    with pytest.raises(DemoFormatError, match=f"{file}: 4 frames, but .*depth/ has 5"):
        load_demo(demo)


def test_array_wrong_shape(demo):
    np.save(demo / "actions.npy", np.zeros((L, 3, 4)))
    with pytest.raises(DemoFormatError, match=r"actions.npy: shape \[5, 3, 4\]"):
        load_demo(demo)


# ----------------------------------------------------------------------------- poses


@pytest.mark.parametrize("file", ["poses/cup.npy", "actions.npy"])
def test_pose_not_rigid(demo, file):
    poses = np.load(demo / file)
    poses[2, :3, :3] *= 1.01
    np.save(demo / file, poses)
    with pytest.raises(DemoFormatError, match=f"{file}: frame 2 is not a rigid"):
        load_demo(demo)


def test_pose_nan(demo):
    poses = np.load(demo / "poses" / "mug.npy")
    poses[3, 0, 3] = np.nan
    np.save(demo / "poses" / "mug.npy", poses)
    with pytest.raises(DemoFormatError, match=r"poses/mug.npy: frame 3 contains NaN"):
        load_demo(demo)


def test_gripper_nan_or_negative(demo):
    np.save(demo / "gripper.npy", np.array([0.08, 0.07, np.inf, 0.02, 0.02]))
    with pytest.raises(DemoFormatError, match=r"gripper.npy: frame 2 contains NaN or inf"):
        load_demo(demo)
    np.save(demo / "gripper.npy", np.array([0.08, 0.07, -0.01, 0.02, 0.02]))
    with pytest.raises(DemoFormatError, match=r"gripper.npy: frame 2 has a negative width"):
        load_demo(demo)


# ----------------------------------------------------------------------------- annotation


@pytest.mark.parametrize("change, match", [
    (lambda d: functionals(d)[1].update(tstamp=0),
     r"objects.mug.functionals\[1\].tstamp: 0 is not after the previous entry's 0"),
    (lambda d: functionals(d)[2].update(tstamp=L),
     r"objects.mug.functionals\[2\].tstamp: 5 is outside \[0, 4\]"),
    (lambda d: functionals(d)[0].update(tstamp=-1), r"functionals\[0\].tstamp: -1 is outside"),
    (lambda d: functionals(d)[0].update(tstamp=1.5),
     r"functionals\[0\].tstamp: must be an integer"),
    (lambda d: functionals(d)[0]["keypoints"].update(mode="affine"),
     r"functionals\[0\].keypoints.mode: unknown mode 'affine'"),
    (lambda d: functionals(d)[0].update(keypoints="ditto"),
     r"functionals\[0\].keypoints: \"ditto\" in the first entry"),
    (lambda d: functionals(d)[2]["keypoints"].update(
        points=functionals(d)[2]["keypoints"]["points"][:2]),
     r"functionals\[2\].keypoints.points: \"rigid\" needs at least 3 points, got 2"),
    (lambda d: functionals(d)[2]["keypoints"].update(
        points=[[0, 0, 0], [0, 0, 0.05], [0, 0, 0.1]]),
     r"functionals\[2\].keypoints.points: \"rigid\" points are collinear"),
    (lambda d: functionals(d)[0]["keypoints"].update(points=[[0, 0]]),
     r"functionals\[0\].keypoints.points: must be a non-empty list"),
    (lambda d: functionals(d)[0].pop("tstamp"), r"functionals\[0\].tstamp: missing"),
    (lambda d: d["objects"]["mug"].update(gripper_keypoint=None),
     r"objects.mug.gripper_keypoint: missing, but the object is gripped"),
    (lambda d: d["objects"]["mug"].pop("gripper_keypoint"), r"objects.mug.gripper_keypoint"),
    (lambda d: d["objects"]["mug"].update(gripped="yes"), r"objects.mug.gripped: must be true"),
    (lambda d: d.update(other_foreground_objects="tree"), r"other_foreground_objects: must be"),
    (lambda d: d.update(other_foreground_objects=["tree", 3]), r"other_foreground_objects"),
    (lambda d: functionals(d)[2]["anchor"].update(object="saucer"),
     r"functionals\[2\].anchor.object: 'saucer' is not an annotated object"),
    (lambda d: functionals(d)[2]["anchor"].update(object="mug"),
     r"functionals\[2\].anchor.object: an anchor must be another object"),
    (lambda d: d["objects"].update(ghost=d["objects"]["cup"]),
     r"annotation.json: objects.ghost: not an object of meta.json"),
    (lambda d: d["objects"]["cup"].update(category="kettle"),
     r"objects.cup.category: 'kettle', but meta.json says 'mug'"),
    (lambda d: d.pop("objects"), r"annotation.json: <top level>.objects: missing"),
])
def test_annotation_errors(demo, change, match):
    edit_json(demo / "annotation.json", change)
    with pytest.raises(DemoFormatError, match=match):
        load_demo(demo)


@pytest.mark.parametrize("change, match", [
    (lambda d: functionals(d)[0]["keypoints"]["points"][0].__setitem__(2, -0.05),
     r"annotation.json: objects.mug.functionals\[0\].keypoints.points\[0\]: 0.05.. m from the "
     r"surface of .*meshes/mug.obj"),
    (lambda d: d["objects"]["mug"]["gripper_keypoint"][0].__setitem__(2, 0.2),
     r"objects.mug.gripper_keypoint\[0\]: 0.09.. m from the surface"),
    (lambda d: functionals(d)[2]["anchor"]["points"][0].__setitem__(0, 0.1),
     r"objects.mug.functionals\[2\].anchor.points\[0\]: .* of .*meshes/cup.obj"),
])
def test_keypoint_off_the_mesh(demo, change, match):
    edit_json(demo / "annotation.json", change)
    with pytest.raises(DemoFormatError, match=match):
        load_demo(demo)


def test_keypoint_within_tolerance_is_accepted(demo, mug):
    # 5 mm outside the bottom is a sloppy click, not a wrong one.
    edit_json(demo / "annotation.json",
              lambda d: functionals(d)[0]["keypoints"]["points"][0].__setitem__(2, -0.005))
    load_demo(demo)


def test_category_the_library_lacks(demo):
    with pytest.raises(DemoFormatError,
                       match=r"objects.mug.category: the Shape Library has no 'mug' "
                             r"\(library categories: kettle\)"):
        load_demo(demo, library_categories=["kettle"])


@pytest.mark.parametrize("file", ["annotation.json", "meta.json"])
def test_bad_json(demo, file):
    (demo / file).write_text('{"objects": {')
    with pytest.raises(DemoFormatError, match=f"{file}: invalid JSON at line 1"):
        load_demo(demo)


def test_parse_annotation_names_the_source():
    with pytest.raises(DemoFormatError, match=r"^x.json: objects: must be a non-empty"):
        parse_annotation({"objects": {}}, "x.json")


# ----------------------------------------------------------------------------- images


def test_mask_size_differs_from_depth(demo):
    cv2.imwrite(str(demo / "masks" / "cup" / "000001.png"), np.zeros((H // 2, W // 2), np.uint8))
    with pytest.raises(DemoFormatError,
                       match=r"masks/cup/000001.png: size 32x24 differs from the depth size 64x48"):
        load_demo(demo)


def test_depth_not_uint16(demo):
    cv2.imwrite(str(demo / "depth" / "000001.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(DemoFormatError, match=r"depth/000001.png: must be a uint16 depth PNG"):
        load_demo(demo)


def test_empty_depth_missing(demo):
    (demo / "empty_depth.png").unlink()
    with pytest.raises(DemoFormatError, match=r"empty_depth.png: file missing"):
        load_demo(demo)


# ----------------------------------------------------------------------------- meta.json


@pytest.mark.parametrize("change, match", [
    (lambda m: m.pop("intrinsics"), r"meta.json: intrinsics: missing"),
    (lambda m: m.update(intrinsics=[[1, 0, 0], [0, 1, 0]]),
     r"meta.json: intrinsics: must have shape \(3, 3\)"),
    (lambda m: m.update(intrinsics=[[0, 0, 32], [0, 60, 24], [0, 0, 1]]),
     r"meta.json: intrinsics: must be \[\[fx"),
    (lambda m: m.update(T_c2b=np.eye(3).tolist()), r"meta.json: T_c2b: must have shape \(4, 4\)"),
    (lambda m: m.update(T_c2b=(2 * np.eye(4)).tolist()), r"meta.json: T_c2b: not a rigid"),
    (lambda m: m.pop("width"), r"meta.json: width: missing"),
    (lambda m: m.update(height=48.5), r"meta.json: height: must be a positive integer"),
    (lambda m: m.update(depth_scale=0), r"meta.json: depth_scale: must be a positive number"),
    (lambda m: m.pop("fps"), r"meta.json: fps: missing"),
    (lambda m: m.pop("objects"), r"meta.json: objects: missing"),
    (lambda m: m["objects"]["mug"].pop("category"), r"meta.json: objects.mug.category"),
    (lambda m: m["objects"]["mug"].update(up_axis="w"), r"meta.json: objects.mug.up_axis"),
    (lambda m: m["objects"]["mug"].update(up_axis="x", front_axis="x"),
     r"meta.json: objects.mug.up_axis/front_axis: front_axis 'x' must be perpendicular"),
    (lambda m: m["objects"].pop("cup"),
     r"annotation.json: objects.cup: not an object of meta.json \(it has no pose, mesh or mask\)"),
    (lambda m: m.update(task=3), r"meta.json: task: must be a string"),
    (lambda m: m["objects"]["cup"].update(center="middle"),
     r"meta.json: objects.cup.center: 'middle' unknown"),
])
def test_meta_errors(demo, change, match):
    edit_json(demo / "meta.json", change)
    with pytest.raises(DemoFormatError, match=match):
        load_demo(demo)


@pytest.mark.parametrize("entry, match", [
    ("poses/cup.npy", r"poses/cup.npy: file missing"),
    ("meshes/cup.obj", r"meshes/cup.obj: file missing \(mesh of object 'cup'"),
    ("masks/cup", r"masks/cup: folder missing"),
    ("meta.json", r"meta.json: file missing"),
    ("annotation.json", r"annotation.json: file missing"),
])
def test_missing_entries(demo, entry, match):
    path = demo / entry
    shutil.rmtree(path) if path.is_dir() else path.unlink()
    with pytest.raises(DemoFormatError, match=match):
        load_demo(demo)


def test_broken_mesh(demo):
    (demo / "meshes" / "cup.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 2\n")
    with pytest.raises(DemoFormatError, match=r"meshes/cup.obj"):
        load_demo(demo)


def test_missing_folder(tmp_path):
    with pytest.raises(DemoFormatError, match=r"nowhere: demo folder does not exist"):
        load_demo(tmp_path / "nowhere")


# ----------------------------------------------------------------------------- write_demo


def test_write_demo_checks_inputs_before_writing(tmp_path, mug, arrays):
    bad = dict(arrays, depth=arrays["depth"][:, :10])
    with pytest.raises(DemoFormatError, match=r"write_demo: depth: shape \[5, 10, 64\]"):
        write(tmp_path / "d", mug, bad, annotation_dict(mug))
    annotation = annotation_dict(mug)
    functionals(annotation)[0]["keypoints"]["mode"] = "affine"
    with pytest.raises(DemoFormatError, match=r"write_demo: annotation: .*unknown mode"):
        write(tmp_path / "d", mug, arrays, annotation)
    annotation = annotation_dict(mug)
    annotation["objects"]["cup"]["category"] = "kettle"
    with pytest.raises(DemoFormatError, match=r"write_demo: annotation: objects.cup.category"):
        write(tmp_path / "d", mug, arrays, annotation)
    assert not (tmp_path / "d").exists()


def test_write_demo_accepts_numpy_annotation(tmp_path, mug, arrays):
    annotation = annotation_dict(mug)
    annotation["objects"]["mug"]["gripper_keypoint"] = mug.keypoints["rim_grasp"]  # [3] array
    source = load_demo(write(tmp_path / "d", mug, arrays, annotation))
    np.testing.assert_array_equal(source.annotation.objects["mug"].gripper_keypoint,
                                  mug.keypoints["rim_grasp"])


def test_written_files(good_demo, mug):
    loaded = trimesh.load(good_demo / "meshes" / "mug.obj", process=False)
    assert len(loaded.faces) == len(mug.mesh.faces)
    meta = json.loads((good_demo / "meta.json").read_text())
    assert meta["objects"]["mug"] == {"category": "mug", "up_axis": "z", "front_axis": "x",
                                      "center": "none"}
    # One line per matrix row, so the file stays readable.
    assert "    [60.0, 0.0, 32.0],\n" in (good_demo / "meta.json").read_text()
    depth = cv2.imread(str(good_demo / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    mask = cv2.imread(str(good_demo / "masks" / "mug" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 255}
