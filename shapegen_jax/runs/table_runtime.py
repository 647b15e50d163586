"""System runtime analysis: the run behind `experiments/table_runtime.py`.

    python experiments/table_runtime.py

The paper's Table "System runtime analysis" and its efficiency analysis (Sec. "Efficiency
Analysis"), measured on this machine:

  T_sdf        one neural SDF, per shape of the library's vmapped fit (batch time / K);
  T_wrp        one library warp W_0j, per warp of the vmapped fit (batch time / (K - 1));
  T_wrp(plug)  plugging the scan S_a: its SDF samples + the one warp W_a0 to the template;
  T_gen        one 300-frame episode of N = 8192 points, end to end (bench_generate's
               routine: correspondence, alignment, action correction, ray casting,
               compositing, downsampling, zarr writing).

The library is built fresh (same shapes, config and vmapped fits as train_library, no
checkpoint to resume from), then generation is timed on it. T_scan, T_demo and T_ann are
human times: flags, the paper's by default. With them the paper's cost model

  T (N_shape, N_demo) = (T_sdf + T_wrp) N_shape + (T_scan + T_wrp(plug)) 1
                        + (T_demo + T_ann) N_demo + T_gen N_shape N_demo
  T'(N_shape, N_demo) = T_demo N_shape N_demo + t(N_shape),   t(N) = t_acquire N

(T': collect every demo by teleoperation, on N_shape physical objects) is evaluated on a
grid of N, and the break-even N_shape is found, with our times and with the paper's
RTX A6000 ones.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
import time

from shapegen_jax.demo import load_demo
from shapegen_jax.errors import ConfigError, MissingInputError
from shapegen_jax.evaluation.cost_model import (MINUTE, PAPER_A6000, PAPER_DEVICE, StageTimes,
                                                breakeven_summary, cost_figure, cost_table,
                                                format_seconds)
from shapegen_jax.library import LibraryConfig, ShapeLibrary
from shapegen_jax.runs import bench_generate, inputs, train_library
from shapegen_jax.runs.generate import GenerateConfig
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.utils.device import device_description

STAGES = ("library", "generate")  # what --reuse may take from committed results

DEFINITIONS = {
    "t_sdf_s": "one neural SDF at the library's config: the vmapped fit of the library's "
               "K shapes (template included) divided by K, wall time incl. compilation",
    "t_wrp_s": "one library warp W_0j: the vmapped fit of the K - 1 warps divided by K - 1",
    "t_plug_s": "plugging the scan S_a (the demo object's mesh): its ground-truth SDF samples "
                "and the one warp W_a0 to the template (ShapeLibrary.plug; no neural SDF of "
                "S_a is needed, W_a0 is fitted against the template's)",
    "t_gen_s_per_demo": "one 300-frame demo of N points end to end, 300 / fps over the timed "
                        "episodes of bench_generate's routine (after a warm-up episode)",
    "cost_table": "T (ShapeGen) and T' (teleoperation) in seconds, speedup = T'/T",
}


# ---------------------------------------------------------------------------- config

@dataclasses.dataclass(frozen=True)
class TableRuntimeConfig:
    """python experiments/table_runtime.py"""

    num_shapes: int = 5  # library shapes besides the template (train_library's default).
    first_seed: int = 0  # procedural library shapes use seeds from first_seed on.
    where: str = "auto"  # procedural params filter (key=value,...); auto: train_library's.
    seed: int = 0  # run seed: network inits and batches.
    library: LibraryConfig = LibraryConfig()
    library_out: str = ""  # where the fresh library is saved; "": <workdir>/libraries/table_runtime_<category>.
    generate: GenerateConfig = GenerateConfig()
    num_episodes: int = 6  # generated episodes timed (bench_generate's default).
    coverage_frames: int = 1  # frames of bench_generate's sampler comparison (not timed).
    reuse: tuple[str, ...] = ()  # stages read from committed metrics instead of measured: library, generate.
    library_metrics: str = ""  # with reuse=library; "": <workdir>/results/train_library_<category>/metrics.json.
    generate_metrics: str = ""  # with reuse=generate; "": <workdir>/results/bench_generate/metrics.json.
    t_scan_min: float = 5.0  # human: scanning S_a, minutes (paper: 5).
    t_demo_min: float = 1.0  # human: teleoperating one demo, minutes (paper: 1).
    t_ann_min: float = 1.0  # human: annotating one source demo, minutes (paper: 1).
    acquire_min_per_object: float = 5.0  # t(N_shape)/N_shape: getting one physical object for teleoperation, minutes (paper: no number).
    n_shapes: tuple[int, ...] = (5, 10, 20, 50)  # N_shape values of the cost table.
    n_demos: tuple[int, ...] = (1, 5, 10)  # N_demo values of the cost table and break-even.
    breakeven_n_demo: int = 5  # N_demo of the headline break-even (paper: 5 source demos a task).
    plot: bool = True  # write costs.png: T and T' against N_shape.
    out_dir: str = ""  # metrics.json, config.json, costs.png, bench_generate/; "": <workdir>/results/table_runtime.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("table_runtime")

    def __post_init__(self):
        unknown = sorted(set(self.reuse) - set(STAGES))
        if unknown:
            raise ConfigError(f"reuse: unknown stage(s) {', '.join(unknown)}; choose from "
                              + ", ".join(STAGES))
        for name in ("t_scan_min", "t_demo_min", "t_ann_min", "acquire_min_per_object"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {value}")
        for name in ("n_shapes", "n_demos"):
            values = getattr(self, name)
            if not values or min(values) < 1:
                raise ConfigError(f"{name} must be one or more integers >= 1, got "
                                  f"{list(values)}")
        if self.breakeven_n_demo < 1:
            raise ConfigError(f"breakeven_n_demo must be >= 1, got {self.breakeven_n_demo}")
        if self.num_shapes < 1:
            raise ConfigError(f"num_shapes must be >= 1 (a library has a template and at "
                              f"least one more shape), got {self.num_shapes}")
        if self.num_episodes < 1:
            raise ConfigError(f"num_episodes must be >= 1, got {self.num_episodes}")

    def human_times(self) -> dict:
        return {"t_scan_s": self.t_scan_min * MINUTE, "t_demo_s": self.t_demo_min * MINUTE,
                "t_ann_s": self.t_ann_min * MINUTE,
                "acquire_s_per_object": self.acquire_min_per_object * MINUTE}


def _quick() -> dict:
    quick = {k: v for k, v in train_library.QUICK.items() if k.startswith("library.")}
    # One jitted chunk per fit: compilation, not steps, is what a quick run waits for.
    quick.update({"library.sdf.steps": 20, "library.sdf.steps_per_call": 20,
                  "library.warp.steps": 10, "library.warp.steps_per_call": 10,
                  "num_shapes": 1, "num_episodes": 1, "coverage_frames": 1,
                  "generate.num_points": 512, "generate.max_frames": 16,
                  "generate.scales": (1.0,)})
    return quick


# --quick: tiny settings for tests and smoke checks (explicit flags still win).
QUICK = _quick()


# ---------------------------------------------------------------------------- measuring

def _stage(index: int, text: str, began: float, progress: bool) -> None:
    """One progress line per stage, with the seconds since the run began."""
    if progress:
        print(f"[{index}/3 {time.perf_counter() - began:6.1f} s] {text}", flush=True)


def _load_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise MissingInputError(f"{path}: no {what} metrics to reuse; run the benchmark, "
                                "or measure fresh (drop it from --reuse)")
    return json.loads(path.read_text())


def measure_library(config: TableRuntimeConfig, category: str, workspace: Workspace,
                    progress: bool) -> dict:
    """Builds the library as train_library does (vmapped SDFs, then vmapped warps) with
    no checkpoint to resume from, saves it, and returns per-shape / per-warp seconds."""
    records = train_library.library_records(category, config.num_shapes + 1,
                                            config.first_seed, config.where)
    began = time.perf_counter()
    library = ShapeLibrary.build(records, template=0, config=config.library,
                                 category=category, seed=config.seed, checkpoint_dir=None,
                                 progress=progress, sample_cache=workspace.cache())
    seconds_build = time.perf_counter() - began
    path = library.save(Path(config.library_out) if config.library_out
                        else workspace.libraries() / f"table_runtime_{category}")
    timings = library.timings
    return {
        "t_sdf_s": timings["seconds_sdf"] / library.num_shapes,
        "t_wrp_s": timings["seconds_warps"] / timings["num_warps"],
        "num_sdfs": library.num_shapes, "num_warps": timings["num_warps"],
        "seconds_sdf_total": timings["seconds_sdf"],
        "seconds_warps_total": timings["seconds_warps"],
        "seconds_build": seconds_build, "path": str(path), "source": "measured",
    }


def reuse_library(config: TableRuntimeConfig, category: str, workspace: Workspace) -> dict:
    path = (Path(config.library_metrics) if config.library_metrics
            else workspace.results(f"train_library_{category}") / "metrics.json")
    m = _load_json(path, "train_library")
    return {
        "t_sdf_s": m["seconds_sdf"] / m["num_shapes"], "t_wrp_s": m["seconds_per_warp"],
        "num_sdfs": m["num_shapes"], "num_warps": m["num_shapes"] - 1,
        "seconds_sdf_total": m["seconds_sdf"], "seconds_warps_total": m["seconds_warps"],
        "path": m.get("library"), "source": f"reused {path}",
    }


def measure_generation(config: TableRuntimeConfig, library_path: str | None, out_dir: Path,
                       workspace: Workspace, progress: bool) -> dict:
    """bench_generate's routine (plug S_a once, a warm-up, then timed episodes) on the
    given library, its metrics under out_dir/bench_generate/."""
    gen = config.generate
    if library_path and not gen.library:
        gen = dataclasses.replace(gen, library=library_path)
    bench = bench_generate.BenchGenerateConfig(generate=gen, num_episodes=config.num_episodes,
                                               coverage_frames=config.coverage_frames,
                                               out_dir=str(out_dir / "bench_generate"))
    m = bench_generate.run(bench, workspace, progress=progress)
    # A W_a0 read from a plug cache would time a file read, not a plug.
    return _generation_summary(m, "measured (plug cached)" if m.get("plug_cached")
                               else "measured")


def reuse_generation(config: TableRuntimeConfig, workspace: Workspace) -> dict:
    path = (Path(config.generate_metrics) if config.generate_metrics
            else workspace.results("bench_generate") / "metrics.json")
    return _generation_summary(_load_json(path, "bench_generate"), f"reused {path}")


def _generation_summary(m: dict, source: str) -> dict:
    return {"t_plug_s": m["seconds_plug"], "t_gen_s_per_demo": m["seconds_per_demo"],
            "fps": m["fps"], "num_points": m["num_points"], "episodes": m["episodes"],
            "frames_per_episode": m["frames_per_episode"], "device": m.get("device"),
            "source": source}


def demo_category(gen: GenerateConfig, workspace: Workspace, progress: bool) -> str:
    """The category of the demo's object that generation substitutes (the library's)."""
    demo = load_demo(inputs.demo_folder(workspace, gen.task, gen.demo, gen.seed, progress))
    if gen.object:
        if gen.object not in demo.annotation.objects:
            raise ConfigError(f"generate_object: '{gen.object}' is not annotated in "
                              f"{demo.root}")
        return demo.annotation.objects[gen.object].category
    categories = sorted({o.category for o in demo.annotation.objects.values() if o.functionals})
    if not categories:
        raise ConfigError(f"{demo.root}: no annotated object with functionals to time")
    return categories[0]


def run(config: TableRuntimeConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Measures (or reuses) the stage times, evaluates the cost model, writes metrics.json,
    config.json and costs.png into out_dir. Returns the metrics."""
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    began = time.perf_counter()

    _stage(1, "the library's category", began, progress)
    if "library" in config.reuse and config.library_metrics:
        category = _load_json(Path(config.library_metrics), "train_library")["category"]
    else:  # the category of the demo object that generation substitutes
        category = demo_category(config.generate, workspace, progress)
    if "library" in config.reuse:
        _stage(2, f"library curation: reusing committed {category} library metrics", began,
               progress)
        library = reuse_library(config, category, workspace)
        library_path = None
    else:
        _stage(2, f"library curation: fitting {config.num_shapes + 1} {category} SDFs, "
               f"then {config.num_shapes} warps (vmapped)", began, progress)
        library = measure_library(config, category, workspace, progress)
        library_path = library["path"]
    if progress:
        print(f"      T_sdf = {format_seconds(library['t_sdf_s'])} per shape, T_wrp = "
              f"{format_seconds(library['t_wrp_s'])} per warp ({library['source']})",
              flush=True)
    if "generate" in config.reuse:
        _stage(3, "plug + generation: reusing committed bench_generate metrics", began,
               progress)
        generation = reuse_generation(config, workspace)
    else:
        _stage(3, f"plug S_a, then generate {config.num_episodes} episode(s) of "
               f"{config.generate.num_points} points (bench_generate)", began, progress)
        generation = measure_generation(config, library_path, out_dir, workspace, progress)
    if progress:
        print(f"      T_wrp(plug) = {format_seconds(generation['t_plug_s'])}, T_gen = "
              f"{format_seconds(generation['t_gen_s_per_demo'])} per 300-frame demo "
              f"({generation['source']})", flush=True)

    human = config.human_times()
    ours = StageTimes(t_sdf=library["t_sdf_s"], t_wrp=library["t_wrp_s"],
                      t_scan=human["t_scan_s"], t_plug=generation["t_plug_s"],
                      t_demo=human["t_demo_s"], t_ann=human["t_ann_s"],
                      t_gen=generation["t_gen_s_per_demo"])
    acquire = human["acquire_s_per_object"]
    measured = not config.reuse
    metrics = {
        "definitions": DEFINITIONS,
        "t_sdf_s": ours.t_sdf,
        "t_wrp_s": ours.t_wrp,
        "t_plug_s": ours.t_plug,
        "t_gen_s_per_demo": ours.t_gen,
        "human_s": human,
        "breakeven": breakeven_summary(ours, config.n_demos, config.breakeven_n_demo, acquire),
        "cost_table": {
            "ours": cost_table(ours, config.n_shapes, config.n_demos, acquire),
            "paper_a6000": cost_table(PAPER_A6000, config.n_shapes, config.n_demos, acquire),
        },
        "stage_times_s": {"ours": dataclasses.asdict(ours),
                          "paper_a6000": dataclasses.asdict(PAPER_A6000)},
        "device": device_description(),
        "paper_device": PAPER_DEVICE,
        "measured": measured,
        "quick": workspace.quick,
        "sources": {"t_sdf_s": library["source"], "t_wrp_s": library["source"],
                    "t_plug_s": generation["source"], "t_gen_s_per_demo": generation["source"]},
        "category": category,
        "library": library,
        "generation": generation,
        "seconds_total": time.perf_counter() - began,
    }
    if config.plot:
        metrics["figure"] = cost_figure(ours, config.n_shapes, config.n_demos, acquire,
                                        out_dir / "costs.png").name
    save_json(metrics, out_dir / "metrics.json")
    return metrics
