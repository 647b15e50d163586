"""System runtime analysis, the run behind `experiments/table_runtime.py`.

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
import time
from pathlib import Path
from typing import Sequence

from shapegen_jax.errors import ConfigError, MissingInputError
from shapegen_jax.generation.pipeline import GenerateConfig
from shapegen_jax.library.library import LibraryConfig
from shapegen_jax.utils.config_flags import save_json, to_dict

STAGES = ("library", "generate")  # what --reuse may take from committed results
MINUTE = 60.0


@dataclasses.dataclass(frozen=True)
class StageTimes:
    """Seconds per unit of each component of the paper's runtime table."""

    t_sdf: float  # one neural SDF.
    t_wrp: float  # one library warp W_0j.
    t_scan: float  # scanning S_a (human).
    t_plug: float  # training W_a0 for the scan (the table's second T_wrp).
    t_demo: float  # collecting one demo by teleoperation (human).
    t_ann: float  # annotating one demo (human).
    t_gen: float  # generating one 300-frame demo.


# The paper's Table "System runtime analysis" (one RTX A6000; human times as quoted).
PAPER_A6000 = StageTimes(t_sdf=5.0, t_wrp=3 * MINUTE, t_scan=5 * MINUTE, t_plug=3 * MINUTE,
                         t_demo=1 * MINUTE, t_ann=1 * MINUTE, t_gen=20.0)
PAPER_DEVICE = "RTX A6000"

BREAKEVEN_DEFINITION = (
    "for each N_demo, the smallest integer N_shape >= 1 with T(N_shape, N_demo) < "
    "T'(N_shape, N_demo) (ShapeGen strictly cheaper than teleoperating every demo on "
    "N_shape objects); T' - T is linear in N_shape, so it stays cheaper from there on. "
    "null: never, because ShapeGen's cost per extra shape (T_sdf + T_wrp + T_gen N_demo) "
    "is not below teleoperation's (T_demo N_demo + t_acquire).")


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


# ---------------------------------------------------------------------------- cost model

def shapegen_cost(times: StageTimes, n_shape: float, n_demo: float) -> float:
    """The paper's T(N_shape, N_demo) in seconds."""
    return ((times.t_sdf + times.t_wrp) * n_shape + (times.t_scan + times.t_plug)
            + (times.t_demo + times.t_ann) * n_demo + times.t_gen * n_shape * n_demo)


def teleop_cost(times: StageTimes, n_shape: float, n_demo: float,
                acquire_s_per_object: float) -> float:
    """The paper's T'(N_shape, N_demo) in seconds, with t(N_shape) = t_acquire N_shape."""
    return times.t_demo * n_shape * n_demo + acquire_s_per_object * n_shape


def crossing_n_shape(times: StageTimes, n_demo: float,
                     acquire_s_per_object: float) -> float | None:
    """The real N_shape where T = T' for this N_demo (None where T' never catches up).

    T' - T = c N_shape - a with a = T_scan + T_wrp(plug) + (T_demo + T_ann) N_demo and
    c = T_demo N_demo + t_acquire - (T_sdf + T_wrp) - T_gen N_demo.
    """
    a = times.t_scan + times.t_plug + (times.t_demo + times.t_ann) * n_demo
    c = (times.t_demo * n_demo + acquire_s_per_object - times.t_sdf - times.t_wrp
         - times.t_gen * n_demo)
    return a / c if c > 0 else None


def breakeven_n_shape(times: StageTimes, n_demo: int,
                      acquire_s_per_object: float) -> int | None:
    """Smallest integer N_shape >= 1 with T(N_shape, n_demo) < T'(N_shape, n_demo), or
    None where there is none (see BREAKEVEN_DEFINITION)."""
    crossing = crossing_n_shape(times, n_demo, acquire_s_per_object)
    if crossing is None:
        return None

    def cheaper(n):
        return shapegen_cost(times, n, n_demo) < teleop_cost(times, n, n_demo,
                                                             acquire_s_per_object)

    n = max(1, math.floor(crossing) + 1)
    # The closed form is exact up to rounding; settle the integer by the costs themselves.
    while n > 1 and cheaper(n - 1):
        n -= 1
    while not cheaper(n):
        n += 1
    return n


