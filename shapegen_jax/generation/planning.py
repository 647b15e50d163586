"""Steps 2 and 3 of generation: the per-frame transforms of one episode.

Function-aware alignment (T~ per functional, interpolated; T^ for functionals anchored
to another object; T_j(t) = T^_t T_t T~_t), then gripper action correction (T^g_t and
the corrected actions a_t'), all frames at once in jnp.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax.numpy as jnp
import numpy as np
import trimesh

from shapegen_jax.errors import ConfigError
from shapegen_jax.generation import alignment, clearance, gripper
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.substitution import Substitution
from shapegen_jax.geometry import transforms
from shapegen_jax.utils.cache import content_key


@dataclasses.dataclass(frozen=True)
class EpisodePlan:
    """The per-frame transforms of one episode (all [L, ...] float32 numpy).

    Attributes:
      keyframes: [F, 4, 4] T~_{t_i}; anchors_keyframes: [F, 4, 4] T^_{t_i}.
      alignments: [L, 4, 4] T~_t; anchors: [L, 4, 4] T^_t.
      poses: [L, 4, 4] T_j(t), S_j -> camera.
      offsets: [L, 3] camera-frame t of T^g_t (the approach clearance's push included).
      pushes: [L, 3] the approach clearance's share of offsets, camera frame.
      actions: [L, 4, 4] corrected a_t' in the base frame.
      anchor_poses: [L, 4, 4] the substituted anchor object -> camera, or None.
      grasp_shift: m the grasp was moved along the approach axis (plan_episode).
    """

    keyframes: np.ndarray
    anchor_keyframes: np.ndarray
    alignments: np.ndarray
    anchors: np.ndarray
    poses: np.ndarray
    offsets: np.ndarray
    actions: np.ndarray
    pushes: np.ndarray
    anchor_poses: np.ndarray | None = None
    grasp_shift: float = 0.0

    def objects(self, substitution: "Substitution") -> list[tuple[trimesh.Trimesh, np.ndarray]]:
        """(mesh, [L, 4, 4] poses -> camera) of every substituted object to draw."""
        out = [(substitution.mesh, self.poses)]
        if substitution.anchor is not None and self.anchor_poses is not None:
            out.append((substitution.anchor.mesh, self.anchor_poses))
        return out


def _padded(point_sets: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """[P_f, 3] sets -> padded [F, P, 3] and 0/1 weights [F, P]."""
    width = max(len(p) for p in point_sets)
    out = np.zeros((len(point_sets), width, 3), np.float32)
    weights = np.zeros((len(point_sets), width), np.float32)
    for i, points in enumerate(point_sets):
        out[i, :len(points)] = points
        weights[i, :len(points)] = 1.0
    return out, weights


def _keyframes(functionals, point_sets, mapped_sets, nofwa: bool):
    """(tstamps, T~_{t_i} [F, 4, 4]) of one object's functionals; identities when the
    object has no functionals or under nofwa."""
    if not functionals or nofwa:
        count = max(len(functionals), 1)
        return ([f.tstamp for f in functionals] or [0],
                np.tile(np.eye(4, dtype=np.float32), (count, 1, 1)))
    points, weights = _padded(point_sets)
    mapped, _ = _padded(mapped_sets)
    rigid = jnp.asarray([f.mode == "rigid" for f in functionals])
    return [f.tstamp for f in functionals], np.asarray(alignment.keyframe_alignments(
        jnp.asarray(points), jnp.asarray(mapped), jnp.asarray(weights), rigid))


# Separates the grasp shift's random stream from the other draws seeded by config.seed.
_GRASP_SHIFT_STREAM = 0x6A5


def grasp_shift_of(config: GenerationConfig, demo, ordinal: int) -> float:
    """The grasp shift (m along the approach axis) of episode `ordinal` of `demo`, uniform
    in config.grasp_shift and seeded by (config.seed, the demo's actions, ordinal): every
    share of a run and every rerun draws the same for the same episode, and demos draw
    apart, so a library shape is not held at one depth in every demo."""
    lo, hi = (float(v) for v in config.grasp_shift)
    if hi == lo:
        return lo
    demo_key = int(content_key(np.asarray(demo.actions, np.float32), length=8), 16)
    return float(np.random.default_rng(
        [config.seed, demo_key, ordinal, _GRASP_SHIFT_STREAM]).uniform(lo, hi))


def approach_axis(demo, poses_a: np.ndarray, poses_j: np.ndarray) -> np.ndarray:
    """The gripper's approach axis (the EE's z) at the first frame of the closing, in
    S_j's frame [3]; poses_a / poses_j: [L, 4, 4] S_a / S_j -> camera. Until the lift
    S_j is at rest, so this is the way the fingers went in."""
    frame = min(clearance.approach_window(demo.gripper, poses_a), demo.num_frames - 1)
    c2b = np.asarray(demo.camera.T_c2b, np.float64)
    axis_c = c2b[:3, :3].T @ np.asarray(demo.actions[frame], np.float64)[:3, 2]
    return np.asarray(poses_j[frame], np.float64)[:3, :3].T @ axis_c


def plan_episode(demo, substitution: Substitution,
                 config: GenerationConfig = GenerationConfig(),
                 grasp_shift: float = 0.0) -> EpisodePlan:
    """Steps 2 and 3: alignments, T_j(t), gripper offsets and corrected actions (jnp,
    all frames at once), under config's nofwa, nogac and approach_clearance. A
    substituted anchor object is aligned by its own functionals first, so that T^ can
    aim at where its anchor points now are.

    grasp_shift (m, `grasp_shift_of`): W_aj(x_g) moved along the approach axis, so the
    gripper holds S_j that much deeper (+) or shallower, while S_j follows T_j(t) as
    before: the hand moves about the object, not the object about the task. Needs the
    correction (x_g annotated, not nogac)."""
    nofwa, nogac = config.nofwa, config.nogac
    name = substitution.object_name
    source = demo.objects[name]
    annotation = demo.annotation.objects[name]
    functionals = annotation.functionals
    length = demo.num_frames
    poses_a = jnp.asarray(source.poses, jnp.float32)
    tstamps, keyframes = _keyframes(functionals, [f.points for f in functionals],
                                    substitution.functional_points, nofwa)
    anchor_poses = None
    anchor = substitution.anchor
    if anchor is not None:
        own = demo.annotation.objects[anchor.object_name].functionals
        anchor_tstamps, anchor_alignments = _keyframes(
            own, [f.points for f in own], anchor.functional_points, nofwa)
        anchor_poses = np.asarray(alignment.object_poses(
            jnp.asarray(demo.objects[anchor.object_name].poses, jnp.float32),
            alignment.interpolate_alignments(anchor_tstamps, anchor_alignments, length)))
    if not functionals or nofwa:
        anchor_keyframes = keyframes
    else:
        anchor_keyframes = _anchor_keyframes(demo, substitution, keyframes, anchor_poses)
    alignments = alignment.interpolate_alignments(tstamps, keyframes, length)
    anchors = alignment.interpolate_alignments(tstamps, anchor_keyframes, length)
    poses_j = alignment.object_poses(poses_a, alignments, anchors)
    corrected = (substitution.gripper_keypoint is not None
                 and annotation.gripper_keypoint is not None and not nogac)
    if grasp_shift and not corrected:
        raise ConfigError(f"grasp_shift: {grasp_shift} m needs the gripper action "
                          f"correction, which '{name}' does not get (nogac, or no x_g)")
    if not corrected:
        offsets = jnp.zeros((length, 3), jnp.float32)
    else:
        keypoint_j = np.asarray(substitution.gripper_keypoint, np.float64)
        if grasp_shift:
            keypoint_j = keypoint_j + grasp_shift * approach_axis(demo, np.asarray(poses_a),
                                                                  np.asarray(poses_j))
        offsets = gripper.gripper_offsets(
            poses_a, poses_j, jnp.asarray(annotation.gripper_keypoint, jnp.float32),
            jnp.asarray(keypoint_j, jnp.float32))
    c2b = jnp.asarray(demo.camera.T_c2b, jnp.float32)
    actions = gripper.correct_actions(jnp.asarray(demo.actions, jnp.float32), offsets, c2b)
    pushes = np.zeros((length, 3), np.float32)
    if corrected and config.approach_clearance > 0:
        pushes = _approach_pushes(demo, substitution, np.asarray(poses_a), np.asarray(poses_j),
                                  np.asarray(actions), config)
        offsets = offsets + jnp.asarray(pushes)
        actions = gripper.correct_actions(jnp.asarray(demo.actions, jnp.float32), offsets, c2b)
    return EpisodePlan(keyframes=np.asarray(keyframes), anchor_keyframes=np.asarray(
        anchor_keyframes), alignments=np.asarray(alignments), anchors=np.asarray(anchors),
        poses=np.asarray(poses_j), offsets=np.asarray(offsets), actions=np.asarray(actions),
        anchor_poses=anchor_poses, pushes=pushes, grasp_shift=float(grasp_shift))


def _approach_pushes(demo, substitution: Substitution, poses_a: np.ndarray,
                     poses_j: np.ndarray, actions: np.ndarray,
                     config: GenerationConfig) -> np.ndarray:
    """The approach clearance's camera-frame offsets [L, 3] (generation/clearance.py)
    for the gripper-corrected actions [L, 4, 4]; poses_a / poses_j: [L, 4, 4] S_a / S_j
    -> camera."""
    fingers = clearance.FingerGeometry(tuple(config.finger_size), config.finger_tip_reach)
    c2b = np.asarray(demo.camera.T_c2b, np.float64)
    window = clearance.approach_window(demo.gripper, poses_a)
    object_poses = np.einsum("ij,fjk->fik", c2b, poses_j)
    points = clearance.surface_points(substitution.mesh, actions, object_poses, window,
                                      seed=config.seed)
    push_b = clearance.approach_push(actions, demo.gripper, object_poses, points,
                                     config.approach_clearance, fingers, window)
    # Base-frame pushes to camera-frame offsets: correct_actions adds R_c2b t.
    return (push_b @ c2b[:3, :3]).astype(np.float32)


def _anchor_keyframes(demo, substitution: Substitution, keyframes: np.ndarray,
                      anchor_poses: np.ndarray | None) -> np.ndarray:
    """T^_{t_i} [F, 4, 4] for functionals with an anchor (identity for the rest).

    The anchor points sit in camera space where the source had them, or, when the
    anchor object is substituted (anchor_poses [L, 4, 4]), at T_m(t_i) W_am[Q]."""
    name = substitution.object_name
    functionals = demo.annotation.objects[name].functionals
    if not any(f.anchor_object for f in functionals):
        return np.tile(np.eye(4, dtype=np.float32), (len(functionals), 1, 1))
    points, weights = _padded([f.points for f in functionals])
    mapped, _ = _padded(substitution.functional_points)
    substituted = substitution.anchor is not None and anchor_poses is not None
    placeholder = np.zeros((1, 3))
    anchor_local, anchor_weights = _padded(
        [f.anchor_points if f.anchor_object else placeholder for f in functionals])
    anchor_mapped, _ = _padded(
        [substitution.anchor_points[i] if substituted and f.anchor_object else placeholder
         for i, f in enumerate(functionals)])
    poses = demo.objects[name].poses
    source_cam, new_cam, anchor_source, anchor_new = [], [], [], []
    for i, f in enumerate(functionals):
        pose = poses[f.tstamp]
        source_cam.append(transforms.apply(pose, points[i]))
        new_cam.append(transforms.apply(pose @ keyframes[i], mapped[i]))
        if not f.anchor_object:
            anchor_source.append(anchor_local[i])
            anchor_new.append(anchor_local[i])
            continue
        anchor_source.append(transforms.apply(demo.objects[f.anchor_object].poses[f.tstamp],
                                    anchor_local[i]))
        anchor_new.append(transforms.apply(anchor_poses[f.tstamp], anchor_mapped[i]) if substituted
                          else anchor_source[-1])
    as32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return np.asarray(alignment.anchor_offsets(
        as32(source_cam), as32(new_cam), as32(anchor_source), as32(anchor_new), weights,
        anchor_weights, jnp.asarray([bool(f.anchor_object) for f in functionals])))
