"""The embedded evaluation world: a kinematic tabletop with a calibrated depth camera, a
gripper on a two-link arm, props, scripted experts and the paper's success predicates.
There is no robot here, so demos are recorded and trajectories judged in this world.

  scene.py       camera (D435 depth intrinsics, T_c2b), table, rack / block props,
                 gripper and arm geometry as analytic primitives (meshes + signed distances)
  render.py      World: depth and per-object masks by open3d ray casting, for any object
                 meshes at any poses (source demos, replays, ground-truth renders)
  expert.py      the scripted expert of the paper's 4 tasks and its annotation.json
  recording.py   an expert episode -> a source-demo folder (+ world.json), and back
  predicates.py  the paper's evaluation protocol as geometric checks (REASONS)
  replay.py      ReplayObject, replay / replay_episode / replay_demo -> ReplayResult
"""
