"""Trains P flow policies at once (training/loop.py): ManiFlow's consistency flow
objective, AdamW with warm-up and cosine decay, and an EMA copy that is the policy
evaluated.

    result, policies = fit_policies([data_a, data_b], PolicyFitConfig(), seeds=[0, 1])

Objective (t = 0 noise x0, t = 1 data x1, x_t = (1 - t) x0 + t x1), the batch split:
  * flow, 1 - consistency_fraction of it: t ~ 0.999 Beta(1, 1.5), dt = 0, target x1 - x0;
  * consistency, the rest: t from {0, 0.1, ..., 0.9}, dt ~ U(0, 1), t_n = min(t + dt, 1),
    target (x_tn + (1 - t_n) v_EMA(x_tn, t_n, dt) - x_t) / (1 - t): where the EMA teacher
    says the path from x_tn ends, reached from x_t in one step;
  * the two MSEs summed.

Population. Each policy's data (its dataset, normalised by its own normaliser) is one row
of stacked arrays, padded to the longest, with its own window count; the loop vmaps the
step over the rows. A row's result depends only on its data and seed, so a vmapped run
equals separate runs (tested).

The EMA lives in the parameters ({"online", "ema"}), updated by the optimizer
(`with_ema`) from the online weights after each step with ManiFlow's warm-up decay
1 - (1 + step)^-power, capped at max_decay; gradients reach only "online".
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Sequence

import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np
import optax

from shapegen_jax.errors import ConfigError
from shapegen_jax.models.policy import FlowPolicy, PolicyModelConfig
from shapegen_jax.training import checkpoint
from shapegen_jax.training.loop import (OnChunk, Objective, Schedule, TrainResult,
                                        bucket_length, train)
from shapegen_jax.utils import rng
from shapegen_jax.utils.config_flags import to_dict

CONSISTENCY_TIMES = 10  # t in {0, 0.1, ..., 0.9}
ACTION_FRAMES = ("absolute", "relative")  # the targets' frame (policy/dataset.action_chunks)


@dataclasses.dataclass(frozen=True)
class PolicyFitConfig:
    """How policies are trained (ManiFlow's recipe; the ShapeGen appendix's optimizer)."""

    steps: int = 3000  # optimisation steps per policy.
    steps_per_call: int = 50  # steps per jitted call (progress and checkpoint granularity).
    checkpoint_every: int = 0  # steps between orbax checkpoints (0: none).
    batch_size: int = 64  # windows per step.
    learning_rate: float = 1e-4  # AdamW peak rate.
    beta1: float = 0.9  # AdamW beta1.
    beta2: float = 0.95  # AdamW beta2.
    weight_decay: float = 1e-3  # AdamW decoupled weight decay.
    warmup_steps: int = 500  # linear warm-up (capped at steps / 5), then cosine decay to 0.
    consistency_fraction: float = 0.25  # share of each batch trained with the consistency target.
    ema_power: float = 0.75  # EMA warm-up power (decay = 1 - (1 + step)^-power).
    ema_max_decay: float = 0.9999  # EMA decay cap.
    obs_horizon: int = 2  # To: observation frames per prediction.
    horizon: int = 16  # Tp: action frames predicted per chunk.
    n_action_steps: int = 8  # actions executed per chunk (sets the sampler's pad_after).
    action_frame: str = "relative"  # targets: absolute rows | relative to the current state (policy/dataset.py).
    slot_limits: bool = False  # action normaliser limits per chunk slot, not only per dimension (policy/normalizer.py).
    width_driver_band: float = 0.0  # m: train on the widths the rollouts' gripper driver with this band executes (policy/gripper.py; set it to the rollouts' gripper_deadband); 0: the recorded widths.
    idle_tolerance: float = 0.0  # drop the frames whose action row equals their state row to this (m and rotation-column units): the expert's holds, which no window can tell apart (policy/population.py); 0: keep every frame.
    shift_augment: float = 0.0  # m: each training window's scene (its points and the state's position) moved by up to this along x and y, uniform; relative chunks are unchanged by it, so the label stays (PolicyData.shift_basis); 0: off.
    model: PolicyModelConfig = PolicyModelConfig()  # the network.

    def __post_init__(self):
        if not 0 <= self.consistency_fraction <= 1:
            raise ConfigError(f"consistency_fraction: must be in [0, 1], got "
                              f"{self.consistency_fraction}")
        if self.obs_horizon + self.n_action_steps - 1 > self.horizon:
            raise ConfigError(f"horizon: {self.horizon} frames hold fewer than obs_horizon - 1 "
                              f"+ n_action_steps = {self.obs_horizon - 1 + self.n_action_steps}")
        if self.action_frame not in ACTION_FRAMES:
            raise ConfigError(f"action_frame: unknown '{self.action_frame}'; known: "
                              + ", ".join(ACTION_FRAMES))
        if self.width_driver_band < 0:
            raise ConfigError(f"width_driver_band: must be >= 0, got {self.width_driver_band}")
        if self.idle_tolerance < 0:
            raise ConfigError(f"idle_tolerance: must be >= 0, got {self.idle_tolerance}")
        if self.shift_augment < 0:
            raise ConfigError(f"shift_augment: must be >= 0, got {self.shift_augment}")
        if self.shift_augment > 0 and self.action_frame != "relative":
            raise ConfigError("shift_augment: needs action_frame relative (absolute targets "
                              "would have to move with the scene)")
        if self.batch_size < 2:
            raise ConfigError(f"batch_size: must be >= 2, got {self.batch_size}")

    @property
    def pad_before(self) -> int:
        return self.obs_horizon - 1

    @property
    def pad_after(self) -> int:
        return self.n_action_steps - 1

    @property
    def num_flow(self) -> int:
        """Rows of a batch trained with the flow target (at least one of each kind
        unless the fraction is 0 or 1)."""
        count = int(round(self.batch_size * (1.0 - self.consistency_fraction)))
        return int(np.clip(count, 1 if self.consistency_fraction < 1 else 0,
                           self.batch_size - (1 if self.consistency_fraction > 0 else 0)))


def with_ema(inner: optax.GradientTransformation, power: float,
             max_decay: float) -> optax.GradientTransformation:
    """Applies `inner` to params["online"] and moves params["ema"] toward the updated
    online weights (module docstring)."""
    def init(params):
        return {"inner": inner.init(params["online"]), "count": jnp.zeros([], jnp.int32)}

    def update(grads, state, params):
        updates, inner_state = inner.update(grads["online"], state["inner"], params["online"])
        online = optax.apply_updates(params["online"], updates)
        step = state["count"].astype(jnp.float32) + 1.0
        decay = jnp.clip(1.0 - (1.0 + step) ** -power, 0.0, max_decay)
        # On one flat vector: a few ops in all instead of a few per leaf (compiles faster).
        flat_online, unravel = ravel_pytree(online)
        flat_ema, _ = ravel_pytree(params["ema"])
        ema_updates = unravel((1.0 - decay) * (flat_online - flat_ema))
        return ({"online": updates, "ema": ema_updates},
                {"inner": inner_state, "count": state["count"] + 1})

    return optax.GradientTransformation(init, update)


def optimizer(config: PolicyFitConfig) -> optax.GradientTransformation:
    warmup = min(config.warmup_steps, config.steps // 5)
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, config.learning_rate, max(warmup, 1), max(config.steps, warmup + 1), 0.0)
    # AdamW is elementwise: run on the parameters raveled into one vector, its update is
    # a few ops instead of a few per leaf, and the policy's training chunk compiles
    # faster (measured, a first fit of the tables' network: 23.1 -> 17.5 s; the values
    # differ by float rounding, 7e-12 at most after 6 steps).
    adamw = optax.flatten(optax.adamw(schedule, b1=config.beta1, b2=config.beta2,
                                      weight_decay=config.weight_decay))
    return with_ema(adamw, config.ema_power, config.ema_max_decay)


def apply_batch(model: FlowPolicy, params, actions, t, dt, points, state):
    """The policy over a batch: actions [B, Tp, A], t [B], dt [B], points [B, To, N, 3],
    state [B, To, S] -> velocity [B, Tp, A]."""
    return jax.vmap(model.apply, in_axes=(None, 0, 0, 0, 0, 0))(params, actions, t, dt,
                                                               points, state)


@functools.lru_cache(maxsize=None)
def policy_objective(config: PolicyFitConfig, num_points: int, state_dim: int) -> Objective:
    """The Objective of one policy (cached per config, so fits compile once)."""
    model = FlowPolicy(dataclasses.replace(config.model))
    To, Tp, A = config.obs_horizon, config.horizon, config.model.action_dim
    B, F = config.batch_size, config.num_flow

    def init(key):
        online = model.init(key, jnp.zeros((Tp, A)), jnp.zeros([]), jnp.zeros([]),
                            jnp.zeros((To, num_points, 3)), jnp.zeros((To, state_dim)))
        return {"online": online, "ema": online}

    def sample(data, key, step):
        key = jax.random.fold_in(key, step)
        k_window, k_noise, k_t, k_ct, k_dt = jax.random.split(key, 5)
        pick = jax.random.randint(k_window, (B,), 0, data["num_windows"])
        frames = data["windows"][pick]                                   # [B, Tp]
        obs = frames[:, :To]
        flow_t = 0.999 * rng.beta_one(k_t, 1.5, (F,))
        consistency_t = jax.random.randint(k_ct, (B - F,), 0, CONSISTENCY_TIMES) \
            / CONSISTENCY_TIMES
        dt = jnp.concatenate([jnp.zeros(F), jax.random.uniform(k_dt, (B - F,))])
        points = data["points"]                                          # [K, T, N, 3]
        if points.shape[0] > 1:
            # One of the K samplings per observed frame (policy/dataset.py); drawn only
            # when there are several, so one sampling keeps the draws it always had.
            which = jax.random.randint(jax.random.fold_in(key, 1), obs.shape, 0,
                                       points.shape[0])
            observed = points[which, obs]
        else:
            observed = points[0][obs]
        state = data["state"][obs]
        if config.shift_augment > 0:
            # The whole scene moved on the table: the points and the state's position
            # (normalised), not the relative targets.
            shift = jax.random.uniform(jax.random.fold_in(key, 2), (B, 2),
                                       minval=-config.shift_augment,
                                       maxval=config.shift_augment)
            move = jnp.pad(shift, ((0, 0), (0, 1))) @ data["shift_basis"]  # [B, 3 + S]
            observed = observed + move[:, None, None, :3]
            state = state + move[:, None, 3:]
        return {"points": observed, "state": state,
                "actions": data["chunks"][pick],
                "noise": rng.normal(k_noise, (B, Tp, A)),
                "t": jnp.concatenate([flow_t, consistency_t]).astype(jnp.float32),
                "dt": dt.astype(jnp.float32)}

    def loss(params, batch, step):
        del step
        x1, x0, t, dt = batch["actions"], batch["noise"], batch["t"], batch["dt"]
        x_t = (1.0 - t)[:, None, None] * x0 + t[:, None, None] * x1
        pred = apply_batch(model, params["online"], x_t, t, dt, batch["points"], batch["state"])
        # A sample-predicting network's loss is measured on the chunk it predicts:
        # x1_hat - x1 = (1 - t) (v_hat - v), so each row's velocity error is weighted by
        # (1 - t)^2 (unweighted, the rows near t = 1 would dominate by up to 1e6).
        weight = ((1.0 - t) ** 2 if config.model.prediction == "sample"
                  else jnp.ones_like(t))[:, None, None]
        flow = (jnp.mean(weight[:F] * (pred[:F] - (x1 - x0)[:F]) ** 2) if F
                else jnp.zeros([]))
        if B - F:
            # The teacher runs on the consistency rows only.
            c = slice(F, B)
            t_n = jnp.minimum(t[c] + dt[c], 1.0)
            x_tn = (1.0 - t_n)[:, None, None] * x0[c] + t_n[:, None, None] * x1[c]
            teacher = apply_batch(model, jax.lax.stop_gradient(params["ema"]), x_tn, t_n,
                                  dt[c], batch["points"][c], batch["state"][c])
            target = (x_tn + (1.0 - t_n)[:, None, None] * teacher - x_t[c]) \
                / (1.0 - t[c])[:, None, None]
            consistency = jnp.mean(weight[c] * (pred[c] - jax.lax.stop_gradient(target)) ** 2)
        else:
            consistency = jnp.zeros([])
        return flow + consistency, jnp.stack([flow, consistency])

    return Objective(init=init, sample=sample, loss=loss, optimizer=optimizer(config),
                     term_names=("flow", "consistency"))


@dataclasses.dataclass
class PolicyData:
    """One policy's training data, normalised.

    Attributes:
      points: [K, T, N, 3] float32 observation clouds, K samplings of each frame
        (policy/dataset.py; one is drawn per observed frame).
      state: [T, S] float32, normalised.
      windows: [W, Tp] int32 frame indices (dataset.window_indices).
      chunks: [W, Tp, A] float32 each window's action targets (dataset.action_chunks),
        normalised.
      shift_basis: [3, 3 + S] float32, how a shift of the scene (m, base frame) moves the
        points (the first 3 columns: the identity for base-frame points, zero for
        gripper-frame ones) and the normalised state (its position's scales); None:
        zeros (PolicyFitConfig.shift_augment needs it).
    """

    points: np.ndarray
    state: np.ndarray
    windows: np.ndarray
    chunks: np.ndarray
    shift_basis: np.ndarray | None = None


def stack_population(data: Sequence[PolicyData]) -> dict[str, np.ndarray]:
    """P policies' data as stacked rows, each padded to the bucket length of the longest
    (loop.bucket_length; padding frames and windows are never sampled: a row samples
    below its own num_windows)."""
    frames = bucket_length(max(len(d.state) for d in data))
    windows = bucket_length(max(len(d.windows) for d in data))

    def pad(array, length, axis=0):
        extra = length - array.shape[axis]
        last = np.take(array, [-1], axis=axis)
        return np.concatenate([array, np.repeat(last, extra, axis)], axis) if extra else array

    return {"points": np.stack([pad(d.points, frames, axis=1) for d in data]),
            "state": np.stack([pad(d.state, frames) for d in data]),
            "windows": np.stack([pad(d.windows, windows) for d in data]),
            "chunks": np.stack([pad(d.chunks, windows) for d in data]),
            "shift_basis": np.stack([np.zeros((3, 3 + d.state.shape[1]), np.float32)
                                     if d.shift_basis is None else d.shift_basis
                                     for d in data]),
            "num_windows": np.array([len(d.windows) for d in data], np.int32)}


def fit_policies(data: Sequence[PolicyData], config: PolicyFitConfig, seeds: Sequence[int],
                 checkpoint_dir: Path | str | None = None, progress: bool = True,
                 names: list[str] | None = None, on_chunk: OnChunk | None = None
                 ) -> TrainResult:
    """Trains len(data) policies, policy p on data[p] with seeds[p]. Returns the loop's
    TrainResult: params {"online", "ema"} stacked [P, ...], losses [P, steps]."""
    if len(data) != len(seeds):
        raise ConfigError(f"fit_policies: {len(data)} datasets but {len(seeds)} seeds")
    shapes = {(d.points.shape[0], d.points.shape[2], d.state.shape[1], d.chunks.shape[2])
              for d in data}
    if len(shapes) != 1:
        raise ConfigError(f"fit_policies: the datasets differ in samplings, point count or "
                          f"widths: {shapes}")
    _, num_points, state_dim, action_dim = shapes.pop()
    if action_dim != config.model.action_dim:
        raise ConfigError(f"model.action_dim: {config.model.action_dim}, but the data's "
                          f"actions have {action_dim} columns")
    objective = policy_objective(config, num_points, state_dim)
    stacked = stack_population(data)
    keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    run_id = checkpoint.fingerprint("policy", to_dict(config), np.asarray(seeds),
                                    stacked["num_windows"], stacked["state"], stacked["chunks"],
                                    stacked["windows"], stacked["points"].shape)
    return train(objective, keys, stacked, Schedule.of(config), run_id,
                 checkpoint_dir=checkpoint_dir, progress=progress, desc="policy",
                 names=names, on_chunk=on_chunk)
