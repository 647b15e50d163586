"""A trained policy on disk: what evaluation needs to act, and nothing it must guess.

    policies/<name>/seed_<s>/
      policy.json     model, observation and fit configs, both normalisers, the seed,
                      the training data's zarrs
      params.msgpack  the EMA weights (flax.serialization)

load_policy refuses a folder whose params do not fit its own model config, and a
caller can compare the observation config with the one it feeds (`expect`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Sequence

from flax import serialization
import jax
import jax.numpy as jnp
import numpy as np

from shapegen_jax.errors import DatasetError
from shapegen_jax.models.policy import FlowPolicy, PolicyModelConfig
from shapegen_jax.policy.dataset import ObservationConfig
from shapegen_jax.policy.inference import Policy
from shapegen_jax.policy.normalizer import LinearNormalizer
from shapegen_jax.utils.config_flags import from_dict, to_dict

POLICY_FILE, PARAMS_FILE = "policy.json", "params.msgpack"
FORMAT_VERSION = 2  # 2: action_frame


def save_policy(folder: Path, policy: Policy, observation: ObservationConfig,
                state_dim: int, seed: int, sources: Sequence[str],
                extra: dict[str, Any] | None = None) -> Path:
    """Writes `policy` to `folder` (atomically: a scratch folder renamed into place)."""
    folder = Path(folder)
    scratch = folder.with_name(f".{folder.name}.saving")
    scratch.mkdir(parents=True, exist_ok=True)
    record = {"format_version": FORMAT_VERSION, "model": to_dict(policy.model),
              "observation": to_dict(observation), "state_dim": int(state_dim),
              "obs_horizon": policy.obs_horizon, "horizon": policy.horizon,
              "n_action_steps": policy.n_action_steps,
              "inference_steps": policy.inference_steps, "action_frame": policy.action_frame,
              "state_normalizer": policy.state_normalizer.to_json(),
              "action_normalizer": policy.action_normalizer.to_json(),
              "seed": int(seed), "sources": list(sources), **(extra or {})}
    (scratch / POLICY_FILE).write_text(json.dumps(record, indent=2) + "\n")
    (scratch / PARAMS_FILE).write_bytes(serialization.to_bytes(
        jax.tree_util.tree_map(lambda x: jax.device_get(x), policy.params)))
    if folder.exists():
        old = folder.with_name(f".{folder.name}.old")
        os.replace(folder, old)
        os.replace(scratch, folder)
        for path in old.iterdir():
            path.unlink()
        old.rmdir()
    else:
        os.replace(scratch, folder)
    return folder


def policy_record(folder: Path) -> dict:
    """The policy.json of a policy folder (its configs, normalisers, seed, sources and
    what the training run added, such as the zarr's point count)."""
    path = Path(folder) / POLICY_FILE
    if not path.is_file():
        raise DatasetError(f"{path}: missing (not a policy folder)")
    try:
        return json.loads(path.read_text())
    except ValueError as error:
        raise DatasetError(f"{path}: unreadable policy record ({error})") from None


def load_policy(folder: Path, inference_steps: int | None = None,
                expect: ObservationConfig | None = None, inference_noise: float = 1.0
                ) -> tuple[Policy, ObservationConfig]:
    """(the Policy, its observation config) from a folder save_policy wrote, acting
    with `inference_steps` (None: the record's) from noise scaled by `inference_noise`.
    DatasetError for a missing or foreign folder, params that do not fit the model
    config, or an observation config other than `expect`."""
    folder = Path(folder)
    path = folder / POLICY_FILE
    record = policy_record(folder)
    # The version first: an older record lacks fields, which is the clearer message.
    if record.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version {record.get('format_version')}, this "
                           f"code reads {FORMAT_VERSION}; train the policy again")
    try:
        model = from_dict(PolicyModelConfig, record["model"])
        observation = from_dict(ObservationConfig, record["observation"])
        state_dim = int(record["state_dim"])
        To, Tp = int(record["obs_horizon"]), int(record["horizon"])
        action_frame = str(record["action_frame"])
    except (ValueError, KeyError, TypeError) as error:
        raise DatasetError(f"{path}: unreadable policy record ({error})") from None
    if expect is not None and expect != observation:
        raise DatasetError(f"{path}: observation: the policy was trained on "
                           f"{dataclasses.asdict(observation)}, not {dataclasses.asdict(expect)}")
    # Shapes only (eval_shape computes nothing): the target structure of the weights.
    template = jax.eval_shape(
        FlowPolicy(model).init, jax.random.PRNGKey(0), jnp.zeros((Tp, model.action_dim)),
        jnp.zeros([]), jnp.zeros([]), jnp.zeros((To, observation.num_points, 3)),
        jnp.zeros((To, state_dim)))
    try:
        params = serialization.from_bytes(template, (folder / PARAMS_FILE).read_bytes())
    except (OSError, ValueError, KeyError) as error:
        raise DatasetError(f"{folder / PARAMS_FILE}: does not hold the weights of {path}'s "
                           f"model ({type(error).__name__})") from None
    shapes = [np.shape(leaf) for leaf in jax.tree_util.tree_leaves(params)]
    if shapes != [leaf.shape for leaf in jax.tree_util.tree_leaves(template)]:
        raise DatasetError(f"{folder / PARAMS_FILE}: weight shapes differ from {path}'s model")
    action_normalizer = LinearNormalizer.from_json(record["action_normalizer"], str(path))
    if action_normalizer.scale.shape not in ((model.action_dim,), (Tp, model.action_dim)):
        raise DatasetError(f"{path}: action_normalizer: shape {list(action_normalizer.scale.shape)}"
                           f", expected [{model.action_dim}] or [{Tp}, {model.action_dim}]")
    policy = Policy(model=model, params=params,
                    state_normalizer=LinearNormalizer.from_json(record["state_normalizer"], str(path)),
                    action_normalizer=action_normalizer,
                    obs_horizon=To, horizon=Tp, n_action_steps=int(record["n_action_steps"]),
                    num_points=observation.num_points,
                    inference_steps=int(inference_steps or record["inference_steps"]),
                    action_frame=action_frame, inference_noise=float(inference_noise))
    return policy, observation
