"""Function-Aware Generation (paper Sec. III-C): alignment, gripper action correction,
novel observations and the DP3/ManiFlow zarr writer."""

from shapegen_jax.generation.alignment import (align_rigid, align_simple, anchor_offsets,
                                               interpolate_alignments, keyframe_alignments,
                                               object_poses)
from shapegen_jax.generation.gripper import (correct_actions, correct_actions_matrix,
                                             gripper_offsets)
from shapegen_jax.generation.observation import composite_frames
from shapegen_jax.generation.sampling import coverage, downsample
from shapegen_jax.generation.writer import EpisodeWriter, pose_rows, rows_to_poses

__all__ = [
    "align_rigid", "align_simple", "anchor_offsets", "interpolate_alignments",
    "keyframe_alignments", "object_poses", "correct_actions", "correct_actions_matrix",
    "gripper_offsets", "composite_frames", "coverage",
    "downsample", "EpisodeWriter", "pose_rows", "rows_to_poses",
]
