"""Test-session setup: JAX's persistent compilation cache (utils/xla_cache.py), shared
by the in-process tests and every experiment script they start, so a jitted function
compiles once per machine, not once per test process; and a cheaper XLA optimisation
level for the tests' tiny configs."""

import os

from shapegen_jax.utils.xla_cache import cache_dir, enable_compilation_cache

# The tests' configs are tiny, so most of their time is XLA compiling, not running.
# Backend optimisation level 1 (XLA's default is higher) compiles faster and runs these
# configs no slower (measured: test_policy's population and resume tests 50 -> 37 s, the
# 3000-step overfit 94 -> 83 s; level 0 compiles faster still but ran the overfit at 137 s).
# Read when JAX starts its backend, which no import above does.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=1"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
# Subprocesses (the experiment scripts) inherit both through the environment.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache_dir()))
enable_compilation_cache()


import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# launch/test.sh hands whole files to the workers (--dist loadfile) in collection order.
# The heaviest go first, so that the last file a worker gets is a short one: with the
# files in name order a 66 s file ran last on one worker while the other had finished
# (measured on the 2-core CPU: the two workers' test time 699 and 639 s, wall 717 s).
# Test time per file, stop 41: 262, 213, 132, 104, 81, 68, 66 and 64 s, the rest <= 56 s.
HEAVY_FIRST = ("test_distributed.py", "test_tables.py", "test_generation.py",
               "test_library.py", "test_policy.py", "test_experiments.py",
               "test_policy_overfit.py", "test_ingest.py")


def pytest_collection_modifyitems(items):
    """Heaviest files first (HEAVY_FIRST), the rest after in name order; the sort is
    stable, so each file's tests keep their order."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def quick_workspace(tmp_path_factory):
    """One working folder for the experiment scripts' --quick runs, so the tiny
    libraries and demos that one script builds (libraries/quick, demos/quick) are
    reused by the next instead of rebuilt."""
    return tmp_path_factory.mktemp("quick_workspace")


@pytest.fixture
def run_on_four_devices(tmp_path):
    """run(script, timeout) runs `script` (python source; argv[1] is the tests folder,
    argv[2] the .npz it writes) in a subprocess whose CPU poses as 4 devices, and returns
    the loaded .npz: how a sharded fit is compared with this one-device process."""
    def run(script: str, timeout: int = 300):
        env = dict(os.environ, XLA_FLAGS=os.environ["XLA_FLAGS"]
                   + " --xla_force_host_platform_device_count=4",
                   JAX_PLATFORMS="cpu")
        out = tmp_path / "sharded.npz"
        done = subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent),
                               str(out)], env=env, capture_output=True, text=True,
                              timeout=timeout)
        assert done.returncode == 0, done.stderr[-3000:]
        return np.load(out)
    return run
