"""Fits K neural SDFs at once: one jit-compiled step, `jax.vmap`ped over stacked params.

The K networks share an architecture, so their parameters stack along a leading axis
and one XLA program trains all of them (the brax population pattern). Each shape has its
own key, split into an init key and a data key; the batch of step s of shape k is drawn
with `fold_in(data_key_k, s)`, so a shape's result depends only on its own key and data.
That is what makes a vmapped fit equal to K separate fits, and a resumed fit equal to
an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from shapegen_jax.errors import ConfigError
from shapegen_jax.models.sdf import SDFModelConfig, make_sdf_model
from shapegen_jax.training.checkpoint import TrainingCheckpointer, chunk_end, fingerprint
from shapegen_jax.utils.config_flags import to_dict


@dataclasses.dataclass(frozen=True)
class SDFFitConfig:
    """How neural SDFs are fitted to ground-truth samples."""

    model: SDFModelConfig = SDFModelConfig()
    steps: int = 600  # optimisation steps for every shape.
    batch_size: int = 8192  # samples per shape per step.
    learning_rate: float = 1e-2  # peak Adam learning rate (hash tables like it high).
    warmup_steps: int = 50  # linear warm-up steps before the cosine decay.
    final_lr_fraction: float = 0.02  # the cosine decay ends at this fraction of the peak.
    clamp: float = 0.2  # DeepSDF clamp on |sdf| in the loss, unit-cube units (= grid cut-off).
    steps_per_call: int = 50  # steps fused in one jitted lax.scan between progress updates.
    checkpoint_every: int = 500  # steps between orbax checkpoints (0 disables them).

    def __post_init__(self):
        for name in ("steps", "batch_size", "steps_per_call"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"sdf fit config: {name} must be positive, got "
                                  f"{getattr(self, name)}")
        if self.clamp <= 0:
            raise ConfigError(f"sdf fit config: clamp must be positive, got {self.clamp}")


@chex.dataclass
class SDFTrainingData:
    """Ground-truth samples of K shapes, padded to a common length N.

    points: [K, N, 3] float32, unit-cube frame of each shape.
    sdf: [K, N] float32, signed distances in unit-cube units.
    counts: [K] int32, how many leading rows of each shape are real samples.
    """

    points: jax.Array
    sdf: jax.Array
    counts: jax.Array


def stack_samples(point_sets: list[np.ndarray], sdf_sets: list[np.ndarray]) -> SDFTrainingData:
    """Pads per-shape samples ([N_k, 3], [N_k]) into one SDFTrainingData."""
    if not point_sets:
        raise ConfigError("no shapes to fit")
    n = max(len(p) for p in point_sets)
    points = np.zeros((len(point_sets), n, 3), np.float32)
    sdf = np.zeros((len(point_sets), n), np.float32)
    for k, (p, s) in enumerate(zip(point_sets, sdf_sets)):
        points[k, :len(p)] = p
        sdf[k, :len(s)] = s
    counts = np.array([len(p) for p in point_sets], np.int32)
    return SDFTrainingData(points=jnp.asarray(points), sdf=jnp.asarray(sdf),
                           counts=jnp.asarray(counts))


def make_optimizer(config: SDFFitConfig) -> optax.GradientTransformation:
    """Adam with linear warm-up and cosine decay."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=config.learning_rate,
        warmup_steps=min(config.warmup_steps, config.steps - 1),
        decay_steps=config.steps, end_value=config.learning_rate * config.final_lr_fraction)
    # Hash-grid tables see sparse gradients; Instant-NGP's eps=1e-15 keeps the rarely
    # touched entries from being scaled up wildly, 1e-10 is as small as float32 allows.
    return optax.adam(schedule, b1=0.9, b2=0.99, eps=1e-10)


def sdf_loss(predicted: jax.Array, target: jax.Array, clamp: float) -> jax.Array:
    """Clamped L1 (DeepSDF's |clip(pred) - clip(target)|) without its dead zone. [B], [B] -> [].

    Clipping the prediction zeroes the gradient wherever it has overshot the clamp,
    even when the target lies inside the band; a small shape whose field starts
    positive everywhere then never learns its interior. So the prediction is compared
    unclipped to targets inside the band, and only pushed to the clamp's side for
    targets beyond it (where the two losses agree).
    """
    inside_band = jnp.abs(target) < clamp
    beyond = jax.nn.relu(clamp - jnp.sign(target) * predicted)
    return jnp.mean(jnp.where(inside_band, jnp.abs(predicted - target), beyond))


def init_sdf_params(config: SDFFitConfig, init_keys: jax.Array):
    """Stacked parameters of K SDF networks. init_keys: [K, 2] -> pytree with leading K."""
    model = make_sdf_model(config.model)
    dummy = jnp.zeros((1, 3), jnp.float32)
    return jax.vmap(lambda key: model.init(key, dummy))(init_keys)


def make_sdf_apply(model_config: SDFModelConfig) -> Callable:
    """apply(params, points [N, 3]) -> sdf [N] for ONE shape's params."""
    model = make_sdf_model(model_config)
    return model.apply


