"""Test-session setup: JAX's persistent compilation cache (utils/xla_cache.py), shared
by the in-process tests and every experiment script they start, so a jitted function
compiles once per machine, not once per test process."""

import os

from shapegen_jax.utils.xla_cache import cache_dir, enable_compilation_cache

# Subprocesses (the experiment scripts) inherit it through the environment.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache_dir()))
enable_compilation_cache()


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def quick_workspace(tmp_path_factory):
    """One working folder for the experiment scripts' --quick runs, so the tiny
    libraries and demos that one script builds (libraries/quick, demos/quick) are
    reused by the next instead of rebuilt."""
    return tmp_path_factory.mktemp("quick_workspace")
