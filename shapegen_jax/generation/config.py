"""The settings of the generation stages, shared by every run that generates
(generate, bench_generate, table_runtime) and by the evaluation's fidelity meter."""

from __future__ import annotations

import dataclasses

from shapegen_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class GenerationConfig:
    """How episodes are generated from a demo; runs/generate.GenerateConfig adds where the
    inputs come from and where the outputs go."""

    num_points: int = 8192  # points per observation (DP3/ManiFlow N).
    sampling: str = "voxel_fps"  # downsampling: fps (exact), voxel_fps or random.
    oversample: float = 1.25  # voxel_fps: voxel candidates per output point before FPS.
    workspace: tuple[float, ...] = (0.1, 0.9, -0.4, 0.4, -0.01, 0.8)  # base-frame crop x0,x1,y0,y1,z0,z1 (m).
    foreground_threshold: float = 0.01  # depth change (m) vs the empty workspace that is foreground.
    table_margin: float = 0.0  # drop points less than this (m) above the table top before sampling; 0: keep the table (0.005: what DP3/ManiFlow users crop).
    render_max_faces: int = 0  # decimate S_j above this many faces before ray casting; 0: never.
    chunk_frames: int = 16  # frames composited per jitted call.
    workers: int = 0  # processes that downsample (FPS) while the main one composites; 0: none.
    max_frames: int = 0  # generate only the first max_frames frames; 0: all.
    nofwa: bool = False  # ablation "w/o f.w.a.": no function-aware alignment, only scaling.
    nogac: bool = False  # ablation "w/o g.a.c.": no gripper action correction.
    approach_clearance: float = 0.003  # m the open fingers are kept from S_j on the way in, by moving the corrected actions (generation/clearance.py; not in the paper); 0: off.
    finger_size: tuple[float, ...] = (0.020, 0.008, 0.050)  # the gripper's finger boxes x, y, z (m) in the EE frame (z approach, y closing); default: the embedded world's gripper.
    finger_tip_reach: float = 0.010  # m past the TCP along z that the fingertips reach.
    grasp_shift: tuple[float, ...] = (0.0, 0.0)  # m (lo, hi): each episode's grasp moves this far along the gripper's approach axis (+: deeper), drawn uniform per episode (planning.grasp_shift_of); (0, 0): the mapped x_g as the paper has it.
    seed: int = 0  # seeds sampling and plugging.

    def __post_init__(self):
        if len(self.finger_size) != 3 or min(self.finger_size) <= 0:
            raise ConfigError(f"finger_size: {tuple(self.finger_size)} must be 3 positive "
                              "extents x, y, z in metres")
        if len(self.grasp_shift) != 2 or not self.grasp_shift[0] <= self.grasp_shift[1]:
            raise ConfigError(f"grasp_shift: {tuple(self.grasp_shift)} must be (lo, hi) in "
                              "metres with lo <= hi")
        if self.nogac and tuple(self.grasp_shift) != (0.0, 0.0):
            raise ConfigError(f"grasp_shift: {tuple(self.grasp_shift)} moves the corrected "
                              "grasp, but nogac turns the correction off")
        if not self.approach_clearance >= 0:
            raise ConfigError(f"approach_clearance: {self.approach_clearance} m must be >= 0 "
                              "(0 turns it off)")
