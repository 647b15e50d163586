"""Records source demos in the synthetic world: expert -> rendered frames -> demo folder.

    from shapegen_jax.demo.synthetic import make_demos
    make_demos(task="hang_mug", out="demos", num_demos=5)   # demos/hang_mug_0 .. _4

Each folder is a complete source demo (shapegen_jax/demo/format.py) plus world.json,
what a replay needs to rebuild the same world: the camera, the props, the source
shapes' (category, seed), their start poses (base frame) and the expert's event frames.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from shapegen_jax.demo.format import CameraMeta, write_demo
from shapegen_jax.demo.synthetic import expert as E
from shapegen_jax.demo.synthetic import world as W
from shapegen_jax.demo.synthetic.render import World
from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes import procedural
from shapegen_jax.utils.config_flags import save_json, to_dict

WORLD_FILE = "world.json"
# Source shapes when --object_seed is -1: a mug, and a side-handled kettle (grasped
# from behind, the common real-world kettle); both from LIBRARY_SEEDS but outside the
# default libraries (train_library.py: mugs 0-5; kettles the first 6 side-handled
# seeds, 1, 6, 9, 11, 14, 21), as a scanned object would be.
DEFAULT_SEEDS = {"mug": 6, "kettle": 23}


@dataclasses.dataclass(frozen=True)
class MakeDemoConfig:
    """Settings of experiments/make_demo.py."""

    task: str = "hang_mug"  # hang_mug | hang_mug_hard | serve_kettle | pour_water.
    num_demos: int = 5  # demos with different spatial configurations.
    out_dir: str = "demos"  # demos go to <out_dir>/<task>_<i>.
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


# Tiny demos for tests: ~1/6 of the frames at 1/4 of the resolution.
QUICK = {"num_demos": 1, "width": 106, "height": 60, "time_scale": 0.15}


def demo_path(config: MakeDemoConfig, index: int) -> Path:
    return Path(config.out_dir) / f"{config.task}_{index}"


def load_world(demo_dir: str | Path) -> tuple[World, dict]:
    """The World of a demo written by run_make_demo, and its world.json record."""
    record = json.loads((Path(demo_dir) / WORLD_FILE).read_text())
    cam = record["camera"]
    camera = W.Camera(np.asarray(cam["intrinsics"], float), int(cam["width"]),
                      int(cam["height"]), np.asarray(cam["T_c2b"], float))
    return World(camera, W.Layout.from_json(record["layout"])), record


def record_episode(episode: E.Episode, camera: W.Camera, out: Path, fps: int = 10,
                   extra: dict | None = None) -> Path:
    """Renders an episode and writes it as a demo folder (plus world.json)."""
    world = World(camera, episode.layout)
    num = episode.num_frames
    names = list(episode.shapes)
    depth = np.zeros((num, camera.height, camera.width), np.float32)
    masks = {name: np.zeros_like(depth, bool) for name in names}
    for t in range(num):
        objs = {n: (episode.shapes[n].mesh, episode.object_poses[n][t]) for n in names}
        frame = world.render(objs, episode.actions[t], float(episode.gripper[t]))
        depth[t] = frame.depth
        for name in names:
            masks[name][t] = frame.mask(name)
    T_b2c = camera.T_b2c
    objects = {n: (episode.shapes[n].category, episode.shapes[n].mesh,
                   T_b2c @ episode.object_poses[n]) for n in names}
    meta = CameraMeta(intrinsics=camera.intrinsics, width=camera.width, height=camera.height,
                      depth_scale=0.001, T_c2b=camera.T_c2b, fps=fps)
    write_demo(out, meta, depth, masks, objects, episode.actions, episode.gripper,
               world.empty_depth(), E.annotation_for(episode), task=episode.task)
    record = {
        "task": episode.task,
        "camera": {"intrinsics": camera.intrinsics.tolist(), "width": camera.width,
                   "height": camera.height, "T_c2b": camera.T_c2b.tolist()},
        "layout": episode.layout.to_json(),
        "objects": {n: {"category": s.category, "seed": s.seed, "name": s.name,
                        "start_pose_base": episode.object_poses[n][0].tolist()}
                    for n, s in episode.shapes.items()},
        "gripped": episode.gripped,
        "grasp": episode.grasp.tolist(),
        "events": episode.events,
        **(extra or {}),
    }
    save_json(record, out / WORLD_FILE)
    return out


def run_make_demo(config: MakeDemoConfig, progress: bool = True) -> dict:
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
        out = record_episode(episode, camera, demo_path(config, i), config.fps,
                             extra={"config": to_dict(config), "demo_seed": config.seed + i})
        seconds += time.perf_counter() - start
        paths.append(str(out))
        frames.append(episode.num_frames)
        if progress:
            print(f"{out}: {episode.num_frames} frames")
    return {"task": config.task, "demos": paths, "frames": frames,
            "seconds_per_frame": seconds / max(sum(frames), 1)}


def make_demos(task: str = "hang_mug", out: str = "demos", num_demos: int = 1, seed: int = 0,
               quick: bool = False, progress: bool = True) -> list[Path]:
    """Convenience entry point: <out>/<task>_0 .. _{num_demos-1}. Returns their paths."""
    fields = {"task": task, "out_dir": out, "num_demos": num_demos, "seed": seed}
    if quick:
        fields = {**QUICK, **fields}
    metrics = run_make_demo(MakeDemoConfig(**fields), progress=progress)
    return [Path(p) for p in metrics["demos"]]
