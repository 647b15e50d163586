"""The tables: test-object feasibility, the table layout, and the runs end to end with
--quick (in this process, as their scripts would run them; one resumed run through its
script), sharing one workspace, so the ablation reuses the realism run's libraries,
demos, plugs and replays."""

import dataclasses
import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation import episodes as ep
from shapegen_jax.evaluation.heldout import PEG_ROOM, infeasible
from shapegen_jax.evaluation.tables import text_table
from shapegen_jax.runs import table_ablation, table_main, table_realism, table_sr_variance
from shapegen_jax.runs.policy_setup import (PolicyDataConfig, policy_folder,
                                            quick_policy_config, recorded_config,
                                            setting_suffix, task_data, trained_policies)
from shapegen_jax.runs.workspace import Workspace, quick_config
from shapegen_jax.training.fit_policy import PolicyFitConfig
from shapegen_jax.utils.config_flags import to_dict
from shapegen_jax.shapes.procedural import make_shape
from shapegen_jax.utils.cache import code_digest, import_closure
from shapegen_jax.world import expert as E
from shapegen_jax.world import predicates as P
from shapegen_jax.world import scene as W

ROOT = Path(__file__).resolve().parents[1]
# The scripts' --quick runs a mug and a kettle task; the tests run the mug task alone
# (the kettle library, its eval library and pour_water's replays are a third of the
# quick runs' time; generation and replay on pour_water are tested in test_generation
# and test_replay).
QUICK_TASKS = ["hang_mug"]


def test_infeasible_names_the_handle_hole_and_the_top_handle():
    mug = make_shape("mug", 1000)
    radius = float(mug.metadata["handle_hole_radius"])
    need = W.Rack(position=np.zeros(2)).peg_radius + E.HANG_CLEARANCE + PEG_ROOM
    for factor in (0.5, 0.8, 1.0, 1.2, 2.0):  # feasible exactly when the scaled hole fits
        assert (infeasible("hang_mug", mug, [factor]) is None) == (radius * factor >= need)
    tiny = infeasible("hang_mug", mug, [0.3, 1.0])
    assert tiny is not None and "handle hole" in tiny and "x0.30" in tiny
    assert infeasible("serve_kettle", mug, [0.3]) is None  # only hanging needs the hole
    top = next(s for s in (make_shape("kettle", seed) for seed in range(1000, 1020))
               if s.metadata["handle_style"] == "top")
    assert infeasible("pour_water", top, [1.0]) == "top handle"


def test_eval_config_key_follows_every_field():
    base = ep.EvalConfig()
    assert base.key() == ep.EvalConfig().key()
    assert base.key() != ep.EvalConfig(scales=(1.0,)).key()
    assert base.key() != ep.EvalConfig(test_first_seed=12001).key()


