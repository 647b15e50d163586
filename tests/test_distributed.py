"""Multi-process runs on jax.distributed: the process-group setup and its errors, the
watchdog that names a lost peer, resumable generation shards, and real 2-process runs
(launch/local.sh on 127.0.0.1) compared with one process."""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import zarr

from shapegen_jax.errors import DistributedError, GenerationError, MissingInputError
from shapegen_jax.generation import shards
from shapegen_jax.generation.shards import ShardedDataset, Unit, episode_count
from shapegen_jax.library import ShapeLibrary
from shapegen_jax.utils import distributed
from shapegen_jax.utils.cache import CACHE_ENV_VAR
from shapegen_jax.runs.generate import GenerateConfig, expand_demos
from shapegen_jax.utils.distributed import ProcessConfig, ProcessGroup, partition, resolve

ROOT = Path(__file__).resolve().parents[1]
LOCAL = ROOT / "launch" / "local.sh"
ENV_NAMES = (distributed.ENV_COORDINATOR, distributed.ENV_NUM_PROCESSES,
             distributed.ENV_PROCESS_ID)


def launch(num: int, *args: str, timeout: int = 300, **env) -> subprocess.CompletedProcess:
    """launch/local.sh num <python> args..., with env added."""
    environment = {k: v for k, v in os.environ.items() if k not in ENV_NAMES}
    environment.update(env)
    return subprocess.run(["bash", str(LOCAL), str(num), sys.executable, *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, env=environment)


# ---------------------------------------------------------------- the process group

@pytest.fixture
def clean_env(monkeypatch):
    for name in ENV_NAMES:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_resolve_layouts(clean_env):
    assert resolve(ProcessConfig()) is None
    assert resolve(ProcessConfig(num_processes=1)) is None
    assert resolve(ProcessConfig(coordinator="10.0.0.1:1234", num_processes=4,
                                 process_id=3)) == ("10.0.0.1:1234", 4, 3)
    clean_env.setenv(distributed.ENV_COORDINATOR, "127.0.0.1:999")
    clean_env.setenv(distributed.ENV_NUM_PROCESSES, "2")
    clean_env.setenv(distributed.ENV_PROCESS_ID, "1")
    assert resolve(ProcessConfig()) == ("127.0.0.1:999", 2, 1)
    assert resolve(ProcessConfig(process_id=0)) == ("127.0.0.1:999", 2, 0)  # flags win


@pytest.mark.parametrize("config, message", [
    (ProcessConfig(num_processes=2, coordinator="h:1"), "--process_id"),
    (ProcessConfig(num_processes=2, process_id=2, coordinator="h:1"), "out of range 0..1"),
    (ProcessConfig(num_processes=2, process_id=0), "--coordinator host:port"),
    (ProcessConfig(num_processes=2, process_id=0, coordinator="nohost"), "expected host:port"),
    (ProcessConfig(process_id=1), "single-process run"),
])
def test_resolve_errors_name_the_flag(clean_env, config, message):
    with pytest.raises(DistributedError, match=message):
        resolve(config)


def test_bad_environment_value(clean_env):
    clean_env.setenv(distributed.ENV_NUM_PROCESSES, "two")
    with pytest.raises(DistributedError, match=r"\$SHAPEGEN_NUM_PROCESSES: 'two'"):
        resolve(ProcessConfig())


def test_partition_is_a_round_robin_cover():
    units = list(range(11))
    shares = [partition(units, p, 3) for p in range(3)]
    assert shares[0] == [0, 3, 6, 9] and shares[2] == [2, 5, 8]
    assert sorted(sum(shares, [])) == units
    assert partition(units) == units  # one process: everything


PROBE = """
import os, signal, sys
from absl import app
from shapegen_jax.errors import ConfigError
from shapegen_jax.utils import cli, distributed

def main(argv):
    group = distributed.group()
    if group.process_id == 1:
        if argv[1] == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        raise ConfigError("--answer: 41 is not the answer")
    distributed.barrier("never", timeout_s=120)  # process 1 never arrives

cli.run(main, multi_process=True)
"""


@pytest.mark.parametrize("mode, reason", [
    ("kill", "process 1 stopped answering"),
    ("fail", "process 1 failed: ConfigError: --answer: 41 is not the answer"),
])
def test_a_lost_peer_is_named(tmp_path, mode, reason):
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    began = time.monotonic()
    result = launch(2, str(script), mode, "--peer_timeout=3", timeout=120,
                    PYTHONPATH=str(ROOT))
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.startswith("[0]")]
    named = [line for line in lines if "DistributedError" in line]
    assert named and reason in named[0], result.stderr[-2000:]
    assert f"exit {distributed.PEER_LOST_EXIT}" in named[0]
    # Well before the barrier's 120 s, and without JAX's SIGABRT on process 0.
    assert time.monotonic() - began < 60
    assert not any("Check failure stack trace" in line for line in lines)


