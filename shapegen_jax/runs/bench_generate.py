"""Generation speed, the run behind `experiments/bench_generate.py`.

    python experiments/bench_generate.py

Plugs S_a once, then generates `num_episodes` episodes (library shapes x scales, cycled)
end to end: correspondence, alignment, action correction, ray casting, compositing,
downsampling to N points and zarr writing. Reports fps (generated frames per second),
seconds_per_demo (a 300-frame demo), peak_rss_mb and the RSS after every episode (it must
not grow with the number of episodes), plus time and coverage of each downsampling method
on the same composited frames. The paper's reference: 15 fps on an RTX A6000.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
import resource
import shutil
import time

import numpy as np

from shapegen_jax.generation import sampling
from shapegen_jax.generation.episodes import generate_episodes
from shapegen_jax.generation.observation import SourceFrames, composite_chunks
from shapegen_jax.generation.planning import plan_episode
from shapegen_jax.generation.substitution import choose_object, resolve_shapes, substitutions
from shapegen_jax.generation.writer import EpisodeWriter
from shapegen_jax.geometry.raycast import ObjectRenderer
from shapegen_jax.runs.generate import GenerateConfig, substitution_inputs
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.utils.device import device_description

DEMO_FRAMES = 300  # seconds_per_demo is quoted for a demo of this many frames


@dataclasses.dataclass(frozen=True)
class BenchGenerateConfig:
    """python experiments/bench_generate.py"""

    generate: GenerateConfig = GenerateConfig()
    num_episodes: int = 6  # episodes timed (library shapes x scales, cycled).
    coverage_frames: int = 4  # composited frames on which the samplers are compared.
    out_dir: str = ""  # metrics.json, config.json and the scratch zarr; "": <workdir>/results/bench_generate.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("bench_generate")
    keep_zarr: bool = False  # keep the generated zarr (else it is deleted after the run).


QUICK = {
    "num_episodes": 2,
    "coverage_frames": 2,
    "generate.num_points": 1024,
    "generate.max_frames": 40,
}


def _rss_mb() -> float:
    """Current resident set size (MB) from /proc; 0 where it is not available."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def compare_samplers(demo, plugged, object_name, index, config: GenerateConfig,
                     num_frames: int) -> dict:
    """Time (ms per frame) and coverage (mm) of every sampling method on the same
    composited, cropped frames of one episode."""
    sub = next(substitutions(demo, plugged, object_name, [index], [1.0]))
    plan = plan_episode(demo, sub, config)
    frames = SourceFrames(demo, object_name, num_frames)
    renderer = ObjectRenderer(sub.mesh, demo.camera.intrinsics, demo.camera.width,
                              demo.camera.height, config.render_max_faces)
    chunk = dataclasses.replace(config, chunk_frames=num_frames)
    _, _, points, keep = next(composite_chunks(frames, [(renderer, plan.poses)],
                                               plan.offsets, chunk))
    clouds = [p[k] for p, k in zip(points, keep)]
    out = {"input_points_mean": float(np.mean([len(c) for c in clouds]))}
    for method in sampling.METHODS:
        seconds, stats = 0.0, []
        for i, cloud in enumerate(clouds):
            began = time.perf_counter()
            sample = sampling.downsample(cloud, config.num_points, method, config.oversample,
                                         seed=i)
            seconds += time.perf_counter() - began
            stats.append(sampling.coverage(cloud, sample))
        out[method] = {"ms_per_frame": 1e3 * seconds / len(clouds),
                       **{k: float(np.mean([s[k] for s in stats])) for k in stats[0]}}
    return out


def run(config: BenchGenerateConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Plugs S_a fresh, generates the timed episodes, writes metrics.json and config.json.
    Returns the metrics."""
    gen = config.generate
    out_dir = os.path.abspath(config.results_dir(workspace))
    os.makedirs(out_dir, exist_ok=True)
    save_config(config, workspace, Path(out_dir))
    demo, _, library = substitution_inputs(gen, workspace, progress)
    object_name = choose_object(demo, library.category, gen.object)
    indices = resolve_shapes(library, gen.shapes, gen.include_template)
    began = time.perf_counter()
    plugged = library.plug(demo.objects[object_name].mesh, name=f"{object_name}_scan",
                           progress=progress, sample_cache=workspace.cache())
    seconds_plug = time.perf_counter() - began

    zarr_path = os.path.join(out_dir, "bench.zarr")
    writer = EpisodeWriter(zarr_path, gen.num_points, action_is_next=gen.action_is_next)
    pairs = [(j, s) for j in indices for s in gen.scales]
    pairs = [pairs[i % len(pairs)] for i in range(config.num_episodes)]
    # Warm-up episode (jit compilation, BVH code paths), not timed.
    warm = dataclasses.replace(gen, max_frames=min(gen.chunk_frames, demo.num_frames))
    generate_episodes(demo, plugged, object_name, [pairs[0][0]], [pairs[0][1]],
                      EpisodeWriter(zarr_path + ".warmup", gen.num_points), warm, progress=False)
    shutil.rmtree(zarr_path + ".warmup", ignore_errors=True)

    began = time.perf_counter()
    frames = SourceFrames(demo, object_name, gen.max_frames)
    seconds_decode = time.perf_counter() - began
    rss, seconds, timings = [], [], {}
    for j, scale in pairs:
        result = generate_episodes(demo, plugged, object_name, [j], [scale], writer, gen,
                                   frames=frames, progress=progress)
        seconds.append(result["episodes"][0]["seconds"])
        for key, value in result["timings"].items():
            timings[key] = timings.get(key, 0.0) + value
        rss.append(_rss_mb())
    total = time.perf_counter() - began
    num_frames = frames.length * len(pairs)
    fps = num_frames / total
    coverage = compare_samplers(demo, plugged, object_name, pairs[0][0], gen,
                                min(config.coverage_frames, frames.length))
    metrics = {
        "fps": fps,
        "seconds_per_demo": DEMO_FRAMES / fps,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "device": device_description(),
        "num_points": gen.num_points, "sampling": gen.sampling,
        "episodes": len(pairs), "frames_per_episode": frames.length,
        "image": [demo.camera.width, demo.camera.height],
        "seconds_total": total, "seconds_decode_source": seconds_decode,
        "seconds_plug": seconds_plug, "seconds_per_episode": seconds,
        "ms_per_frame": {k: 1e3 * v / num_frames for k, v in timings.items()},
        "rss_mb_after_episode": rss,
        "rss_growth_mb_after_first": (rss[-1] - rss[0]) if rss else 0.0,
        "samplers": coverage,
        "demo": str(demo.root),
    }
    save_json(metrics, os.path.join(out_dir, "metrics.json"))
    if not config.keep_zarr:
        shutil.rmtree(zarr_path, ignore_errors=True)
    return metrics
