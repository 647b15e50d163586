"""Warp-training losses and the vmapped, sharded, resumable warp fit."""

import dataclasses
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shapegen_jax.errors import CheckpointError, ConfigError
from shapegen_jax.models.sdf import SDFModelConfig
from shapegen_jax.geometry.cpd import CPDConfig, nonrigid_cpd
from shapegen_jax.models.warp import WarpModelConfig, start_points, with_prealign
from shapegen_jax.training import checkpoint as checkpoint_lib
from shapegen_jax.training import losses
from shapegen_jax.training.fit_sdf import SDFFitConfig, init_sdf_params, shape_keys
from shapegen_jax.training.fit_warp import (WarpFitConfig, apply_warps, bbox_prealign,
                                            fit_warps, init_warp_params, warp_start_fields)

TINY_SDF = SDFModelConfig(num_levels=4, log2_table_size=10, min_resolution=4,
                          max_resolution=32, hidden_dim=16, num_hidden_layers=1)
# One config for every fit below, so the jitted step compiles once per shape of K.
# The paper's loss (no L_cov), which needs no surface points; the coverage test adds it.
TINY = WarpFitConfig(model=WarpModelConfig(hidden_size=8, steps=4), steps=30, batch_size=128,
                     learning_rate=5e-3, pointpair_anchors=16, steps_per_call=10,
                     checkpoint_every=10, coverage_weight=0.0)


# --- losses -------------------------------------------------------------------------

def test_sdf_consistency_clamps_both_sides():
    warped = jnp.array([[0.3, -0.01, 0.02]])
    source = jnp.array([0.5, 0.01, -0.02])
    # |0.1 - 0.1| = 0 (both clamped), |-0.01 - 0.01|, |0.02 + 0.02|.
    loss = losses.sdf_consistency_loss(warped, source, clamp=0.1)
    np.testing.assert_allclose(float(loss), (0.0 + 0.02 + 0.04) / 3, rtol=1e-6)


def test_sdf_curriculum_dead_zones_and_sign_weights():
    warped = jnp.array([[0.05], [0.05]])
    source = jnp.array([0.08])
    # Level 0: error 0.03 inside its 0.04 dead zone. Level 1: 0.03 - 0.01, and the warped
    # value is on the surface side of the source (sgn(gt) sgn(gt - pred) = 1): x (1 + 0.5).
    loss = losses.sdf_consistency_loss(warped, source, 0.1, tolerances=(0.04, 0.01),
                                       sign_weights=(0.0, 0.5))
    np.testing.assert_allclose(float(loss), (0.0 + 0.02 * 1.5) / 2, rtol=1e-5)


def test_pointwise_huber_values_and_finite_gradient_at_zero():
    points = jnp.zeros((2, 3))
    warped = jnp.array([[[0.1, 0.0, 0.0], [0.0, 0.0, 0.5]]])
    delta = 0.2
    expected = (0.5 * 0.1 ** 2 + (delta * 0.5 - 0.5 * delta ** 2)) / 2
    np.testing.assert_allclose(float(losses.pointwise_loss(warped, points, delta)), expected,
                               rtol=1e-6)
    # The identity warp has zero displacement everywhere: sqrt's gradient would be inf.
    grad = jax.jit(jax.grad(lambda w: losses.pointwise_loss(w, points, delta)))(
        jnp.zeros((1, 2, 3)))
    assert np.all(np.isfinite(np.asarray(grad))) and np.all(np.asarray(grad) == 0)


def test_point_pair_zero_for_rigid_translation_with_finite_gradient():
    points = jax.random.uniform(jax.random.PRNGKey(0), (40, 3))
    translation = jnp.broadcast_to(jnp.array([0.1, -0.2, 0.05]), points.shape)
    loss, grad = jax.jit(jax.value_and_grad(
        lambda d: losses.point_pair_loss(points, d, 8, 0.5, 5e-4)))(translation)
    assert float(loss) == 0.0
    assert np.all(np.isfinite(np.asarray(grad)))


