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
import hashlib
import json
import time
import types
from pathlib import Path
from typing import Sequence

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.utils.config_flags import to_dict

# The code that decides a replay's verdict (relative to the package). The replay cache
# is keyed by its text too, so a changed predicate reruns the tables instead of
# reprinting stale verdicts.
REPLAY_CODE = ("evaluation/predicates.py", "evaluation/replay.py", "evaluation/episodes.py",
               "evaluation/fidelity.py", "generation/pipeline.py", "generation/alignment.py",
               "generation/gripper.py", "generation/observation.py",
               "correspondence/baselines.py")
VARIANTS = ("full", "nofwa", "nogac", "source", "uniform_scaling", "cpd", "fpfh_nn")
BASELINE_VARIANTS = ("uniform_scaling", "cpd", "fpfh_nn")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What the replay tables run on (shared by table_realism and table_ablation)."""

    tasks: tuple[str, ...] = ("hang_mug", "hang_mug_hard", "serve_kettle", "pour_water")
    num_demos: int = 5  # source demos per task: <demo_dir>/<task>_0 .. (made if missing).
    num_test_shapes: int = 5  # held-out test shapes per category.
    scales: tuple[float, ...] = (0.8, 1.0, 1.2)  # bbox diagonals relative to S_a's.
    test_first_seed: int = 12000  # test shapes: HELDOUT_SEEDS from here on.
    demo_dir: str = "demos"  # where the source demos are (or are made).
    library_dir: str = "libraries"  # default libraries <library_dir>/<category> (built if missing).
    cache_dir: str = "cache"  # eval libraries, plugs and replay results, keyed by config.
    quick_inputs: bool = False  # tiny demos and libraries (tests): demos/quick, libraries/quick.
    seed: int = 0  # demo i is made with seed + i.

    def key(self) -> str:
        """Hash of the config (the eval libraries and plugs are keyed by their inputs)."""
        return hashlib.sha1(json.dumps(to_dict(self), sort_keys=True).encode()).hexdigest()[:16]

    def replay_key(self) -> str:
        """Hash of the config and of REPLAY_CODE: what a cached replay verdict depends on."""
        package = Path(__file__).resolve().parents[1]
        digest = hashlib.sha1(self.key().encode())
        for name in REPLAY_CODE:
            digest.update((package / name).read_bytes())
        return digest.hexdigest()[:16]


@dataclasses.dataclass
class TaskSetup:
    """Everything one task's episodes need, built once.

    Attributes:
      task: task name; demos: the loaded source demos; worlds: their World objects.
      object_name / anchor_name: the substituted object and pour_water's static mug (or
        None).
      library / anchor_library: eval libraries (default library + test shapes).
      test_indices / anchor_indices: the test shapes' library indices.
      shapes: library shape name -> ProceduralShape, for the test shapes.
      plugged / anchor_plugged: S_a (and the static mug) plugged into their library.
    """

    task: str
    demos: list
    worlds: list
    object_name: str
    anchor_name: str | None
    library: object
    test_indices: list[int]
    shapes: dict
    plugged: object
    anchor_library: object = None
    anchor_indices: list[int] = dataclasses.field(default_factory=list)
    anchor_plugged: object = None
    mappers: dict = dataclasses.field(default_factory=dict)
    inputs_key: str = ""  # hash of the demos' world.json and actions and the libraries' shapes


class BaselineMapper:
    """Stands in for PluggedShape (library, record, map_points) with a correspondence
    baseline, so generation code runs unchanged. Results are memoised per (shape,
    points): the demos of a task share their keypoints, and CPD is slow."""

    def __init__(self, method: str, library, record_a):
        from shapegen_jax.correspondence import baselines

        if method not in baselines.BASELINES:
            raise ConfigError(f"unknown correspondence baseline '{method}'; known: "
                              + ", ".join(baselines.BASELINES))
        self.method = method
        self.library = library
        self.record = record_a
        self._prepared_a = baselines.prepare(record_a)
        self._memo: dict = {}

    def _map_one(self, points: np.ndarray, j: int) -> np.ndarray:
        from shapegen_jax.correspondence import baselines

        shape_b = baselines.prepare(self.library.records[j])
        if self.method == "uniform_scaling":
            return baselines.uniform_scaling(points, self._prepared_a, shape_b,
                                             refine_b=baselines.library_refiner(self.library, j))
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


def source_demos(config: EvalConfig, task: str, progress: bool = True) -> list[Path]:
    """<demo_dir>/<task>_0 .. _{num_demos-1} (demos/quick with quick_inputs), made (all
    of them) if any is missing."""
    from shapegen_jax.demo.synthetic import make_demos
    from shapegen_jax.generation import builtin

    root = builtin.QUICK_DEMO_ROOT if config.quick_inputs else Path(config.demo_dir)
    paths = [root / f"{task}_{i}" for i in range(config.num_demos)]
    if not all((p / "meta.json").is_file() and (p / "world.json").is_file() for p in paths):
        if progress:
            print(f"making {config.num_demos} {task} demos in {root}")
        make_demos(task=task, out=str(root), num_demos=config.num_demos, seed=config.seed,
                   quick=config.quick_inputs, progress=progress)
    return paths


def default_library(config: EvalConfig, category: str, progress: bool = True) -> Path:
    """<library_dir>/<category>: the default one (libraries/, or libraries/quick with
    quick_inputs) is built if missing, as generate.py does; another must exist."""
    from shapegen_jax.generation import builtin

    default = config.quick_inputs or Path(config.library_dir) == Path("libraries")
    choice = types.SimpleNamespace(
        library="" if default else str(Path(config.library_dir) / category))
    return builtin.library_dir(choice, [category], quick=config.quick_inputs,
                               progress=progress)


_LIBRARIES: dict = {}


def _eval_library(config: EvalConfig, category: str, progress: bool):
    """(library, test indices, name -> ProceduralShape), one per category and run.

    The test set of a category does not depend on which tasks run: it is the first
    num_test_shapes held-out shapes that every task of the category (expert
    TASK_CATEGORY) can do at every scale, judged against the category's default source
    shape, so pour_water's test mugs are the hang tasks' test mugs."""
    from shapegen_jax.demo.synthetic import expert as E
    from shapegen_jax.demo.synthetic.make import DEFAULT_SEEDS
    from shapegen_jax.evaluation.heldout import evaluation_library, held_out_shapes
    from shapegen_jax.shapes import procedural

    key = (config.key(), category)
    if key not in _LIBRARIES:
        tasks = [t for t in E.TASKS if E.TASK_CATEGORY[t] == category]
        source = procedural.make_shape(category, DEFAULT_SEEDS[category])
        shapes = held_out_shapes(tasks, source, config.num_test_shapes, config.scales,
                                 config.test_first_seed)
        library, _, indices = evaluation_library(
            default_library(config, category, progress), shapes,
            Path(config.cache_dir) / "eval_libraries", progress)
        named = {library.names[i]: s for i, s in zip(indices, shapes)}
        _LIBRARIES[key] = (library, indices, named)
    return _LIBRARIES[key]


def prepare_task(config: EvalConfig, task: str, progress: bool = True) -> TaskSetup:
    """Demos, eval libraries with the test shapes, and the plugged source objects."""
    from shapegen_jax.demo import load_demo
    from shapegen_jax.demo.synthetic import expert as E
    from shapegen_jax.demo.synthetic.make import load_world
    from shapegen_jax.generation.pipeline import anchor_objects

    if task not in E.TASKS:
        raise ConfigError(f"tasks: unknown '{task}'; known: " + ", ".join(E.TASKS))
    paths = source_demos(config, task, progress)
    demos = [load_demo(p) for p in paths]
    worlds = [load_world(p) for p in paths]
    name = worlds[0][1]["gripped"]
    category = E.TASK_CATEGORY[task]
    library, indices, shapes = _eval_library(config, category, progress)
    plug_cache = Path(config.cache_dir) / "plugs"
    plugged = library.plug(demos[0].objects[name].mesh, name=f"{name}_scan",
                           progress=progress, cache_dir=plug_cache)
    setup = TaskSetup(task=task, demos=demos, worlds=[w for w, _ in worlds], object_name=name,
                      anchor_name=None, library=library, test_indices=indices,
                      shapes=dict(shapes), plugged=plugged,
                      inputs_key=_inputs_key(paths, demos, library))
    anchors = anchor_objects(demos[0], name)
    if anchors:
        anchor = anchors[0]
        anchor_category = demos[0].annotation.objects[anchor].category
        a_library, a_indices, a_shapes = _eval_library(config, anchor_category, progress)
        setup.anchor_name = anchor
        setup.anchor_library, setup.anchor_indices = a_library, a_indices
        setup.shapes.update(a_shapes)
        setup.anchor_plugged = a_library.plug(demos[0].objects[anchor].mesh,
                                              name=f"{anchor}_scan", progress=progress,
                                              cache_dir=plug_cache)
    return setup


def _inputs_key(paths, demos, library) -> str:
    """What a task's verdicts depend on beyond config and code: the demos (world.json,
    actions, gripper widths) and the library's shapes, so remade demos or a rebuilt
    library are not answered from the replay cache."""
    digest = hashlib.sha1()
    for path, demo in zip(paths, demos):
        digest.update((Path(path) / "world.json").read_bytes())
        digest.update(np.ascontiguousarray(demo.actions, np.float64).tobytes())
        digest.update(np.ascontiguousarray(demo.gripper, np.float64).tobytes())
    digest.update(json.dumps(library.names).encode())
    return digest.hexdigest()[:12]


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
    from shapegen_jax.generation.pipeline import AnchorSource, substitutions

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
    from shapegen_jax.evaluation.replay import ReplayObject, replay
    from shapegen_jax.generation.pipeline import plan_episode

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
        plan = plan_episode(demo, sub, nofwa=variant == "nofwa", nogac=variant == "nogac")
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


def run_variant(config: EvalConfig, setup: TaskSetup, variant: str, progress: bool = True,
                fidelity=None) -> list[dict]:
    """Every episode of a task for one variant, replayed. fidelity: a FidelityMeter
    that also measures each generated episode's observations (record["fidelity"]).
    Cached under <cache_dir>/tables/<replay key>/<task>_<inputs key>/
    <variant>[_fidelity<every>].json.
    Returns one record per episode."""
    from tqdm import tqdm

    if variant not in VARIANTS:
        raise ConfigError(f"variants: unknown '{variant}'; known: " + ", ".join(VARIANTS))
    if fidelity is not None and variant == "source":
        raise ConfigError("fidelity is measured on generated episodes, not on 'source'")
    suffix = f"_fidelity{fidelity.every}" if fidelity is not None else ""
    path = (Path(config.cache_dir) / "tables" / config.replay_key()
            / f"{setup.task}_{setup.inputs_key}" / f"{variant}{suffix}.json")
    if path.is_file():
        return json.loads(path.read_text())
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
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(records, indent=1))
    return records


def tally(records: Sequence[dict]) -> dict:
    """{success, total} of records."""
    return {"success": int(sum(r["success"] for r in records)), "total": len(records)}


def failure_reasons(records: Sequence[dict]) -> dict:
    """reason -> count over the failed records."""
    out: dict = {}
    for r in records:
        if not r["success"]:
            out[r["reason"]] = out.get(r["reason"], 0) + 1
    return dict(sorted(out.items()))
