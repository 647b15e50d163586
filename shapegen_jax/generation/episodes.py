"""Generation of episodes, steps 1-5 for every (shape, scale) of a plugged source object:
substitution, planning, novel observations, and the zarr writer; optionally a screen
between planning and observing (the run's replay filter)."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Sequence

import numpy as np

from shapegen_jax.errors import GenerationError
from shapegen_jax.generation import sampling
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import SourceFrames, observe_episode
from shapegen_jax.generation.planning import EpisodePlan, grasp_shift_of, plan_episode
from shapegen_jax.generation.substitution import (AnchorSource, PointMapper, Substitution,
                                                  substitutions)
from shapegen_jax.generation.writer import EpisodeWriter
from shapegen_jax.geometry.raycast import ObjectRenderer
from shapegen_jax.training.fit_warp import LOSS_TERMS


def plug_losses(plugged: PointMapper) -> dict | None:
    """The last loss terms of S_a's warp W_a0 by name (LOSS_TERMS), or None for a
    mapper that is not a trained warp (a correspondence baseline)."""
    losses = getattr(plugged, "final_losses", None)
    return dict(zip(LOSS_TERMS, map(float, losses))) if losses else None


def episode_metadata(demo, substitution: Substitution, plan: EpisodePlan,
                     config: GenerationConfig, length: int, losses: dict | None = None,
                     ordinal: int | None = None) -> dict:
    functionals = demo.annotation.objects[substitution.object_name].functionals
    anchor = substitution.anchor
    return {
        "source_demo": str(demo.root), "episode": ordinal, "object": substitution.object_name,
        "shape": substitution.shape_name, "scale": substitution.scale,
        "scale_factor": substitution.scale_factor, "frames": length,
        "nofwa": config.nofwa, "nogac": config.nogac,
        "tstamps": [f.tstamp for f in functionals],
        "modes": [f.mode for f in functionals],
        "alignments": plan.keyframes.tolist(), "anchor_alignments": plan.anchor_keyframes.tolist(),
        "gripper_keypoint": (None if substitution.gripper_keypoint is None
                             else np.asarray(substitution.gripper_keypoint).tolist()),
        "max_gripper_offset_m": float(np.linalg.norm(plan.offsets, axis=1).max()),
        "approach_clearance": config.approach_clearance,
        "max_approach_push_m": float(np.linalg.norm(plan.pushes, axis=1).max()),
        "grasp_shift_m": plan.grasp_shift,
        "anchor_object": None if anchor is None else anchor.object_name,
        "anchor_shape": None if anchor is None else anchor.shape_name,
        "anchor_scale": None if anchor is None else anchor.scale,
        "anchor_scale_factor": None if anchor is None else anchor.scale_factor,
        "anchor_pose_t0": None if plan.anchor_poses is None else plan.anchor_poses[0].tolist(),
        "plug_losses": losses,
    }


@dataclasses.dataclass(frozen=True)
class EpisodeScreen:
    """A check of each planned episode before it is observed and written.

    judge(substitution, plan) -> a verdict {"success": bool, "reason": str | None, ...};
    an episode judged unsuccessful is neither observed nor written, and
    reject(metadata | {"verdict": verdict}) records it, so that it counts as done.
    """

    judge: Callable[[Substitution, EpisodePlan], dict]
    reject: Callable[[dict], None]


def generate_episodes(demo, plugged: PointMapper, object_name: str, indices: Sequence[int],
                      scales: Sequence[float], writer: EpisodeWriter, config: GenerationConfig,
                      frames: SourceFrames | None = None, progress: bool = True,
                      anchor: AnchorSource | None = None,
                      episodes: Sequence[int] | None = None,
                      screen: EpisodeScreen | None = None) -> dict:
    """Steps 1-5 for every (shape, scale), shapes outer, or for the ordinals `episodes`
    of that order only (None: all; `substitutions`). Each episode's metadata carries its
    ordinal ("episode"). screen: judges each plan first (EpisodeScreen). Returns timings
    and per-episode summaries (a screened episode's with its "verdict", a rejected
    one's with 0 frames)."""
    pool = sampling.SamplerPool(config.workers)
    try:
        return _generate_episodes(demo, plugged, object_name, indices, scales, writer, config,
                                  frames, progress, pool, anchor, episodes, screen)
    finally:
        pool.close()


def _generate_episodes(demo, plugged, object_name, indices, scales, writer, config, frames,
                       progress, pool, anchor, selected, screen) -> dict:
    timings: dict = {}
    ordinals = list(range(len(indices) * len(scales))) if selected is None else sorted(selected)
    subs = substitutions(demo, plugged, object_name, indices, scales, anchor, timings,
                         episodes=set(ordinals))
    began = time.perf_counter()
    removed = [object_name] + ([anchor.object_name] if anchor is not None else [])
    frames = frames or SourceFrames(demo, removed, config.max_frames)
    if not set(removed) <= frames.object_names:
        raise GenerationError(f"the shared source frames remove {sorted(frames.object_names)}"
                              f", but this run substitutes {removed}")
    timings["decode"] = time.perf_counter() - began
    renderers: dict = {}  # the anchor's meshes repeat across episodes

    def renderer_of(mesh):
        if id(mesh) not in renderers:
            renderers[id(mesh)] = (mesh, ObjectRenderer(
                mesh, demo.camera.intrinsics, demo.camera.width, demo.camera.height,
                config.render_max_faces))
        return renderers[id(mesh)][1]

    episodes = []
    start = time.perf_counter()
    for ordinal, sub in zip(ordinals, subs):
        plan = plan_episode(demo, sub, config, grasp_shift_of(config, demo, ordinal))
        t_plan = time.perf_counter()
        timings["plan"] = timings.get("plan", 0.0) + t_plan - start
        verdict = None
        if screen is not None:
            verdict = screen.judge(sub, plan)
            timings["screen"] = timings.get("screen", 0.0) + time.perf_counter() - t_plan
            t_plan = time.perf_counter()
        summary = {"episode": ordinal, "shape": sub.shape_name, "scale": sub.scale,
                   "anchor_shape": sub.anchor.shape_name if sub.anchor else None,
                   "max_gripper_offset_m": float(np.linalg.norm(plan.offsets, axis=1).max())}
        judged = {} if verdict is None else {"verdict": verdict}
        if verdict is not None and not verdict["success"]:
            screen.reject(episode_metadata(demo, sub, plan, config, 0, plug_losses(plugged),
                                           ordinal) | judged)
            episodes.append(summary | judged | {"seconds": time.perf_counter() - start,
                                                "frames": 0})
            if progress:
                print(f"  [{len(episodes)}/{len(ordinals)}] {sub.shape_name} x{sub.scale:g}: "
                      f"left out, {verdict['reason']}: {verdict.get('message') or ''}")
            start = time.perf_counter()
            continue
        objects = [(renderer_of(mesh), poses) for mesh, poses in plan.objects(sub)]
        timings["scene"] = timings.get("scene", 0.0) + time.perf_counter() - t_plan
        points = observe_episode(frames, objects, plan.offsets, config, timings,
                                 seed=config.seed, pool=pool)
        t_write = time.perf_counter()
        length = frames.length
        writer.add_episode(points, plan.actions[:length], demo.gripper[:length],
                           episode_metadata(demo, sub, plan, config, length,
                                            plug_losses(plugged), ordinal) | judged)
        timings["write"] = timings.get("write", 0.0) + time.perf_counter() - t_write
        renderers.pop(id(sub.mesh), None)
        episodes.append(summary | judged | {"seconds": time.perf_counter() - start,
                                            "frames": length})
        if progress:
            extra = (f" (anchor {sub.anchor.shape_name} x{sub.anchor.scale:g})"
                     if sub.anchor else "")
            print(f"  [{len(episodes)}/{len(ordinals)}] {sub.shape_name} "
                  f"x{sub.scale:g}{extra}: {length} frames in {episodes[-1]['seconds']:.1f} s")
        start = time.perf_counter()
    return {"timings": timings, "episodes": episodes}
