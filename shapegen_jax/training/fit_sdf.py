"""Fits K neural SDFs at once: one jit-compiled step, `jax.vmap`ped over stacked params
and sharded over devices (`loop.train`).

The K networks share an architecture, so their parameters stack along a leading axis
and one XLA program trains all of them. This module holds what is specific to SDFs: the
config, the samples, the loss and the batch draw (the `Objective`), and evaluation. Each
shape has its own key, split into an init key and a data key; the batch of step s of
shape k is drawn with `fold_in(data_key_k, s)`, so a shape's result depends only on its
own key and data. That is what makes a vmapped fit equal to K separate fits, a sharded
fit equal to a single-device one, and a resumed fit equal to an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable

import chex
import jax
import jax.numpy as jnp
from jax.sharding import Mesh
import numpy as np
import optax

from shapegen_jax.errors import ConfigError
from shapegen_jax.models.sdf import SDFModelConfig, make_sdf_model
from shapegen_jax.training import loop
from shapegen_jax.training.checkpoint import fingerprint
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
    """Pads per-shape samples ([N_k, 3], [N_k]) into one SDFTrainingData, N =
    loop.bucket_length(max N_k)."""
    if not point_sets:
        raise ConfigError("no shapes to fit")
    n = loop.bucket_length(max(len(p) for p in point_sets))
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
    """Stacked parameters of K SDF networks. init_keys: [K, 2] -> pytree with leading K.

    Traceable (a vmap), so it may run inside a caller's jit.
    """
    return jax.vmap(loop.point_model_init(make_sdf_model(config.model)))(init_keys)


def make_sdf_apply(model_config: SDFModelConfig) -> Callable:
    """apply(params, points [N, 3]) -> sdf [N] for ONE shape's params."""
    model = make_sdf_model(model_config)
    return model.apply


@functools.lru_cache(maxsize=None)
def _objective(config: SDFFitConfig) -> loop.Objective:
    """One shape's init, batch draw and loss (cached: it keys the compiled chunk).

    data: {"points": [N, 3], "sdf": [N], "count": []}; a batch is `batch_size` of the
    first `count` rows, (points [B, 3], sdf [B]).
    """
    apply = make_sdf_apply(config.model)

    def sample(data, data_key, step):
        index = jax.random.randint(jax.random.fold_in(data_key, step),
                                   (config.batch_size,), 0, data["count"])
        return data["points"][index], data["sdf"][index]

    def loss(params, batch, step):
        points, target = batch
        value = sdf_loss(apply(params, points), target, config.clamp)
        return value, value[None]

    return loop.Objective(init=loop.point_model_init(make_sdf_model(config.model)),
                          sample=sample, loss=loss, optimizer=make_optimizer(config),
                          term_names=("loss",))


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
             names: list[str] | None = None, mesh: Mesh | None = None,
             on_chunk: loop.OnChunk | None = None) -> SDFFitResult:
    """Fits K SDFs to their samples in one vmapped, jitted loop, sharded over devices.

    data: samples of K shapes. keys: [K, 2], one key per shape (see `shape_keys`).
    checkpoint_dir: where orbax checkpoints go; an interrupted fit with the same data,
      keys and config resumes from the latest one.
    names: one label per shape for the progress bar.
    mesh: a Mesh with a "shapes" axis to shard over; None: all local devices.
    on_chunk: progress callback (`loop.train`); None: a tqdm bar unless not `progress`.
    """
    num_shapes = data.points.shape[0]
    chex.assert_shape(data.sdf, (num_shapes, data.points.shape[1]))
    chex.assert_shape(keys, (num_shapes, 2))
    run_id = fingerprint(to_dict(config), np.asarray(keys), np.asarray(data.counts),
                         np.asarray(data.points[:, :64]), np.asarray(data.sdf[:, :64]))
    result = loop.train(
        _objective(config), keys, {"points": data.points, "sdf": data.sdf,
                                   "count": data.counts},
        loop.Schedule.of(config), run_id, checkpoint_dir=checkpoint_dir, mesh=mesh,
        on_chunk=on_chunk, progress=progress, names=names,
        desc=f"fit {num_shapes} SDF" + ("s" if num_shapes > 1 else ""))
    return SDFFitResult(params=result.params, losses=result.totals, seconds=result.seconds)


@functools.lru_cache(maxsize=None)
def _jitted_evaluate(model_config: SDFModelConfig) -> Callable:
    """params [K, ...], points [K, C, 3] -> sdf [K, C] (cached: compiles once per shape)."""
    return jax.jit(jax.vmap(make_sdf_apply(model_config)))


def evaluate_sdf(model_config: SDFModelConfig, params, points: jax.Array,
                 chunk: int = 65536) -> np.ndarray:
    """SDF of K shapes at their own points. params: stacked [K, ...]; points: [K, N, 3].

    Returns [K, N] as numpy, evaluating in chunks of `chunk` points so memory stays flat.
    """
    points = jnp.asarray(points, jnp.float32)
    chex.assert_rank(points, 3)
    return loop.apply_in_chunks(_jitted_evaluate(model_config), params, points, chunk)
