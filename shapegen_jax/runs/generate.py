"""Function-aware generation, the run behind `experiments/generate.py`.

    python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug \
        --out generated/hang_mug.zarr

For the source object S_a of the demo (the annotated object of the library's category)
and every library shape j at the appendix's scales (bounding-box diagonal 0.8, 1.0 and
1.2 x that of S_a), one episode is generated (shapegen_jax/generation/):

  1. correspondence: lib.plug(S_a), then W_aj of every annotated keypoint and of x_g;
  2. function-aware alignment: T~ per functional, interpolated; T_j(t) = T^_t T_t T~_t;
  3. gripper action correction: T^g_t and a_t' (translation by R_c2b t);
  4. novel observations: z-buffer composite, base frame, crop, N points;
  5. the episode is appended to the DP3/ManiFlow zarr (writer.py).

Ablations: nofwa (T~ = T^ = I: S_j only scaled, placed at T_t) and nogac (T^g = I).
A missing default demo or library is made first (runs/inputs.py).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

from shapegen_jax.demo import load_demo
from shapegen_jax.errors import GenerationError
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.episodes import generate_episodes
from shapegen_jax.generation.figures import episode_figure
from shapegen_jax.generation.substitution import (AnchorSource, anchor_objects, choose_object,
                                                  resolve_shapes)
from shapegen_jax.generation.writer import EpisodeWriter
from shapegen_jax.library import ShapeLibrary
from shapegen_jax.runs import inputs
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils.config_flags import save_json


@dataclasses.dataclass(frozen=True)
class GenerateConfig(GenerationConfig):
    """python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug"""

    demo: str = ""  # source-demo folder; "": the built-in synthetic demo of `task` (made if missing).
    task: str = "hang_mug"  # built-in demo's task when demo is "".
    library: str = ""  # Shape Library folder; "": <workdir>/libraries/<category of the demo's object>.
    anchor_library: str = ""  # library that substitutes anchor objects (pour_water's static mug); "": <workdir>/libraries/<their category>; "none": keep them as recorded.
    out: str = ""  # output zarr; "": <workdir>/generated/<demo folder name>.zarr.
    out_dir: str = ""  # metrics, config, figures; "": <workdir>/results/generate_<demo folder name>.
    plug_cache: bool = True  # reuse W_a0 of an already plugged S_a from <workdir>/cache/plugs; false: always train.
    append: bool = False  # add episodes to an existing zarr instead of replacing it.
    object: str = ""  # demo object to substitute; "": the annotated one of the library's category.
    shapes: tuple[str, ...] = ("all",)  # library shape names or indices; "all": every non-template shape.
    scales: tuple[float, ...] = (0.8, 1.0, 1.2)  # bbox diagonals relative to S_a's (appendix).
    include_template: bool = False  # also substitute the library's template shape.
    action_is_next: bool = True  # zarr action[t] = pose at t+1 (DP3), else the pose at t.
    state_key: str = "state"  # zarr state array: state | agent_pos (DemoGen, DP3 real-robot datasets).
    action_mode: str = "absolute"  # zarr actions: absolute poses | delta (change to the next pose; generation/writer.py).
    figure: bool = True  # write a PNG/GIF of generated point clouds beside the source's.

    def demo_name(self) -> str:
        return Path(self.demo).name if self.demo else f"{self.task}_0"

    def zarr_path(self, workspace: Workspace) -> Path:
        return Path(self.out) if self.out else workspace.generated(self.demo_name())

    def results_dir(self, workspace: Workspace) -> Path:
        return (Path(self.out_dir) if self.out_dir
                else workspace.results(f"generate_{self.demo_name()}"))

    def plug_cache_dir(self, workspace: Workspace) -> Path | None:
        return workspace.cache() if self.plug_cache else None


# --quick: tiny settings for tests and smoke checks (explicit flags still win).
QUICK = {
    "num_points": 1024,
    "scales": (0.8, 1.2),
    "max_frames": 40,
}


def substitution_inputs(config: GenerateConfig, workspace: Workspace, progress: bool = True):
    """(demo, library folder, library) of a generation run: the demo and the library of
    its gripped object's category, each made first if it is a missing default."""
    demo = load_demo(inputs.demo_folder(workspace, config.task, config.demo, config.seed,
                                        progress))
    category = inputs.categories_to_substitute(demo)[0] if not config.library else ""
    library_dir = inputs.library_folder(workspace, category, config.library, progress)
    return demo, library_dir, ShapeLibrary.load(library_dir)