def test_demo_globs_and_shares(tmp_path):
    for name in ("pour_1", "hang_2", "hang_1"):
        (tmp_path / name).mkdir()
    found = expand_demos([str(tmp_path / "hang_*"), str(tmp_path / "hang_1"),
                          str(tmp_path / "pour_1")])
    assert [p.name for p in found] == ["hang_1", "hang_2", "pour_1"]
    with pytest.raises(MissingInputError, match="matches no demo folder"):
        expand_demos([str(tmp_path / "nope_*")])
    config = GenerateConfig(demo=f"{tmp_path / 'hang_*'}, {tmp_path / 'pour_1'}")
    assert config.demo_name() == "hang_1_plus_2"
    assert GenerateConfig(share="2/3").share_of(ProcessGroup()) == (2, 3)
    for bad in ("3/3", "1", "a/b"):
        with pytest.raises(GenerationError, match="is not i/n"):
            GenerateConfig(share=bad).share_of(ProcessGroup())
    with pytest.raises(GenerationError, match="single-process runs only"):
        GenerateConfig(share="0/2").share_of(ProcessGroup(0, 2))


def test_single_process_scripts_refuse_several():
    result = launch(2, "experiments/make_demo.py", "--quick", timeout=120)
    assert result.returncode != 0
    assert "make_demo.py runs as one process" in result.stderr
    assert "Traceback" not in result.stderr


# ---------------------------------------------------------------- shards

WRITER = dict(num_points=8, action_is_next=True, state_key="state", action_mode="absolute")


def _episode(seed: int, length: int = 3):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (length, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(length, 3))
    return rng.normal(size=(length, 8, 3)).astype(np.float32), poses, np.full(length, 0.04)


def _write(dataset, process, unit: Unit, seed: int):
    points, poses, widths = _episode(seed)
    dataset.writer(process).add_episode(points, poses, widths,
                                        {"source_demo": unit.demo, "episode": unit.episode})


def test_shards_resume_and_merge_in_plan_order(tmp_path):
    units = [Unit("demo_a", k) for k in range(3)] + [Unit("demo_b", k) for k in range(2)]
    dataset = ShardedDataset(tmp_path / "out.zarr", units, "fp1", WRITER)
    dataset.open(create=True)
    # Process 1 finishes its units first; process 0 finishes one and is killed while
    # writing the next (frames appended, episode_ends not).
    for index in (1, 3):
        _write(dataset, 1, units[index], index)
    _write(dataset, 0, units[0], 0)
    partial = dataset.writer(0)
    partial.root["data/point_cloud"].append(np.zeros((2, 8, 3), np.float32))
    assert dataset.finished() == {units[i].key() for i in (0, 1, 3)}
    with pytest.raises(GenerationError, match="2 of 5 episodes are not generated yet"):
        dataset.merge()
    # The rerun, here with one process: the partial episode is cut off on open.
    rerun = ShardedDataset(tmp_path / "out.zarr", units, "fp1", WRITER)
    rerun.open(create=True)
    for index in (2, 4):
        _write(rerun, 0, units[index], index)
    assert rerun.merge() == 5
    assert not rerun.parts.exists()
    merged = zarr.open_group(str(tmp_path / "out.zarr"), mode="r")
    assert [(e["source_demo"], e["episode"]) for e in merged.attrs["episodes"]] == [
        (u.demo, u.episode) for u in units]
    assert merged["meta/episode_ends"][:].tolist() == [3, 6, 9, 12, 15]
    for index in range(5):
        np.testing.assert_array_equal(merged["data/point_cloud"][3 * index:3 * index + 3],
                                      _episode(index)[0])


