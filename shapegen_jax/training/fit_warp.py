"""Fits K spatial warps at once: one jit-compiled step, `jax.vmap`ped over stacked warp
params and stacked frozen target SDFs, sharded over devices (paper appendix "Warping
Training").

Warp k maps the source shape onto target shape k: it is trained so that
f_target_k(W_k(x)) matches f_source(x) at near-surface samples x of the source
(`losses.py` has the loss and its DIT constants). Both directions of the paper use the
same call:

  * library: W_0j, template -> shape j. One shared source (the template's samples, one
    [N, 3] array, not copied K times), K target SDFs stacked;
  * plug: W_a0, scan -> template. The scan's samples are the source and the template's
    SDF is the (K = 1) target; several scans at once pass per-warp sources [K, N, 3].

The source SDF enters only through its values at the training inputs, `source_sdf`:
f_i(x) of the source network (`fit_sdf.evaluate_sdf`), or the ground-truth values.

Each warp has its own key, split into an init key and a data key; the batch of step s
of warp k is drawn with `fold_in(data_key_k, s)`, so a warp's result depends only on its
own key and data: a vmapped fit equals K separate fits, a sharded fit equals a
single-device one, and a resumed fit equals an uninterrupted one.

Devices: the stacked K axis is split over a Mesh with a "shapes" axis (all local devices
by default) with `shard_map`, so each device trains its own slice of warps with no
communication; K is padded up to a multiple of the device count with copies of the
last warp, which are dropped at the end. Checkpoints hold the unpadded state, so a run
may resume on a different number of devices.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm.auto import tqdm

from shapegen_jax.errors import ConfigError
from shapegen_jax.models.sdf import SDFModelConfig, make_sdf_model
from shapegen_jax.models.warp import NUM_INTERMEDIATES, WarpModelConfig, make_warp_model
from shapegen_jax.training import losses
from shapegen_jax.training.checkpoint import TrainingCheckpointer, chunk_end, fingerprint
from shapegen_jax.utils.config_flags import to_dict

SHAPES_AXIS = "shapes"
LOSS_TERMS = ("sdf", "pw", "pp", "cov")


@dataclasses.dataclass(frozen=True)
class WarpFitConfig:
    """How spatial warps are trained. Distances are unit-cube units (DIT's / 2, see
    `losses.py` for how each DIT constant was rescaled)."""

    model: WarpModelConfig = WarpModelConfig()  # architecture of every warp.
    steps: int = 350  # optimisation steps per warp (paper: 2 epochs of ~5M samples / 8192).
    batch_size: int = 2048  # samples per warp per step (paper: 8196).
    learning_rate: float = 5e-4  # initial Adam learning rate (DIT's warper).
    lr_decay_factor: float = 0.5  # the learning rate is multiplied by this at each decay.
    lr_decay_intervals: int = 4  # equal intervals of the run, one decay at each boundary (DIT).
    clamp: float = 0.05  # clamp on |sdf| of both sides of L_sdf (DIT 0.1 in the unit sphere).
    curriculum: bool = True  # L_sdf over the 4 intermediate warps (DIT), else the final only.
    curriculum_tolerances: tuple[float, ...] = (0.0125, 0.005, 0.00125, 0.0)  # dead zones.
    curriculum_sign_weights: tuple[float, ...] = (0.0, 0.1, 0.2, 0.5)  # DIT's soft-L1 lambdas.
    pointwise_weight: float = 0.01  # a_pw after the ramp (DIT 0.005 / c, c = 1/2).
    pointwise_delta: float = 0.125  # Huber threshold of L_pw (DIT 0.25 * c).
    pointpair_weight: float = 5.5e-3  # a_pp after the ramp, on the mean over pairs.
    pointpair_epsilon: float = 0.5  # allowed stretch ratio in L_pp (DIT's k, scale-free).
    pointpair_anchors: int = 256  # M: the first M batch points are paired with the rest.
    pointpair_floor: float = 5e-4  # added to pair distances in L_pp (DIT 1e-3 * c).
    ramp_fraction: float = 0.05  # share of the run over which a_pw falls and a_pp rises.
    coverage_weight: float = 1.0  # weight of L_cov (not in the paper; 0 = the paper's loss).
    coverage_points: int = 1024  # surface points per side per step for L_cov.
    steps_per_call: int = 50  # steps fused in one jitted lax.scan between progress updates.
    checkpoint_every: int = 500  # steps between orbax checkpoints (0 disables them).

    def __post_init__(self):
        for name in ("steps", "batch_size", "steps_per_call", "lr_decay_intervals",
                     "pointpair_anchors", "coverage_points"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"warp fit config: {name} must be positive, got "
                                  f"{getattr(self, name)}")
        if self.batch_size < 2:
            raise ConfigError("warp fit config: batch_size must be at least 2 (point pairs)")
        if self.clamp <= 0:
            raise ConfigError(f"warp fit config: clamp must be positive, got {self.clamp}")
        if self.coverage_weight < 0:
            raise ConfigError(f"warp fit config: coverage_weight must be >= 0, got "
                              f"{self.coverage_weight}")
        for name in ("curriculum_tolerances", "curriculum_sign_weights"):
            if len(getattr(self, name)) != NUM_INTERMEDIATES:
                raise ConfigError(f"warp fit config: {name} needs {NUM_INTERMEDIATES} "
                                  f"values, got {getattr(self, name)}")


def make_optimizer(config: WarpFitConfig) -> optax.GradientTransformation:
    """Adam with DIT's step decay: the rate drops by `lr_decay_factor` at each of
    `lr_decay_intervals - 1` equally spaced boundaries (DIT: x0.5 every 500 of 2000
    epochs)."""
    interval = max(1, -(-config.steps // config.lr_decay_intervals))
    schedule = optax.exponential_decay(config.learning_rate, transition_steps=interval,
                                       decay_rate=config.lr_decay_factor, staircase=True)
    return optax.adam(schedule)


def init_warp_params(model_config: WarpModelConfig, init_keys: jax.Array):
    """Stacked parameters of K identity-initialised warps. init_keys: [K, 2]."""
    init = _jitted_init(model_config)
    return _stack([init(key) for key in np.asarray(init_keys)])


def _stack(trees: list):
    """Stacks K pytrees on a new axis 0 (host-side, so no program is compiled per K)."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.asarray(np.stack(leaves)), *trees)


