"""Test-session setup: JAX's persistent compilation cache (utils/xla_cache.py), shared
by the in-process tests and every experiment script they start, so a jitted function
compiles once per machine, not once per test process; and a cheaper XLA optimisation
level for the tests' tiny configs."""

import os

from shapegen_jax.utils.xla_cache import cache_dir, enable_compilation_cache

# The tests' configs are tiny, so much of their time is XLA compiling, not running.
# Two compiler settings compile faster and run these configs no slower (measured on the
# 2-core CPU, cold caches):
# - backend optimisation level 1 (XLA's default is higher): a quick table_realism run
#   91.8 -> 83.6 s; the suite 713-725 s -> 704-717 s. Level 0 compiles a little faster
#   still but ran the 3000-step overfit test at 137 s against 94 s.
# - XLA:CPU's older loop emitters instead of its fusion emitters: quick table_realism and
#   table_ablation in one process 126 -> 89 s (167 -> 113 s of CPU), the same metrics to
#   the last digit; the overfit test 69.7 -> 68.4 s. Not for the full runs: a
#   table-size policy population trains at 101 against 96 ms per step with it.
# Read when JAX starts its backend, which no import above does.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
# Subprocesses (the experiment scripts) inherit both through the environment.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache_dir()))
enable_compilation_cache()


import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from shapegen_jax.runs.workspace import Workspace, quick_config  # noqa: E402


@pytest.fixture(scope="session")
def quick_workspace(tmp_path_factory):
    """One working folder for the experiment scripts' --quick runs, so the tiny
    libraries and demos that one script builds (libraries/quick, demos/quick) are
    reused by the next instead of rebuilt."""
    return tmp_path_factory.mktemp("quick_workspace")


@pytest.fixture
def run_quick():
    """run_quick(module, config_class, workspace, **given) runs a run module as `<its
    script> --quick --workdir workspace` with the config fields `given` (dotted names
    spelt with "__") would, but in this process: a script's start (imports, about 5 s)
    and the XLA programs compiled for the tests before it are not paid again. Returns
    its metrics. The scripts' own flag handling is tested by the tests that start them."""
    def run(module, config_class, workspace, **given):
        given = {name.replace("__", "."): value for name, value in given.items()}
        config = quick_config(config_class(), {**module.QUICK, **given})  # given wins
        return module.run(config, Workspace(root=str(workspace), quick=True))
    return run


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
