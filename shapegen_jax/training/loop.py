"""One training loop for K stacked models: chunked, jitted, sharded over devices, resumable.

Both fits (`fit_sdf`, `fit_warp`) train K networks of one architecture at once: their
parameters stack along a leading axis and one XLA program, `jax.vmap`ped over that axis,
trains all of them (the brax population pattern). What differs between the fits is an
`Objective`: how one model is initialised, which batch it draws at a step, and its loss.
Everything else lives here:

  * chunks: `steps_per_call` optimisation steps run in one jitted `lax.scan`; between two
    chunks the host records the losses, reports progress and writes checkpoints. A chunk
    never crosses a checkpoint boundary, so a resumed run replays exactly the chunks of
    an uninterrupted one;
  * keys: model k's key splits into an init key and a data key, and its batch of step s
    is drawn with `fold_in(data_key_k, s)`, so a model's result depends only on its own
    key and data: a vmapped fit equals K separate fits, a sharded fit a single-device
    one, and a resumed fit an uninterrupted one;
  * devices: the stacked axis is split over a Mesh with a "shapes" axis (all local
    devices by default) with `shard_map`, so each device trains its own slice of models
    with no communication; K is padded up to a multiple of the device count with copies
    of the last model, which are dropped at the end. Checkpoints hold the unpadded
    state, so a run may resume on a different number of devices. A mesh over several
    processes' devices (`global_shapes_mesh`, in a jax.distributed run) makes the fit
    one global computation: each process places the rows its devices hold and gathers
    every model's result and losses (`to_host`);
  * resume: `TrainingCheckpointer` (orbax), under the caller's run fingerprint;
  * progress: one callback, `on_chunk(step, total, losses)`, by default a tqdm bar;
  * compilation: every jitted function is cached with `functools.lru_cache` on hashable
    keys (an Objective, which the fits cache on their frozen configs, and a Mesh), so
    fits with the same settings compile once per input shape.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
import time
from typing import Any, Callable, Collection, Mapping

import chex
import jax
import jax.numpy as jnp
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import numpy as np
import optax
from tqdm.auto import tqdm

from shapegen_jax.errors import ConfigError
from shapegen_jax.training.checkpoint import TrainingCheckpointer

try:  # top-level from jax 0.6, with check_vma; before that only the experimental one.
    from jax import shard_map as _shard_map_impl
    _SHARD_MAP_OPTIONS = {"check_vma": False}
except ImportError:
    from jax.experimental.shard_map import shard_map as _shard_map_impl
    _SHARD_MAP_OPTIONS = {"check_rep": False}

SHAPES_AXIS = "shapes"
TOTAL = "total"  # the key of the total loss in the `losses` given to on_chunk.

# on_chunk(step, total_steps, losses): called after every chunk with the step reached and
# `losses`, {"total": [K], term name: [K] for each term}, the values at the chunk's last step.
OnChunk = Callable[[int, int, Mapping[str, np.ndarray]], None]


@dataclasses.dataclass(frozen=True, eq=False)
class Objective:
    """What the loop trains, written for ONE model (the loop vmaps it over the K).

    init(init_key [2]) -> params of one model.
    sample(data, data_key [2], step []) -> batch: what the loss reads at `step`, drawn
      with `fold_in(data_key, step)`. `data` maps each name to this model's row of a
      stacked entry, or to the whole of a shared one.
    loss(params, batch, step []) -> (total [], terms [T]): the minimised total, and T
      unweighted terms recorded per step.
    optimizer: applied to the gradient of the total.
    term_names: the T names of the terms, for progress reports (not "total").

    Compared and hashed by identity (eq=False): the fits build one per config and cache
    it, so an Objective can key the cache of its compiled programs.
    """

    init: Callable
    sample: Callable
    loss: Callable
    optimizer: optax.GradientTransformation
    term_names: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Schedule:
    """How many steps a run has, how many one jitted call runs, and how often the state
    is checkpointed (0: never)."""

    steps: int
    steps_per_call: int
    checkpoint_every: int

    @classmethod
    def of(cls, config: Any) -> Schedule:
        """The schedule of a fit config (any object with these three fields)."""
        return cls(config.steps, config.steps_per_call, config.checkpoint_every)

    def chunk_end(self, step: int) -> int:
        """Where the chunk that starts at `step` ends: after `steps_per_call` steps, but
        never past the run's end or the next checkpoint boundary, so that a resumed run
        replays exactly the chunks of an uninterrupted one."""
        end = min(step + self.steps_per_call, self.steps)
        if self.checkpoint_every > 0:
            end = min(end, (step // self.checkpoint_every + 1) * self.checkpoint_every)
        return end


@dataclasses.dataclass
class TrainResult:
    """params: stacked pytree [K, ...] on the default device. totals: [K, steps] total
    loss. terms: [K, steps, T] unweighted terms. Steps a resumed run did not run again
    are zeros. seconds: wall time of the chunks."""

    params: Any
    totals: np.ndarray
    terms: np.ndarray
    seconds: float


def shapes_mesh(devices=None) -> Mesh:
    """A 1-D Mesh with a "shapes" axis over `devices` (default: all local devices)."""
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), (SHAPES_AXIS,))


def global_shapes_mesh() -> Mesh:
    """The "shapes" Mesh over every device of every process of the run, ordered by
    process (so each process holds one contiguous block of rows). One process: all its
    devices, as `shapes_mesh()`."""
    return shapes_mesh(sorted(jax.devices(), key=lambda d: (d.process_index, d.id)))


def spans_processes(mesh: Mesh) -> bool:
    """Whether some of the mesh's devices belong to other processes."""
    return any(d.process_index != jax.process_index() for d in mesh.devices.flat)


