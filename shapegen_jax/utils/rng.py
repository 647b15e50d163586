"""Random draws that XLA:CPU compiles quickly.

With JAX's partitionable threefry, a draw of rank 3 (or rank 2 under `vmap`) compiles in
about 1.2 s on the 2-core CPU, against 0.2 s for the same number of values drawn flat
(measured with jax 0.10, `jax.random.normal(key, (8, 4, 10))`). The counters of a draw
are its elements' flat indices, so the flat draw reshaped is bitwise the same array.

`beta_one` draws Beta(1, b) by inverting its CDF: exact, where jax.random.beta samples
two gammas by rejection, a loop XLA:CPU takes 1.6 s to compile (measured, jax 0.10).
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp


def normal(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jnp.ndarray:
    """jax.random.normal(key, shape, dtype), bitwise, drawn flat: [*shape]."""
    shape = tuple(int(s) for s in shape)
    return jax.random.normal(key, (math.prod(shape),), dtype).reshape(shape)


def beta_one(key: jax.Array, b: float, shape: Sequence[int]) -> jnp.ndarray:
    """Beta(1, b) draws [*shape], float32: 1 - (1 - u)^(1/b) with u ~ U[0, 1), since
    Beta(1, b)'s CDF is 1 - (1 - x)^b."""
    shape = tuple(int(s) for s in shape)
    u = jax.random.uniform(key, (math.prod(shape),))
    return (1.0 - (1.0 - u) ** (1.0 / b)).reshape(shape)
