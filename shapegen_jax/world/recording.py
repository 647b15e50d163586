"""Records an expert episode of the embedded world as a source-demo folder, and turns a
recorded folder back into its world.

    record_episode(run_expert("hang_mug", shape, rng), make_camera(), Path("demos/x"))
    world, record = load_world("demos/x")

Each folder is a complete source demo (shapegen_jax/demo/schema.py) plus world.json,
what a replay needs to rebuild the same world: the camera, the props, the source
shapes' (category, seed), their start poses (base frame) and the expert's event frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from shapegen_jax.demo.schema import CameraMeta
from shapegen_jax.demo.write import write_demo
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.world import expert as E
from shapegen_jax.world import scene as W
from shapegen_jax.world.render import World

WORLD_FILE = "world.json"
# Source shapes when --object_seed is -1: a mug, and a side-handled kettle (grasped
# from behind, the common real-world kettle); both from LIBRARY_SEEDS but outside the
# default libraries (train_library.py: mugs 0-5; kettles the first 6 side-handled
# seeds, 1, 6, 9, 11, 14, 21), as a scanned object would be.
DEFAULT_SEEDS = {"mug": 6, "kettle": 23}


def load_world(demo_dir: str | Path) -> tuple[World, dict]:
    """The World of a demo written by record_episode, and its world.json record."""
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