# Initialisation is jitted for ONE key and looped over the K keys: it compiles once
# whatever K is (a vmapped init compiles again for every K), and eager init would
# compile op by op. Either way it takes seconds on a CPU; the loop costs ms per warp.
@functools.lru_cache(maxsize=None)
def _jitted_init(model_config: WarpModelConfig):
    model = make_warp_model(model_config)
    dummy = jnp.zeros((1, 3), jnp.float32)
    return jax.jit(lambda key: model.init(key, dummy))


@functools.lru_cache(maxsize=None)
def _jitted_initial_state(config: WarpFitConfig):
    """key [2] -> ({params, opt_state}, data_key [2]) of one warp."""
    model = make_warp_model(config.model)
    tx = make_optimizer(config)
    dummy = jnp.zeros((1, 3), jnp.float32)

    def one(key):
        init_key, data_key = jax.random.split(key)
        params = model.init(init_key, dummy)
        return {"params": params, "opt_state": tx.init(params)}, data_key

    return jax.jit(one)


def _initial_state(config: WarpFitConfig, keys: jax.Array):
    """keys [K, 2] -> (stacked {params, opt_state}, data_keys [K, 2])."""
    one = _jitted_initial_state(config)
    return _stack([one(key) for key in np.asarray(keys)])


def near_surface(points: np.ndarray, sdf: np.ndarray,
                 band: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """The training inputs of a warp: samples with |sdf| <= band (paper: grid, 0.2).

    points: [N, 3], sdf: [N]. Returns the kept points [M, 3] and sdf [M].
    """
    keep = np.abs(sdf) <= band
    return points[keep], sdf[keep]


def _warp_loss(config: WarpFitConfig, sdf_model: SDFModelConfig):
    """loss(warp_params, target_params, points [B, 3], source_sdf [B], step,
    source_surface [Bs, 3], target_surface [Bt, 3]) -> (total [], terms [4] =
    (sdf, pw, pp, cov)); the surfaces are only read when coverage_weight > 0."""
    warp_apply = make_warp_model(config.model).apply
    sdf_apply = make_sdf_model(sdf_model).apply

    def loss_fn(warp_params, target_params, points, source_sdf, step, source_surface,
                target_surface):
        warped, levels = warp_apply(warp_params, points)
        if config.curriculum:
            # One SDF call on all four levels: [4 B, 3] -> [4, B].
            warped_sdf = sdf_apply(target_params, levels.reshape(-1, 3)).reshape(
                NUM_INTERMEDIATES, -1)
            l_sdf = losses.sdf_consistency_loss(warped_sdf, source_sdf, config.clamp,
                                                config.curriculum_tolerances,
                                                config.curriculum_sign_weights)
        else:
            warped_sdf = sdf_apply(target_params, warped)[None]
            l_sdf = losses.sdf_consistency_loss(warped_sdf, source_sdf, config.clamp)
        l_pw = losses.pointwise_loss(levels, points, config.pointwise_delta)
        l_pp = losses.point_pair_loss(points, warped - points, config.pointpair_anchors,
                                      config.pointpair_epsilon, config.pointpair_floor)
        a_pw, a_pp = losses.regularisation_weights(step, config.steps,
                                                   config.pointwise_weight,
                                                   config.pointpair_weight,
                                                   config.ramp_fraction)
        total = l_sdf + a_pw * l_pw + a_pp * l_pp
        if config.coverage_weight > 0:
            l_cov = losses.coverage_loss(warp_apply(warp_params, source_surface)[0],
                                         target_surface)
            total = total + config.coverage_weight * l_cov
        else:
            l_cov = jnp.zeros(())
        return total, jnp.stack([l_sdf, l_pw, l_pp, l_cov])

    return loss_fn


def _shard_map(fn, mesh: Mesh, in_specs, out_specs):
    """jax.shard_map across jax versions (top-level with check_vma from 0.7)."""
    if hasattr(jax, "shard_map"):
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)
    from jax.experimental.shard_map import shard_map
    return shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


