"""Generation over several processes, and the cost model for scale: the run behind
`experiments/bench_processes.py`.

    python experiments/bench_processes.py                     # 1, 2 and 4 processes

Runs the same generation (the workspace's default demo and library, every shape at the
appendix's scales) as `launch/local.sh N python experiments/generate.py ...` for each N
in --processes, one after the other on this machine, and reports for each: frames/s over
the generation phase (the slowest process's), end-to-end wall time, the merge, and
whether the dataset equals the 1-process one. W_a0 is plugged once beforehand, so no
run trains it. Then a library of --library_shapes shapes is built with each N from
empty caches (short fits of --library_steps steps), to check the model's library
split: the GT samples divide over the processes, the fits do not shrink.

From the 1-process run's costs (and T_sdf, T_wrp from results/table_runtime) the cost
model (evaluation/cost_model.py) predicts each N's run, to check against the measured
ones, and the wall time of a library of --scale_shapes shapes with --scale_per_demo
demos generated from each of --scale_demos source demos on K hosts, of this machine's
kind and of A6000-class GPU hosts (the paper's times).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import time

import numpy as np
import zarr

from shapegen_jax.evaluation.cost_model import (PAPER_A6000, PAPER_DEVICE, ScaleCosts,
                                                contention, predict_local_generation,
                                                predict_scale)
from shapegen_jax.runs import generate
from shapegen_jax.runs.generate import GenerateConfig
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.shapes.sample_cache import training_samples
from shapegen_jax.utils.cache import CACHE_ENV_VAR
from shapegen_jax.utils.config_flags import save_json, to_dict
from shapegen_jax.utils.device import device_description
from shapegen_jax.utils.xla_cache import cache_dir as xla_cache_dir
from shapegen_jax.visualization.figures import plt, save_figure

ROOT = Path(__file__).resolve().parents[2]
RUNTIME_METRICS = ROOT / "results" / "table_runtime" / "metrics.json"


@dataclasses.dataclass(frozen=True)
class BenchProcessesConfig:
    """python experiments/bench_processes.py"""

    generate: GenerateConfig = GenerateConfig(figure=False)
    processes: tuple[int, ...] = (1, 2, 4)  # process counts to run, one after the other (the first is the baseline).
    out_dir: str = ""  # metrics.json, config.json, processes.png and scratch zarrs; "": <workdir>/results/bench_processes.
    keep_zarr: bool = False  # keep the generated zarrs (else deleted after the run).
    scale_shapes: int = 1000  # cost model: library shapes.
    scale_demos: int = 100  # cost model: source demos (one scan each).
    scale_per_demo: int = 15  # cost model: demos generated per source demo (the paper's 15).
    scale_frames: int = 300  # cost model: frames per generated demo.
    scale_hosts: tuple[int, ...] = (1, 2, 4, 16, 64)  # cost model: host counts.
    library_shapes: int = 8  # library check: shapes besides the template, built with each process count (0: skip).
    library_steps: int = 20  # library check: SDF and warp fit steps (few: the check is about the host-side split).
    timeout: int = 1800  # seconds each generation or library run may take.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("bench_processes")


QUICK = {
    "processes": (1, 2),
    "generate.num_points": 1024,
    "generate.max_frames": 12,
    "generate.scales": (0.8, 1.2),
    "generate.shapes": ("1", "2"),
    "library_shapes": 0,
}


def generate_flags(config: GenerateConfig) -> list[str]:
    """Command-line flags that give generate.py `config` (the fields that differ from
    the defaults)."""
    default, given = to_dict(GenerateConfig()), to_dict(config)
    flags = []
    for name, value in given.items():
        if value == default[name]:
            continue
        if isinstance(value, (list, tuple)):
            value = ",".join(str(v) for v in value)
        elif isinstance(value, bool):
            value = str(value).lower()
        flags.append(f"--{name}={value}")
    return flags


def launch(num: int, script: str, flags: list[str], config: BenchProcessesConfig,
           workspace: Workspace, metrics_dir: Path,
           cache_root: Path | None = None) -> tuple[dict, float]:
    """(metrics, wall seconds) of one `launch/local.sh num python experiments/<script>`
    run in `workspace` that writes metrics_dir/metrics.json; cache_root: the default
    content-cache root ($SHAPEGEN_CACHE) of the run, None: this process's."""
    env = dict(os.environ)
    if cache_root is not None:  # the compiled programs stay in the checkout's cache
        env.update({CACHE_ENV_VAR: str(cache_root),
                    "JAX_COMPILATION_CACHE_DIR": str(xla_cache_dir())})
    command = ["bash", str(ROOT / "launch" / "local.sh"), str(num), sys.executable,
               str(ROOT / "experiments" / script), f"--workdir={workspace.root}", *flags]
    if workspace.quick:
        command.append("--quick")
    print(f"{num} process{'es' if num > 1 else ''}: {' '.join(command[2:])}", flush=True)
    began = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True,
                          timeout=config.timeout, env=env)
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise RuntimeError(f"{script} with {num} processes failed:\n{done.stderr[-3000:]}")
    return json.loads((metrics_dir / "metrics.json").read_text()), wall


