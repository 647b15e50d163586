"""The paper's cost model (Sec. "Efficiency Analysis") and the runtime table's layout.

  T (N_shape, N_demo) = (T_sdf + T_wrp) N_shape + (T_scan + T_wrp(plug)) 1
                        + (T_demo + T_ann) N_demo + T_gen N_shape N_demo
  T'(N_shape, N_demo) = T_demo N_shape N_demo + t(N_shape),   t(N) = t_acquire N

(T': collect every demo by teleoperation, on N_shape physical objects), with the
break-even N_shape where ShapeGen becomes cheaper; evaluated by runs/table_runtime.py on
times measured here and on the paper's RTX A6000 ones.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from shapegen_jax.visualization.figures import plt, save_figure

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


def cost_figure(ours: StageTimes, n_shapes: Sequence[int], n_demos: Sequence[int],
                acquire: float, path: Path) -> Path:
    """T and T' (hours) against N_shape, one colour per N_demo; ours and the paper's."""
    n = np.arange(1, max(n_shapes) + 1)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, times, title in [(axes[0], ours, "ours (this machine)"),
                             (axes[1], PAPER_A6000, "paper (RTX A6000)")]:
        for i, n_demo in enumerate(sorted(n_demos)):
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


# ------------------------------------------------------------------ scale-out cost model

@dataclasses.dataclass(frozen=True)
class ScaleCosts:
    """Machine seconds per unit of a library build and of generation on one kind of
    host, for predicting multi-host runs (`predict_scale`)."""

    t_samples: float  # ground-truth SDF samples of one shape, one process (host CPU).
    samples_host_speedup: float  # a host's sample rate with all its processes / one process's (open3d already threads).
    t_sdf: float  # one neural SDF, per shape of the host's vmapped fit.
    t_wrp: float  # one library warp W_0j, per warp of the host's vmapped fit.
    t_plug: float  # plugging one scan S_a: its samples and W_a0.
    fps_process: float  # generated frames per second of one process.
    host_speedup: float  # a host's frames/s with all its processes / one process's.
    t_merge_frame: float  # merging one generated frame into the dataset (process 0, serial).


def predict_scale(costs: ScaleCosts, n_shapes: int, n_demos: int, per_demo: int,
                  frames_per_demo: int, hosts: int) -> dict:
    """Predicted wall seconds of building an n_shapes library and generating per_demo
    demos from each of n_demos source demos (one scan each) on `hosts` hosts: every
    stage splits evenly over the hosts (the fits have no communication, the processes
    of a host share its cores), except the merge, which process 0 does alone."""
    host_rate = costs.host_speedup
    library = n_shapes * (costs.t_samples / costs.samples_host_speedup + costs.t_sdf
                          + costs.t_wrp) / hosts
    plugs = math.ceil(n_demos / hosts) * costs.t_plug
    frames = n_demos * per_demo * frames_per_demo
    generation = frames / (hosts * costs.fps_process * host_rate)
    merge = frames * costs.t_merge_frame
    return {"hosts": hosts, "library_s": library, "plugs_s": plugs,
            "generation_s": generation, "merge_s": merge,
            "total_s": library + plugs + generation + merge}


def contention(processes: int, cores: int, cores_per_process: float = 1.0) -> float:
    """How much slower each of `processes` processes runs when each would keep
    cores_per_process cores busy alone: 1 until they fill the host's cores, then in
    proportion."""
    return max(1.0, processes * cores_per_process / cores)


def predict_local_generation(episode_frames: Sequence[int], processes: int, cores: int,
                             s_per_frame: float, startup_s: float,
                             t_merge_frame: float) -> dict:
    """Predicted seconds of one generation run of `processes` processes on a host of
    `cores` cores, from one process's measured costs: the round-robin share with the most
    frames sets the generation time, processes beyond the cores slow each other down in
    proportion (a generating process keeps about one core busy: FPS), and process 0
    merges every frame at the end."""
    slowdown = contention(processes, cores)
    slowest = max(sum(episode_frames[p::processes]) for p in range(processes))
    generate = slowest * s_per_frame * slowdown
    merge = sum(episode_frames) * t_merge_frame
    return {"seconds_generate": generate, "seconds_merge": merge,
            "wall_s": startup_s * slowdown + generate + merge,
            "fps": sum(episode_frames) / generate}