@functools.lru_cache(maxsize=16)
def _make_train_chunk(config: WarpFitConfig, sdf_model: SDFModelConfig, shared_source: bool,
                      mesh: Mesh):
    """A jitted function that runs `steps_per_call` steps for all K warps at once (cached,
    so fits with the same settings and shapes compile once).

    chunk(warp_params, opt_state, target_params, points, source_sdf, counts,
          source_surface, target_surface, data_keys, steps [C])
      -> (warp_params, opt_state, terms [K, C, 4], totals [K, C]).
    points/source_sdf/source_surface are [N, 3]/[N]/[Ns, 3] when shared_source, else
    [K, N, 3]/[K, N]/[K, Ns, 3]; target_surface is [K, Nt, 3].
    """
    loss_fn = _warp_loss(config, sdf_model)
    tx = make_optimizer(config)

    def one_warp(params, opt_state, target_params, points, source_sdf, count, source_surface,
                 target_surface, data_key, steps):
        def body(carry, step):
            params, opt_state = carry
            step_key = jax.random.fold_in(data_key, step)
            index = jax.random.randint(step_key, (config.batch_size,), 0, count)
            # Own keys for the coverage draws, so the main batch is the same with L_cov off.
            source_key, target_key = jax.random.split(jax.random.fold_in(step_key, 1))
            source_index = jax.random.randint(source_key, (config.coverage_points,), 0,
                                              source_surface.shape[0])
            target_index = jax.random.randint(target_key, (config.coverage_points,), 0,
                                              target_surface.shape[0])
            (total, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, target_params, points[index], source_sdf[index], step,
                source_surface[source_index], target_surface[target_index])
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (terms, total)

        (params, opt_state), (terms, totals) = jax.lax.scan(body, (params, opt_state), steps)
        return params, opt_state, terms, totals

    source_axis = None if shared_source else 0
    chunk = jax.vmap(one_warp, in_axes=(0, 0, 0, source_axis, source_axis, 0, source_axis, 0,
                                        0, None))
    stacked, replicated = P(SHAPES_AXIS), P()
    source_spec = replicated if shared_source else stacked
    chunk = _shard_map(chunk, mesh,
                       in_specs=(stacked, stacked, stacked, source_spec, source_spec,
                                 stacked, source_spec, stacked, stacked, replicated),
                       out_specs=(stacked, stacked, stacked, stacked))
    return jax.jit(chunk, donate_argnums=(0, 1))


def shapes_mesh(devices=None) -> Mesh:
    """A 1-D Mesh with a "shapes" axis over `devices` (default: all local devices)."""
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), (SHAPES_AXIS,))


def _pad_stacked(tree, padded: int):
    """Pads axis 0 of every leaf up to `padded` with copies of the last row (host-side)."""
    def pad(leaf):
        leaf = np.asarray(leaf)
        extra = padded - leaf.shape[0]
        return np.concatenate([leaf, np.repeat(leaf[-1:], extra, axis=0)]) if extra else leaf
    return jax.tree_util.tree_map(pad, tree)