def test_shards_rejected_units_count_as_done_and_are_left_out(tmp_path):
    """A replay filter's rejections: logged at once by the process that judged them,
    finished for a rerun, absent from the merge; a line cut short by a crash is no
    record, so that unit is judged again."""
    units = [Unit("demo", k) for k in range(4)]
    dataset = ShardedDataset(tmp_path / "out.zarr", units, "fp1", WRITER)
    dataset.open(create=True)
    _write(dataset, 0, units[0], 0)
    dataset.reject(1, {"source_demo": "demo", "episode": 1, "verdict": {
        "success": False, "reason": "collision", "depth": np.float32(3.1)}})
    with open(dataset.parts / "rejected_0.jsonl", "a") as log:
        log.write('{"unit": "demo#2", "source_demo": "de')  # killed mid-line
    assert dataset.finished() == {"demo#0", "demo#1"}
    assert dataset.rejected()["demo#1"]["verdict"]["depth"] == pytest.approx(3.1)
    with pytest.raises(GenerationError, match="2 of 4 episodes are not generated yet"):
        dataset.merge()
    _write(dataset, 0, units[2], 2)
    dataset.reject(0, {"source_demo": "demo", "episode": 3, "verdict": {"success": False}})
    assert dataset.merge() == 2
    merged = zarr.open_group(str(tmp_path / "out.zarr"), mode="r")
    assert [e["episode"] for e in merged.attrs["episodes"]] == [0, 2]
    assert merged["meta/episode_ends"][:].tolist() == [3, 6]


def test_shards_refuse_another_runs_parts(tmp_path):
    units = [Unit("demo", 0)]
    ShardedDataset(tmp_path / "out.zarr", units, "fp1", WRITER).open(create=True)
    with pytest.raises(GenerationError, match="holds the unfinished parts of a different"):
        ShardedDataset(tmp_path / "out.zarr", units, "fp2", WRITER).open(create=True)


def test_shards_append_merge_is_idempotent(tmp_path, monkeypatch):
    out = tmp_path / "out.zarr"
    first = ShardedDataset(out, [Unit("demo", 0)], "fp1", WRITER)
    first.open(create=True)
    _write(first, 0, Unit("demo", 0), 0)
    first.merge()
    second = ShardedDataset(out, [Unit("demo", 1)], "fp2", WRITER)
    second.open(create=True)
    _write(second, 0, Unit("demo", 1), 1)

    def die(path, *args, **kwargs):
        raise KeyboardInterrupt("killed while removing the parts")

    # A merge killed after appending, then run again, adds the episode once.
    monkeypatch.setattr(shards.shutil, "rmtree", die)
    with pytest.raises(KeyboardInterrupt):
        second.merge(append=True)
    monkeypatch.undo()
    assert second.parts.exists()
    second.merge(append=True)
    merged = zarr.open_group(str(out), mode="r")
    assert [e["episode"] for e in merged.attrs["episodes"]] == [0, 1]
    assert merged["meta/episode_ends"][:].tolist() == [3, 6]


# ---------------------------------------------------------------- real 2-process runs

# Tiny library settings. Batches stay at 256 samples: with larger ones XLA's CPU kernels
# round differently with 2 devices per process than with 4 (about 1e-7, measured), and
# this test asks for bitwise equality.
LIBRARY_FLAGS = ("--quick", "--num_shapes=4", "--figure_points=0",
                 "--library_sdf_batch_size=256", "--library_warp_batch_size=256",
                 "--library_sdf_steps=20", "--library_warp_steps=10",
                 "--library_samples_num_surface=8000", "--library_sdf_model_num_levels=4",
                 "--library_warp_model_hidden_size=8")


@pytest.fixture(scope="module")
def two_process_runs(tmp_path_factory):
    """A 4-warp library built by 1 process x 4 devices and by 2 processes x 2 devices,
    in workdirs that share one sample cache."""
    root = tmp_path_factory.mktemp("distributed")
    cache = root / "cache"
    runs = {}
    for num, devices in ((1, 4), (2, 2)):
        workdir = root / f"{num}x{devices}"
        result = launch(num, "experiments/train_library.py", *LIBRARY_FLAGS,
                        f"--workdir={workdir}", f"--cpu_devices={devices}",
                        SHAPEGEN_CACHE=str(cache))
        assert result.returncode == 0, result.stderr[-3000:]
        runs[num] = workdir
    return root, runs


