"""Typed errors. Every bad input ends in one of these, with one line that names the
file or field and what is wrong, never a traceback from deep inside a dependency."""


class ShapeGenError(Exception):
    """Base class of every error this package raises on purpose."""


class MeshLoadError(ShapeGenError, ValueError):
    """A mesh file (or directory of part meshes) cannot be used: missing, empty, not a
    mesh, non-finite vertices, degenerate, or too small to sample."""


class ConfigError(ShapeGenError, ValueError):
    """A flag or config field has a value that cannot work."""


class CheckpointError(ShapeGenError):
    """A checkpoint or library directory is missing, corrupt or of the wrong kind."""


class DemoFormatError(ShapeGenError, ValueError):
    """A source-demo folder or its annotation.json cannot be used: a missing file, a
    frame count that disagrees, a non-rigid pose, a bad tstamp or keypoint mode, ..."""


class GenerationError(ShapeGenError, ValueError):
    """Generation cannot run on these inputs: no object of the library's category in the
    demo, an unknown shape name, a bad scale or workspace box, ..."""


class MissingInputError(ShapeGenError, FileNotFoundError):
    """A demo or library folder that was asked for by path does not exist."""


class RecordingError(ShapeGenError, ValueError):
    """A lab recording cannot be imported as a demo: a missing or malformed file, a
    quaternion or unit convention that contradicts the data, a robot log that does not
    cover the camera frames, or an import check (mask overlap, depth agreement,
    hand-eye, pose jumps, time alignment) outside its bound."""


class DatasetError(ShapeGenError, ValueError):
    """A policy dataset (a DP3/ManiFlow zarr) or a policy checkpoint cannot be used:
    missing keys, lengths that disagree with meta/episode_ends, NaN, a state or action
    width the policy was not trained on, or a checkpoint of another config."""


class DistributedError(ShapeGenError, RuntimeError):
    """A multi-process run cannot go on: contradictory process flags, a coordinator that
    cannot be reached, or a peer process that failed or stopped answering."""