def to_host(tree):
    """Every leaf as a numpy array on this host, gathered from every process when the
    array is split over several (a global fit's result)."""
    def gather(leaf):
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))
        return np.asarray(leaf)
    return jax.tree_util.tree_map(gather, tree)


def point_model_init(model) -> Callable:
    """init(init_key [2]) -> params of ONE flax model of points [N, 3] (both fits' models);
    parameter shapes do not depend on N, so one dummy point initialises it."""
    dummy = jnp.zeros((1, 3), jnp.float32)
    return lambda key: model.init(key, dummy)


def bucket_length(n: int) -> int:
    """The length a fit pads its per-sample data to, n rounded up to the next of 1, 1.5,
    2, 3, 4, 6, 8, ... x a power of two (at most 1.5x the data). A fit draws its batches
    below its real counts, so the padding is never read and the result is the same; but
    fits whose data differ only a little in length (the GT samples of two libraries,
    two policies' datasets) run one compiled chunk instead of compiling again, here and
    through the persistent compilation cache. Compiling a fit's chunk takes 1 to 10 s on
    the 2-core CPU."""
    n = int(n)
    if n <= 2:
        return max(n, 1)
    power = 1 << (n.bit_length() - 1)          # the largest power of two <= n
    return power if n == power else (power + power // 2 if n <= power + power // 2
                                     else 2 * power)