def run(config: GenerateConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Loads (or makes) the demo and the library, generates every episode, writes the
    zarr, metrics.json, config.json and a figure. Returns the metrics."""
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    began = time.perf_counter()
    demo, library_dir, library = substitution_inputs(config, workspace, progress)
    object_name = choose_object(demo, library.category, config.object)
    indices = resolve_shapes(library, config.shapes, config.include_template)
    t_loaded = time.perf_counter()
    plugged = library.plug(demo.objects[object_name].mesh, name=f"{object_name}_scan",
                           progress=progress, cache_dir=config.plug_cache_dir(workspace),
                           sample_cache=workspace.cache())
    anchor = anchor_source(demo, object_name, config, workspace, progress)
    t_plugged = time.perf_counter()
    zarr_path = config.zarr_path(workspace)
    writer = EpisodeWriter(zarr_path, config.num_points, append=config.append,
                           action_is_next=config.action_is_next, state_key=config.state_key,
                           action_mode=config.action_mode)
    result = generate_episodes(demo, plugged, object_name, indices, config.scales, writer,
                               config, progress=progress, anchor=anchor)
    seconds_generate = time.perf_counter() - t_plugged
    frames = sum(e["frames"] for e in result["episodes"])
    figure = None
    if config.figure:
        figure = episode_figure(demo, zarr_path, writer.num_episodes - len(result["episodes"]),
                                out_dir, config)
    metrics = {
        "demo": str(demo.root), "library": str(library_dir), "object": object_name,
        "anchor_object": anchor.object_name if anchor else None,
        "anchor_library": anchor.library_dir if anchor else None,
        "zarr": str(zarr_path), "episodes": len(result["episodes"]),
        "frames": frames, "num_points": config.num_points, "sampling": config.sampling,
        "nofwa": config.nofwa, "nogac": config.nogac,
        "seconds_load": t_loaded - began, "seconds_plug": t_plugged - t_loaded,
        "plug_cached": plugged.cached,
        "seconds_generate": seconds_generate,
        "fps": frames / max(seconds_generate, 1e-9),
        "timings": result["timings"], "per_episode": result["episodes"],
        "figure": figure,
    }
    save_json(metrics, out_dir / "metrics.json")
    return metrics


def anchor_source(demo, object_name: str, config: GenerateConfig, workspace: Workspace,
                  progress: bool = True) -> AnchorSource | None:
    """The anchor object of object_name's functionals, plugged into its own library
    (built if missing, like the main one), or None (no anchor, or anchor_library
    "none"). Only one anchor object is supported: the paper's pour_water has one."""
    names = anchor_objects(demo, object_name)
    if not names or config.anchor_library == "none":
        return None
    if len(names) > 1:
        raise GenerationError(f"{demo.root}: {object_name}'s functionals anchor to "
                              f"{names}; only one anchor object is supported")
    name = names[0]
    category = demo.annotation.objects[name].category
    library_dir = inputs.library_folder(workspace, category, config.anchor_library, progress)
    library = ShapeLibrary.load(library_dir)
    if library.category != category:
        raise GenerationError(f"anchor_library: {library_dir} holds {library.category} "
                              f"shapes, but anchor object '{name}' is a {category}")
    plugged = library.plug(demo.objects[name].mesh, name=f"{name}_scan", progress=progress,
                           cache_dir=config.plug_cache_dir(workspace),
                           sample_cache=workspace.cache())
    return AnchorSource(plugged=plugged, object_name=name, anchored_by=object_name,
                        indices=tuple(resolve_shapes(library, ("all",), False)),
                        scales=tuple(config.scales), library_dir=str(library_dir))