def test_library_from_two_processes_is_bitwise_one_process(two_process_runs):
    _, runs = two_process_runs
    one, two = (ShapeLibrary.load(runs[n] / "libraries" / "quick" / "mug") for n in (1, 2))
    assert one.names == two.names and len(one.names) == 5
    for a, b in zip(jax.tree_util.tree_leaves((one.sdf_params, one.warp_params)),
                    jax.tree_util.tree_leaves((two.sdf_params, two.warp_params))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    metrics = json.loads((runs[2] / "results" / "quick" / "train_library_mug" /
                          "metrics.json").read_text())
    assert metrics["num_processes"] == 2 and metrics["devices"] == 4


def _shard_episodes(parts: Path) -> int:
    total = 0
    for shard in parts.glob("process_*.zarr"):
        try:
            total += episode_count(shard)
        except (ValueError, KeyError, OSError):  # its metadata is being written right now
            pass
    return total


# bench_processes --quick's generation, so the kill test below can compare with its
# 1-process dataset.
GENERATION_FLAGS = ("--quick", "--figure=false", "--shapes=1,2", "--max_frames=12",
                    "--scales=0.8,1.2", "--num_points=1024")


@pytest.fixture(scope="module")
def bench_run(two_process_runs):
    """bench_processes --quick (1 and 2 processes) in the 2-process library's workdir."""
    root, runs = two_process_runs
    environment = {k: v for k, v in os.environ.items() if k not in ENV_NAMES}
    environment[CACHE_ENV_VAR] = str(root / "cache")
    done = subprocess.run([sys.executable, "experiments/bench_processes.py", "--quick",
                           f"--workdir={runs[2]}", f"--out_dir={root / 'bench'}",
                           "--keep_zarr"], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, env=environment)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads((root / "bench" / "metrics.json").read_text()), root / "bench"


def test_bench_processes_quick(bench_run):
    metrics, folder = bench_run
    assert set(metrics["processes"]) == {"1", "2"} and metrics["episodes"] == 4
    two = metrics["processes"]["2"]
    assert two["same_episodes_as_baseline"] and two["speedup"] > 0
    assert sum(p["episodes"] for p in two["per_process"]) == 4
    assert two["predicted"]["seconds_generate"] > 0 and metrics["library"] is None
    for name, rows in metrics["scale"]["predictions"].items():
        totals = [row["total_s"] for row in rows]
        assert totals == sorted(totals, reverse=True), name  # more hosts, less time
    assert (folder / "processes.png").stat().st_size > 5000


def test_generation_two_processes_survive_a_kill_and_equal_one(two_process_runs, bench_run):
    root, runs = two_process_runs
    common = ("experiments/generate.py", f"--workdir={runs[2]}", *GENERATION_FLAGS)
    env = {CACHE_ENV_VAR: str(root / "cache")}
    one = zarr.open_group(str(bench_run[1] / "scratch" / "processes_1.zarr"), mode="r")
    assert len(one.attrs["episodes"]) == 4  # 2 shapes x 2 scales

    # Two processes, both killed once a shard holds a finished episode, then rerun.
    out = root / "gen_2.zarr"
    parts = out.with_name(out.name + ".parts")
    environment = {k: v for k, v in os.environ.items() if k not in ENV_NAMES}
    environment.update(env)
    run = subprocess.Popen(["bash", str(LOCAL), "2", sys.executable, *common, f"--out={out}",
                            f"--out_dir={root / 'res_2'}"], cwd=ROOT, env=environment,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    deadline = time.monotonic() + 240
    while _shard_episodes(parts) < 1 and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    os.killpg(run.pid, signal.SIGKILL)
    run.wait()
    done_before = _shard_episodes(parts)
    assert 1 <= done_before < 4 and not out.exists()
    result = launch(2, *common, f"--out={out}", f"--out_dir={root / 'res_2'}", **env)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((root / "res_2" / "metrics.json").read_text())
    assert metrics["episodes"] == 4 and metrics["episodes_generated"] == 4 - done_before
    assert metrics["num_processes"] == 2 and len(metrics["per_process"]) == 2
    two = zarr.open_group(str(out), mode="r")
    assert two.attrs["episodes"] == one.attrs["episodes"]
    for key in ("data/point_cloud", "data/state", "data/action", "meta/episode_ends"):
        np.testing.assert_array_equal(one[key][:], two[key][:])
    assert not parts.exists()
