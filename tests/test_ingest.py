"""Importing lab recordings (shapegen_jax/ingest/): the lab layout's readers, the clock
alignment, the round trip of every built-in task through the lab layout, and each
corrupted input caught with the message that names it."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from shapegen_jax.demo import load_demo
from shapegen_jax.errors import ConfigError, RecordingError
from shapegen_jax.geometry import transforms
from shapegen_jax.ingest import (ExportOptions, ImportOptions, RobotLog, estimate_offset,
                                 export_lab, import_recording, read_robot_log, resample)
from shapegen_jax.ingest import lab_layout as lab
from shapegen_jax.runs.import_demo import roundtrip_errors
from shapegen_jax.runs.make_demo import make_demos
from shapegen_jax.runs.workspace import Workspace
from shapegen_jax.world.expert import TASKS

RNG = np.random.default_rng(0)


def random_poses(count: int) -> np.ndarray:
    q = RNG.normal(size=(count, 4))
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = lab.quaternion_to_rotation(q, "wxyz")
    poses[:, :3, 3] = RNG.normal(size=(count, 3)) * 0.3
    return poses


# ----------------------------------------------------------------------------- readers


def test_quaternion_orders_round_trip():
    rotations = random_poses(20)[:, :3, :3]
    for order in lab.QUAT_ORDERS:
        q = lab.rotation_to_quaternion(rotations, order)
        np.testing.assert_allclose(lab.quaternion_to_rotation(q, order), rotations, atol=1e-6)
    wxyz, xyzw = (lab.rotation_to_quaternion(rotations, o) for o in lab.QUAT_ORDERS)
    np.testing.assert_allclose(xyzw, np.concatenate([wxyz[:, 1:], wxyz[:, :1]], 1))
    with pytest.raises(RecordingError, match="quat_order: 'zyxw' unknown"):
        lab.quaternion_to_rotation(wxyz, "zyxw")


def test_robot_log_formats_agree(tmp_path):
    times, poses, widths = np.arange(6) * 0.05 + 3.0, random_poses(6), RNG.uniform(0, 0.08, 6)
    lab.write_robot_log(tmp_path / "unnamed.csv", times, poses, widths, "wxyz")
    # Named quaternion columns fix their own order, whatever --quat_order says.
    q = lab.rotation_to_quaternion(poses[:, :3, :3], "xyzw")
    named = ["time,x,y,z,qx,qy,qz,qw,width"] + [
        ",".join(repr(float(v)) for v in (t, *p[:3, 3], *qq, w))
        for t, p, qq, w in zip(times, poses, q, widths)]
    (tmp_path / "named.csv").write_text("\n".join(named) + "\n")
    matrix_rows = np.concatenate([times[:, None], poses.reshape(6, 16), widths[:, None]], 1)
    np.save(tmp_path / "matrix.npy", matrix_rows)
    quat_rows = np.concatenate([times[:, None], poses[:, :3, 3], q, widths[:, None]], 1)
    np.save(tmp_path / "quat.npy", quat_rows)
    logs = [read_robot_log(tmp_path / "unnamed.csv", "wxyz"),
            read_robot_log(tmp_path / "named.csv", "wxyz"),
            read_robot_log(tmp_path / "matrix.npy", "wxyz"),
            read_robot_log(tmp_path / "quat.npy", "xyzw")]
    for log in logs:
        np.testing.assert_allclose(log.times, times)
        np.testing.assert_allclose(log.poses, poses, atol=1e-6)
        np.testing.assert_allclose(log.widths, widths)
    millimetres = read_robot_log(tmp_path / "matrix.npy", "wxyz", units=0.001)
    np.testing.assert_allclose(millimetres.poses[:, :3, 3], poses[:, :3, 3] * 0.001)


def test_robot_log_bad_inputs(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("t,x,y,z,gripper\n0,0,0,0,0\n1,0,0,0,0\n")
    with pytest.raises(RecordingError, match="log.csv: no orientation columns"):
        read_robot_log(path, "xyzw")
    path.write_text("x,y,z,q0,q1,q2,q3,gripper\n0,0,0,1,0,0,0,0\n")
    with pytest.raises(RecordingError, match="no time column"):
        read_robot_log(path, "wxyz")
    path.write_text("t,x,y,z,q0,q1,q2,q3,gripper\n1,0,0,0,1,0,0,0,0\n0.5,0,0,0,1,0,0,0,0\n")
    with pytest.raises(RecordingError, match="timestamps must increase; row 1"):
        read_robot_log(path, "wxyz")


def test_handeye_files_agree(tmp_path):
    T = random_poses(1)[0]
    lab.write_handeye_yaml(tmp_path / "he.yaml", T)
    lab.write_handeye_txt(tmp_path / "he.txt", T, "xyzw")
    (tmp_path / "he.json").write_text(json.dumps(dict(zip(
        ("x", "y", "z"), T[:3, 3].tolist())) | dict(zip(
            ("qw", "qx", "qy", "qz"), lab.rotation_to_quaternion(T[:3, :3], "wxyz").tolist()))))
    np.savetxt(tmp_path / "he4.txt", T)
    for name, order in (("he.yaml", "wxyz"), ("he.txt", "xyzw"), ("he.json", "xyzw"),
                        ("he4.txt", "wxyz")):
        np.testing.assert_allclose(lab.read_handeye(tmp_path / name, order), T, atol=1e-6)
    (tmp_path / "bad.yaml").write_text("transformation: {x: 0, y: 0}\n")
    with pytest.raises(RecordingError, match="bad.yaml: transformation: needs keys"):
        lab.read_handeye(tmp_path / "bad.yaml", "wxyz")


# ----------------------------------------------------------------------------- timing


def test_resample_hits_samples_and_interpolates():
    poses = random_poses(4)
    log = RobotLog(np.array([0.0, 1.0, 2.0, 3.0]), poses, np.array([0.0, 0.02, 0.04, 0.0]), "x")
    at, widths = resample(log, log.times)
    np.testing.assert_allclose(at, poses, atol=1e-5)
    middle, width = resample(log, np.array([0.5]))
    np.testing.assert_allclose(middle[0, :3, 3], poses[:2, :3, 3].mean(0), atol=1e-6)
    assert width[0] == pytest.approx(0.01)
    # Slerp: the midpoint rotation is equally far from both ends.
    angle = lambda a, b: np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))
    assert angle(middle[0], poses[0]) == pytest.approx(angle(middle[0], poses[1]), abs=1e-4)
    with pytest.raises(RecordingError, match=r"covers robot time \[0.000, 3.000\] s"):
        resample(log, np.array([2.0, 3.5]))


def test_offset_estimate_recovers_a_known_shift():
    """A carried object (O = E · G^-1 while it moves) seen on a camera clock 0.23 s behind
    the robot's: the estimate is within a millisecond, and the residual ~0."""
    robot_times = np.arange(0.0, 12.0, 1 / 30)
    s = np.clip((robot_times - 3.0) / 6.0, 0, 1)
    s = s * s * (3 - 2 * s)
    poses = np.tile(np.eye(4), (len(s), 1, 1))
    poses[:, :3, 3] = np.stack([0.4 + 0.2 * s, -0.1 + 0.3 * s, 0.2 + 0.1 * np.sin(np.pi * s)], -1)
    poses[:, :3, :3] = np.stack([transforms.rot_z(0.8 * v) for v in s])
    log = RobotLog(robot_times, poses, np.zeros(len(s)), "log")
    offset = 0.23
    frame_times = np.arange(1.0, 10.0, 0.1)
    ee, _ = resample(log, frame_times + offset)
    grasp = transforms.pose(transforms.rot_z(0.3), [0.0, 0.02, 0.05])
    objects = {"mug": (ee @ transforms.invert(grasp),
                       np.array([[x, y, z] for x in (-.05, .05) for y in (-.04, .06)
                                 for z in (0, .1)]))}
    estimate = estimate_offset(log, frame_times, objects, max_offset=2.0)
    assert estimate.object == "mug" and estimate.frames > 30
    assert abs(estimate.offset - offset) < 1e-3
    assert estimate.residual_mm < 0.05
    # Tracking noise of 1 mm per axis: the object's still frames are not taken for
    # carried ones, and the estimate stays within a tenth of a frame.
    noisy = objects["mug"][0].copy()
    noisy[:, :3, 3] += RNG.normal(0, 0.001, (len(noisy), 3))
    estimate = estimate_offset(log, frame_times, {"mug": (noisy, objects["mug"][1])}, 2.0)
    assert abs(estimate.offset - offset) < 0.01 and 0.5 < estimate.residual_mm < 3.0
    still = {"mug": (np.tile(np.eye(4), (len(frame_times), 1, 1)), objects["mug"][1])}
    with pytest.raises(RecordingError, match="no tracked object moves"):
        estimate_offset(log, frame_times, still, max_offset=2.0)


