"""The one place that builds a missing input: a run asks here for its demo folders and
libraries, and gets the path of one that exists.

A path the user gave must exist (MissingInputError says how to make it). The defaults,
the built-in synthetic demos and the default libraries under the workspace, are made
when missing, with the workspace's settings (tiny ones with --quick), so that
`python experiments/generate.py` works on a fresh machine.
"""

from __future__ import annotations

from pathlib import Path

from shapegen_jax.errors import MissingInputError
from shapegen_jax.runs import make_demo, train_library
from shapegen_jax.runs.workspace import Workspace, quick_config


def demo_folder(workspace: Workspace, task: str, given: str = "", seed: int = 0,
                progress: bool = True) -> Path:
    """`given`, or the built-in synthetic demo <task>_0 of the workspace (recorded if
    missing)."""
    if given:
        path = Path(given)
        if not path.is_dir():
            raise MissingInputError(f"{path}: demo folder does not exist; record one, or make "
                                    "a synthetic one with python experiments/make_demo.py "
                                    f"--task {task}")
        return path
    return source_demos(workspace, task, 1, seed, progress)[0]


def source_demos(workspace: Workspace, task: str, num_demos: int, seed: int = 0,
                 progress: bool = True) -> list[Path]:
    """The workspace's built-in demos <task>_0 .. _{num_demos-1}; all of them are recorded
    (demo i with seed + i) if any is missing."""
    paths = [workspace.demo(task, i) for i in range(num_demos)]
    if not all((p / "meta.json").is_file() and (p / "world.json").is_file() for p in paths):
        if progress:
            print(f"no {task} demos at {workspace.demos()}: recording {num_demos} (python "
                  f"experiments/make_demo.py --task {task} --num_demos {num_demos}"
                  f"{' --quick' if workspace.quick else ''})")
        make_demo.make_demos(task, workspace, num_demos=num_demos, seed=seed,
                             progress=progress)
    return paths


def library_folder(workspace: Workspace, category: str, given: str = "",
                   progress: bool = True) -> Path:
    """`given`, or the workspace's default library of `category` (built if missing with
    train_library's defaults, or its --quick settings)."""
    if given:
        path = Path(given)
        if not path.is_dir():  # a folder without a manifest: ShapeLibrary.load says why
            raise MissingInputError(f"{path}: library does not exist; build it with python "
                                    f"experiments/train_library.py --category {category or '<category>'} "
                                    f"--out {path}")
        return path
    path = workspace.library(category)
    if not (path / "manifest.json").is_file():
        if progress:
            print(f"no library at {path}: building it (python experiments/train_library.py "
                  f"--category {category}{' --quick' if workspace.quick else ''})")
        config = train_library.TrainLibraryConfig(category=category)
        if workspace.quick:
            config = quick_config(config, train_library.QUICK)
        train_library.run(config, workspace, progress=progress)
    return path


def categories_to_substitute(demo) -> list[str]:
    """The categories of a demo's annotated objects with functionals, the gripped
    object's first: its library is the default one (anchor objects, pour_water's static
    mug, come from their own)."""
    annotated = [o for o in demo.annotation.objects.values() if o.functionals]
    if not annotated:
        raise MissingInputError(f"{demo.root}: the demo has no annotated object with "
                                "functionals, so there is no category to pick a library "
                                "for; pass --library")
    return list(dict.fromkeys(o.category for o in sorted(
        annotated, key=lambda o: (not o.gripped, o.name))))