def run_generation(num: int, config: BenchProcessesConfig, workspace: Workspace,
                   scratch: Path) -> tuple[dict, float]:
    """(metrics, wall seconds) of the generation with `num` processes."""
    out = scratch / f"processes_{num}"
    gen = dataclasses.replace(config.generate, out=str(out) + ".zarr", out_dir=str(out))
    return launch(num, "generate.py", generate_flags(gen), config, workspace, out)


def run_library(num: int, config: BenchProcessesConfig, workspace: Workspace,
                category: str, scratch: Path) -> tuple[dict, float]:
    """(metrics, wall seconds) of a library build with `num` processes, in a workdir of
    its own whose caches start empty, so the meshes and GT samples are made (and
    split) in the run."""
    out = scratch / f"library_{num}"
    flags = [f"--category={category}", f"--num_shapes={config.library_shapes}",
             f"--library_sdf_steps={config.library_steps}",
             f"--library_warp_steps={config.library_steps}", "--figure_points=0",
             f"--out={out / 'library'}", f"--out_dir={out / 'results'}"]
    return launch(num, "train_library.py", flags, config,
                  dataclasses.replace(workspace, root=str(out)), out / "results",
                  cache_root=out / "cache")


def library_check(config: BenchProcessesConfig, workspace: Workspace, category: str,
                  scratch: Path, samples_cores: float) -> dict | None:
    """Library builds with each process count against the cost model's split: the GT
    samples divide over the processes but share the cores (one process's sampling
    already keeps samples_cores busy), the fits do not shrink."""
    if config.library_shapes <= 0:
        return None
    runs = {num: run_library(num, config, workspace, category, scratch)
            for num in config.processes}
    base, base_wall = runs[config.processes[0]]
    cores = os.cpu_count() or 1
    rest = base_wall - base["seconds_samples"]
    shapes = config.library_shapes + 1
    out = {}
    for num, (metrics, wall) in runs.items():
        # Round-robin: the process with the most shapes sets the samples' time.
        share = -(-shapes // num) / shapes
        samples = base["seconds_samples"] * share * contention(num, cores, samples_cores)
        out[str(num)] = {"wall_s": wall, "seconds_samples": metrics["seconds_samples"],
                         "seconds_total": metrics["seconds_total"],
                         "predicted_seconds_samples": samples,
                         "predicted_wall_s": rest + samples,
                         "prediction_error_wall": (rest + samples) / wall - 1}
    return {"shapes": shapes, "fit_steps": config.library_steps, "processes": out}


def same_episodes(a: Path, b: Path) -> bool:
    """Whether two generated zarrs hold the same episodes, bit for bit."""
    x, y = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    keys = ("data/point_cloud", "data/state", "data/action", "meta/episode_ends")
    return x.attrs["episodes"] == y.attrs["episodes"] and all(
        np.array_equal(x[k][:], y[k][:]) for k in keys)


def run(config: BenchProcessesConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Runs the generation with each process count, checks the cost model against them,
    predicts the scale-out; writes metrics.json, config.json and processes.png."""
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    load_before = os.getloadavg()
    # Inputs first (made when missing defaults), and W_a0 plugged into the cache.
    jobs = generate.source_jobs(config.generate, workspace, progress)
    for job in jobs:
        generate.plug_job(job, config.generate, workspace, progress)
    library = jobs[0].library
    samples_config = dataclasses.replace(library.config.samples, use_cache=False)
    began, cpu = time.perf_counter(), time.process_time()
    training_samples(library.records[-1].mesh_unit, samples_config)
    t_samples = time.perf_counter() - began
    samples_cores = (time.process_time() - cpu) / t_samples  # open3d's ray casts thread
    cores = os.cpu_count() or 1

    scratch = out_dir / "scratch"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    runs = {}
    for num in config.processes:
        metrics, wall = run_generation(num, config, workspace, scratch)
        runs[num] = {"wall_s": wall, "metrics": metrics}
    library_runs = library_check(config, workspace, jobs[0].library.category, scratch,
                                 samples_cores)
    base = runs[config.processes[0]]
    base_zarr = Path(base["metrics"]["zarr"])
    episode_frames = [e["frames"] for e in base["metrics"]["per_episode"]]
    frames = sum(episode_frames)
    s_per_frame = base["metrics"]["seconds_generate"] / frames
    t_merge_frame = base["metrics"]["seconds_merge"] / frames
    startup = base["wall_s"] - base["metrics"]["seconds_generate"] - base["metrics"]["seconds_merge"]
    per_processes = {}
    for num, entry in runs.items():
        metrics = entry["metrics"]
        predicted = predict_local_generation(episode_frames, num, cores, s_per_frame, startup,
                                             t_merge_frame)
        per_processes[str(num)] = {
            "fps": metrics["fps"], "speedup": metrics["fps"] / base["metrics"]["fps"],
            "wall_s": entry["wall_s"], "fps_end_to_end": frames / entry["wall_s"],
            "speedup_end_to_end": base["wall_s"] / entry["wall_s"],
            "seconds_generate": metrics["seconds_generate"],
            "seconds_merge": metrics["seconds_merge"],
            "per_process": metrics["per_process"],
            "same_episodes_as_baseline": same_episodes(base_zarr, Path(metrics["zarr"])),
            "predicted": predicted,
            "prediction_error": {
                "seconds_generate": predicted["seconds_generate"] / metrics["seconds_generate"] - 1,
                "wall_s": predicted["wall_s"] / entry["wall_s"] - 1},
        }
    best = max(config.processes, key=lambda n: runs[n]["metrics"]["fps"])
    host_speedup = per_processes[str(best)]["speedup"]
    runtime = json.loads(RUNTIME_METRICS.read_text()) if RUNTIME_METRICS.is_file() else None
    samples_host_speedup = max(1.0, cores / samples_cores)
    ours = ScaleCosts(
        t_samples=t_samples, samples_host_speedup=samples_host_speedup, t_sdf=runtime["t_sdf_s"] if runtime else float("nan"),
        t_wrp=runtime["t_wrp_s"] if runtime else float("nan"),
        t_plug=runtime["t_plug_s"] if runtime else float("nan"),
        fps_process=base["metrics"]["fps"], host_speedup=host_speedup,
        t_merge_frame=t_merge_frame)
    # A6000-class hosts: the paper's fits and 15 frames/s, one process per GPU; the GT
    # samples and the merge are host CPU work, as measured here.
    paper = ScaleCosts(t_samples=t_samples, samples_host_speedup=samples_host_speedup,
                       t_sdf=PAPER_A6000.t_sdf, t_wrp=PAPER_A6000.t_wrp,
                       t_plug=PAPER_A6000.t_plug, fps_process=300 / PAPER_A6000.t_gen,
                       host_speedup=1.0, t_merge_frame=t_merge_frame)
    scale = {name: [predict_scale(costs, config.scale_shapes, config.scale_demos,
                                  config.scale_per_demo, config.scale_frames, hosts)
                    for hosts in config.scale_hosts]
             for name, costs in (("this_machine", ours), (PAPER_DEVICE, paper))}
    metrics = {
        "device": device_description(), "load_average_before": list(load_before),
        "demo": base["metrics"]["demo"], "episodes": len(episode_frames), "frames": frames,
        "num_points": config.generate.num_points,
        "processes": per_processes,
        "speedup_2_processes": per_processes.get("2", {}).get("speedup"),
        "library": library_runs,
        "unit_costs": {"this_machine": dataclasses.asdict(ours),
                       PAPER_DEVICE: dataclasses.asdict(paper),
                       "t_sdf_t_wrp_t_plug_from": str(RUNTIME_METRICS) if runtime else None,
                       "startup_s": startup, "s_per_frame": s_per_frame,
                       "samples_cores_busy": samples_cores},
        "scale": {"shapes": config.scale_shapes, "source_demos": config.scale_demos,
                  "per_demo": config.scale_per_demo, "frames": config.scale_frames,
                  "predictions": scale},
        "figure": processes_figure(per_processes, out_dir / "processes.png").name,
    }
    save_json(metrics, out_dir / "metrics.json")
    if not config.keep_zarr:
        shutil.rmtree(scratch, ignore_errors=True)
    return metrics


def processes_figure(per_processes: dict, path: Path) -> Path:
    """Measured and predicted frames/s against the number of processes."""
    counts = list(per_processes)
    x = np.arange(len(counts))
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.bar(x - 0.2, [per_processes[n]["fps"] for n in counts], 0.4, label="measured")
    ax.bar(x + 0.2, [per_processes[n]["predicted"]["fps"] for n in counts], 0.4,
           label="cost model")
    ax.set_xticks(x, [f"{n} process{'es' if n != '1' else ''}" for n in counts])
    ax.set_ylabel("generated frames / s")
    ax.legend()
    return save_figure(fig, path)
