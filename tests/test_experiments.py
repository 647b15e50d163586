"""Every experiment script runs end to end with --quick and writes what it promises."""

import json
from pathlib import Path
import subprocess
import sys

from absl import flags
import numpy as np
import pytest

from shapegen_jax.runs import eval_policy, table_main, table_sr_variance, train_policy
from shapegen_jax.utils.config_flags import define_flags, from_flags

ROOT = Path(__file__).resolve().parents[1]
SHARED_MESHES = ROOT / ".." / "shared" / "meshes"


def run_script(name: str, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, str(ROOT / "experiments" / name), *args],
                            cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_fit_sdfs_quick(tmp_path):
    run_script("fit_sdfs.py", "--quick", f"--out_dir={tmp_path}", "--seed=1")
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["num_shapes"] == 2
    assert 0 < metrics["chamfer_l1_mm_mean"] <= metrics["chamfer_l1_mm_max"]
    assert 0 < metrics["sdf_mae_mm_mean"] < 10
    assert 0.5 < metrics["normal_consistency_mean"] <= 1.0
    assert metrics["seconds_per_shape"] > 0 and metrics["vmapped_vs_loop_speedup"] > 0
    assert metrics["device"].startswith(("cpu", "gpu", "tpu"))
    # Even a 40-step fit finds a surface of the right size: a lost fit is centimetres off.
    assert 0 < metrics["chamfer_l1_mm_mean"] < 10
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["seed"] == 1 and config["fit"]["steps"] == 40
    assert (tmp_path / "reconstructions.png").stat().st_size > 10000


@pytest.mark.skipif(not SHARED_MESHES.exists(), reason="shared meshes not present")
def test_fit_sdfs_quick_on_real_meshes(tmp_path):
    run_script("fit_sdfs.py", "--quick", f"--out_dir={tmp_path}",
               f"--mesh_dir={SHARED_MESHES / 'mug'}", "--up_axis=y", "--front_axis=-z",
               "--loop_baseline=false")
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["num_shapes"] == 2
    assert set(metrics["per_shape"]) == {"shapenet_1a97f3c83016abca21d0de04f408950f",
                                         "shapenet_1c9f9e25c654cbca3c71bf3f4dd78475"}


def test_bad_flag_value_gives_one_clear_line(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "experiments" / "fit_sdfs.py"),
                             "--quick", f"--out_dir={tmp_path}", "--category=teapot"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "unknown category 'teapot'" in result.stderr
    assert "Traceback" not in result.stderr


def test_train_library_quick(tmp_path, quick_workspace):
    # Where generate.py --quick looks for its tiny library: the later quick runs reuse it.
    library_dir = quick_workspace / "libraries" / "quick" / "mug"
    run_script("train_library.py", "--quick", f"--out={library_dir}",
               f"--out_dir={tmp_path / 'results'}")
    metrics = json.loads((tmp_path / "results" / "metrics.json").read_text())
    assert metrics["num_shapes"] == 3 and len(metrics["warps"]) == 2
    assert 0 < metrics["seconds_sdf"] and 0 < metrics["seconds_warps"]
    assert metrics["seconds_total"] >= metrics["seconds_sdf"] + metrics["seconds_warps"] - 1e-6
    assert metrics["seconds_per_warp"] == pytest.approx(metrics["seconds_warps"] / 2)
    for warp in metrics["warps"].values():
        assert warp and all(np.isfinite(v) and v >= 0 for v in warp.values())
    manifest = json.loads((library_dir / "manifest.json").read_text())
    assert manifest["category"] == "mug" and len(manifest["shapes"]) == 3
    assert (tmp_path / "results" / "library.png").stat().st_size > 10000


def test_train_library_bad_inputs(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    # (flags, message, whether the run is refused while its inputs are read, before it
    # writes anything; the template is checked later, by the library's build)
    cases = [((f"--mesh_dir={empty}",), "no mesh files", True),
             (("--category=teapot",), "unknown category 'teapot'", True)]
    if SHARED_MESHES.exists():
        cases.append(((f"--mesh_dir={SHARED_MESHES / 'mug'}", "--template=nope",
                       "--up_axis=y"), "template 'nope' is not among", False))
    for args, message, refused_on_reading in cases:
        result = subprocess.run([sys.executable, str(ROOT / "experiments" / "train_library.py"),
                                 "--quick", f"--out={tmp_path / 'lib'}",
                                 f"--out_dir={tmp_path / 'res'}", *args],
                                cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert result.returncode != 0
        assert message in result.stderr and "Traceback" not in result.stderr
        if refused_on_reading:
            assert not (tmp_path / "res").exists(), args   # no results for a refused run


def test_flag_defaults_are_the_configs_defaults():
    """Every run config built from its flags with nothing given equals its default
    instance, nested fields included (a nested field's default instance, such as the
    policy tables' CPU fit, is not its class's defaults)."""
    for cls in (table_main.TableMainConfig, table_sr_variance.TableSRVarianceConfig,
                train_policy.TrainPolicyConfig, eval_policy.EvalPolicyConfig):
        values = flags.FlagValues()
        define_flags(cls, flag_values=values)
        values(["prog"])
        assert from_flags(cls, values) == cls(), cls.__name__
    assert table_main.TableMainConfig().policy.fit.steps != \
        train_policy.TrainPolicyConfig().fit.steps   # the case this guards
