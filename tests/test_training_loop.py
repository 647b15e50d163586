"""The shared training loop (training/loop.py) on a toy objective: K linear regressions.

A toy keeps every compile in milliseconds; the SDF and warp fits run the same loop (their
own tests check their losses and the end-to-end fits).
"""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from shapegen_jax.errors import ConfigError
from shapegen_jax.training import loop

NUM_POINTS = 64
BATCH = 16


def _init(key):
    return {"w": 0.1 * jax.random.normal(key, (2,)), "b": jnp.zeros(())}


def _sample(data, data_key, step):
    index = jax.random.randint(jax.random.fold_in(data_key, step), (BATCH,), 0, NUM_POINTS)
    return data["x"][index], data["y"][index]


def _loss(params, batch, step):
    x, y = batch
    mse = jnp.mean((x @ params["w"] + params["b"] - y) ** 2)
    l2 = jnp.sum(params["w"] ** 2)
    return mse + 0.01 * l2, jnp.stack([mse, l2])


# Module-level: an Objective keys the compiled-chunk cache, so every test shares programs.
TOY = loop.Objective(init=_init, sample=_sample, loss=_loss, optimizer=optax.adam(0.05),
                     term_names=("mse", "l2"))


def _problem(num_models):
    """Shared inputs x [N, 2], per-model targets y [K, N] of K different lines, keys [K, 2]."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (NUM_POINTS, 2)).astype(np.float32)
    slopes = rng.normal(size=(num_models, 2)).astype(np.float32)
    y = (slopes @ x.T + np.arange(num_models, dtype=np.float32)[:, None]).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(3), num_models)
    return {"x": x, "y": y}, keys


# Every run below has K = 3 (or 1) and chunks of 5 and 2 steps, so they share programs.
SCHEDULE = loop.Schedule(steps=12, steps_per_call=5, checkpoint_every=0)


def _train(data, keys, schedule, **kwargs):
    return loop.train(TOY, keys, data, schedule, run_id="toy", shared=("x",), progress=False,
                      **kwargs)


def _leaves(tree):
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(tree)]


def test_vmapped_models_equal_models_trained_alone():
    data, keys = _problem(3)
    together = _train(data, keys, SCHEDULE)
    assert together.totals.shape == (3, 12) and together.terms.shape == (3, 12, 2)
    assert np.all(together.totals[:, -1] < together.totals[:, 0])  # it trains
    assert len({float(t) for t in together.totals[:, -1]}) == 3  # on three different lines
    for k in range(3):
        alone = _train({"x": data["x"], "y": data["y"][k:k + 1]}, keys[k:k + 1], SCHEDULE)
        np.testing.assert_allclose(together.totals[k], alone.totals[0], rtol=1e-6)
        np.testing.assert_allclose(together.terms[k], alone.terms[0], rtol=1e-6)
        for a, b in zip(_leaves(together.params), _leaves(alone.params)):
            np.testing.assert_allclose(a[k], b[0], rtol=1e-6, atol=1e-7)


def test_on_chunk_per_chunk_and_resume_equals_uninterrupted(tmp_path):
    data, keys = _problem(3)
    # Chunks of 5 that stop at every checkpoint (7): they end at 5, 7, 12, 14, 19.
    schedule = loop.Schedule(steps=19, steps_per_call=5, checkpoint_every=7)
    calls = []

    def record(step, total, losses):
        calls.append((step, total, {name: np.array(v) for name, v in losses.items()}))

    reference = _train(data, keys, schedule, on_chunk=record)
    assert [(step, total) for step, total, _ in calls] == [
        (5, 19), (7, 19), (12, 19), (14, 19), (19, 19)]
    for step, _, losses in calls:  # each call reports the chunk's last step, per model
        assert set(losses) == {"total", "mse", "l2"}
        np.testing.assert_array_equal(losses["total"], reference.totals[:, step - 1])
        np.testing.assert_array_equal(losses["l2"], reference.terms[:, step - 1, 1])

    def die_at_12(step, total, losses):
        if step == 12:  # after the checkpoint at 7, before the one at 14
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _train(data, keys, schedule, checkpoint_dir=tmp_path / "c", on_chunk=die_at_12)
    calls.clear()
    resumed = _train(data, keys, schedule, checkpoint_dir=tmp_path / "c", on_chunk=record)
    assert [step for step, _, _ in calls] == [12, 14, 19]  # from the checkpoint at 7
    assert np.all(resumed.totals[:, :7] == 0)  # steps that were not run again
    np.testing.assert_array_equal(resumed.totals[:, 7:], reference.totals[:, 7:])
    np.testing.assert_array_equal(resumed.terms[:, 7:], reference.terms[:, 7:])
    for a, b in zip(_leaves(resumed.params), _leaves(reference.params)):
        np.testing.assert_array_equal(a, b)


def test_data_that_does_not_stack_is_refused():
    data, keys = _problem(2)
    with pytest.raises(ConfigError, match="'y'"):
        _train({"x": data["x"], "y": data["y"][:1]}, keys, SCHEDULE)
    with pytest.raises(ConfigError, match="shared"):
        loop.train(TOY, keys, data, SCHEDULE, "toy", shared=("z",), progress=False)


def test_progress_postfix_means_terms_and_labels_models():
    losses = {"total": np.array([1.0, 3.0]), "mse": np.array([0.5, 1.5])}
    assert loop.progress_postfix(losses, ["mug", "cup"]) == {
        "mse": "1.00e+00", "mug": "1.00e+00", "cup": "3.00e+00"}
    many = {"total": np.arange(6.0), "mse": np.ones(6)}
    assert loop.progress_postfix(many) == {"mse": "1.00e+00", "max": "5.00e+00"}


_SHARDED_SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    import test_training_loop as t
    assert len(jax.devices()) == 4, jax.devices()
    data, keys = t._problem(3)
    result = t._train(data, keys, t.SCHEDULE)  # K = 3 padded to 4 devices
    np.savez(sys.argv[2], totals=result.totals, *t._leaves(result.params))
""")


def test_sharded_over_four_devices_equals_one_device(run_on_four_devices):
    sharded = run_on_four_devices(_SHARDED_SCRIPT, timeout=120)
    data, keys = _problem(3)
    single = _train(data, keys, SCHEDULE)
    np.testing.assert_allclose(sharded["totals"], single.totals, rtol=1e-6)
    for i, leaf in enumerate(_leaves(single.params)):
        assert sharded[f"arr_{i}"].shape[0] == 3  # the padding model was dropped
        np.testing.assert_allclose(sharded[f"arr_{i}"], leaf, rtol=1e-6, atol=1e-7)


def test_bucket_length_is_a_short_ladder_above_n():
    lengths = [loop.bucket_length(n) for n in range(1, 5000)]
    assert all(n <= b <= max(1.5 * n, 2) for n, b in zip(range(1, 5000), lengths))
    assert lengths == sorted(lengths)
    assert len(set(lengths)) <= 2 * 13 + 2   # two rungs an octave
    assert loop.bucket_length(42349) == loop.bucket_length(35126) == 49152