def test_point_pair_hand_example():
    points = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    moves = jnp.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    # One anchor (point 0) against points 1 and 2: stretch ratios 3 / 1 and 0 / 2.
    loss = losses.point_pair_loss(points, moves, 1, epsilon=0.5, distance_floor=0.0)
    np.testing.assert_allclose(float(loss), (2.5 + 0.0) / 2, rtol=1e-6)


def test_coverage_zero_on_covered_target_and_finite_gradient():
    # A lattice of spacing 1: a point shifted by 0.3 stays nearest to its own original.
    target = jnp.asarray(np.stack(np.meshgrid(*[np.arange(3.0)] * 3), -1).reshape(-1, 3),
                         jnp.float32)
    shifted = target + jnp.asarray([0.3, 0.0, 0.0])
    warped = jnp.concatenate([target, shifted])  # covers every target point exactly
    assert float(losses.coverage_loss(warped, target)) == 0.0
    grad = jax.jit(jax.grad(lambda w: losses.coverage_loss(w, target)))(warped)
    assert np.all(np.isfinite(np.asarray(grad)))
    np.testing.assert_allclose(float(losses.coverage_loss(shifted, target)), 0.3, rtol=1e-5)
    # One point too few: the uncovered target point pays its distance to the nearest.
    partial = float(losses.coverage_loss(target[1:], target))
    np.testing.assert_allclose(partial, 1.0 / len(target), rtol=1e-5)


