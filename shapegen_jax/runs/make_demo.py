"""Records source demos in the embedded world with the scripted expert: the run behind
`experiments/make_demo.py`.

    python experiments/make_demo.py --task hang_mug --num_demos 5   # demos/hang_mug_0..4

Each demo is a source-demo folder (shapegen_jax/demo/) plus world.json, written by
world/recording.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.runs.workspace import Workspace, quick_config
from shapegen_jax.shapes import procedural
from shapegen_jax.utils.config_flags import to_dict
from shapegen_jax.world import expert as E
from shapegen_jax.world import scene as W
from shapegen_jax.world.recording import DEFAULT_SEEDS, record_episode


@dataclasses.dataclass(frozen=True)
class MakeDemoConfig:
    """python experiments/make_demo.py --task hang_mug --num_demos 5"""

    task: str = "hang_mug"  # hang_mug | hang_mug_hard | serve_kettle | pour_water.
    num_demos: int = 5  # demos with different spatial configurations.
    out_dir: str = ""  # demos go to <out_dir>/<task>_<i>; "": <workdir>/demos.
    seed: int = 0  # demo i samples its configuration with seed + i.
    object_seed: int = -1  # procedural seed of the source object (LIBRARY_SEEDS); -1: default.
    static_mug_seed: int = 1  # procedural seed of pour_water's static mug (LIBRARY_SEEDS).
    width: int = W.D435_WIDTH  # image width (D435 depth intrinsics are scaled to it).
    height: int = W.D435_HEIGHT  # image height.
    time_scale: float = 1.0  # multiplies every move's frame count (1: ~170-220 frames).
    prop_jitter: float = 0.02  # props move up to this far (m) between demos.
    fps: int = 10  # recording rate written to meta.json.

    def __post_init__(self):
        if self.task not in E.TASKS:
            raise ConfigError(f"task: unknown '{self.task}'; known: " + ", ".join(E.TASKS))
        if self.num_demos < 1:
            raise ConfigError(f"num_demos: must be >= 1, got {self.num_demos}")
        for name in ("object_seed", "static_mug_seed"):
            seed = getattr(self, name)
            if seed != -1 and seed not in procedural.LIBRARY_SEEDS:
                raise ConfigError(f"{name}: {seed} is outside LIBRARY_SEEDS "
                                  f"({procedural.LIBRARY_SEEDS.start}-"
                                  f"{procedural.LIBRARY_SEEDS.stop - 1}); source demos use "
                                  "library seeds only")

    def demos_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.demos()


# --quick: tiny demos, ~1/6 of the frames at 1/4 of the resolution.
QUICK = {"num_demos": 1, "width": 106, "height": 60, "time_scale": 0.15}


def run(config: MakeDemoConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Makes config.num_demos demos of config.task. Returns metrics (paths, frames,
    seconds per frame)."""
    category = E.TASK_CATEGORY[config.task]
    seed = DEFAULT_SEEDS[category] if config.object_seed == -1 else config.object_seed
    shape = procedural.make_shape(category, seed)
    static_mug = (procedural.make_shape("mug", config.static_mug_seed)
                  if config.task == "pour_water" else None)
    camera = W.make_camera(config.width, config.height)
    paths, frames, seconds = [], [], 0.0
    for i in range(config.num_demos):
        rng = np.random.default_rng(config.seed + i)
        episode = E.run_expert(config.task, shape, rng, static_mug=static_mug,
                               time_scale=config.time_scale, jitter=config.prop_jitter)
        start = time.perf_counter()
        out = record_episode(episode, camera,
                             config.demos_dir(workspace) / f"{config.task}_{i}", config.fps,
                             extra={"config": to_dict(config), "demo_seed": config.seed + i})
        seconds += time.perf_counter() - start
        paths.append(str(out))
        frames.append(episode.num_frames)
        if progress:
            print(f"{out}: {episode.num_frames} frames")
    return {"task": config.task, "demos": paths, "frames": frames,
            "seconds_per_frame": seconds / max(sum(frames), 1)}


def make_demos(task: str, workspace: Workspace, num_demos: int = 1, seed: int = 0,
               progress: bool = True) -> list[Path]:
    """The workspace's demos <task>_0 .. _{num_demos-1}, at its (quick or full)
    settings. Returns their paths."""
    config = MakeDemoConfig(task=task, num_demos=num_demos, seed=seed)
    if workspace.quick:
        config = quick_config(config, QUICK, given=frozenset({"num_demos"}))
    return [Path(p) for p in run(config, workspace, progress)["demos"]]
