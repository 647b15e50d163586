"""The replay tables' episodes: for a task, every (source demo, test shape, scale),
as the trajectory of each variant, replayed in the demo's world on the test shape.

Variants (paper Tables "Results of data realism" and "Ablation on system components"):
  full             ShapeGen: warp correspondence, function-aware alignment, gripper
                   action correction;
  nofwa / nogac    without function-aware alignment / gripper action correction;
  source           the source trajectory, unchanged;
  uniform_scaling, cpd, fpfh_nn
                   full ShapeGen with a correspondence baseline
                   (correspondence/baselines.py) in place of the warp W_aj, for the
                   object and for pour_water's static mug alike.

The test scene is the same for every variant: the test shape (at the episode's scale)
stands where the source object stood, its canonical frame at the source object's
start pose (every procedural shape has its base centre at its origin), and in
pour_water a test mug replaces the static mug the same way. So a variant succeeds only
if its trajectory fits the object that is really there; errors of the correspondence
are not forgiven by placing the object where the method believes it is.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from shapegen_jax.correspondence import baselines
from shapegen_jax.demo import load_demo
from shapegen_jax.errors import ConfigError
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.planning import plan_episode
from shapegen_jax.generation.substitution import (AnchorSource, PointMapper, anchor_objects,
                                                  substitutions)
from shapegen_jax.library import ShapeLibrary
from shapegen_jax.utils.cache import ContentCache, code_digest, content_key
from shapegen_jax.world import expert as E
from shapegen_jax.world.recording import load_world
from shapegen_jax.world.replay import ReplayObject, replay

# The code that decides a replay's verdict: this module and the fidelity meter, and
# everything they import (the world, generation, the library, the baselines, geometry,
# shapes, demo loading, ...). The replay cache is keyed by all of its text
# (utils.cache.code_digest), so a changed line anywhere in it reruns the tables instead
# of reprinting stale verdicts.
VERDICT_MODULES = (__name__, "shapegen_jax.evaluation.fidelity")
VARIANTS = ("full", "nofwa", "nogac", "source", "uniform_scaling", "cpd", "fpfh_nn")
BASELINE_VARIANTS = ("uniform_scaling", "cpd", "fpfh_nn")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What the replay tables run on (shared by table_realism and table_ablation)."""

    tasks: tuple[str, ...] = ("hang_mug", "hang_mug_hard", "serve_kettle", "pour_water")
    num_demos: int = 5  # source demos per task: <workdir>/demos/<task>_0 .. (made if missing).
    num_test_shapes: int = 5  # held-out test shapes per category.
    scales: tuple[float, ...] = (0.8, 1.0, 1.2)  # bbox diagonals relative to S_a's.
    test_first_seed: int = 12000  # test shapes: HELDOUT_SEEDS from here on.
    seed: int = 0  # demo i is made with seed + i.

    def key(self) -> str:
        """Hash of the config (the eval libraries and plugs are keyed by their inputs)."""
        return content_key(self)

    def replay_key(self) -> str:
        """Hash of the config and of VERDICT_MODULES' code: what a verdict depends on."""
        return content_key(self.key(), code_digest(*VERDICT_MODULES))


@dataclasses.dataclass
class TaskSetup:
    """Everything one task's episodes need, built once.

    Attributes:
      task: task name; demos: the loaded source demos; worlds: their World objects.
      object_name / anchor_name: the substituted object and pour_water's static mug (or
        None).
      library / anchor_library: eval libraries (default library + test shapes);
        library_dir: the former's folder.
      test_indices / anchor_indices: the test shapes' library indices.
      shapes: library shape name -> ProceduralShape, for the test shapes.
      plugged / anchor_plugged: S_a (and the static mug) plugged into their library.
    """

    task: str
    demos: list
    worlds: list
    object_name: str
    anchor_name: str | None
    library: ShapeLibrary
    test_indices: list[int]
    shapes: dict
    plugged: PointMapper
    library_dir: Path | None = None
    anchor_library: ShapeLibrary | None = None
    anchor_indices: list[int] = dataclasses.field(default_factory=list)
    anchor_plugged: PointMapper | None = None
    mappers: dict = dataclasses.field(default_factory=dict)
    inputs_key: str = ""  # hash of the demos' world.json and actions and the libraries' shapes


