"""JAX's persistent compilation cache, on for every entry script and the tests.

On a 2-core CPU, XLA compilation is a large part of a short run (about 40% of
`table_realism.py --quick`); the same jitted fits, warps and composites compile in
every run and every test subprocess. Cached executables are keyed by JAX on the
computation, the backend and its flags, so a stale entry is never used.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from shapegen_jax.utils.cache import CACHE_ENV_VAR

# Compilations shorter than this are not worth a disk write and read.
MIN_COMPILE_SECONDS = 0.1


def cache_dir() -> Path:
    """$JAX_COMPILATION_CACHE_DIR if set, else $SHAPEGEN_CACHE/xla, else cache/xla under
    the repository root (git-ignored), beside the SDF sample cache."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    root = os.environ.get(CACHE_ENV_VAR)
    base = Path(root) if root else Path(__file__).resolve().parents[2] / "cache"
    return base / "xla"


def enable_compilation_cache() -> Path:
    """Points JAX's persistent compilation cache at cache_dir(). Returns the folder."""
    path = cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path