# ----------------------------------------------------------------------------- round trips


@pytest.fixture(scope="module")
def quick_demos(tmp_path_factory):
    workspace = Workspace(str(tmp_path_factory.mktemp("ingest")), quick=True)
    return {task: make_demos(task, workspace, progress=False)[0] for task in TASKS}


@pytest.mark.parametrize("task", TASKS)
def test_round_trip_every_task(task, quick_demos, tmp_path):
    """Export in the lab layout (scan in mm, y up, turned and off-centre; poses per frame;
    30 Hz log 0.37 s off the camera; easy_handeye YAML) and import back with every
    convention on auto."""
    source = load_demo(quick_demos[task])
    options = ExportOptions()
    recording = export_lab(source, tmp_path / "lab", options)
    report = import_recording(recording, tmp_path / "demo", log=lambda _: None)
    back = load_demo(tmp_path / "demo")
    errors = roundtrip_errors(source, back, options.time_offset, report.time["offset_s"])
    for name, entry in errors["objects"].items():
        assert entry["pose_error_max"] < 1e-6, name
    assert errors["action_error_mm_max"] < 1.0
    assert errors["action_rotation_error_deg_max"] < 0.05
    assert errors["gripper_error_mm_max"] < 1.0
    assert errors["time_offset_error_frames"] < 1.0
    assert report.to_json()["ok"]
    for unit in report.conventions["objects"].values():
        assert unit["mesh_units"]["value"] == "mm" and unit["mesh_up"]["value"] == "y"
    # The imported scan is the source mesh in a (nearly) unchanged canonical frame, and
    # the annotation clicked on the scan lands on the same object points.
    for name, obj in source.objects.items():
        frame_change = np.linalg.inv(back.objects[name].poses[0]) @ obj.poses[0]
        np.testing.assert_allclose(back.objects[name].mesh.bounds,
                                   transforms.apply(frame_change, obj.mesh.bounds), atol=0.01)
        ours, theirs = back.annotation.objects[name], source.annotation.objects[name]
        for f_back, f_src in zip(ours.functionals, theirs.functionals):
            np.testing.assert_allclose(f_back.points, transforms.apply(frame_change, f_src.points),
                                       atol=1e-5)
    assert (tmp_path / "demo" / "import_report.png").stat().st_size > 10000
    written = json.loads((tmp_path / "demo" / "import_report.json").read_text())
    assert written["time"]["how"] == "auto" and written["ok"]