class BaselineMapper:
    """A generation.substitution.PointMapper, like PluggedShape, whose correspondence is a
    baseline's instead of the warp's, so generation code runs unchanged. Results are memoised per (shape,
    points): the demos of a task share their keypoints, and CPD is slow."""

    def __init__(self, method: str, library: ShapeLibrary, record_a):
        if method not in baselines.BASELINES:
            raise ConfigError(f"unknown correspondence baseline '{method}'; known: "
                              + ", ".join(baselines.BASELINES))
        self.method = method
        self.library = library
        self.record = record_a
        self._prepared_a = baselines.prepare(record_a)
        self._memo: dict = {}

    def _map_one(self, points: np.ndarray, j: int) -> np.ndarray:
        shape_b = baselines.prepare(self.library.records[j])
        if self.method == "uniform_scaling":
            refine_b = baselines.library_refiner(self.library, j, baselines.BASELINE_REFINE)
            return baselines.uniform_scaling(points, self._prepared_a, shape_b, refine_b)
        return baselines.BASELINES[self.method](points, self._prepared_a, shape_b)

    def map_points(self, points_a: np.ndarray, j) -> np.ndarray:
        """points_a [N, 3] -> [J, N, 3] for a list j (or [N, 3] for one index)."""
        single = not isinstance(j, (list, tuple, np.ndarray))
        out = []
        for index in ([j] if single else j):
            index = self.library.index(index)
            key = (index, np.asarray(points_a, np.float64).tobytes())
            if key not in self._memo:
                self._memo[key] = np.asarray(self._map_one(np.asarray(points_a), index))
            out.append(self._memo[key])
        return out[0] if single else np.stack(out)


# An eval library: (the library with the test shapes, their indices, their names ->
# ProceduralShape, the library's folder).
EvalLibrary = tuple[ShapeLibrary, list, dict, Path]


def prepare_task(task: str, demo_paths: Sequence[Path],
                 eval_library: Callable[[str], EvalLibrary], cache_root: Path | None,
                 progress: bool = True) -> TaskSetup:
    """A task's TaskSetup from its recorded demos (folders with world.json) and the eval
    library of each category (eval_library(category)): the demos and worlds loaded, the
    source object (and pour_water's static mug) plugged into its eval library (plugs and
    GT samples kept in the content cache at cache_root)."""
    if task not in E.TASKS:
        raise ConfigError(f"tasks: unknown '{task}'; known: " + ", ".join(E.TASKS))
    demos = [load_demo(p) for p in demo_paths]
    worlds = [load_world(p) for p in demo_paths]
    name = worlds[0][1]["gripped"]
    library, indices, shapes, library_dir = eval_library(E.TASK_CATEGORY[task])
    plugged = library.plug(demos[0].objects[name].mesh, name=f"{name}_scan",
                           progress=progress, cache_dir=cache_root, sample_cache=cache_root)
    setup = TaskSetup(task=task, demos=demos, worlds=[w for w, _ in worlds], object_name=name,
                      anchor_name=None, library=library, test_indices=indices,
                      shapes=dict(shapes), plugged=plugged, library_dir=Path(library_dir),
                      inputs_key=_inputs_key(demo_paths, demos, library))
    anchors = anchor_objects(demos[0], name)
    if anchors:
        anchor = anchors[0]
        a_library, a_indices, a_shapes, _ = eval_library(
            demos[0].annotation.objects[anchor].category)
        setup.anchor_name = anchor
        setup.anchor_library, setup.anchor_indices = a_library, a_indices
        setup.shapes.update(a_shapes)
        setup.anchor_plugged = a_library.plug(demos[0].objects[anchor].mesh,
                                              name=f"{anchor}_scan", progress=progress,
                                              cache_dir=cache_root, sample_cache=cache_root)
    return setup


def _inputs_key(paths, demos, library) -> str:
    """What a task's verdicts depend on beyond config and code: the demos (world.json,
    actions, gripper widths) and the library's shapes, so remade demos or a rebuilt
    library are not answered from the replay cache."""
    parts = []
    for path, demo in zip(paths, demos):
        parts += [(Path(path) / "world.json").read_bytes(),
                  np.asarray(demo.actions, np.float64), np.asarray(demo.gripper, np.float64)]
    return content_key(*parts, library.names, length=12)


def _mappers(setup: TaskSetup, variant: str):
    """(mapper of the object, mapper of the anchor) for a variant."""
    if variant not in BASELINE_VARIANTS:
        return setup.plugged, setup.anchor_plugged
    if variant not in setup.mappers:
        anchor = (BaselineMapper(variant, setup.anchor_library, setup.anchor_plugged.record)
                  if setup.anchor_plugged is not None else None)
        setup.mappers[variant] = (BaselineMapper(variant, setup.library, setup.plugged.record),
                                  anchor)
    return setup.mappers[variant]


