"""The LSTM warp module, and a tiny end-to-end warp fit between two fitted spheres."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shapegen_jax.errors import ConfigError
from shapegen_jax.models.sdf import SDFModelConfig
from shapegen_jax.models.warp import FORGET_GATE_BIAS, WarpModelConfig, make_warp_model
from shapegen_jax.training.fit_sdf import (SDFFitConfig, evaluate_sdf, fit_sdfs, shape_keys,
                                           stack_samples)
from shapegen_jax.training.fit_warp import (WarpFitConfig, apply_warps, fit_warps,
                                            near_surface)


@pytest.mark.parametrize("residual", [True, False])
def test_warp_is_identity_at_init(residual):
    config = WarpModelConfig(hidden_size=32, steps=8, residual=residual)
    model = make_warp_model(config)
    points = jax.random.uniform(jax.random.PRNGKey(0), (500, 3), minval=-0.05, maxval=1.05)
    params = jax.jit(model.init)(jax.random.PRNGKey(1), points)
    warped, intermediates = jax.jit(model.apply)(params, points)
    assert warped.shape == (500, 3) and intermediates.shape == (4, 500, 3)
    np.testing.assert_array_equal(np.asarray(intermediates[-1]), np.asarray(warped))
    assert np.abs(np.asarray(warped - points)).max() < 1e-3
    lstm = params["params"]["step"]["lstm"]
    # The residual variant reads [p, x], the plain one p only.
    assert lstm["input"]["kernel"].shape == (6 if residual else 3, 4 * 32)
    bias = np.asarray(lstm["recurrent"]["bias"])
    np.testing.assert_array_equal(bias[32:64], FORGET_GATE_BIAS)
    np.testing.assert_array_equal(np.delete(bias, np.s_[32:64]), 0.0)


def test_warp_gradients_are_finite():
    model = make_warp_model(WarpModelConfig(hidden_size=16, steps=4))
    points = jax.random.uniform(jax.random.PRNGKey(2), (64, 3))
    params = jax.jit(model.init)(jax.random.PRNGKey(3), points)
    grads = jax.jit(jax.grad(lambda p: jnp.sum(model.apply(p, points)[0] ** 2)))(params)
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves)
    assert any(np.abs(np.asarray(g)).max() > 0 for g in leaves)


def test_bad_warp_config_raises():
    with pytest.raises(ConfigError, match="multiple of 4"):
        WarpModelConfig(steps=6)
    with pytest.raises(ConfigError, match="hidden_size"):
        WarpModelConfig(hidden_size=0)
    with pytest.raises(ConfigError, match="curriculum_tolerances"):
        WarpFitConfig(curriculum_tolerances=(0.0,))


def _sphere_samples(n, radius, seed):
    points = np.random.default_rng(seed).uniform(-0.05, 1.05, (n, 3)).astype(np.float32)
    return points, (np.linalg.norm(points - 0.5, axis=1) - radius).astype(np.float32)


def test_warp_maps_sphere_onto_bigger_sphere():
    # Two tiny neural SDFs (spheres of radius 0.3 and 0.4), then the warp between them.
    sdf_model = SDFModelConfig(num_levels=4, log2_table_size=10, min_resolution=4,
                               max_resolution=32, hidden_dim=16, num_hidden_layers=1)
    sets = [_sphere_samples(20000, 0.3, 0), _sphere_samples(20000, 0.4, 1)]
    data = stack_samples([s[0] for s in sets], [s[1] for s in sets])
    sdfs = fit_sdfs(data, shape_keys(0, 2), SDFFitConfig(
        model=sdf_model, steps=200, batch_size=2048, checkpoint_every=0), progress=False)
    source = jax.tree_util.tree_map(lambda a: a[:1], sdfs.params)
    target = jax.tree_util.tree_map(lambda a: a[1:], sdfs.params)
    points, _ = near_surface(*sets[0], band=0.2)
    source_sdf = evaluate_sdf(sdf_model, source, points[None])[0]  # f_i(x), the paper's L_sdf
    config = WarpFitConfig(model=WarpModelConfig(hidden_size=16), steps=150, batch_size=512,
                           learning_rate=5e-3, pointpair_anchors=64, steps_per_call=50,
                           checkpoint_every=0, coverage_weight=0.0)
    result = fit_warps(points, source_sdf, target, sdf_model, shape_keys(5, 1), config,
                       progress=False)
    assert result.losses.shape == (1, 150, 4)
    assert result.losses[0, -10:, 0].mean() < 0.2 * result.losses[0, 0, 0]

    directions = np.random.default_rng(3).normal(size=(1000, 3))
    surface = 0.5 + 0.3 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    warped = apply_warps(config.model, result.params, surface[None].astype(np.float32))
    on_target = evaluate_sdf(sdf_model, target, warped)[0]
    true_error = np.abs(np.linalg.norm(warped[0] - 0.5, axis=1) - 0.4)
    # The identity is 0.1 off; the warp lands on the target surface.
    assert np.abs(on_target).mean() < 0.02 and true_error.mean() < 0.02
    assert true_error.max() < 0.06
