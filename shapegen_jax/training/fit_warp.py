"""Fits K spatial warps at once: one jit-compiled step, `jax.vmap`ped over stacked warp
params and stacked frozen target SDFs, sharded over devices (`loop.train`; paper appendix
"Warping Training").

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

Devices, chunks, resume and progress are `loop.train`'s: the K axis is split over a
Mesh with a "shapes" axis (`loop.shapes_mesh`), padded to a multiple of the device count.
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
from shapegen_jax.geometry.cpd import CPDConfig, nonrigid_cpd
from shapegen_jax.models.sdf import SDFModelConfig, make_sdf_model
from shapegen_jax.models.warp import (NUM_INTERMEDIATES, WarpModelConfig, make_warp_model,
                                      identity_start, prealigned, with_prealign)
from shapegen_jax.training import loop, losses
from shapegen_jax.training.checkpoint import fingerprint
from shapegen_jax.utils.config_flags import to_dict

LOSS_TERMS = ("sdf", "pw", "pp", "cov")
# WarpFitConfig.coverage_pairing: the columns of L_cov's surface points each one needs.
COVERAGE_PAIRINGS = {"nearest": "points", "normals": "points and outward normals",
                     "parts": "points and one-hot part classes"}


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
    pointpair_weight: float = 0.022  # a_pp after the ramp, on the mean over pairs (DIT's: 5.5e-3).
    pointpair_epsilon: float = 0.1  # allowed stretch ratio in L_pp (DIT's k: 0.5; see losses.py).
    pointpair_anchors: int = 256  # M: the first M batch points are paired with the rest.
    pointpair_floor: float = 5e-4  # added to pair distances in L_pp (DIT 1e-3 * c).
    ramp_fraction: float = 0.05  # share of the run over which a_pw falls and a_pp rises.
    coverage_weight: float = 1.0  # weight of L_cov (not in the paper; 0 = the paper's loss).
    coverage_points: int = 1024  # surface points per side per step for L_cov.
    # Which target and warped source points L_cov may pair (not in the paper):
    # "nearest": the nearest point of all (the first version);
    # "normals": only points whose normals face one way (measured on the real mugs:
    #   better on two-sheet walls, broken on a single sheet; README);
    # "parts": only points of the same geometric part: the body, what sticks out in
    #   front, what sticks out behind (shapes/orientation.protrusion_classes, from each
    #   shape's geometry alone). The default since stop 33: it moves the kettle spout's
    #   root off the body wall, 88.3 -> 92.2 % on the shared kettles (README).
    coverage_pairing: str = "parts"  # which points L_cov pairs: nearest, normals or parts.
    prealign: bool = True  # start from the per-axis bbox scaling source -> target (not in the paper).
    # With model.start_centres = M > 0, the start field is non-rigid CPD of M surface
    # points of the scaled source onto M of the target (geometry/cpd.py), with these:
    start_alpha: float = 2.0  # CPD's motion-coherence weight lambda.
    start_beta: float = 2.0  # CPD's kernel width (unit cube), also the field's width.
    start_iterations: int = 50  # CPD's EM iterations.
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
        if self.coverage_pairing not in COVERAGE_PAIRINGS:
            raise ConfigError(f"warp fit config: coverage_pairing must be one of "
                              f"{', '.join(COVERAGE_PAIRINGS)}, got {self.coverage_pairing!r}")
        if self.coverage_weight < 0:
            raise ConfigError(f"warp fit config: coverage_weight must be >= 0, got "
                              f"{self.coverage_weight}")
        for name in ("curriculum_tolerances", "curriculum_sign_weights"):
            if len(getattr(self, name)) != NUM_INTERMEDIATES:
                raise ConfigError(f"warp fit config: {name} needs {NUM_INTERMEDIATES} "
                                  f"values, got {getattr(self, name)}")


def pairing_width(config: WarpFitConfig) -> int:
    """Columns of L_cov's surface points: xyz, and 3 more that decide which pairs count
    (outward normals, or one-hot part classes; `losses.coverage_loss` pairs points
    whose extra columns have a positive dot product, and zeros with any)."""
    return 3 if config.coverage_pairing == "nearest" else 6


def make_optimizer(config: WarpFitConfig) -> optax.GradientTransformation:
    """Adam with DIT's step decay: the rate drops by `lr_decay_factor` at each of
    `lr_decay_intervals - 1` equally spaced boundaries (DIT: x0.5 every 500 of 2000
    epochs)."""
    interval = max(1, -(-config.steps // config.lr_decay_intervals))
    schedule = optax.exponential_decay(config.learning_rate, transition_steps=interval,
                                       decay_rate=config.lr_decay_factor, staircase=True)
    return optax.adam(schedule)


@functools.lru_cache(maxsize=None)
def _jitted_init(model_config: WarpModelConfig) -> Callable:
    """init(init_key [2]) -> params of ONE warp, jitted (cached: compiles once)."""
    return jax.jit(loop.point_model_init(make_warp_model(model_config)))


def init_warp_params(model_config: WarpModelConfig, init_keys: jax.Array):
    """Stacked parameters of K identity-initialised warps. init_keys: [K, 2].

    Jitted for one key and looped (`loop.stack_per_key`): compiles once whatever K is.
    """
    return loop.stack_per_key(_jitted_init(model_config), init_keys)


def bbox_prealign(source_extents: np.ndarray, target_extents: np.ndarray) -> np.ndarray:
    """Per-axis scales [K, 3] that take the source's unit-cube bounding box onto each
    target's (both centred on the cube centre): target extents [K, 3] / source extents
    [3] or [K, 3]."""
    return (np.asarray(target_extents, np.float64)
            / np.asarray(source_extents, np.float64)).astype(np.float32)


def warp_start_fields(source_surfaces: np.ndarray | None,
                      target_surfaces: np.ndarray | None,
                      source_extents: np.ndarray, target_extents: np.ndarray,
                      config: WarpFitConfig, seed: int = 0) -> dict:
    """The fixed starts of K warps source -> target_k, for `fit_warps`' start_fields.

    source_surfaces: [Ns, 3] (one source) or [K, Ns, 3] surface points, unit cube;
    target_surfaces: [K, Nt, 3]; source_extents: [3] or [K, 3], target_extents: [K, 3]
    (unit-cube bounding boxes). Returns {"scale": [K, 3]} (`bbox_prealign` when
    config.prealign, else ones) and, with config.model.start_centres = M > 0, the CPD
    field of each warp: "centres" [K, M, 3] (M scaled source points), "weights" [K, M, 3],
    "width" [K]. M points of each side are drawn with `seed`; the surfaces are only
    read when M > 0 (None otherwise).
    """
    target_extents = np.asarray(target_extents, np.float64)
    num_warps = target_extents.shape[0]
    scales = (np.broadcast_to(bbox_prealign(source_extents, target_extents), (num_warps, 3))
              if config.prealign else np.ones((num_warps, 3)))
    fields = {"scale": np.asarray(scales, np.float32)}
    m = config.model.start_centres
    if not m:
        return fields
    target_surfaces = np.asarray(target_surfaces, np.float64)[..., :3]
    sources = np.broadcast_to(np.asarray(source_surfaces, np.float64)[..., :3],
                              (num_warps,) + np.shape(source_surfaces)[-2:-1] + (3,))
    cpd_config = CPDConfig(num_points=m, alpha=config.start_alpha, beta=config.start_beta,
                           max_iterations=config.start_iterations)
    rng = np.random.default_rng(seed)
    centres, weights = [], []
    for source, target, scale in zip(sources, target_surfaces, scales):
        if len(source) < m or len(target) < m:
            raise ConfigError(f"warp start: start_centres={m} needs that many surface "
                              f"points per shape, got {len(source)} and {len(target)}")
        moving = 0.5 + (source[rng.choice(len(source), m, replace=False)] - 0.5) * scale
        field = nonrigid_cpd(moving, target[rng.choice(len(target), m, replace=False)],
                             cpd_config)
        centres.append(field.source)
        weights.append(field.weights)
    fields.update(centres=np.asarray(centres, np.float32),
                  weights=np.asarray(weights, np.float32),
                  width=np.full((num_warps,), config.start_beta, np.float32))
    return fields


def near_surface(points: np.ndarray, sdf: np.ndarray,
                 band: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """The training inputs of a warp: samples with |sdf| <= band (paper: grid, 0.2).

    points: [N, 3], sdf: [N]. Returns the kept points [M, 3] and sdf [M].
    """
    keep = np.abs(sdf) <= band
    return points[keep], sdf[keep]


def _warp_loss(config: WarpFitConfig, sdf_model: SDFModelConfig):
    """loss(warp_params, batch, step) -> (total [], terms [4] = (sdf, pw, pp, cov)) of one
    warp, for a batch of `_objective`'s sample; the surfaces are only read when
    coverage_weight > 0."""
    warp_apply = make_warp_model(config.model).apply
    sdf_apply = make_sdf_model(sdf_model).apply

    def loss_fn(warp_params, batch, step):
        target_params, points = batch["target_params"], batch["points"]
        # The start is data, not a parameter: no gradient reaches it.
        warp_params = with_prealign(warp_params, batch["prealign"])
        start = prealigned(warp_params, points)
        warped, levels = warp_apply(warp_params, points)
        if config.curriculum:
            # One SDF call on all four levels: [4 B, 3] -> [4, B].
            warped_sdf = sdf_apply(target_params, levels.reshape(-1, 3)).reshape(
                NUM_INTERMEDIATES, -1)
            l_sdf = losses.sdf_consistency_loss(warped_sdf, batch["source_sdf"], config.clamp,
                                                config.curriculum_tolerances,
                                                config.curriculum_sign_weights)
        else:
            warped_sdf = sdf_apply(target_params, warped)[None]
            l_sdf = losses.sdf_consistency_loss(warped_sdf, batch["source_sdf"], config.clamp)
        # Both regularisers measure the LSTM's own motion, away from the pre-alignment.
        l_pw = losses.pointwise_loss(levels, start, config.pointwise_delta)
        l_pp = losses.point_pair_loss(start, warped - start, config.pointpair_anchors,
                                      config.pointpair_epsilon, config.pointpair_floor)
        a_pw, a_pp = losses.regularisation_weights(step, config.steps,
                                                   config.pointwise_weight,
                                                   config.pointpair_weight,
                                                   config.ramp_fraction)
        total = l_sdf + a_pw * l_pw + a_pp * l_pp
        if config.coverage_weight > 0:
            source, target = batch["source_surface"], batch["target_surface"]
            normals = ((source[:, 3:], target[:, 3:]) if pairing_width(config) == 6
                       else (None, None))
            l_cov = losses.coverage_loss(warp_apply(warp_params, source[:, :3])[0],
                                         target[:, :3], *normals)
            total = total + config.coverage_weight * l_cov
        else:
            l_cov = jnp.zeros(())
        return total, jnp.stack([l_sdf, l_pw, l_pp, l_cov])

    return loss_fn


@functools.lru_cache(maxsize=None)
def _objective(config: WarpFitConfig, sdf_model: SDFModelConfig) -> loop.Objective:
    """One warp's init, batch draw and loss (cached: it keys the compiled chunk).

    data: {"target_params": one target SDF's params, "prealign": the start field
    (`warp_start_fields`), "points": [N, 3],
    "source_sdf": [N],
    "count": [], "source_surface": [Ns, 3], "target_surface": [Nt, 3]} ([.., 6] with
    outward normals or one-hot part classes, by coverage_pairing);
    a batch is
    `batch_size` of the first `count` source rows and `coverage_points` of each surface.
    """
    def sample(data, data_key, step):
        step_key = jax.random.fold_in(data_key, step)
        index = jax.random.randint(step_key, (config.batch_size,), 0, data["count"])
        # Own keys for the coverage draws, so the main batch is the same with L_cov off.
        source_key, target_key = jax.random.split(jax.random.fold_in(step_key, 1))
        source_surface, target_surface = data["source_surface"], data["target_surface"]
        source_index = jax.random.randint(source_key, (config.coverage_points,), 0,
                                          source_surface.shape[0])
        target_index = jax.random.randint(target_key, (config.coverage_points,), 0,
                                          target_surface.shape[0])
        return {"target_params": data["target_params"], "prealign": data["prealign"],
                "points": data["points"][index],
                "source_sdf": data["source_sdf"][index],
                "source_surface": source_surface[source_index],
                "target_surface": target_surface[target_index]}

    return loop.Objective(init=loop.point_model_init(make_warp_model(config.model)),
                          sample=sample,
                          loss=_warp_loss(config, sdf_model),
                          optimizer=make_optimizer(config), term_names=LOSS_TERMS)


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
              start_fields: dict | None = None,
              checkpoint_dir: Path | str | None = None, mesh: Mesh | None = None,
              progress: bool = True, names: list[str] | None = None,
              on_chunk: loop.OnChunk | None = None) -> WarpFitResult:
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
    start_fields: the fixed start of each warp, stacked (`warp_start_fields`); None: the
      identity.
    checkpoint_dir: where orbax checkpoints go; an interrupted fit with the same inputs
      and config resumes from the latest one.
    mesh: a Mesh with a "shapes" axis to shard over; None: all local devices.
    names: one label per warp for the progress bar.
    on_chunk: progress callback (`loop.train`); None: a tqdm bar unless not `progress`.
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
    # Padded to the bucket length (loop.bucket_length): batches draw below the counts.
    extra = loop.bucket_length(num_samples) - num_samples
    pad = [(0, 0)] * (source_points.ndim - 2) + [(0, extra)]
    source_points = np.pad(source_points, pad + [(0, 0)])
    source_sdf = np.pad(source_sdf, pad)

    if config.coverage_weight > 0:
        if source_surface is None or target_surface is None:
            raise ConfigError("fit_warps: coverage_weight > 0 needs source_surface and "
                              "target_surface points")
        source_surface = np.asarray(source_surface, np.float32)
        target_surface = np.asarray(target_surface, np.float32)
        width = pairing_width(config)
        columns = COVERAGE_PAIRINGS[config.coverage_pairing]
        for name, surface in (("source_surface", source_surface),
                              ("target_surface", target_surface)):
            if surface.shape[-1] != width:
                raise ConfigError(f"fit_warps: {name} must be [..., N, {width}] ({columns}), "
                                  f"got shape {surface.shape}")
        chex.assert_shape(source_surface, ((num_warps,) if not shared else ()) + (None, width))
        chex.assert_shape(target_surface, (num_warps, None, width))
    else:  # one dummy point each: the loss does not read them
        source_surface = np.zeros(((num_warps,) if not shared else ()) + (1, 3), np.float32)
        target_surface = np.zeros((num_warps, 1, 3), np.float32)

    identity = identity_start(config.model, num_warps)
    starts = {k: np.asarray(v, np.float32) for k, v in (start_fields or identity).items()}
    for name, leaf in identity.items():
        if name not in starts or starts[name].shape != leaf.shape:
            raise ConfigError(f"fit_warps: start_fields['{name}'] must have shape "
                              f"{tuple(leaf.shape)} (model.start_centres="
                              f"{config.model.start_centres}), got "
                              f"{getattr(starts.get(name), 'shape', 'nothing')}")
    # Host-side slices: eager slicing of device arrays would compile one program each.
    target_sample = [np.asarray(leaf).reshape(num_warps, -1)[:, :4096]
                     for leaf in jax.tree_util.tree_leaves(target_sdf_params)]
    run_id = fingerprint(to_dict(config), to_dict(sdf_model), np.asarray(keys),
                         source_counts, source_points[..., :64, :], source_sdf[..., :64],
                         source_surface[..., :64, :], target_surface[:, :64],
                         *[starts[k] for k in sorted(starts)],
                         *target_sample)
    data = {"target_params": target_sdf_params, "prealign": starts, "points": source_points,
            "source_sdf": source_sdf, "count": source_counts,
            "source_surface": source_surface, "target_surface": target_surface}
    result = loop.train(
        _objective(config, sdf_model), keys, data, loop.Schedule.of(config), run_id,
        shared=("points", "source_sdf", "source_surface") if shared else (),
        checkpoint_dir=checkpoint_dir, mesh=mesh, on_chunk=on_chunk, progress=progress,
        names=names, desc=f"fit {num_warps} warp" + ("s" if num_warps > 1 else ""))
    return WarpFitResult(params=with_prealign(result.params, starts), losses=result.terms,
                         totals=result.totals,
                         seconds=result.seconds)


def apply_warps(model_config: WarpModelConfig, params, points: jax.Array,
                chunk: int = 65536) -> np.ndarray:
    """Warps K point sets. params: stacked [K, ...]; points: [K, N, 3] (or [N, 3], the
    same points through every warp). Returns [K, N, 3] as numpy, in chunks of `chunk`
    points so memory stays flat."""
    points = jnp.asarray(points, jnp.float32)
    batched = _jitted_apply(model_config, points.ndim == 2)
    return loop.apply_in_chunks(batched, params, points, chunk)


@functools.lru_cache(maxsize=None)
def _jitted_apply(model_config: WarpModelConfig, shared: bool):
    """Cached so repeated calls with the same shapes compile once."""
    model = make_warp_model(model_config)
    return jax.jit(jax.vmap(lambda q, p: model.apply(q, p)[0],
                            in_axes=(0, None if shared else 0)))