def stack_trees(trees: list):
    """Stacks K pytrees on a new axis 0 (host-side, so no program is compiled per K)."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.asarray(np.stack(leaves)), *trees)


def stack_per_key(fn: Callable, keys: jax.Array):
    """fn(key [2]) for each of keys [K, 2], stacked on axis 0.

    For initialisation: a function jitted for ONE key compiles once whatever K is (a
    vmapped one compiles again for every K, an eager one op by op); the loop costs ms
    per model.
    """
    return stack_trees([fn(key) for key in np.asarray(keys)])


@functools.lru_cache(maxsize=None)
def _jitted_initial_state(objective: Objective):
    """key [2] -> ({params, opt_state}, data_key [2]) of one model."""
    def one(key):
        init_key, data_key = jax.random.split(key)
        params = objective.init(init_key)
        return {"params": params, "opt_state": objective.optimizer.init(params)}, data_key

    return jax.jit(one)


def initial_state(objective: Objective, keys: jax.Array):
    """keys [K, 2] -> (stacked {params, opt_state} [K, ...], data_keys [K, 2])."""
    return stack_per_key(_jitted_initial_state(objective), keys)


@functools.lru_cache(maxsize=16)
def _train_chunk(objective: Objective, names: tuple[str, ...], shared: frozenset[str],
                 mesh: Mesh):
    """The jitted chunk: runs the steps it is given for all K models at once.

    chunk(params [K, ...], opt_state [K, ...], data {name: [K, ...] or shared}, data_keys
          [K, 2], steps [C]) -> (params, opt_state, (totals [K, C], terms [K, C, T])).
    Cached, with the data's names and which of them are shared as part of the key, so
    fits with the same settings compile once per input shape.
    """
    tx = objective.optimizer

    def one_model(params, opt_state, data, data_key, steps):
        def body(carry, step):
            params, opt_state = carry
            batch = objective.sample(data, data_key, step)
            (total, terms), grads = jax.value_and_grad(objective.loss, has_aux=True)(
                params, batch, step)
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (total, terms)

        (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), steps)
        return params, opt_state, losses

    data_axes = {name: None if name in shared else 0 for name in names}
    chunk = jax.vmap(one_model, in_axes=(0, 0, data_axes, 0, None))
    stacked, replicated = P(SHAPES_AXIS), P()
    data_specs = {name: replicated if name in shared else stacked for name in names}
    # Each device trains its own rows: nothing is communicated, so no replication check.
    chunk = _shard_map_impl(chunk, mesh=mesh,
                            in_specs=(stacked, stacked, data_specs, stacked, replicated),
                            out_specs=(stacked, stacked, stacked), **_SHARD_MAP_OPTIONS)
    return jax.jit(chunk, donate_argnums=(0, 1))


def _put(leaf, sharding: NamedSharding) -> jax.Array:
    """A host value placed by `sharding`: each process puts the parts its own devices
    hold (every process passes the same value), so it works for a mesh that spans
    several processes as for a local one."""
    leaf = np.asarray(leaf)
    return jax.make_array_from_callback(leaf.shape, sharding, lambda index: leaf[index])


def _put_stacked(tree, padded: int, sharding: NamedSharding):
    """Places every leaf split over the mesh, axis 0 padded up to `padded` with copies of
    the last row (host-side)."""
    def put(leaf):
        leaf = np.asarray(leaf)
        extra = padded - leaf.shape[0]
        if extra:
            leaf = np.concatenate([leaf, np.repeat(leaf[-1:], extra, axis=0)])
        return _put(leaf, sharding)
    return jax.tree_util.tree_map(put, tree)


def _host_rows(tree, num: int):
    """The first `num` rows of every leaf, as numpy on this host (gathered from every
    process): what checkpoints hold, so a run may resume on another layout."""
    return jax.tree_util.tree_map(lambda leaf: leaf[:num], to_host(tree))


def _unpad(tree, num: int):
    """The first `num` rows of every leaf, on the default device."""
    return jax.tree_util.tree_map(jnp.asarray, _host_rows(tree, num))


def _check_data(data: Mapping[str, Any], shared: Collection[str], num: int) -> None:
    unknown = set(shared) - set(data)
    if unknown:
        raise ConfigError(f"training data: shared entries {sorted(unknown)} are not in the "
                          f"data ({sorted(data)})")
    for name, value in data.items():
        if name in shared:
            continue
        for leaf in jax.tree_util.tree_leaves(value):
            if np.ndim(leaf) == 0 or leaf.shape[0] != num:
                raise ConfigError(f"training data '{name}': {np.shape(leaf)} does not stack "
                                  f"{num} models on axis 0")


class ProgressBar:
    """The default on_chunk: a tqdm bar with ETA, the mean of each loss term over the K
    models, and each model's total (when K <= 4, labelled by `names`) or the largest."""

    def __init__(self, total: int, initial: int, desc: str, names: list[str] | None = None):
        self._bar = tqdm(total=total, initial=initial, unit="step", desc=desc)
        self._names = names

    def __call__(self, step: int, total: int, losses: Mapping[str, np.ndarray]) -> None:
        self._bar.update(step - self._bar.n)
        self._bar.set_postfix(progress_postfix(losses, self._names))

    def close(self) -> None:
        self._bar.close()


def progress_postfix(losses: Mapping[str, np.ndarray],
                     names: list[str] | None = None) -> dict[str, str]:
    """What the bar shows for on_chunk's `losses` ({"total": [K], term: [K]})."""
    totals = losses[TOTAL]
    postfix = {name: f"{np.mean(v):.2e}" for name, v in losses.items() if name != TOTAL}
    if len(totals) <= 4:
        labels = names if names and len(names) == len(totals) else [
            f"#{k}" for k in range(len(totals))]
        postfix.update({label: f"{value:.2e}" for label, value in zip(labels, totals)})
    else:
        postfix["max"] = f"{np.max(totals):.2e}"
    return postfix


