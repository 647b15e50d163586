"""Gripper action correction (paper Sec. III-C and appendix "Action Correction").

The observed gripper held S_a at the annotated gripper keypoint x_g. After substitution
the corresponding point of S_j is W_aj(x_g), so per frame the translation-only T^g_t in
the camera frame moves T_t x_g onto T_j(t) W_aj(x_g), and the action becomes

    a_t' = T_c2b T^g_t T_c2b^-1 a_t  =  a_t with its translation shifted by R_c2b t,

the appendix's closed form: only the rotation of the hand-eye calibration matters.

    offsets = gripper_offsets(poses_a, poses_j, x_g, w_xg)     # [L, 3] camera frame
    actions_j = correct_actions(actions, offsets, T_c2b)       # [L, 4, 4] base frame
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shapegen_jax.geometry import se3


def _apply(transform: jnp.ndarray, point: jnp.ndarray) -> jnp.ndarray:
    """[4, 4] x [3] -> [3]."""
    return transform[:3, :3] @ point + transform[:3, 3]


@jax.jit
def gripper_offsets(poses_a: jnp.ndarray, poses_j: jnp.ndarray, keypoint_a: jnp.ndarray,
                    keypoint_j: jnp.ndarray) -> jnp.ndarray:
    """Translations t of T^g_t, vmapped over frames.

    poses_a: [L, 4, 4] S_a -> camera (T_t); poses_j: [L, 4, 4] S_j -> camera (T_j(t));
    keypoint_a: [3] x_g in S_a's frame; keypoint_j: [3] W_aj(x_g) in S_j's frame.
    Returns [L, 3] camera-frame offsets, T^g_t = translation(t).
    """
    step = lambda pa, pj: _apply(pj, keypoint_j) - _apply(pa, keypoint_a)
    return jax.vmap(step)(poses_a, poses_j)


@jax.jit
def correct_actions(actions: jnp.ndarray, offsets: jnp.ndarray,
                    camera_to_base: jnp.ndarray) -> jnp.ndarray:
    """a_t' by the closed form, vmapped over frames.

    actions: [L, 4, 4] end-effector -> base; offsets: [L, 3] camera-frame t of T^g_t;
    camera_to_base: [4, 4] T_c2b (p_b = T_c2b p_c). Returns [L, 4, 4].
    """
    def step(action, offset):
        return action.at[:3, 3].add(camera_to_base[:3, :3] @ offset)

    return jax.vmap(step)(actions, offsets)


def correct_actions_matrix(actions: jnp.ndarray, offsets: jnp.ndarray,
                           camera_to_base: jnp.ndarray) -> jnp.ndarray:
    """a_t' = T_c2b T^g_t T_c2b^-1 a_t as the literal matrix product: the reference the
    closed form is tested against. Same shapes as `correct_actions`."""
    return se3.compose(camera_to_base, se3.translation(offsets), se3.invert(camera_to_base),
                       actions)
