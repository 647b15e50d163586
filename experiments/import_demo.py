"""Imports what a lab records (RGB-D frames, SAM2 masks, FoundationPose poses, the robot's
log, a hand-eye calibration, the scanned mesh) as a source-demo folder.

    python experiments/import_demo.py --rgbd rec/rgbd --masks rec/masks --poses rec/poses \
        --mesh mug=rec/mug_scan.ply --robot_log rec/robot_log.csv \
        --handeye rec/handeye.yaml --empty_depth rec/empty_depth.png --out demos/mug_0
    python experiments/import_demo.py              # round trip of the 4 built-in demos
    python experiments/import_demo.py --quick --roundtrip hang_mug

Conventions (printed): --quat_order xyzw, --depth_scale 0.001, --mesh_units/--mesh_up/
--mesh_front auto, --robot_units m, --time_offset auto. Every check that fails stops the
import with its numbers (--warn_only writes the demo anyway). Writes the demo folder
with import_report.json and import_report.png in it, and metrics.json, config.json and
the figure to --out_dir.
"""

from shapegen_jax.runs import import_demo
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(import_demo.ImportDemoConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(import_demo.ImportDemoConfig, import_demo.QUICK)
    metrics = import_demo.run(config, workspace)
    for name, entry in metrics["imports"].items():
        for setting, result in (entry.items() if "report" not in entry else [("", entry)]):
            report = result["report"]
            line = (f"{name}{' ' + setting if setting else ''}: {report['num_frames']} frames "
                    f"-> {report['demo']}; clock offset {report['time']['offset_s']:+.4f} s; "
                    f"checks {'ok' if report['ok'] else 'FAILED (warn_only)'}")
            if "roundtrip" in result:
                errors = result["roundtrip"]
                line += (f"; round trip: actions {errors['action_error_mm_max']:.3g} mm, offset "
                         f"error {errors['time_offset_error_frames']:.2g} frames")
            print(line)
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