def cost_table(times: StageTimes, n_shapes: Sequence[int], n_demos: Sequence[int],
               acquire_s_per_object: float) -> list[dict]:
    """One row per (N_shape, N_demo): T, T' (seconds) and the speed-up T'/T."""
    rows = []
    for n_demo in n_demos:
        for n_shape in n_shapes:
            t = shapegen_cost(times, n_shape, n_demo)
            t_prime = teleop_cost(times, n_shape, n_demo, acquire_s_per_object)
            rows.append({"n_shape": n_shape, "n_demo": n_demo, "demos": n_shape * n_demo,
                         "shapegen_s": t, "teleop_s": t_prime, "speedup": t_prime / t})
    return rows


def breakeven_summary(ours: StageTimes, n_demos: Sequence[int], headline_n_demo: int,
                      acquire_s_per_object: float, paper: StageTimes = PAPER_A6000) -> dict:
    """metrics.json's `breakeven`: headline N_shape at headline_n_demo, and per N_demo."""
    demos = sorted(set(n_demos) | {headline_n_demo})

    def by_demo(times):
        return {str(d): breakeven_n_shape(times, d, acquire_s_per_object) for d in demos}

    def crossings(times):
        return {str(d): crossing_n_shape(times, d, acquire_s_per_object) for d in demos}

    return {
        "definition": BREAKEVEN_DEFINITION,
        "n_demo": headline_n_demo,
        "acquire_s_per_object": acquire_s_per_object,
        "ours": breakeven_n_shape(ours, headline_n_demo, acquire_s_per_object),
        "paper_a6000": breakeven_n_shape(paper, headline_n_demo, acquire_s_per_object),
        "ours_by_n_demo": by_demo(ours),
        "paper_a6000_by_n_demo": by_demo(paper),
        "ours_crossing_by_n_demo": crossings(ours),
        "paper_a6000_crossing_by_n_demo": crossings(paper),
        # The same with objects already at hand (t = 0): library curation must then pay
        # for itself through generation alone.
        "without_acquisition": {
            "ours_by_n_demo": {str(d): breakeven_n_shape(ours, d, 0.0) for d in demos},
            "paper_a6000_by_n_demo": {str(d): breakeven_n_shape(paper, d, 0.0)
                                      for d in demos},
        },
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
    library_out: str = ""  # where the fresh library is saved; "": libraries/[quick/]table_runtime_<category>.
    generate: GenerateConfig = GenerateConfig()
    num_episodes: int = 6  # generated episodes timed (bench_generate's default).
    coverage_frames: int = 1  # frames of bench_generate's sampler comparison (not timed).
    reuse: tuple[str, ...] = ()  # stages read from committed metrics instead of measured: library, generate.
    library_metrics: str = ""  # with reuse=library; "": results/train_library_<category>/metrics.json.
    generate_metrics: str = "results/bench_generate/metrics.json"  # with reuse=generate.
    t_scan_min: float = 5.0  # human: scanning S_a, minutes (paper: 5).
    t_demo_min: float = 1.0  # human: teleoperating one demo, minutes (paper: 1).
    t_ann_min: float = 1.0  # human: annotating one source demo, minutes (paper: 1).
    acquire_min_per_object: float = 5.0  # t(N_shape)/N_shape: getting one physical object for teleoperation, minutes (paper: no number).
    n_shapes: tuple[int, ...] = (5, 10, 20, 50)  # N_shape values of the cost table.
    n_demos: tuple[int, ...] = (1, 5, 10)  # N_demo values of the cost table and break-even.
    breakeven_n_demo: int = 5  # N_demo of the headline break-even (paper: 5 source demos a task).
    plot: bool = True  # write costs.png: T and T' against N_shape.
    out_dir: str = "results/table_runtime"  # metrics.json, config.json, costs.png, bench_generate/.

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
    from shapegen_jax.library import curation

    quick = {k: v for k, v in curation.QUICK.items() if k.startswith("library.")}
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


def measure_library(config: TableRuntimeConfig, category: str, quick: bool,
                    progress: bool) -> dict:
    """Builds the library as train_library does (vmapped SDFs, then vmapped warps) with
    no checkpoint to resume from, saves it, and returns per-shape / per-warp seconds."""
    from shapegen_jax.library import ShapeLibrary
    from shapegen_jax.library.curation import DEFAULT_WHERE
    from shapegen_jax.shapes.sources import resolve_shapes

    where = DEFAULT_WHERE.get(category, "") if config.where == "auto" else config.where
    records = resolve_shapes(category, config.num_shapes + 1, first_seed=config.first_seed,
                             where=where)
    began = time.perf_counter()
    library = ShapeLibrary.build(records, template=0, config=config.library,
                                 category=category, seed=config.seed, checkpoint_dir=None,
                                 progress=progress)
    seconds_build = time.perf_counter() - began
    root = Path("libraries/quick" if quick else "libraries")
    path = library.save(Path(config.library_out or root / f"table_runtime_{category}"))
    timings = library.timings
    return {
        "t_sdf_s": timings["seconds_sdf"] / library.num_shapes,
        "t_wrp_s": timings["seconds_warps"] / timings["num_warps"],
        "num_sdfs": library.num_shapes, "num_warps": timings["num_warps"],
        "seconds_sdf_total": timings["seconds_sdf"],
        "seconds_warps_total": timings["seconds_warps"],
        "seconds_build": seconds_build, "path": str(path), "source": "measured",
    }


def reuse_library(config: TableRuntimeConfig, category: str) -> dict:
    path = Path(config.library_metrics or f"results/train_library_{category}/metrics.json")
    m = _load_json(path, "train_library")
    return {
        "t_sdf_s": m["seconds_sdf"] / m["num_shapes"], "t_wrp_s": m["seconds_per_warp"],
        "num_sdfs": m["num_shapes"], "num_warps": m["num_shapes"] - 1,
        "seconds_sdf_total": m["seconds_sdf"], "seconds_warps_total": m["seconds_warps"],
        "path": m.get("library"), "source": f"reused {path}",
    }


def measure_generation(config: TableRuntimeConfig, library_path: str | None, quick: bool,
                       progress: bool) -> dict:
    """bench_generate's routine (plug S_a once, a warm-up, then timed episodes) on the
    given library, its metrics under out_dir/bench_generate/."""
    from shapegen_jax.generation.bench import BenchGenerateConfig, run_bench_generate

    gen = config.generate
    if library_path and not gen.library:
        gen = dataclasses.replace(gen, library=library_path)
    bench = BenchGenerateConfig(generate=gen, num_episodes=config.num_episodes,
                                coverage_frames=config.coverage_frames,
                                out_dir=str(Path(config.out_dir) / "bench_generate"))
    m = run_bench_generate(bench, quick=quick, progress=progress)
    # A W_a0 read from a plug cache would time a file read, not a plug.
    return _generation_summary(m, "measured (plug cached)" if m.get("plug_cached")
                               else "measured")


def reuse_generation(config: TableRuntimeConfig) -> dict:
    path = Path(config.generate_metrics)
    return _generation_summary(_load_json(path, "bench_generate"), f"reused {path}")


def _generation_summary(m: dict, source: str) -> dict:
    return {"t_plug_s": m["seconds_plug"], "t_gen_s_per_demo": m["seconds_per_demo"],
            "fps": m["fps"], "num_points": m["num_points"], "episodes": m["episodes"],
            "frames_per_episode": m["frames_per_episode"], "device": m.get("device"),
            "source": source}


def demo_category(gen: GenerateConfig, quick: bool, progress: bool) -> str:
    """The category of the demo's object that generation substitutes (the library's)."""
    from shapegen_jax.demo import load_demo
    from shapegen_jax.generation import builtin

    demo = load_demo(builtin.demo_dir(gen, quick=quick, progress=progress))
    if gen.object:
        if gen.object not in demo.annotation.objects:
            raise ConfigError(f"generate_object: '{gen.object}' is not annotated in "
                              f"{demo.root}")
        return demo.annotation.objects[gen.object].category
    categories = sorted({o.category for o in demo.annotation.objects.values() if o.functionals})
    if not categories:
        raise ConfigError(f"{demo.root}: no annotated object with functionals to time")
    return categories[0]


def run_table_runtime(config: TableRuntimeConfig, quick: bool = False,
                      progress: bool = True) -> dict:
    """Measures (or reuses) the stage times, evaluates the cost model, writes metrics.json,
    config.json and costs.png into out_dir. Returns the metrics."""
    from shapegen_jax.evaluation.sdf_benchmark import device_description

    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_json(to_dict(config), out_dir / "config.json")
    began = time.perf_counter()

    _stage(1, "the library's category", began, progress)
    if "library" in config.reuse and config.library_metrics:
        category = _load_json(Path(config.library_metrics), "train_library")["category"]
    else:  # the category of the demo object that generation substitutes
        category = demo_category(config.generate, quick, progress)
    if "library" in config.reuse:
        _stage(2, f"library curation: reusing committed {category} library metrics", began,
               progress)
        library = reuse_library(config, category)
        library_path = None
    else:
        _stage(2, f"library curation: fitting {config.num_shapes + 1} {category} SDFs, "
               f"then {config.num_shapes} warps (vmapped)", began, progress)
        library = measure_library(config, category, quick, progress)
        library_path = library["path"]
    if progress:
        print(f"      T_sdf = {format_seconds(library['t_sdf_s'])} per shape, T_wrp = "
              f"{format_seconds(library['t_wrp_s'])} per warp ({library['source']})",
              flush=True)
    if "generate" in config.reuse:
        _stage(3, "plug + generation: reusing committed bench_generate metrics", began,
               progress)
        generation = reuse_generation(config)
    else:
        _stage(3, f"plug S_a, then generate {config.num_episodes} episode(s) of "
               f"{config.generate.num_points} points (bench_generate)", began, progress)
        generation = measure_generation(config, library_path, quick, progress)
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
        "quick": quick,
        "sources": {"t_sdf_s": library["source"], "t_wrp_s": library["source"],
                    "t_plug_s": generation["source"], "t_gen_s_per_demo": generation["source"]},
        "category": category,
        "library": library,
        "generation": generation,
        "seconds_total": time.perf_counter() - began,
    }
    if config.plot:
        metrics["figure"] = cost_figure(ours, config, acquire, out_dir / "costs.png").name
    save_json(metrics, out_dir / "metrics.json")
    return metrics