def test_coverage_with_normals_skips_the_wall_behind():
    # A target point on an outer wall (normal +x). The nearest source point is the inner
    # wall 0.1 behind it (normal -x); the outward-facing one is 0.2 ahead.
    target = jnp.asarray([[1.0, 0.0, 0.0]])
    target_normals = jnp.asarray([[1.0, 0.0, 0.0]])
    warped = jnp.asarray([[0.9, 0.0, 0.0], [1.2, 0.0, 0.0]])
    normals = jnp.asarray([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(float(losses.coverage_loss(warped, target)), 0.1, rtol=1e-5)
    np.testing.assert_allclose(float(losses.coverage_loss(warped, target, normals,
                                                          target_normals)), 0.2, rtol=1e-5)
    # A single sheet's zero normal faces both ways: it pairs like any.
    sheet = jnp.asarray([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(float(losses.coverage_loss(warped, target, sheet,
                                                          target_normals)), 0.1, rtol=1e-5)
    # No source point faces the target's way: the nearest of all, as without normals.
    np.testing.assert_allclose(float(losses.coverage_loss(warped, target, -jnp.abs(normals),
                                                          target_normals)), 0.1, rtol=1e-5)


def test_coverage_with_part_classes_pairs_within_a_part():
    # A spout point (class 1) whose nearest warped source point is the body's (class 0,
    # 0.1 away); the source's spout point is 0.3 away, and it is the one paired.
    target = jnp.asarray([[1.0, 0.0, 0.0]])
    warped = jnp.asarray([[1.1, 0.0, 0.0], [1.3, 0.0, 0.0]])
    one_hot = jnp.eye(3)
    body_spout, spout, body = one_hot[:2], one_hot[1:2], one_hot[:1]
    np.testing.assert_allclose(float(losses.coverage_loss(warped, target, body_spout,
                                                          spout)), 0.3, rtol=1e-5)
    np.testing.assert_allclose(float(losses.coverage_loss(warped, target, body_spout,
                                                          body)), 0.1, rtol=1e-5)


def test_regularisation_schedules():
    weights = [losses.regularisation_weights(s, 1000, 0.01, 0.005, 0.05)
               for s in (0, 25, 45, 50, 999)]
    pw, pp = np.array([[float(a), float(b)] for a, b in weights]).T
    np.testing.assert_allclose(pw, [0.1, 0.05, 0.01, 0.01, 0.01], rtol=1e-5)
    np.testing.assert_allclose(pp, [0.0, 0.0025, 0.0045, 0.005, 0.005], rtol=1e-5)


# --- fits ---------------------------------------------------------------------------
# Every fit uses per-warp sources padded to SOURCE_ROWS and the TINY config, so all K = 1
# fits (looped, resumed, the sharded reference) share one compiled step. The shared-source
# path is exercised by the end-to-end test in test_warp.py.

SOURCE_ROWS = 900


def _sources(lengths, seed=0):
    """Per-warp sphere samples, padded: points [K, 900, 3], sdf [K, 900], counts [K]."""
    points = np.zeros((len(lengths), SOURCE_ROWS, 3), np.float32)
    sdf = np.zeros((len(lengths), SOURCE_ROWS), np.float32)
    for k, n in enumerate(lengths):
        p = np.random.default_rng(seed + k).uniform(0.1, 0.9, (n, 3)).astype(np.float32)
        points[k, :n], sdf[k, :n] = p, np.linalg.norm(p - 0.5, axis=1) - 0.3
    return points, sdf, np.asarray(lengths, np.int32)


# Untrained target SDFs do for equality tests. One jitted init looped over the keys
# compiles once for every K (eager init would compile op by op).
_init_target = jax.jit(
    lambda key: init_sdf_params(SDFFitConfig(model=TINY_SDF), key[None]))


def _targets(num, seed=1):
    trees = [_init_target(key) for key in np.asarray(shape_keys(seed, num))]
    return jax.tree_util.tree_map(lambda *a: jnp.asarray(np.concatenate(a)), *trees)


def _slice(tree, k):
    # Host-side: eager slicing of device arrays compiles a program per leaf shape.
    return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[k:k + 1]), tree)


def _fit_one(points, sdf, counts, targets, keys, k, **kwargs):
    """Warp k of a stacked problem, fitted on its own (K = 1)."""
    return fit_warps(points[k:k + 1], sdf[k:k + 1], _slice(targets, k), TINY_SDF,
                     keys[k:k + 1], TINY, source_counts=counts[k:k + 1], progress=False,
                     **kwargs)


def test_vmapped_fit_equals_looped_fits():
    points, sdf, counts = _sources([900, 600])
    targets, keys = _targets(2), shape_keys(3, 2)
    both = fit_warps(points, sdf, targets, TINY_SDF, keys, TINY, source_counts=counts,
                     progress=False)
    assert both.losses.shape == (2, 30, 4) and both.totals.shape == (2, 30)
    assert np.all(np.isfinite(both.losses))
    for k in range(2):
        alone = _fit_one(points, sdf, counts, targets, keys, k)
        np.testing.assert_allclose(both.losses[k], alone.losses[0], rtol=2e-4, atol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(both.params),
                        jax.tree_util.tree_leaves(alone.params)):
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[0]), rtol=2e-3,
                                       atol=2e-5)