def test_replay_key_covers_the_code_that_decides_a_verdict(tmp_path, monkeypatch):
    closure = {"/".join(p.parts[-2:]) for p in import_closure(*ep.VERDICT_MODULES)}
    assert {"world/predicates.py", "world/replay.py", "geometry/transforms.py",
            "generation/planning.py", "library/composite.py", "shapes/sources.py",
            "correspondence/baselines.py", "demo/load.py"} <= closure
    assert not any(p.startswith("runs/") for p in closure)
    # A change two imports away, inside a function, changes the digest.
    package = tmp_path / "verdictpkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "top.py").write_text("def f():\n    from verdictpkg import middle\n")
    (package / "middle.py").write_text("from verdictpkg.bottom import g\n")
    (package / "bottom.py").write_text("def g():\n    return 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    before = code_digest("verdictpkg.top")
    (package / "bottom.py").write_text("def g():\n    return 2\n")
    assert code_digest("verdictpkg.top") != before


def test_table_totals_rows_over_columns():
    rows = {"a": {"t1": {"success": 1, "total": 2}, "t2": {"success": 3, "total": 3}},
            "b": {"t1": {"success": 0, "total": 2}, "t2": {"success": 1, "total": 3}}}
    lines = text_table(rows, ["t1", "t2"]).splitlines()
    assert lines[0].split("|")[-1].strip() == "total"
    assert [line.split("|")[-1].strip() for line in lines[2:]] == ["4/5", "1/5"]


def test_unknown_baseline_and_variant_are_config_errors():
    with pytest.raises(ConfigError, match="unknown correspondence baseline 'sift'"):
        ep.BaselineMapper("sift", None, None)
    with pytest.raises(ConfigError, match="variants: unknown 'magic'"):
        ep.run_variant(ep.EvalConfig(), None, "magic")


@pytest.fixture
def workspace(quick_workspace):
    return quick_workspace


def run_script(workspace, name, *args, timeout=600):
    result = subprocess.run([sys.executable, str(ROOT / "experiments" / name), *args],
                            cwd=workspace, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_table_realism_and_ablation_quick(workspace, run_quick):
    out = run_quick(table_realism, table_realism.TableRealismConfig, workspace,
                    eval__tasks=("hang_mug",), out_dir=str(workspace / "realism"))
    realism = json.loads((workspace / "realism" / "metrics.json").read_text())
    assert sorted(realism["tasks"]) == sorted(QUICK_TASKS)
    for task in QUICK_TASKS:
        for variant in ("shapegen", "source"):
            assert realism["tasks"][task][variant]["total"] == 1
    assert realism["total"]["shapegen"]["total"] == len(QUICK_TASKS)
    failed = len(QUICK_TASKS) - realism["total"]["shapegen"]["success"]
    assert sum(realism["failure_reasons"]["shapegen"].values()) == failed
    assert set(realism["failure_reasons"]["shapegen"]) <= set(P.REASONS)
    assert [f["task"] for f in realism["failures"]] == [
        t for t in QUICK_TASKS if not realism["tasks"][t]["shapegen"]["success"]]
    # The composite draws the test shape where the ground-truth render has it, so it is
    # much closer to the truth than the unchanged source observation (measured: 0.36 mm
    # against 1.7 mm on the quick episodes; 0.41 against 1.84 mm on the full table).
    assert realism["fidelity_frames"] > 0
    assert 0 < realism["fidelity_chamfer_mm_mean"] < realism["source_fidelity_chamfer_mm_mean"]
    assert (realism["fidelity_foreground_chamfer_mm_mean"]
            < realism["source_fidelity_foreground_chamfer_mm_mean"])
    assert "ShapeGen" in out["table"] and (workspace / "realism" / "table.png").is_file()
    assert json.loads((workspace / "realism" / "config.json").read_text())["eval"][
        "num_demos"] == 1
    # The policy columns: hang_mug's shapegen policy trained on the episode generated onto
    # the test shape alone, both policies run on that shape at the demo's layout.
    columns = realism["policy"]["tasks"]
    assert list(columns) == ["hang_mug"]
    assert columns["hang_mug"]["test_shape"].startswith("test_")
    assert columns["hang_mug"]["scale_factor"] > 0
    for policy in ("shapegen", "source"):
        cell = columns["hang_mug"][policy]
        assert cell["total"] == 1 and cell["per_seed"] == [cell["success"]], policy
        assert sum(cell["reasons"].values()) == 1 - cell["success"]
    record = json.loads((workspace / "policies" / "quick" / "table_realism" / "hang_mug" /
                         "shapegen" / "seed_0" / "policy.json").read_text())
    assert len(record["sources"]) == 1 and "realism" in record["sources"][0]
    assert (workspace / "realism" / "policy.png").is_file()

    run_quick(table_ablation, table_ablation.TableAblationConfig, workspace,
              eval__tasks=("hang_mug",), out_dir=str(workspace / "ablation"))
    ablation = json.loads((workspace / "ablation" / "metrics.json").read_text())
    assert sorted(ablation["variants"]) == sorted(ep.VARIANTS)
    for name, cell in ablation["variants"].items():
        assert cell["total"] == len(QUICK_TASKS), name
        assert sum(ablation["per_task"][name][t]["success"]
                   for t in QUICK_TASKS) == cell["success"]
    # The ablation's full and source rows are the realism run's replays (shared cache).
    assert ablation["variants"]["full"] == realism["total"]["shapegen"]
    assert ablation["variants"]["source"] == realism["total"]["source"]
    # At replay level ShapeGen changes actions only through the gripper action
    # correction, and every row replays the same scene: w/o g.a.c. is the source replay.
    assert ablation["per_task"]["nogac"] == ablation["per_task"]["source"]
    # The policy rows: one policy per row on hang_mug's cell (1 test instance x 1 layout).
    policy = ablation["policy"]
    assert list(policy["variants"]) == ["full", "nofwa", "nogac", "source"]
    for row, cell in policy["variants"].items():
        assert cell["total"] == 1 and cell["per_seed"] == [cell["success"]], row
        assert {k: policy["per_task"]["hang_mug"][row][k] for k in cell} == cell
    # nofwa and nogac trained on their own generated episodes.
    for variant in ("nofwa", "nogac"):
        assert (workspace / "generated" / "quick" / f"policy_hang_mug_{variant}_0.zarr").is_dir()


def test_policy_checkpoints_follow_the_run(workspace):
    """A table's training checkpoints live in one folder per training run: a run with
    another fit starts afresh (the old run's folder goes) instead of refusing it."""
    config = quick_config(table_main.TableMainConfig(), table_main.QUICK).policy
    config = dataclasses.replace(config, fit=dataclasses.replace(config.fit, checkpoint_every=20))
    space = Workspace(root=str(workspace), quick=True)
    data = task_data(config, space, "hang_mug", progress=False)
    root = Path(workspace, "policies", "quick", "ckpt_test", "hang_mug.ckpt")
    trained_policies(config, space, "ckpt_test", data, progress=False)
    first = sorted(p.name for p in root.iterdir())
    shorter = dataclasses.replace(config, fit=dataclasses.replace(config.fit, steps=20))
    trained_policies(shorter, space, "ckpt_test", data, progress=False)
    second = sorted(p.name for p in root.iterdir())
    assert len(first) == len(second) == 1 and first != second


def test_added_seeds_train_only_the_new_members(workspace):
    """A table asked for one more seed trains that seed alone and keeps the current
    policies (a member's result depends only on its data and seed:
    test_population_equals_separate_runs)."""
    config = quick_config(table_main.TableMainConfig(), table_main.QUICK).policy
    space = Workspace(root=str(workspace), quick=True)
    data = task_data(config, space, "hang_mug", progress=False)
    first, seconds = trained_policies(config, space, "seeds_test", data, ("source",),
                                      progress=False)
    assert list(first) == [("source", 0)] and seconds > 0
    kept = first[("source", 0)] / "params.msgpack"
    before = (kept.stat().st_mtime_ns, kept.read_bytes())
    more = dataclasses.replace(config, seeds=(0, 1))
    second, seconds = trained_policies(more, space, "seeds_test", data, ("source",),
                                       progress=False)
    assert list(second) == [("source", 0), ("source", 1)] and seconds > 0
    assert (kept.stat().st_mtime_ns, kept.read_bytes()) == before      # not trained again
    added = json.loads((second[("source", 1)] / "policy.json").read_text())
    assert added["seed"] == 1
    assert (second[("source", 1)] / "params.msgpack").read_bytes() != before[1]
    _, seconds = trained_policies(more, space, "seeds_test", data, ("source",),
                                  progress=False)
    assert seconds == 0.0                                              # all current


def test_table_bad_task_is_one_line(workspace):
    result = subprocess.run([sys.executable, str(ROOT / "experiments" / "table_ablation.py"),
                             "--eval_tasks", "juggle"], cwd=workspace, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1].startswith("ConfigError: eval.tasks")


def test_realism_policy_columns_refuse_what_the_replay_does_not_run():
    with pytest.raises(ConfigError, match=r"policy_tasks: \['hang_mug_hard'\] are not in "
                                          "eval.tasks"):
        table_realism.check_policy_columns(table_realism.TableRealismConfig(
            eval=ep.EvalConfig(tasks=("hang_mug",))))
    with pytest.raises(ConfigError, match="policy_test_shape: 5 is not one of the 5"):
        table_realism.check_policy_columns(table_realism.TableRealismConfig(
            policy_test_shape=5))
    table_realism.check_policy_columns(table_realism.TableRealismConfig(  # replay only
        eval=ep.EvalConfig(tasks=("serve_kettle",)), policy_tasks=()))


def test_policy_tables_quick(workspace, capfd, run_quick):
    """table_main then table_sr_variance with --quick in one workspace: the main table's
    cells have the promised layout, a second run (the script, from inside the workspace,
    --workdir "." where the first was given it spelt absolute) reuses its policies and
    verdicts, and the SR-variance run reuses its hang_mug policies (no second training)
    and judges every repeat."""
    run_quick(table_main, table_main.TableMainConfig, workspace,
              out_dir=str(workspace / "main"))
    main = json.loads((workspace / "main" / "metrics.json").read_text())
    for policy in ("source", "shapegen"):
        cell = main["tasks"]["hang_mug"][policy]
        assert cell["total"] == 1 and cell["per_seed"] == [cell["success"]]
        assert sum(cell["per_instance"]) == cell["success"]
    assert main["seconds_train_per_policy"] > 0 and main["inference_ms_per_chunk"] > 0
    assert (workspace / "main" / "table.png").is_file()
    again = run_script(workspace, "table_main.py", "--quick", "--out_dir", "main")
    assert "policy:" not in again.stderr                     # policies reused, not trained
    resumed = json.loads((workspace / "main" / "metrics.json").read_text())
    assert resumed["seconds_train_per_policy"] == main["seconds_train_per_policy"]
    assert resumed["tasks"] == main["tasks"]                 # the cells' verdicts reused
    capfd.readouterr()
    run_quick(table_sr_variance, table_sr_variance.TableSRVarianceConfig, workspace,
              out_dir=str(workspace / "variance"))
    assert "policy:" not in capfd.readouterr().err           # no training progress bar
    rows = json.loads((workspace / "variance" / "metrics.json").read_text())["rows"]
    for policy in ("source", "shapegen"):
        assert [p["total"] for p in rows[policy]["per_position"]] == [2]
        assert rows[policy]["repeatable_positions"] in (0, 1)


def test_policies_of_another_setting_get_their_own_folder(tmp_path):
    """The tables' own setting keeps the plain folder (--quick: the quick setting), any
    other fit or observation gets a folder keyed by what it changes."""
    workspace = Workspace(root=str(tmp_path))
    default = PolicyDataConfig()
    plain = policy_folder(workspace, "table_main", "hang_mug", "shapegen", 0, default)
    assert plain == tmp_path / "policies" / "table_main" / "hang_mug" / "shapegen" / "seed_0"
    idle = dataclasses.replace(default, fit=dataclasses.replace(default.fit,
                                                                idle_tolerance=1e-5))
    local = dataclasses.replace(default, observation=dataclasses.replace(
        default.observation, local_points=64))
    suffixes = {setting_suffix(c) for c in (idle, local)}
    assert len(suffixes) == 2 and all(x.startswith("@") for x in suffixes)
    assert setting_suffix(dataclasses.replace(default, fit=dataclasses.replace(
        default.fit, idle_tolerance=1e-5))) == setting_suffix(idle)  # a key, not a count
    assert policy_folder(workspace, "table_main", "hang_mug", "shapegen", 0, idle).parent.name \
        == "shapegen" + setting_suffix(idle)
    quick = quick_policy_config()
    assert setting_suffix(quick, quick=True) == ""
    assert setting_suffix(quick) != "" and setting_suffix(default, quick=True) != ""


def test_a_policy_record_without_a_newer_field_reads_as_its_default():
    """A policy.json written before a fit field existed (here idle_tolerance and a model
    field) matches the config that sets them to their class defaults, and no other."""
    fit = table_main.TableMainConfig().policy.fit
    old = to_dict(fit)
    del old["idle_tolerance"], old["model"]["mlp_ratio"]
    assert recorded_config(PolicyFitConfig, old) == fit
    changed = dataclasses.replace(fit, idle_tolerance=1e-5)
    assert recorded_config(PolicyFitConfig, old) != changed
    # The tables' point features are not the class default: a record without them
    # was trained without them.
    assert fit.model.point_frequencies != PolicyFitConfig().model.point_frequencies
    del old["model"]["point_frequencies"]
    assert recorded_config(PolicyFitConfig, old) != fit
    assert recorded_config(PolicyFitConfig, None) is None
    assert recorded_config(PolicyFitConfig, {**old, "removed_field": 1}) is None
