"""Neural SDF modules and the vmapped SDF fit."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from shapegen_jax.errors import CheckpointError, ConfigError
from shapegen_jax.evaluation.reconstruction import chamfer_and_normals, extract_meshes
from shapegen_jax.models.hash_grid import HashGridEncoding, level_layout
from shapegen_jax.models.sdf import SDFModelConfig, make_sdf_model
from shapegen_jax.training import checkpoint as checkpoint_lib, loop
from shapegen_jax.training.fit_sdf import (SDFFitConfig, evaluate_sdf, fit_sdfs, shape_keys,
                                           stack_samples)

TINY_MODEL = SDFModelConfig(num_levels=4, log2_table_size=10, min_resolution=4,
                            max_resolution=32, hidden_dim=16, num_hidden_layers=1)


def sphere_samples(n, radius, seed):
    points = np.random.default_rng(seed).uniform(-0.05, 1.05, (n, 3)).astype(np.float32)
    return points, (np.linalg.norm(points - 0.5, axis=1) - radius).astype(np.float32)


def test_level_layout_dense_then_hashed():
    res, sizes, offsets, dense = level_layout(6, 12, 4, 64)
    assert res[0] == 4 and res[-1] == 64
    assert np.all(np.diff(res) > 0)
    # Coarse levels fit densely; fine ones are capped at the table size.
    assert dense[0] and not dense[-1]
    np.testing.assert_array_equal(sizes[dense], (res[dense] + 1) ** 3)
    assert np.all(sizes[~dense] == 2 ** 12)
    np.testing.assert_array_equal(offsets[1:], np.cumsum(sizes)[:-1])


def test_dense_level_has_no_collisions():
    # One dense level: every grid vertex must own its own table entry, so a table whose
    # entries are their own index reproduces trilinear interpolation of that index.
    enc = HashGridEncoding(num_levels=1, features_per_level=1, log2_table_size=12,
                           min_resolution=8, max_resolution=8)
    table = jnp.arange(9 ** 3, dtype=jnp.float32)[:, None]
    vertices = np.stack(np.meshgrid(*[np.arange(9)] * 3, indexing="ij"), -1).reshape(-1, 3)
    out = enc.apply({"params": {"table": table}}, jnp.asarray(vertices / 8.0, jnp.float32))
    expected = vertices[:, 0] + 9 * vertices[:, 1] + 81 * vertices[:, 2]
    np.testing.assert_allclose(np.asarray(out[:, 0]), expected, atol=1e-3)


@pytest.mark.parametrize("kind", ["hash_grid", "pe_mlp"])
def test_sdf_model_shapes_and_spatial_gradient(kind):
    model = make_sdf_model(SDFModelConfig(kind=kind, num_levels=4, log2_table_size=10,
                                          hidden_dim=16, num_frequencies=4))
    points = jax.random.uniform(jax.random.PRNGKey(0), (7, 3))
    # Jitted: eagerly, every op of the model would dispatch and compile on its own.
    params = jax.jit(model.init)(jax.random.PRNGKey(1), points)
    assert jax.jit(model.apply)(params, points).shape == (7,)
    grad = jax.jit(jax.vmap(jax.grad(lambda p: model.apply(params, p[None])[0])))(points)
    assert grad.shape == (7, 3) and np.all(np.isfinite(np.asarray(grad)))


def test_sdf_grows_by_distance_outside_domain():
    model = make_sdf_model(TINY_MODEL)
    params = jax.jit(model.init)(jax.random.PRNGKey(1), jnp.zeros((1, 3)))
    inside = jnp.array([[1.05, 0.5, 0.5]])
    outside = jnp.array([[1.35, 0.5, 0.5]])
    apply = jax.jit(model.apply)
    diff = apply(params, outside) - apply(params, inside)
    np.testing.assert_allclose(np.asarray(diff), 0.3, atol=1e-5)


def test_bad_sdf_config_raises():
    with pytest.raises(ConfigError, match="kind"):
        SDFModelConfig(kind="octree")
    with pytest.raises(ConfigError, match="steps"):
        SDFFitConfig(steps=0)


def _tiny_fit_config(**kwargs):
    base = dict(model=TINY_MODEL, steps=30, batch_size=256, steps_per_call=10,
                checkpoint_every=0)
    base.update(kwargs)
    return SDFFitConfig(**base)


def _two_spheres():
    """Samples of two spheres (4000 and 3000 rows, padded), their keys [2, 2]."""
    sets = [sphere_samples(4000, 0.3, 0), sphere_samples(3000, 0.2, 1)]
    return sets, stack_samples([s[0] for s in sets], [s[1] for s in sets]), shape_keys(3, 2)


def test_vmapped_fit_equals_sequential_fits():
    sets, data, keys = _two_spheres()
    config = _tiny_fit_config()
    both = fit_sdfs(data, keys, config, progress=False)
    for k in range(2):
        single = stack_samples([sets[k][0]], [sets[k][1]])
        alone = fit_sdfs(single, keys[k:k + 1], config, progress=False)
        np.testing.assert_allclose(both.losses[k], alone.losses[0], rtol=2e-4, atol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(both.params),
                        jax.tree_util.tree_leaves(alone.params)):
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[0]), rtol=2e-3, atol=2e-5)


_SHARDED_SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    import test_sdf_models as t
    assert len(jax.devices()) == 4, jax.devices()
    _, data, keys = t._two_spheres()
    result = t.fit_sdfs(data, keys, t._tiny_fit_config(), progress=False)  # K = 2 -> 4 devices
    leaves = jax.tree_util.tree_leaves(result.params)
    np.savez(sys.argv[2], losses=result.losses, *[np.asarray(a) for a in leaves])
""")