def _make_train_chunk(config: SDFFitConfig):
    """A jitted function that runs `steps_per_call` steps for all K shapes at once."""
    apply = make_sdf_apply(config.model)
    tx = make_optimizer(config)

    def loss_fn(params, points, target):
        return sdf_loss(apply(params, points), target, config.clamp)

    def one_shape(params, opt_state, points, sdf, count, data_key, steps):
        def body(carry, step):
            params, opt_state = carry
            index = jax.random.randint(jax.random.fold_in(data_key, step),
                                       (config.batch_size,), 0, count)
            loss, grads = jax.value_and_grad(loss_fn)(params, points[index], sdf[index])
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), steps)
        return params, opt_state, losses

    chunk = jax.vmap(one_shape, in_axes=(0, 0, 0, 0, 0, 0, None))
    return jax.jit(chunk, donate_argnums=(0, 1)), tx


@dataclasses.dataclass
class SDFFitResult:
    """params: stacked pytree [K, ...]. losses: [K, steps]. seconds: wall time of the fit."""

    params: dict
    losses: np.ndarray
    seconds: float


def shape_keys(seed: int, num_shapes: int) -> jax.Array:
    """Per-shape keys [K, 2] for a run seed."""
    return jax.random.split(jax.random.PRNGKey(seed), num_shapes)


def fit_sdfs(data: SDFTrainingData, keys: jax.Array, config: SDFFitConfig,
             checkpoint_dir: Path | str | None = None, progress: bool = True,
             names: list[str] | None = None) -> SDFFitResult:
    """Fits K SDFs to their samples in one vmapped, jitted loop.

    data: samples of K shapes. keys: [K, 2], one key per shape (see `shape_keys`).
    checkpoint_dir: where orbax checkpoints go; an interrupted fit with the same data,
      keys and config resumes from the latest one.
    """
    num_shapes = data.points.shape[0]
    chex.assert_shape(data.sdf, (num_shapes, data.points.shape[1]))
    chex.assert_shape(keys, (num_shapes, 2))
    init_keys, data_keys = jax.vmap(lambda k: jax.random.split(k, 2), out_axes=1)(keys)
    train_chunk, tx = _make_train_chunk(config)
    params = init_sdf_params(config, init_keys)
    opt_state = jax.vmap(tx.init)(params)
    state = {"params": params, "opt_state": opt_state}

    run_id = fingerprint(to_dict(config), np.asarray(keys), np.asarray(data.counts),
                         np.asarray(data.points[:, :64]), np.asarray(data.sdf[:, :64]))
    checkpointer = TrainingCheckpointer(checkpoint_dir, run_id, config.checkpoint_every)
    start, state = checkpointer.restore_or(state)

    losses = np.zeros((num_shapes, config.steps), np.float32)
    bar = tqdm(total=config.steps, initial=start, disable=not progress, unit="step",
               desc=f"fit {num_shapes} SDF" + ("s" if num_shapes > 1 else ""))
    began = time.perf_counter()
    step = start
    while step < config.steps:
        end = chunk_end(step, config.steps, config.steps_per_call, config.checkpoint_every)
        steps = jnp.arange(step, end, dtype=jnp.int32)
        p, o, chunk_losses = train_chunk(state["params"], state["opt_state"], data.points,
                                         data.sdf, data.counts, data_keys, steps)
        state = {"params": p, "opt_state": o}
        chunk_losses = np.asarray(chunk_losses)
        losses[:, step:end] = chunk_losses
        step = end
        checkpointer.maybe_save(step, state, force=step == config.steps)
        bar.update(len(steps))
        last = chunk_losses[:, -1]
        postfix = {"loss_mean": f"{last.mean():.2e}", "loss_max": f"{last.max():.2e}"}
        if names and len(names) <= 4:
            postfix = {n: f"{v:.2e}" for n, v in zip(names, last)}
        bar.set_postfix(postfix)
    bar.close()
    jax.block_until_ready(state["params"])
    seconds = time.perf_counter() - began
    checkpointer.close()
    return SDFFitResult(params=state["params"], losses=losses, seconds=seconds)


def evaluate_sdf(model_config: SDFModelConfig, params, points: jax.Array,
                 chunk: int = 65536) -> np.ndarray:
    """SDF of K shapes at their own points. params: stacked [K, ...]; points: [K, N, 3].

    Returns [K, N] as numpy, evaluating in chunks of `chunk` points so memory stays flat.
    """
    apply = make_sdf_apply(model_config)
    batched = jax.jit(jax.vmap(apply))
    points = jnp.asarray(points, jnp.float32)
    chex.assert_rank(points, 3)
    num = points.shape[1]
    chunk = min(chunk, num)
    # Pad to whole chunks so every call has the same shape and compiles once.
    padded = jnp.pad(points, ((0, 0), (0, -num % chunk), (0, 0)))
    out = [np.asarray(batched(params, padded[:, s:s + chunk]))
           for s in range(0, padded.shape[1], chunk)]
    return np.concatenate(out, axis=1)[:, :num]