def _unpad_to_default_device(tree, num: int):
    """The first `num` rows of every leaf, gathered onto the default device."""
    return jax.tree_util.tree_map(lambda leaf: jnp.asarray(np.asarray(leaf)[:num]), tree)


@dataclasses.dataclass
class WarpFitResult:
    """params: stacked pytree [K, ...]. losses: [K, steps, 4] unweighted (sdf, pw, pp, cov)
    terms. totals: [K, steps] weighted total loss. seconds: wall time of the fit."""

    params: dict
    losses: np.ndarray
    totals: np.ndarray
    seconds: float


def fit_warps(source_points: jax.Array, source_sdf: jax.Array, target_sdf_params,
              sdf_model: SDFModelConfig, keys: jax.Array, config: WarpFitConfig,
              source_counts: jax.Array | None = None,
              source_surface: jax.Array | None = None, target_surface: jax.Array | None = None,
              checkpoint_dir: Path | str | None = None, mesh: Mesh | None = None,
              progress: bool = True, names: list[str] | None = None) -> WarpFitResult:
    """Trains K warps source -> target_k in one vmapped, jitted, sharded loop.

    source_points: [N, 3] one source shared by all warps (library: the template), or
      [K, N, 3] one per warp; unit-cube frame of the source, near-surface samples
      (see `near_surface`).
    source_sdf: [N] or [K, N], the source SDF f_i at those points.
    target_sdf_params: stacked SDF params [K, ...] of the targets (frozen).
    sdf_model: architecture of the target SDFs.
    keys: [K, 2], one key per warp (`fit_sdf.shape_keys`).
    source_counts: [K] real rows of each per-warp source (padding after them); None: all.
    source_surface: [Ns, 3] (shared) or [K, Ns, 3] points on the source surface, and
    target_surface: [K, Nt, 3] points on each target's surface (unit cube of each side),
      for L_cov; needed when config.coverage_weight > 0, ignored otherwise.
    checkpoint_dir: where orbax checkpoints go; an interrupted fit with the same inputs
      and config resumes from the latest one.
    mesh: a Mesh with a "shapes" axis to shard over; None: all local devices.
    names: one label per warp for the progress bar.
    """
    source_points = np.asarray(source_points, np.float32)
    source_sdf = np.asarray(source_sdf, np.float32)
    shared = source_points.ndim == 2
    num_warps = keys.shape[0]
    chex.assert_shape(keys, (num_warps, 2))
    chex.assert_shape(source_points, ((num_warps,) if not shared else ()) + (None, 3))
    chex.assert_shape(source_sdf, source_points.shape[:-1])
    for leaf in jax.tree_util.tree_leaves(target_sdf_params):
        if leaf.shape[0] != num_warps:
            raise ConfigError(f"fit_warps: target_sdf_params have {leaf.shape[0]} shapes "
                              f"on axis 0, keys have {num_warps}")
    num_samples = source_points.shape[-2]
    if source_counts is None:
        source_counts = np.full((num_warps,), num_samples, np.int32)
    source_counts = np.asarray(source_counts, np.int32)
    chex.assert_shape(source_counts, (num_warps,))

    if config.coverage_weight > 0:
        if source_surface is None or target_surface is None:
            raise ConfigError("fit_warps: coverage_weight > 0 needs source_surface and "
                              "target_surface points")
        source_surface = np.asarray(source_surface, np.float32)
        target_surface = np.asarray(target_surface, np.float32)
        chex.assert_shape(source_surface, ((num_warps,) if not shared else ()) + (None, 3))
        chex.assert_shape(target_surface, (num_warps, None, 3))
    else:  # one dummy point each: the loss does not read them
        source_surface = np.zeros(((num_warps,) if not shared else ()) + (1, 3), np.float32)
        target_surface = np.zeros((num_warps, 1, 3), np.float32)

    mesh = shapes_mesh() if mesh is None else mesh
    num_devices = mesh.shape[SHAPES_AXIS]
    padded = -(-num_warps // num_devices) * num_devices
    train_chunk = _make_train_chunk(config, sdf_model, shared, mesh)

    state, data_keys = _initial_state(config, keys)

    # Host-side slices: eager slicing of device arrays would compile one program each.
    target_sample = [np.asarray(leaf).reshape(num_warps, -1)[:, :4096]
                     for leaf in jax.tree_util.tree_leaves(target_sdf_params)]
    run_id = fingerprint(to_dict(config), to_dict(sdf_model), np.asarray(keys),
                         source_counts, source_points[..., :64, :], source_sdf[..., :64],
                         source_surface[..., :64, :], target_surface[:, :64], *target_sample)
    checkpointer = TrainingCheckpointer(checkpoint_dir, run_id, config.checkpoint_every)
    start, state = checkpointer.restore_or(state)

    stacked = NamedSharding(mesh, P(SHAPES_AXIS))
    replicated = NamedSharding(mesh, P())

    def put_stacked(tree):
        return jax.device_put(_pad_stacked(tree, padded), stacked)

    source_sharding = replicated if shared else stacked
    if not shared:
        source_points, source_sdf, source_surface = _pad_stacked(
            (source_points, source_sdf, source_surface), padded)
    source_points = jax.device_put(source_points, source_sharding)
    source_sdf = jax.device_put(source_sdf, source_sharding)
    source_surface = jax.device_put(source_surface, source_sharding)
    target_surface = put_stacked(target_surface)
    state = put_stacked(state)
    target_params = put_stacked(target_sdf_params)
    counts = put_stacked(source_counts)
    data_keys = put_stacked(data_keys)

    terms = np.zeros((num_warps, config.steps, len(LOSS_TERMS)), np.float32)
    totals = np.zeros((num_warps, config.steps), np.float32)
    bar = tqdm(total=config.steps, initial=start, disable=not progress, unit="step",
               desc=f"fit {num_warps} warp" + ("s" if num_warps > 1 else ""))
    began = time.perf_counter()
    step = start
    while step < config.steps:
        end = chunk_end(step, config.steps, config.steps_per_call, config.checkpoint_every)
        steps = jax.device_put(np.arange(step, end, dtype=np.int32), replicated)
        p, o, chunk_terms, chunk_totals = train_chunk(
            state["params"], state["opt_state"], target_params, source_points, source_sdf,
            counts, source_surface, target_surface, data_keys, steps)
        state = {"params": p, "opt_state": o}
        terms[:, step:end] = np.asarray(chunk_terms)[:num_warps]
        totals[:, step:end] = np.asarray(chunk_totals)[:num_warps]
        step = end
        if checkpointer.every > 0 and checkpoint_dir is not None:
            checkpointer.maybe_save(step, _unpad_to_default_device(state, num_warps),
                                    force=step == config.steps)
        bar.update(end - bar.n)
        bar.set_postfix(_progress_postfix(terms[:, end - 1], totals[:, end - 1], names))
    bar.close()
    jax.block_until_ready(state["params"])
    seconds = time.perf_counter() - began
    checkpointer.close()
    return WarpFitResult(params=_unpad_to_default_device(state["params"], num_warps),
                         losses=terms, totals=totals, seconds=seconds)


def _progress_postfix(terms: np.ndarray, totals: np.ndarray,
                      names: list[str] | None) -> dict[str, str]:
    """Mean of each loss term, and each warp's total when there are at most 4."""
    postfix = {name: f"{value:.2e}" for name, value in zip(LOSS_TERMS, terms.mean(axis=0))}
    if len(totals) <= 4:
        labels = names if names and len(names) == len(totals) else [
            f"w{k}" for k in range(len(totals))]
        postfix.update({label: f"{value:.2e}" for label, value in zip(labels, totals)})
    return postfix


def apply_warps(model_config: WarpModelConfig, params, points: jax.Array,
                chunk: int = 65536) -> np.ndarray:
    """Warps K point sets. params: stacked [K, ...]; points: [K, N, 3] (or [N, 3], the
    same points through every warp). Returns [K, N, 3] as numpy, in chunks of `chunk`
    points so memory stays flat."""
    points = jnp.asarray(points, jnp.float32)
    shared = points.ndim == 2
    batched = _jitted_apply(model_config, shared)
    num = points.shape[-2]
    chunk = min(chunk, num)
    # Pad to whole chunks so every call has the same shape and compiles once.
    pad = [(0, 0)] * (points.ndim - 2) + [(0, -num % chunk), (0, 0)]
    padded = jnp.pad(points, pad)
    out = [np.asarray(batched(params, padded[..., s:s + chunk, :]))
           for s in range(0, padded.shape[-2], chunk)]
    return np.concatenate(out, axis=1)[:, :num]


@functools.lru_cache(maxsize=None)
def _jitted_apply(model_config: WarpModelConfig, shared: bool):
    """Cached so repeated calls with the same shapes compile once."""
    model = make_warp_model(model_config)
    return jax.jit(jax.vmap(lambda q, p: model.apply(q, p)[0],
                            in_axes=(0, None if shared else 0)))
