"""Imports a lab recording as a source-demo folder: the run behind
`experiments/import_demo.py` (shapegen_jax/ingest/ does the work).

    python experiments/import_demo.py --rgbd rec/rgbd --masks rec/masks --poses rec/poses \
        --mesh mug=rec/mug_scan.ply --category mug=mug --robot_log rec/robot_log.csv \
        --handeye rec/handeye.yaml --empty_depth rec/empty_depth.png --out demos/mug_0

Without --rgbd it is a round trip, the check without a robot: each built-in demo of
--roundtrip (recorded if missing) is exported in the lab layout (ingest/export.py: mesh
in mm, y up and turned, FoundationPose pose files, a 30 Hz robot log 0.37 s off the
camera clock, an easy_handeye YAML) under <workdir>/lab/, imported back to
<workdir>/demos/imported_<demo>, and compared with the original: relative object
poses, actions, gripper widths and the estimated clock offset.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import shutil
import time

import numpy as np

from shapegen_jax.demo import load_demo
from shapegen_jax.errors import ConfigError
from shapegen_jax.ingest.checks import rotation_angles_deg
from shapegen_jax.ingest.export import ExportOptions, export_lab
from shapegen_jax.ingest.importer import REPORT_FIGURE, ImportOptions, import_recording
from shapegen_jax.ingest.lab_layout import LabRecording
from shapegen_jax.runs import inputs
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.world.expert import TASKS


@dataclasses.dataclass(frozen=True)
class ImportDemoConfig(ImportOptions):
    """python experiments/import_demo.py --rgbd rec/rgbd --masks rec/masks --poses rec/poses --mesh mug=rec/mug.ply --robot_log rec/robot_log.csv --handeye rec/handeye.yaml --empty_depth rec/empty_depth.png --out demos/mug_0"""

    rgbd: str = ""  # folder with depth/, rgb/ (optional), cam_K.txt, timestamps.txt (optional); "": round trip of the built-in demos.
    masks: str = ""  # SAM2 masks, one sub-folder per object (masks/<name>/<frame>.png).
    poses: str = ""  # FoundationPose output, one sub-folder per object (<name>/ob_in_cam/<frame>.txt).
    mesh: tuple[str, ...] = ()  # NAME=PATH of each object's scanned mesh.
    category: tuple[str, ...] = ()  # NAME=CATEGORY of each object; a name that is a category (mug, kettle) needs none.
    robot_log: str = ""  # the robot's EE log (.csv or .npy; see ingest/lab_layout.py).
    handeye: str = ""  # hand-eye calibration: the camera's pose in the robot base frame (.yaml, .json or .txt).
    empty_depth: str = ""  # depth PNG of the empty workspace.
    annotation: str = ""  # optional annotation.json, points in the mesh files' frames and units.
    task: str = ""  # task name for meta.json (optional).
    out: str = ""  # demo folder to write; with the round trip "": <workdir>/demos/imported_<demo>.
    out_dir: str = ""  # metrics.json, config.json, the report figure; "": <workdir>/results/import_demo.
    roundtrip: tuple[str, ...] = TASKS  # built-in tasks the round trip exports and imports back.
    roundtrip_settings: tuple[str, ...] = ("exact", "noisy")  # exact: the lab files carry the demo unchanged; noisy: with the noise below.
    roundtrip_pose_noise_mm: float = 1.0  # the noisy round trip's tracking noise (mm per axis; FoundationPose-like).
    roundtrip_pose_noise_deg: float = 0.5  # the noisy round trip's rotation noise (deg).
    roundtrip_log_jitter_ms: float = 2.0  # the noisy round trip's robot-log sampling jitter (ms).

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("import_demo")


QUICK: dict = {}  # the round trip's demos are the workspace's tiny ones under --quick.


def _pairs(entries: tuple[str, ...], flag: str) -> dict[str, str]:
    pairs = {}
    for entry in entries:
        name, sep, value = entry.partition("=")
        if not sep or not name or not value:
            raise ConfigError(f"{flag}: '{entry}' must be NAME=VALUE")
        pairs[name] = value
    return pairs


def recording_from_config(config: ImportDemoConfig) -> LabRecording:
    """The LabRecording the flags name; ConfigError naming a missing flag."""
    for flag in ("masks", "poses", "robot_log", "handeye", "empty_depth", "out"):
        if not getattr(config, flag):
            raise ConfigError(f"--{flag}: required when --rgbd is given")
    meshes = {name: Path(path) for name, path in _pairs(config.mesh, "--mesh").items()}
    if not meshes:
        raise ConfigError("--mesh: required (NAME=PATH for each tracked object)")
    categories = _pairs(config.category, "--category")
    for name in meshes:
        categories.setdefault(name, name if name in ("mug", "kettle") else "")
    return LabRecording(rgbd=Path(config.rgbd), masks=Path(config.masks),
                        poses=Path(config.poses), meshes=meshes, categories=categories,
                        robot_log=Path(config.robot_log), handeye=Path(config.handeye),
                        empty_depth=Path(config.empty_depth),
                        annotation=Path(config.annotation) if config.annotation else None,
                        task=config.task or None)


def roundtrip_errors(source, imported, true_offset: float, estimated_offset: float) -> dict:
    """How far an imported demo is from the demo it was exported from. Object poses are
    compared as motions, T(t) · T(0)^-1, since the importer finds the canonical frame
    again from the scan (front and body axis), which may differ from the original by a
    rigid change of frame; that change is reported too."""
    out = {"objects": {}}
    for name, original in source.objects.items():
        back = imported.objects[name]
        motion_o = original.poses @ np.linalg.inv(original.poses[0])
        motion_b = back.poses @ np.linalg.inv(back.poses[0])
        frame_change = np.linalg.inv(back.poses[0]) @ original.poses[0]
        yaw = np.degrees(np.arctan2(frame_change[1, 0], frame_change[0, 0]))
        out["objects"][name] = {
            "pose_error_max": float(np.abs(motion_o - motion_b).max()),
            "canonical_frame_shift_mm": float(1000 * np.linalg.norm(frame_change[:3, 3])),
            "canonical_frame_yaw_deg": float(yaw)}
    out["action_error_mm_max"] = float(1000 * np.linalg.norm(
        imported.actions[:, :3, 3] - source.actions[:, :3, 3], axis=-1).max())
    relative = np.einsum("nji,njk->nik", imported.actions[:, :3, :3], source.actions[:, :3, :3])
    out["action_rotation_error_deg_max"] = float(rotation_angles_deg(relative).max())
    out["gripper_error_mm_max"] = float(1000 * np.abs(imported.gripper - source.gripper).max())
    out["time_offset_error_s"] = float(abs(estimated_offset - true_offset))
    out["time_offset_error_frames"] = float(abs(estimated_offset - true_offset)
                                            * source.camera.fps)
    return out


def _summary(report) -> dict:
    """The report without its per-frame series (those stay in the demo's
    import_report.json)."""
    out = report.to_json()
    out["checks"] = [{k: v for k, v in c.items() if k != "per_frame"} for c in out["checks"]]
    return out


def run(config: ImportDemoConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Imports the recording of the flags, or runs the round trip. Returns metrics."""
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = print if progress else (lambda _: None)
    options = ImportOptions(**{f.name: getattr(config, f.name)
                               for f in dataclasses.fields(ImportOptions)})
    metrics: dict = {"imports": {}}
    if config.rgbd:
        recording = recording_from_config(config)
        start = time.perf_counter()
        report = import_recording(recording, Path(config.out), options, log)
        metrics["imports"][Path(config.out).name] = {
            "report": _summary(report), "seconds": time.perf_counter() - start}
        shutil.copyfile(Path(config.out) / REPORT_FIGURE, out_dir / REPORT_FIGURE)
    else:
        unknown = [t for t in config.roundtrip if t not in TASKS]
        if unknown:
            raise ConfigError(f"roundtrip: unknown task '{unknown[0]}'; known: "
                              + ", ".join(TASKS))
        settings = {
            "exact": ExportOptions(),
            "noisy": ExportOptions(pose_noise_mm=config.roundtrip_pose_noise_mm,
                                   pose_noise_deg=config.roundtrip_pose_noise_deg,
                                   log_jitter_ms=config.roundtrip_log_jitter_ms)}
        unknown = [s for s in config.roundtrip_settings if s not in settings]
        if unknown:
            raise ConfigError(f"roundtrip_settings: unknown '{unknown[0]}'; use exact, noisy")
        settings = {name: settings[name] for name in config.roundtrip_settings}
        for task in config.roundtrip:
            demo_path = inputs.demo_folder(workspace, task, progress=progress)
            source = load_demo(demo_path)
            entry = metrics["imports"][demo_path.name] = {}
            for setting, export in settings.items():
                lab_dir = Path(workspace.root, "lab", *(("quick",) if workspace.quick else ()),
                               f"{demo_path.name}_{setting}")
                recording = export_lab(source, lab_dir, export)
                target = (Path(config.out) if config.out and len(config.roundtrip) == 1
                          else workspace.demos() / f"imported_{demo_path.name}")
                if setting != "exact":
                    target = target.with_name(f"{target.name}_{setting}")
                log(f"--- {task} ({setting}): {demo_path} -> lab layout {lab_dir} -> {target}")
                start = time.perf_counter()
                report = import_recording(recording, target, options, log)
                seconds = time.perf_counter() - start
                errors = roundtrip_errors(source, load_demo(target), export.time_offset,
                                          report.time["offset_s"])
                entry[setting] = {"export": dataclasses.asdict(export), "report": _summary(report),
                                  "roundtrip": errors, "seconds": seconds}
                worst_pose = max(o["pose_error_max"] for o in errors["objects"].values())
                log(f"round trip ({setting}): pose motion error {worst_pose:.2g}, actions "
                    f"{errors['action_error_mm_max']:.3g} mm, clock offset error "
                    f"{errors['time_offset_error_frames']:.2g} frames; {seconds:.1f} s")
                shutil.copyfile(target / REPORT_FIGURE,
                                out_dir / f"{demo_path.name}_{setting}_{REPORT_FIGURE}")
    save_json(metrics, out_dir / "metrics.json")
    save_config(config, workspace, out_dir)
    return metrics