def test_vmapped_fit_with_coverage_equals_looped_fits():
    config = dataclasses.replace(TINY, coverage_weight=1.0, coverage_points=64,
                                 coverage_pairing="nearest")
    points, sdf, counts = _sources([900, 600])
    targets, keys = _targets(2), shape_keys(3, 2)
    rng = np.random.default_rng(5)
    source_surface = rng.uniform(0.2, 0.8, (2, 300, 3)).astype(np.float32)
    target_surface = rng.uniform(0.1, 0.9, (2, 200, 3)).astype(np.float32)
    both = fit_warps(points, sdf, targets, TINY_SDF, keys, config, source_counts=counts,
                     source_surface=source_surface, target_surface=target_surface,
                     progress=False)
    assert np.all(both.losses[:, :, 3] > 0)
    for k in range(2):
        alone = fit_warps(points[k:k + 1], sdf[k:k + 1], _slice(targets, k), TINY_SDF,
                          keys[k:k + 1], config, source_counts=counts[k:k + 1],
                          source_surface=source_surface[k:k + 1],
                          target_surface=target_surface[k:k + 1], progress=False)
        np.testing.assert_allclose(both.losses[k], alone.losses[0], rtol=2e-4, atol=1e-6)
    with pytest.raises(ConfigError, match="source_surface"):
        fit_warps(points, sdf, targets, TINY_SDF, keys, config, progress=False)
    # Pairing by normals needs the normals beside the points.
    with pytest.raises(ConfigError, match=r"source_surface must be \[\.\.\., N, 6\]"):
        fit_warps(points, sdf, targets, TINY_SDF, keys,
                  dataclasses.replace(config, coverage_pairing="normals"),
                  source_counts=counts, source_surface=source_surface,
                  target_surface=target_surface, progress=False)
    # So does pairing by part classes (the default), and an unknown pairing is refused.
    with pytest.raises(ConfigError, match=r"N, 6\] \(points and one-hot part classes\)"):
        fit_warps(points, sdf, targets, TINY_SDF, keys,
                  dataclasses.replace(config, coverage_pairing="parts"),
                  source_counts=counts, source_surface=source_surface,
                  target_surface=target_surface, progress=False)
    with pytest.raises(ConfigError, match="coverage_pairing must be one of nearest, normals"):
        dataclasses.replace(config, coverage_pairing="both")


def test_fit_resumes_after_interruption(tmp_path, monkeypatch):
    points, sdf, counts = _sources([800])
    targets, keys = _targets(1), shape_keys(0, 1)
    reference = _fit_one(points, sdf, counts, targets, keys, 0)

    original = checkpoint_lib.TrainingCheckpointer.maybe_save

    def save_then_die(self, step, state, force=False):
        original(self, step, state, force)
        if step == 20:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint_lib.TrainingCheckpointer, "maybe_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        _fit_one(points, sdf, counts, targets, keys, 0, checkpoint_dir=tmp_path / "c")
    monkeypatch.setattr(checkpoint_lib.TrainingCheckpointer, "maybe_save", original)
    resumed = _fit_one(points, sdf, counts, targets, keys, 0, checkpoint_dir=tmp_path / "c")
    assert np.all(resumed.losses[:, :20] == 0)  # those steps were not run again
    np.testing.assert_allclose(resumed.losses[:, 20:], reference.losses[:, 20:], rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(resumed.params),
                    jax.tree_util.tree_leaves(reference.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)

    with pytest.raises(CheckpointError, match="different run"):
        _fit_one(points, sdf, counts, targets, shape_keys(1, 1), 0,
                 checkpoint_dir=tmp_path / "c")


def test_bad_inputs_raise():
    points, sdf, counts = _sources([100, 100])
    with pytest.raises(ConfigError, match="target_sdf_params"):
        fit_warps(points, sdf, _targets(3), TINY_SDF, shape_keys(0, 2), TINY,
                  source_counts=counts, progress=False)
    with pytest.raises(ConfigError, match="steps"):
        WarpFitConfig(steps=0)


def test_apply_warps_routes_each_warp_and_chunks():
    config = WarpModelConfig(hidden_size=8, steps=4)
    params = init_warp_params(config, shape_keys(0, 2))
    # Warp 1 translates: each of the 4 steps adds b in the internal frame (2 x unit cube).
    b = np.array([0.01, -0.02, 0.03], np.float32)
    bias = params["params"]["step"]["affine"]["bias"]
    params["params"]["step"]["affine"]["bias"] = bias.at[1, 3:].set(b)
    points = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (2, 50, 3)))
    warped = apply_warps(config, params, points, chunk=16)  # 50 = 3 chunks + padding
    assert warped.shape == (2, 50, 3)
    np.testing.assert_allclose(warped[0], points[0], atol=1e-3)
    np.testing.assert_allclose(warped[1], points[1] + 4 * b / 2, atol=1e-3)
    shared = apply_warps(config, params, points[0], chunk=16)
    np.testing.assert_allclose(shared[0], warped[0], rtol=1e-6, atol=1e-7)