# ---------------------------------------------------------------------------- reporting

def format_seconds(seconds: float) -> str:
    """12.3 s, 4.1 min or 2.3 h."""
    if seconds < MINUTE:
        return f"{seconds:.1f} s"
    if seconds < 100 * MINUTE:
        return f"{seconds / MINUTE:.1f} min"
    return f"{seconds / 3600:.1f} h"


def runtime_table(metrics: dict) -> str:
    """The paper's table: our row and the paper's RTX A6000 row."""
    groups = [("shape library curation", 2), ("data collection preparation", 2),
              ("data collection", 2), ("data generation", 1)]
    columns = ["T_sdf", "T_wrp", "T_scan", "T_wrp(plug)", "T_demo", "T_ann", "T_gen"]
    keys = ["t_sdf", "t_wrp", "t_scan", "t_plug", "t_demo", "t_ann", "t_gen"]
    human = {"t_scan", "t_demo", "t_ann"}
    rows = [(f"ours, {metrics['device']}", metrics["stage_times_s"]["ours"], True),
            (f"paper, {metrics['paper_device']}", metrics["stage_times_s"]["paper_a6000"],
             False)]
    width = 14
    label = max(len(name) for name, _, _ in rows) + 2

    def line(first: str, cells: list[str]) -> str:
        out, i = f"{first:<{label}}", 0
        for g, (_, n) in enumerate(groups):
            out += ("| " if g else "") + "".join(f"{c:<{width}}" for c in cells[i:i + n])
            i += n
        return out.rstrip()

    head = ""
    for g, (name, n) in enumerate(groups):
        head += ("| " if g else "") + f"{name:<{n * width}}"
    lines = [" " * label + head.rstrip(), line("", columns)]
    lines.append("-" * len(lines[1]))
    for name, times, mark in rows:
        lines.append(line(name, [format_seconds(times[k]) + ("*" if mark and k in human else "")
                                 for k in keys]))
    notes = ["* human times, from flags (the paper's by default)"]
    reused: dict[str, list[str]] = {}
    for key, source in metrics["sources"].items():
        if source.startswith("reused "):
            reused.setdefault(source[len("reused "):], []).append(key)
    notes.append("reused, not measured: " + "; ".join(
        f"{', '.join(keys)} from {source}" for source, keys in reused.items())
        if reused else "the rest measured in this run")
    if metrics["quick"]:
        notes.append("--quick: tiny configs, these numbers are not the benchmark")
    return "\n".join(lines + notes)


