"""experiments/table_runtime.py: the cost model, the break-even point and a --quick run."""

import json
from pathlib import Path
import subprocess
import sys

import pytest

from shapegen_jax.errors import ConfigError, MissingInputError
from shapegen_jax.evaluation.cost_model import (PAPER_A6000, StageTimes, breakeven_n_shape,
                                                breakeven_summary, cost_table, crossing_n_shape,
                                                runtime_table, shapegen_cost, teleop_cost)
from shapegen_jax.runs import table_runtime
from shapegen_jax.runs.table_runtime import TableRuntimeConfig

ROOT = Path(__file__).resolve().parents[1]

# T' - T = 100 N_shape - 200 at N_demo = 1, t_acquire = 100 s: equal at N_shape = 2 exactly.
HAND = StageTimes(t_sdf=10, t_wrp=20, t_scan=50, t_plug=50, t_demo=60, t_ann=40, t_gen=30)


def test_costs_by_hand():
    # Paper, N_shape 5, N_demo 1: (5 + 180) 5 + (300 + 180) + (60 + 60) 1 + 20 * 5.
    assert shapegen_cost(PAPER_A6000, 5, 1) == pytest.approx(1625.0)
    assert teleop_cost(PAPER_A6000, 5, 1, acquire_s_per_object=300) == pytest.approx(1800.0)
    assert shapegen_cost(HAND, 2, 1) == pytest.approx(30 * 2 + 100 + 100 + 30 * 2)
    assert teleop_cost(HAND, 2, 1, 100) == pytest.approx(60 * 2 + 100 * 2)
    rows = cost_table(HAND, [1, 3], [1, 2], 100)
    assert [(r["n_shape"], r["n_demo"], r["demos"]) for r in rows] == [(1, 1, 1), (3, 1, 3),
                                                                      (1, 2, 2), (3, 2, 6)]
    assert rows[1]["shapegen_s"] == pytest.approx(380.0)
    assert rows[1]["teleop_s"] == pytest.approx(480.0)
    assert rows[1]["speedup"] == pytest.approx(480 / 380)


def test_breakeven_where_t_crosses_t_prime():
    # T(2, 1) = T'(2, 1) = 320 s: not yet cheaper (strict), cheaper from 3 on.
    assert crossing_n_shape(HAND, 1, 100) == pytest.approx(2.0)
    assert shapegen_cost(HAND, 2, 1) == teleop_cost(HAND, 2, 1, 100)
    assert breakeven_n_shape(HAND, 1, 100) == 3
    # Paper's times, objects at hand, N_demo 5: T' - T = 15 N_shape - 1080, equal at 72.
    assert shapegen_cost(PAPER_A6000, 72, 5) == teleop_cost(PAPER_A6000, 72, 5, 0.0) == 21600
    assert breakeven_n_shape(PAPER_A6000, 5, 0.0) == 73
    # A cheap pipeline is cheaper from the first shape on: T(1, 1) = 66 s < T' = 70 s.
    cheap = StageTimes(t_sdf=1, t_wrp=1, t_scan=1, t_plug=1, t_demo=60, t_ann=1, t_gen=1)
    assert breakeven_n_shape(cheap, 1, 10.0) == 1


def test_breakeven_never():
    # Paper's times, N_demo 1, objects at hand: each shape costs 185 + 20 s, teleop 60 s.
    assert crossing_n_shape(PAPER_A6000, 1, 0.0) is None
    assert breakeven_n_shape(PAPER_A6000, 1, 0.0) is None
    summary = breakeven_summary(HAND, [1, 5], headline_n_demo=1, acquire_s_per_object=100)
    assert summary["ours"] == 3 and summary["n_demo"] == 1
    assert summary["without_acquisition"]["paper_a6000_by_n_demo"] == {"1": None, "5": 73}
    assert set(summary) >= {"definition", "ours", "paper_a6000", "ours_by_n_demo",
                            "paper_a6000_by_n_demo"}


@pytest.mark.parametrize("kwargs, message", [
    ({"reuse": ("everything",)}, "reuse: unknown stage"),
    ({"t_demo_min": -1.0}, "t_demo_min must be"),
    ({"n_shapes": (0, 5)}, "n_shapes must be"),
    ({"breakeven_n_demo": 0}, "breakeven_n_demo must be"),
])
def test_bad_config(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        TableRuntimeConfig(**kwargs)


def test_reuse_committed_metrics(tmp_path):
    library = tmp_path / "library.json"
    library.write_text(json.dumps({"category": "mug", "num_shapes": 6, "seconds_sdf": 120.0,
                                   "seconds_warps": 200.0, "seconds_per_warp": 40.0}))
    generate = tmp_path / "generate.json"
    generate.write_text(json.dumps({"seconds_plug": 80.0, "seconds_per_demo": 9.0,
                                    "fps": 300 / 9.0, "num_points": 8192, "episodes": 6,
                                    "frames_per_episode": 199, "device": "cpu x1"}))
    config = TableRuntimeConfig(reuse=("library", "generate"), library_metrics=str(library),
                                generate_metrics=str(generate), plot=False,
                                out_dir=str(tmp_path / "out"))
    metrics = table_runtime.run(config, progress=False)
    assert metrics["t_sdf_s"] == pytest.approx(20.0) and metrics["t_wrp_s"] == 40.0
    assert metrics["t_plug_s"] == 80.0 and metrics["t_gen_s_per_demo"] == 9.0
    assert not metrics["measured"]
    assert metrics["sources"]["t_sdf_s"] == f"reused {library}"
    assert "reused, not measured" in runtime_table(metrics)
    with pytest.raises(MissingInputError):
        table_runtime.run(TableRuntimeConfig(
            reuse=("library", "generate"), library_metrics=str(library),
            generate_metrics=str(tmp_path / "nope.json"), out_dir=str(tmp_path / "o2")),
            progress=False)


def test_table_runtime_quick(tmp_path, quick_workspace):
    """The script measures everything end to end with tiny configs."""
    result = subprocess.run([sys.executable, str(ROOT / "experiments" / "table_runtime.py"),
                             "--quick", f"--out_dir={tmp_path}",
                             f"--library_out={tmp_path / 'library'}"],
                            cwd=quick_workspace, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("t_sdf_s", "t_wrp_s", "t_plug_s", "t_gen_s_per_demo"):
        assert 0 < metrics[key] < 600, key
        assert metrics["sources"][key] == "measured"
    assert metrics["measured"] and metrics["quick"] and metrics["device"]
    breakeven = metrics["breakeven"]
    assert breakeven["n_demo"] == 5 and "definition" in breakeven
    assert set(breakeven["ours_by_n_demo"]) == {"1", "5", "10"}
    assert breakeven["paper_a6000"] == breakeven_n_shape(PAPER_A6000, 5, 300.0)
    assert len(metrics["cost_table"]["ours"]) == len(metrics["cost_table"]["paper_a6000"]) == 12
    assert metrics["library"]["num_warps"] == 1 and metrics["generation"]["num_points"] == 512
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["num_shapes"] == 1 and config["library"]["sdf"]["steps"] == 20
    assert (tmp_path / "bench_generate" / "metrics.json").is_file()
    assert (tmp_path / "costs.png").stat().st_size > 10000
    assert (tmp_path / "library" / "manifest.json").is_file()
    for text in ("T_wrp(plug)", "paper, RTX A6000", "break-even"):
        assert text in result.stdout
