"""The embedded kinematic tabletop world that records source demos without a robot.

  world.py   camera (D435 depth intrinsics, T_c2b), table, rack / block props, gripper
             and arm geometry as analytic primitives (meshes + signed distances)
  render.py  World: depth and per-object masks by open3d ray casting, for any object
             meshes at any poses (source demos, replays, ground-truth renders)
  expert.py  the scripted expert of the 4 tasks and its annotation.json
  make.py    run_make_demo / make_demos: expert -> frames -> demo folder (+ world.json)

    python experiments/make_demo.py --task hang_mug --num_demos 5   # demos/hang_mug_0..4
"""

from shapegen_jax.demo.synthetic.expert import TASKS, Episode, annotation_for, run_expert
from shapegen_jax.demo.synthetic.make import (QUICK, MakeDemoConfig, load_world, make_demos,
                                              record_episode, run_make_demo)
from shapegen_jax.demo.synthetic.render import Frame, World
from shapegen_jax.demo.synthetic.world import Camera, Layout, make_camera

__all__ = [
    "TASKS", "Episode", "annotation_for", "run_expert", "QUICK", "MakeDemoConfig",
    "load_world", "make_demos", "record_episode", "run_make_demo", "Frame", "World",
    "Camera", "Layout", "make_camera",
]
