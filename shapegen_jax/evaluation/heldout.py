"""The replay tables' test objects, and the evaluation libraries that hold them.

Test objects are procedural shapes with HELDOUT_SEEDS from TEST_FIRST_SEED on (the
correspondence benchmark takes its held-out sources from 10000; these start further
on, so the two never share a shape). They are never used for libraries, source demos
or tests. As in the paper's realism experiment, where the scanned test object
`mug_white` is "used as the model from a Shape Library", each test object is added to
the category's default library (plug-and-play: its SDF and one warp W_0j, all test
objects of a category fitted in one vmapped batch), and ShapeGen generates onto it.

A test object must be able to do the task at every test scale, or no trajectory
could succeed and the table would measure the object, not the method: a mug's handle
hole must let the rack peg through with room to spare, and a kettle needs a side
handle, as every source kettle has.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.generation.substitution import relative_scale_factor
from shapegen_jax.library import ShapeLibrary
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.procedural import ProceduralShape
from shapegen_jax.shapes.sources import matching_seeds
from shapegen_jax.utils.cache import ContentCache, content_key
from shapegen_jax.world import expert as E
from shapegen_jax.world import scene as W
from shapegen_jax.world.recording import DEFAULT_SEEDS

TEST_FIRST_SEED = 12000
WHERE = {"kettle": "handle_style=side"}
# The peg must pass the scaled handle hole with this much room beyond the expert's
# hang clearance (m): correspondence and alignment errors of a few millimetres are what
# the tables measure, an object whose hole the peg barely fits is not.
PEG_ROOM = 0.0015


def infeasible(task: str, shape: ProceduralShape, factors: Sequence[float]) -> str | None:
    """Why `shape` cannot do `task` at one of the uniform `factors`, or None."""
    if task in ("hang_mug", "hang_mug_hard"):
        need = W.Rack(position=np.zeros(2)).peg_radius + E.HANG_CLEARANCE + PEG_ROOM
        smallest = float(shape.metadata["handle_hole_radius"]) * min(factors)
        if smallest < need:
            return (f"handle hole radius {1e3 * smallest:.1f} mm at x{min(factors):.2f} "
                    f"< {1e3 * need:.1f} mm")
    if shape.category == "kettle" and shape.metadata["handle_style"] != "side":
        return "top handle"
    return None


def held_out_shapes(tasks: Sequence[str], source: ProceduralShape, count: int,
                scales: Sequence[float], first_seed: int = TEST_FIRST_SEED,
                max_scan: int = 200) -> list[ProceduralShape]:
    """The first `count` held-out shapes of the source's category from first_seed on
    that every task in `tasks` can do at every scale."""
    category = source.category
    if first_seed not in procedural.HELDOUT_SEEDS:
        raise ConfigError(f"test_first_seed: {first_seed} is outside HELDOUT_SEEDS "
                          f"({procedural.HELDOUT_SEEDS.start}-{procedural.HELDOUT_SEEDS.stop - 1})")
    out = []
    for seed in matching_seeds(category, max_scan, first_seed, WHERE.get(category, "")):
        shape = procedural.make_shape(category, seed)
        factors = [relative_scale_factor(shape.mesh, source.mesh, s) for s in scales]
        if not any(infeasible(task, shape, factors) for task in tasks):
            out.append(shape)
        if len(out) == count:
            return out
    raise ConfigError(f"only {len(out)} of {count} {category} test shapes from seed "
                      f"{first_seed} can do {list(tasks)} at scales {list(scales)}")


def task_test_shapes(task: str, count: int, scales: Sequence[float] = (1.0,),
                     first_seed: int = TEST_FIRST_SEED) -> list[ProceduralShape]:
    """held_out_shapes for a task's policy tests: shapes that every task of its category
    can do (so one test set serves the category), the source being the category's
    default demo shape."""
    category = E.TASK_CATEGORY[task]
    source = procedural.make_shape(category, DEFAULT_SEEDS[category])
    return held_out_shapes([t for t in E.TASKS if E.TASK_CATEGORY[t] == category], source,
                           count, scales, first_seed)


def evaluation_library(base_dir: str | Path, shapes: Sequence[ProceduralShape],
                       cache_root: str | Path | None = None, progress: bool = True):
    """The library at base_dir plus the test shapes (named test_<name>), built once and
    kept in the content cache (namespace eval_libraries) keyed by the base library's
    manifest and the test shapes. Returns (ShapeLibrary, its directory, the test shapes'
    indices)."""
    base_dir = Path(base_dir)
    names = [f"test_{s.name}" for s in shapes]
    category = shapes[0].category
    key = f"{category}_" + content_key((base_dir / "manifest.json").read_text(), names)

    def build(path: Path) -> None:
        library = ShapeLibrary.load(base_dir)
        if progress:
            print(f"adding {len(shapes)} test {category}s to {base_dir} -> {path.name}")
        library.add_shapes(list(shapes), names=names, progress=progress,
                           sample_cache=cache_root)
        library.save(path)

    path, _ = ContentCache(cache_root, "eval_libraries").folder(key, build)
    library = ShapeLibrary.load(path)
    return library, path, [library.index(n) for n in names]
