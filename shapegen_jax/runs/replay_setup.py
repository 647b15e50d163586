"""What both replay tables compose before they replay: per task, the source demos (recorded
if missing), the default libraries (built if missing), the eval libraries with the
held-out test shapes (evaluation/heldout.py, cached) and the plugged source objects."""

from __future__ import annotations

import functools
from typing import Iterator

from shapegen_jax.evaluation import episodes as ep
from shapegen_jax.evaluation.heldout import evaluation_library, held_out_shapes
from shapegen_jax.runs import inputs
from shapegen_jax.runs.workspace import Workspace
from shapegen_jax.shapes import procedural
from shapegen_jax.world import expert as E
from shapegen_jax.world.recording import DEFAULT_SEEDS

# --quick for both tables: one tiny demo of one mug and one kettle task (pour_water: both
# libraries and the substituted anchor), one test shape, one scale.
QUICK = {
    "eval.tasks": ("hang_mug", "pour_water"),
    "eval.num_demos": 1,
    "eval.num_test_shapes": 1,
    "eval.scales": (1.0,),
}


def task_setups(config: ep.EvalConfig, workspace: Workspace,
                progress: bool = True) -> Iterator[ep.TaskSetup]:
    """One TaskSetup per task of config.tasks, in order; a category's eval library is
    built (or read from the cache) once and shared by its tasks."""

    @functools.cache
    def eval_library(category: str) -> ep.EvalLibrary:
        # The test set of a category does not depend on which tasks run: it is the first
        # num_test_shapes held-out shapes that every task of the category can do at every
        # scale, judged against the category's default source shape, so pour_water's test
        # mugs are the hang tasks' test mugs.
        tasks = [t for t in E.TASKS if E.TASK_CATEGORY[t] == category]
        source = procedural.make_shape(category, DEFAULT_SEEDS[category])
        shapes = held_out_shapes(tasks, source, config.num_test_shapes, config.scales,
                                 config.test_first_seed)
        library, folder, indices = evaluation_library(
            inputs.library_folder(workspace, category, progress=progress), shapes,
            workspace.cache(), progress)
        return (library, indices, {library.names[i]: s for i, s in zip(indices, shapes)},
                folder)

    for task in config.tasks:
        paths = inputs.source_demos(workspace, task, config.num_demos, config.seed, progress)
        yield ep.prepare_task(task, paths, eval_library, workspace.cache(), progress)
