"""Real recordings in: the files a lab records (lab_layout.py) turned into a demo folder
(importer.py), with the checks a user needs before trusting it (checks.py), the clock
alignment of robot log and camera (timing.py), and an exporter that writes any demo in
the lab's layout, so the whole path is tested without a robot (export.py).

    from shapegen_jax import ingest
    recording = ingest.export_lab(load_demo("demos/hang_mug_0"), Path("lab/hang_mug_0"))
    report = ingest.import_recording(recording, Path("demos/hang_mug_0_imported"))
"""

from shapegen_jax.ingest.checks import Bounds, Check
from shapegen_jax.ingest.export import ExportOptions, export_lab
from shapegen_jax.ingest.importer import ImportOptions, ImportReport, import_recording
from shapegen_jax.ingest.lab_layout import LabRecording, RobotLog, read_robot_log
from shapegen_jax.ingest.timing import OffsetEstimate, estimate_offset, resample

__all__ = [
    "Bounds", "Check", "ExportOptions", "export_lab", "ImportOptions", "ImportReport",
    "import_recording", "LabRecording", "RobotLog", "read_robot_log", "OffsetEstimate",
    "estimate_offset", "resample",
]