def test_sharded_fit_equals_single_device(run_on_four_devices):
    sharded = run_on_four_devices(_SHARDED_SCRIPT, timeout=300)
    _, data, keys = _two_spheres()
    single = fit_sdfs(data, keys, _tiny_fit_config(), progress=False)  # this process: 1 device
    np.testing.assert_allclose(sharded["losses"], single.losses, rtol=1e-5, atol=1e-7)
    for i, leaf in enumerate(jax.tree_util.tree_leaves(single.params)):
        assert sharded[f"arr_{i}"].shape[0] == 2  # the padding shapes were dropped
        np.testing.assert_allclose(sharded[f"arr_{i}"], np.asarray(leaf), rtol=1e-5, atol=1e-6)


def test_fit_resumes_after_interruption(tmp_path, monkeypatch):
    points, sdf = sphere_samples(4000, 0.3, 0)
    data = stack_samples([points], [sdf])
    keys = shape_keys(0, 1)
    config = _tiny_fit_config(checkpoint_every=10)
    reference = fit_sdfs(data, keys, _tiny_fit_config(), progress=False)

    original = checkpoint_lib.TrainingCheckpointer.maybe_save

    def save_then_die(self, step, state, force=False):
        original(self, step, state, force)
        if step == 20:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint_lib.TrainingCheckpointer, "maybe_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        fit_sdfs(data, keys, config, checkpoint_dir=tmp_path / "ckpt", progress=False)
    monkeypatch.setattr(checkpoint_lib.TrainingCheckpointer, "maybe_save", original)
    resumed = fit_sdfs(data, keys, config, checkpoint_dir=tmp_path / "ckpt", progress=False)
    assert np.all(resumed.losses[:, :20] == 0)  # those steps were not run again
    np.testing.assert_allclose(resumed.losses[:, 20:], reference.losses[:, 20:], rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(resumed.params),
                    jax.tree_util.tree_leaves(reference.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_checkpoint_of_another_run_is_refused(tmp_path):
    points, sdf = sphere_samples(2000, 0.3, 0)
    data = stack_samples([points], [sdf])
    fit_sdfs(data, shape_keys(0, 1), _tiny_fit_config(checkpoint_every=10),
             checkpoint_dir=tmp_path, progress=False)
    with pytest.raises(CheckpointError, match="different run"):
        fit_sdfs(data, shape_keys(1, 1), _tiny_fit_config(checkpoint_every=10),
                 checkpoint_dir=tmp_path, progress=False)


def test_corrupt_checkpoint_is_reported(tmp_path):
    points, sdf = sphere_samples(2000, 0.3, 0)
    data = stack_samples([points], [sdf])
    config = _tiny_fit_config(checkpoint_every=10)
    fit_sdfs(data, shape_keys(0, 1), config, checkpoint_dir=tmp_path, progress=False)
    for f in (tmp_path / "30").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="corrupt"):
        fit_sdfs(data, shape_keys(0, 1), config, checkpoint_dir=tmp_path, progress=False)


def test_fit_recovers_a_sphere():
    points, sdf = sphere_samples(60000, 0.3, 0)
    data = stack_samples([points], [sdf])
    config = SDFFitConfig(model=SDFModelConfig(num_levels=6, log2_table_size=12,
                                               max_resolution=64, hidden_dim=32),
                          steps=300, batch_size=2048, checkpoint_every=0)
    result = fit_sdfs(data, shape_keys(0, 1), config, progress=False)
    held_out, truth = sphere_samples(5000, 0.3, 9)
    predicted = evaluate_sdf(config.model, result.params, held_out[None])[0]
    near = np.abs(truth) < 0.1
    assert np.mean(np.abs(predicted[near] - truth[near])) < 0.01  # untrained: ~0.3
    mesh = extract_meshes(config.model, result.params, resolution=48)[0]
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    sphere.apply_translation([0.5, 0.5, 0.5])
    chamfer, consistency = chamfer_and_normals(mesh, sphere, num_points=5000)
    assert chamfer < 0.01 and consistency > 0.95


def test_fit_never_reads_the_padding():
    """stack_samples pads each shape to a bucket length; NaN in every padded row leaves
    the fit as it is (a batch that drew one would make the loss NaN)."""
    sets, data, keys = _two_spheres()
    assert data.points.shape[1] == loop.bucket_length(4000) > 4000
    rows = np.arange(data.points.shape[1])[None, :] >= np.asarray(data.counts)[:, None]
    poisoned = stack_samples([s[0] for s in sets], [s[1] for s in sets])
    poisoned.points = jnp.where(rows[..., None], jnp.nan, poisoned.points)
    poisoned.sdf = jnp.where(rows, jnp.nan, poisoned.sdf)
    config = _tiny_fit_config()
    clean = fit_sdfs(data, keys, config, progress=False)
    dirty = fit_sdfs(poisoned, keys, config, progress=False)
    np.testing.assert_array_equal(clean.losses, dirty.losses)