_SHARDED_SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    import test_fit_warp as t
    from shapegen_jax.training.fit_warp import fit_warps
    assert len(jax.devices()) == 4, jax.devices()
    points, sdf, counts = t._sources(t.SHARDED_LENGTHS)
    result = fit_warps(points, sdf, t._targets(3), t.TINY_SDF, t.shape_keys(7, 3), t.TINY,
                       source_counts=counts, progress=False)  # K = 3 padded to 4 devices
    leaves = jax.tree_util.tree_leaves(result.params)
    np.savez(sys.argv[2], losses=result.losses, *[np.asarray(a) for a in leaves])
""")
SHARDED_LENGTHS = [900, 700, 800]


def test_sharded_fit_equals_single_device(run_on_four_devices):
    sharded = run_on_four_devices(_SHARDED_SCRIPT, timeout=300)
    # The single-device reference: each warp fitted alone, in this (one-device) process.
    points, sdf, counts = _sources(SHARDED_LENGTHS)
    targets, keys = _targets(3), shape_keys(7, 3)
    for k in range(3):
        alone = _fit_one(points, sdf, counts, targets, keys, k)
        np.testing.assert_allclose(sharded["losses"][k], alone.losses[0], rtol=1e-5,
                                   atol=1e-7)
        leaves = jax.tree_util.tree_leaves(alone.params)
        for i, leaf in enumerate(leaves):
            assert sharded[f"arr_{i}"].shape[0] == 3  # the padding warp was dropped
            np.testing.assert_allclose(sharded[f"arr_{i}"][k], np.asarray(leaf[0]),
                                       rtol=1e-5, atol=1e-6)


# --- pre-alignment ------------------------------------------------------------------

def test_prealigned_warp_starts_as_the_per_axis_scaling():
    scale = bbox_prealign(np.array([1.0, 0.8, 0.6]), np.array([[1.0, 0.6, 0.9]]))
    np.testing.assert_allclose(scale, [[1.0, 0.75, 1.5]], rtol=1e-6)
    params = with_prealign(init_warp_params(TINY.model, shape_keys(0, 1)), {"scale": scale})
    points = np.random.default_rng(0).uniform(0.0, 1.0, (50, 3)).astype(np.float32)
    warped = apply_warps(TINY.model, params, points[None])[0]
    # The output layer starts at ~1e-5: the untrained warp is a(x), to that precision.
    np.testing.assert_allclose(warped, 0.5 + (points - 0.5) * scale[0], atol=1e-3)


def test_fit_carries_its_prealign_scale_and_regularises_motion_away_from_it():
    points, sdf, counts = _sources([900])
    scale = np.array([[1.0, 0.7, 1.3]], np.float32)
    config = dataclasses.replace(TINY, pointwise_weight=1e6)  # the LSTM may not move
    fitted = fit_warps(points, sdf, _targets(1), TINY_SDF, shape_keys(4, 1), config,
                       source_counts=counts, start_fields={"scale": scale}, progress=False)
    np.testing.assert_array_equal(np.asarray(fitted.params["prealign"]["scale"]), scale)
    warped = apply_warps(TINY.model, fitted.params, points[:, :200])[0]
    # Pinned by the pointwise term, the warp stays the pre-alignment, not the identity.
    start = 0.5 + (points[0, :200] - 0.5) * scale[0]
    moved = np.linalg.norm(warped - start, axis=1)
    # (Adam's steps have a fixed size whatever the weight, so "still" is ~lr x steps.)
    assert moved.mean() < 0.01 < 0.05 < np.linalg.norm(start - points[0, :200], axis=1).mean()
    plain = fit_warps(points, sdf, _targets(1), TINY_SDF, shape_keys(4, 1), config,
                      source_counts=counts, progress=False)
    np.testing.assert_array_equal(np.asarray(plain.params["prealign"]["scale"]), 1.0)
    off = dataclasses.replace(config, prealign=False)
    extents = (np.array([1.0, 0.8, 0.6]), np.array([[1.0, 0.6, 0.9]]))
    np.testing.assert_array_equal(warp_start_fields(None, None, *extents, off)["scale"], 1.0)
    np.testing.assert_allclose(warp_start_fields(None, None, *extents, config)["scale"],
                               [[1.0, 0.75, 1.5]], rtol=1e-6)


# --- the CPD start --------------------------------------------------------------------

CPD_START = dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, start_centres=120),
                                start_iterations=30)


def _blob(n, seed):
    """n points on an ellipsoid inside the unit cube [n, 3]."""
    direction = np.random.default_rng(seed).normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return 0.5 + direction * np.array([0.3, 0.25, 0.2])


def test_start_field_is_the_scaling_then_the_cpd_displacement():
    source, target = _blob(300, 0), _blob(300, 1) * np.array([1.0, 1.1, 0.9]) + 0.02
    field = nonrigid_cpd(source[:40], target[:40], CPDConfig(max_iterations=20))
    points = np.random.default_rng(2).uniform(0.2, 0.8, (64, 3))
    start = {"scale": np.ones(3, np.float32), "centres": field.source, "weights": field.weights,
             "width": np.float32(field.beta)}
    got = start_points({k: jnp.asarray(v, jnp.float32) for k, v in start.items()},
                       jnp.asarray(points, jnp.float32))
    # float32 (the weights cancel across the wide kernel): 1e-4 of the cube.
    np.testing.assert_allclose(np.asarray(got), field.transform(points), atol=1e-4)


def test_cpd_start_moves_the_source_onto_the_target_and_the_untrained_warp_is_it():
    source = _blob(400, 0)
    # The same points stretched and shifted: target[i] is where source[i] belongs.
    target = 0.5 + (source - 0.5) * np.array([1.0, 0.8, 1.2]) + [0.03, 0.0, -0.02]
    extents = (np.ptp(source, 0), np.ptp(target, 0)[None])
    scaled_only = warp_start_fields(source, target[None], *extents, TINY)
    fields = warp_start_fields(source, target[None], *extents, CPD_START)
    assert set(fields) == {"scale", "centres", "weights", "width"}
    assert fields["centres"].shape == fields["weights"].shape == (1, 120, 3)
    np.testing.assert_array_equal(fields["scale"], scaled_only["scale"])
    scaled = np.asarray(start_points({"scale": jnp.asarray(fields["scale"][0])},
                                     jnp.asarray(source, jnp.float32)))
    field = {k: jnp.asarray(v[0]) for k, v in fields.items()}
    moved = np.asarray(start_points(field, jnp.asarray(source, jnp.float32)))
    # The bbox scaling takes the stretch but not the shift; CPD's field takes the shift.
    error_scaled = np.linalg.norm(scaled - target, axis=1).mean()
    error_moved = np.linalg.norm(moved - target, axis=1).mean()
    assert error_moved < 0.75 * error_scaled and error_scaled > 0.03
    params = with_prealign(init_warp_params(CPD_START.model, shape_keys(0, 1)), fields)
    warped = apply_warps(CPD_START.model, params, source[None].astype(np.float32))[0]
    np.testing.assert_allclose(warped, moved, atol=1e-3)  # the output layer starts at ~1e-5


def test_fit_rejects_start_fields_of_the_wrong_shape():
    points, sdf, counts = _sources([300])
    message = r"start_fields\['centres'\] must have shape \(1, 120, 3\)"
    with pytest.raises(ConfigError, match=message):
        fit_warps(points, sdf, _targets(1), TINY_SDF, shape_keys(4, 1), CPD_START,
                  source_counts=counts, start_fields={"scale": np.ones((1, 3))},
                  progress=False)