def episode_substitutions(setup: TaskSetup, demo_index: int, variant: str,
                          scales: Sequence[float]) -> list:
    """The Substitutions of one demo's episodes (test shapes outer, scales inner), with
    the variant's correspondence."""
    mapper, anchor_mapper = _mappers(setup, variant)
    anchor = None
    if setup.anchor_name is not None:
        anchor = AnchorSource(plugged=anchor_mapper, object_name=setup.anchor_name,
                              anchored_by=setup.object_name,
                              indices=tuple(setup.anchor_indices), scales=tuple(scales))
    return list(substitutions(setup.demos[demo_index], mapper, setup.object_name,
                              setup.test_indices, scales, anchor))


def replay_substitution(setup: TaskSetup, demo_index: int, sub, variant: str,
                        scene=None):
    """Replays one episode of a variant. scene: the full variant's Substitution of the
    same episode, which fixes the test objects and their scales (default: sub).
    Returns (ReplayResult, EpisodePlan or None for source)."""
    scene = scene or sub
    demo = setup.demos[demo_index]
    c2b = np.asarray(demo.camera.T_c2b, np.float64)
    name = setup.object_name
    obj = ReplayObject(setup.shapes[scene.shape_name], float(scene.scale_factor))
    start = c2b @ np.asarray(demo.objects[name].poses[0], np.float64)
    static = None
    if scene.anchor is not None:
        static = {setup.anchor_name: (
            ReplayObject(setup.shapes[scene.anchor.shape_name],
                         float(scene.anchor.scale_factor)),
            c2b @ np.asarray(demo.objects[setup.anchor_name].poses[0], np.float64))}
    plan = None
    if variant == "source":
        actions = np.asarray(demo.actions, np.float64)
    else:
        plan = plan_episode(demo, sub, GenerationConfig(nofwa=variant == "nofwa",
                                                         nogac=variant == "nogac"))
        actions = np.asarray(plan.actions, np.float64)
    result = replay(setup.task, setup.worlds[demo_index].layout, obj, start, actions,
                    np.asarray(demo.gripper, np.float64), static)
    return result, plan


def _summary(result) -> dict:
    details = {k: (float(v) if isinstance(v, (int, float, np.floating, np.integer))
                   and not isinstance(v, bool) else v)
               for k, v in (result.details or {}).items()
               if isinstance(v, (int, float, str, bool, np.floating, np.integer, type(None)))}
    return {"success": bool(result.success), "reason": result.reason, "details": details}


def run_variant(config: EvalConfig, setup: TaskSetup, variant: str,
                cache_root: Path | None = None, progress: bool = True,
                fidelity=None) -> list[dict]:
    """Every episode of a task for one variant, replayed. fidelity: a FidelityMeter
    that also measures each generated episode's observations (record["fidelity"]).
    Cached in the content cache (namespace tables/<replay key>) under
    <task>_<inputs key>_<variant>[_fidelity<every>]. Returns one record per episode."""
    if variant not in VARIANTS:
        raise ConfigError(f"variants: unknown '{variant}'; known: " + ", ".join(VARIANTS))
    if fidelity is not None and variant == "source":
        raise ConfigError("fidelity is measured on generated episodes, not on 'source'")
    suffix = f"_fidelity{fidelity.every}" if fidelity is not None else ""
    cache = ContentCache(cache_root, f"tables/{config.replay_key()}")
    return cache.json(f"{setup.task}_{setup.inputs_key}_{variant}{suffix}",
                      lambda: _replay_all(config, setup, variant, progress, fidelity))


def _replay_all(config: EvalConfig, setup: TaskSetup, variant: str, progress: bool,
                fidelity) -> list[dict]:
    records = []
    total = len(setup.demos) * len(setup.test_indices) * len(config.scales)
    bar = tqdm(total=total, desc=f"{setup.task} {variant}", disable=not progress,
               unit="episode")
    for d in range(len(setup.demos)):
        scenes = episode_substitutions(setup, d, "full", config.scales)
        subs = (episode_substitutions(setup, d, variant, config.scales)
                if variant in BASELINE_VARIANTS else scenes)
        for sub, scene in zip(subs, scenes):
            began = time.perf_counter()
            result, plan = replay_substitution(setup, d, sub, variant, scene)
            record = {"task": setup.task, "variant": variant, "demo": d,
                      "shape": scene.shape_name, "scale": scene.scale,
                      "anchor_shape": scene.anchor.shape_name if scene.anchor else None,
                      **_summary(result), "seconds_replay": time.perf_counter() - began}
            if fidelity is not None:
                record["fidelity"] = fidelity.measure(d, sub, plan)
            records.append(record)
            bar.set_postfix_str(f"success {sum(r['success'] for r in records)}/"
                                f"{len(records)}")
            bar.update()
    bar.close()
    return records