def train(objective: Objective, keys: jax.Array, data: Mapping[str, Any], schedule: Schedule,
          run_id: str, *, shared: Collection[str] = (), checkpoint_dir: Path | str | None = None,
          mesh: Mesh | None = None, on_chunk: OnChunk | None = None, progress: bool = True,
          desc: str = "train", names: list[str] | None = None) -> TrainResult:
    """Trains K models of `objective` in chunks of jitted steps, sharded over `mesh`.

    keys: [K, 2], one per model; each splits into its init key and its data key.
    data: {name: array or pytree}, [K, ...] stacked (row k is model k's), or the same for
      every model when the name is in `shared` (replicated to every device, not copied).
    schedule: steps, steps per jitted call, checkpoint interval.
    run_id: fingerprint of everything that determines the run (`checkpoint.fingerprint`);
      a checkpoint in `checkpoint_dir` of another run is refused, one of this run resumed.
    mesh: a Mesh with a "shapes" axis to shard the K models over; None: all local devices.
      A mesh over several processes' devices (`global_shapes_mesh`) makes this one
      global computation: every process calls train with the same arguments, trains
      the rows its devices hold, and gets every model's result.
    on_chunk: called after every chunk as on_chunk(step, schedule.steps, losses); None: a
      tqdm bar titled `desc`, models labelled by `names` (no report if not `progress`).
    """
    num = keys.shape[0]
    chex.assert_shape(keys, (num, 2))
    _check_data(data, shared, num)
    shared = frozenset(shared)
    mesh = shapes_mesh() if mesh is None else mesh
    num_devices = mesh.shape[SHAPES_AXIS]
    padded = -(-num // num_devices) * num_devices
    train_chunk = _train_chunk(objective, tuple(sorted(data)), shared, mesh)

    state, data_keys = initial_state(objective, keys)
    checkpointer = TrainingCheckpointer(checkpoint_dir, run_id, schedule.checkpoint_every,
                                        local=not spans_processes(mesh))
    bar = None
    try:
        start = 0
        if checkpointer.enabled:  # restored host-side, like what is saved
            start, state = checkpointer.restore_or(to_host(state))
        stacked = NamedSharding(mesh, P(SHAPES_AXIS))
        replicated = NamedSharding(mesh, P())
        state, data_keys = _put_stacked((state, data_keys), padded, stacked)
        data = {name: jax.tree_util.tree_map(lambda leaf: _put(leaf, replicated), value)
                if name in shared else _put_stacked(value, padded, stacked)
                for name, value in data.items()}
        if on_chunk is None and progress:
            on_chunk = bar = ProgressBar(schedule.steps, start, desc, names)

        totals = np.zeros((num, schedule.steps), np.float32)
        terms = np.zeros((num, schedule.steps, len(objective.term_names)), np.float32)
        began = time.perf_counter()
        step = start
        while step < schedule.steps:
            end = schedule.chunk_end(step)
            steps = _put(np.arange(step, end, dtype=np.int32), replicated)
            params, opt_state, (chunk_totals, chunk_terms) = train_chunk(
                state["params"], state["opt_state"], data, data_keys, steps)
            state = {"params": params, "opt_state": opt_state}
            chunk_totals, chunk_terms = to_host((chunk_totals, chunk_terms))
            totals[:, step:end] = chunk_totals[:num]
            terms[:, step:end] = chunk_terms[:num]
            step = end
            if checkpointer.enabled:  # gathering the state costs a copy: only to save it
                checkpointer.maybe_save(step, _host_rows(state, num),
                                        force=step == schedule.steps)
            if on_chunk is not None:
                last = {TOTAL: totals[:, end - 1]}
                last.update({n: terms[:, end - 1, i]
                             for i, n in enumerate(objective.term_names)})
                on_chunk(step, schedule.steps, last)
        jax.block_until_ready(state["params"])
        seconds = time.perf_counter() - began
    finally:
        if bar is not None:
            bar.close()
        checkpointer.close()
    return TrainResult(params=_unpad(state["params"], num), totals=totals, terms=terms,
                       seconds=seconds)


def apply_in_chunks(batched: Callable, params, points: jax.Array, chunk: int) -> np.ndarray:
    """batched(params [K, ...], points [K, C, 3] or [C, 3]) -> [K, C, ...], evaluated on
    points [K, N, 3] (or [N, 3], the same for every model) `chunk` points at a time, so
    memory stays flat. Returns [K, N, ...] as numpy."""
    points = jnp.asarray(points, jnp.float32)
    num = points.shape[-2]
    chunk = min(chunk, num)
    # Pad to whole chunks so every call has the same shape and compiles once.
    pad = [(0, 0)] * (points.ndim - 2) + [(0, -num % chunk), (0, 0)]
    padded = jnp.pad(points, pad)
    out = [np.asarray(batched(params, padded[..., s:s + chunk, :]))
           for s in range(0, padded.shape[-2], chunk)]
    return np.concatenate(out, axis=1)[:, :num]
