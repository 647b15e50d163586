"""Where generate.py finds its demo and library, and how it makes the built-in ones when
they are missing, so `python experiments/generate.py` works on a fresh machine."""

from __future__ import annotations

from pathlib import Path

from shapegen_jax.errors import MissingInputError


QUICK_LIBRARY_ROOT = Path("libraries/quick")
QUICK_DEMO_ROOT = Path("demos/quick")


def demo_dir(config, quick: bool = False, progress: bool = True) -> Path:
    """config.demo, or the built-in synthetic demo of config.task (made if missing)."""
    if config.demo:
        path = Path(config.demo)
        if not path.is_dir():
            raise MissingInputError(f"{path}: demo folder does not exist; record one, or make "
                                    "a synthetic one with python experiments/make_demo.py "
                                    f"--task {config.task}")
        return path
    root = QUICK_DEMO_ROOT if quick else Path("demos")
    path = root / f"{config.task}_0"
    if not (path / "meta.json").is_file():
        if progress:
            print(f"no demo at {path}: making it (python experiments/make_demo.py --task "
                  f"{config.task} --num_demos 1{' --quick' if quick else ''})")
        _make_demo(config.task, root, quick, config.seed)
    return path


def _make_demo(task: str, root: Path, quick: bool, seed: int) -> None:
    try:
        from shapegen_jax.demo.synthetic import make_demos
    except ImportError:
        raise MissingInputError(
            f"{root / (task + '_0')}: no built-in demo and the synthetic world cannot make "
            f"one here; run python experiments/make_demo.py --task {task}") from None
    make_demos(task=task, out=str(root), num_demos=1, seed=seed, quick=quick)


def library_dir(config, categories, quick: bool = False, progress: bool = True) -> Path:
    """config.library, or libraries/<category> (built if missing; a tiny one with quick)."""
    if config.library:
        path = Path(config.library)
        if not (path / "manifest.json").is_file() and not path.is_dir():
            raise MissingInputError(f"{path}: library does not exist; build it with python "
                                    "experiments/train_library.py --category "
                                    f"{categories[0] if categories else '<category>'} "
                                    f"--out {path}")
        return path
    if not categories:
        raise MissingInputError("the demo has no annotated object with functionals, so there "
                                "is no category to pick a library for; pass --library")
    category = categories[0]
    root = QUICK_LIBRARY_ROOT if quick else Path("libraries")
    path = root / category
    if not path.is_dir():
        from shapegen_jax.library.curation import QUICK, TrainLibraryConfig, run_train_library
        from shapegen_jax.utils.config_flags import replace_path

        if progress:
            print(f"no library at {path}: building it (python experiments/train_library.py "
                  f"--category {category}{' --quick' if quick else ''} --out {path})")
        # A quick library's metrics stay beside it: results/ holds full runs only.
        results = (root / f"{category}_metrics" if quick
                   else Path("results") / f"train_library_{category}")
        train = TrainLibraryConfig(category=category, out=str(path), out_dir=str(results))
        if quick:
            for dotted, value in QUICK.items():
                train = replace_path(train, dotted, value)
        run_train_library(train, progress=progress)
    return path