@pytest.fixture(scope="module")
def hang_recording(quick_demos, tmp_path_factory):
    source = load_demo(quick_demos["hang_mug"])
    root = tmp_path_factory.mktemp("lab")
    return (export_lab(source, root / "yaml"),
            export_lab(source, root / "txt", ExportOptions(handeye_format="txt")))


def expect_caught(recording, out: Path, options: ImportOptions, message: str) -> None:
    with pytest.raises(RecordingError, match=message):
        import_recording(recording, out, options, log=lambda _: None)
    assert not out.exists() and not out.with_name(f".{out.name}.importing").exists()


def test_corrupted_inputs_are_caught(hang_recording, tmp_path):
    recording, with_txt_handeye = hang_recording
    out = tmp_path / "demo"
    # Unnamed quaternions (the log's, and a .txt hand-eye's) read in the wrong order: the
    # grasp is not rigid, and the other order says why.
    for corrupt in (recording, with_txt_handeye):
        expect_caught(corrupt, out, ImportOptions(quat_order="wxyz"),
                      r"the unnamed quaternions are xyzw, not wxyz: .* pass --quat_order xyzw")
    # Depth in metres where millimetres were meant.
    expect_caught(recording, out, ImportOptions(depth_scale=1.0),
                  "the depth is 1000 times the rendered mesh depth: --depth_scale")
    # The mesh read in metres: it no longer covers its mask.
    expect_caught(recording, out, ImportOptions(mesh_units="m"),
                  r"masks/mug: object 'mug': the mask overlaps .* wrong mesh units")
    # A clock shifted from the one given.
    expect_caught(recording, out, ImportOptions(time_offset="1.37"),
                  r"at --time_offset \+1.370 s .* but at \+0.370 s .* the robot clock is "
                  r"shifted; pass --time_offset auto or 0.370")
    # A dropped mask frame.
    broken = tmp_path / "broken"
    shutil.copytree(recording.masks, broken)
    (broken / "mug" / "000007.png").unlink()
    expect_caught(dataclasses.replace(recording, masks=broken), out, ImportOptions(),
                  r"broken/mug: mask missing for frame\(s\) 000007 \(32 depth frames, 31 mask")
    # A log that stops before the recording does.
    rows = (recording.robot_log.read_text().splitlines())
    short = tmp_path / "short.csv"
    short.write_text("\n".join(rows[: len(rows) // 2]) + "\n")
    expect_caught(dataclasses.replace(recording, robot_log=short), out,
                  ImportOptions(time_offset="0.37"), "short.csv: covers robot time")


def test_warn_only_writes_and_reports(hang_recording, tmp_path):
    recording, _ = hang_recording
    report = import_recording(recording, tmp_path / "demo",
                              ImportOptions(time_offset="1.37", warn_only=True),
                              log=lambda _: None)
    assert not report.to_json()["ok"] and "the robot clock is shifted" in report.warnings[0]
    load_demo(tmp_path / "demo")


def test_starting_annotation_suggests_the_grasp(hang_recording, tmp_path):
    """Without --annotation, the carried object is marked gripped, its suggested
    gripper_keypoint within 2 cm of the expert's (the same grasp)."""
    recording, _ = hang_recording
    import_recording(dataclasses.replace(recording, annotation=None), tmp_path / "demo",
                     log=lambda _: None)
    mug = load_demo(tmp_path / "demo").annotation.objects["mug"]
    assert mug.gripped and mug.functionals == ()
    # The expert's keypoint as clicked on the scan (mm), mapped to the imported frame:
    # canonical pose T = P_scan · F^-1, so F = T^-1 · P_scan.
    clicked = 0.001 * np.asarray(json.loads(recording.annotation.read_text())
                                 ["objects"]["mug"]["gripper_keypoint"][0])
    scan_pose = np.loadtxt(recording.poses / "mug" / "ob_in_cam" / "000000.txt")
    canonical_pose = load_demo(tmp_path / "demo").objects["mug"].poses[0]
    to_canonical = np.linalg.inv(canonical_pose) @ scan_pose
    expert = transforms.apply(to_canonical, clicked[None])[0]
    assert np.linalg.norm(mug.gripper_keypoint - expert) < 0.02


def test_bad_options_and_outputs(hang_recording, tmp_path):
    with pytest.raises(ConfigError, match="time_offset: 'soon' is neither auto nor"):
        ImportOptions(time_offset="soon")
    with pytest.raises(ConfigError, match="mesh_units: 'inch' unknown"):
        ImportOptions(mesh_units="inch")
    recording, _ = hang_recording
    occupied = tmp_path / "notes"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("mine")
    with pytest.raises(RecordingError, match="exists and is not a demo folder"):
        import_recording(recording, occupied, log=lambda _: None)
    assert (occupied / "keep.txt").read_text() == "mine"