def cost_table_text(metrics: dict) -> str:
    """The cost table (T ours, T paper, T', speed-ups) and the break-even lines."""
    ours, paper = metrics["cost_table"]["ours"], metrics["cost_table"]["paper_a6000"]
    acquire = metrics["human_s"]["acquire_s_per_object"]
    same_teleop = all(abs(o["teleop_s"] - p["teleop_s"]) < 1e-9 for o, p in zip(ours, paper))
    names = ["N_shape", "N_demo", "T ours", "T paper", "T'", "T' paper", "T'/T ours",
             "T'/T paper"]
    header = f"{names[0]:>8} {names[1]:>7} {names[2]:>10} {names[3]:>10} {names[4]:>10}"
    if not same_teleop:
        header += f" {names[5]:>14}"
    header += f" {names[6]:>15} {names[7]:>16}"
    lines = [f"cost model (T: ShapeGen, T': teleoperation), t(N_shape) = "
             f"{format_seconds(acquire)} x N_shape", header]
    for o, p in zip(ours, paper):
        row = (f"{o['n_shape']:>8} {o['n_demo']:>7} {format_seconds(o['shapegen_s']):>10} "
               f"{format_seconds(p['shapegen_s']):>10} {format_seconds(o['teleop_s']):>10}")
        if not same_teleop:
            row += f" {format_seconds(p['teleop_s']):>14}"
        lines.append(row + f" {o['speedup']:>14.2f}x {p['speedup']:>15.2f}x")
    b = metrics["breakeven"]

    def listing(by_demo):
        return ", ".join(f"N_demo={d}: {'never' if v is None else v}"
                         for d, v in by_demo.items())

    lines += ["break-even: smallest N_shape with T < T', for each N_demo",
              f"  ours:          {listing(b['ours_by_n_demo'])}",
              f"  paper's A6000: {listing(b['paper_a6000_by_n_demo'])}",
              "  with t = 0 (objects at hand):",
              f"  ours:          {listing(b['without_acquisition']['ours_by_n_demo'])}",
              f"  paper's A6000: {listing(b['without_acquisition']['paper_a6000_by_n_demo'])}"]
    return "\n".join(lines)


def cost_figure(ours: StageTimes, config: TableRuntimeConfig, acquire: float,
                path: Path) -> Path:
    """T and T' (hours) against N_shape, one colour per N_demo; ours and the paper's."""
    import numpy as np

    from shapegen_jax.visualization.figures import plt, save_figure

    n = np.arange(1, max(config.n_shapes) + 1)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, times, title in [(axes[0], ours, "ours (this machine)"),
                             (axes[1], PAPER_A6000, "paper (RTX A6000)")]:
        for i, n_demo in enumerate(sorted(config.n_demos)):
            color = f"C{i}"
            ax.plot(n, shapegen_cost(times, n, n_demo) / 3600, color=color,
                    label=f"T, N_demo={n_demo}")
            ax.plot(n, teleop_cost(times, n, n_demo, acquire) / 3600, color=color,
                    linestyle="--", label=f"T', N_demo={n_demo}")
        ax.set_title(title)
        ax.set_xlabel("N_shape")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("hours")
    axes[1].legend(fontsize=7)
    fig.suptitle(f"ShapeGen T (solid) and teleoperation T' (dashed), t(N_shape) = "
                 f"{format_seconds(acquire)} x N_shape", fontsize=10)
    return save_figure(fig, path)
