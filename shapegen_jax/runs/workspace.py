"""Where a run's inputs and outputs live, and how --quick shrinks it: one mechanism for
every experiment.

Every entry script has `--workdir` (default: the current folder) and `--quick`. Under the
workdir:

    libraries/<category>          default Shape Libraries (libraries/quick/ with --quick)
    demos/<task>_<i>              default source demos (demos/quick/ with --quick)
    cache/                        content-hash caches (SDF samples, plugs, eval libraries,
                                  replay verdicts) and XLA's compilation cache
    results/<experiment>/         metrics.json, config.json, figures (results/quick/ with
                                  --quick: results/ holds full runs only)
    generated/<demo>.zarr         generated datasets

--quick also replaces every config value that was not given explicitly by the run
module's QUICK overrides (dotted field paths), so a quick run finishes in about a minute.
A path given explicitly (--out, --out_dir, --library, ...) is used as given.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

from absl import flags

from shapegen_jax.utils.config_flags import (define_flags, from_flags, replace_path, save_json,
                                             to_dict)


@dataclasses.dataclass(frozen=True)
class Workspace:
    """The folder tree of a run (module docstring) and whether it is a --quick run."""

    root: str = "."  # the workdir: libraries, demos, cache, results and generated go under it.
    quick: bool = False  # tiny settings, and tiny inputs kept apart from the full ones.

    def _quick_part(self) -> tuple[str, ...]:
        return ("quick",) if self.quick else ()

    def libraries(self) -> Path:
        return Path(self.root, "libraries", *self._quick_part())

    def library(self, category: str) -> Path:
        """The default library of a category (built by the runs when missing)."""
        return self.libraries() / category

    def demos(self) -> Path:
        return Path(self.root, "demos", *self._quick_part())

    def demo(self, task: str, index: int = 0) -> Path:
        """The built-in synthetic demo <task>_<index> (recorded by the runs when missing)."""
        return self.demos() / f"{task}_{index}"

    def cache(self, *parts: str) -> Path:
        """<workdir>/cache/<parts>: caches are keyed by content, so quick and full runs
        share one tree."""
        return Path(self.root, "cache", *parts)

    def results(self, name: str) -> Path:
        return Path(self.root, "results", *self._quick_part(), name)

    def generated(self, name: str) -> Path:
        return Path(self.root, "generated", *self._quick_part(), f"{name}.zarr")


def quick_config(config, overrides: Mapping[str, Any], given: frozenset[str] = frozenset()):
    """config with every dotted field in `overrides` replaced, except those in `given`
    (the flags a user passed explicitly, which win)."""
    for dotted, value in overrides.items():
        if dotted not in given:
            config = replace_path(config, dotted, value)
    return config


def define_run_flags(cls, flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """An entry script's flags: every field of its config, plus --workdir and --quick."""
    define_flags(cls, flag_values=flag_values)
    flags.DEFINE_string("workdir", ".", "folder under which libraries, demos, cache, "
                        "results and generated data go", flag_values=flag_values)
    flags.DEFINE_boolean("quick", False, "tiny settings and tiny inputs that finish in about "
                         "a minute (used by the tests); flags given explicitly still win",
                         flag_values=flag_values)


def run_from_flags(cls, quick: Mapping[str, Any],
                   flag_values: flags.FlagValues = flags.FLAGS) -> tuple[Any, Workspace]:
    """(the run's config, its Workspace) from the flags of `define_run_flags`. The
    workdir is made absolute: the runs record the paths of what they made (a policy's
    zarrs, a zarr's output path) and reuse it only when the record matches, so
    `--workdir .` and the same folder spelt absolute must give the same paths."""
    workspace = Workspace(root=str(Path(flag_values["workdir"].value).resolve()),
                          quick=flag_values["quick"].value)
    config = from_flags(cls, flag_values)
    if workspace.quick:
        given = frozenset(d for d in quick if flag_values[d.replace(".", "_")].present)
        config = quick_config(config, quick, given)
    return config, workspace


def save_config(config, workspace: Workspace, out_dir: Path) -> None:
    """config.json beside the results: every config field, and the workspace."""
    save_json({**to_dict(config), "workspace": dataclasses.asdict(workspace)},
              Path(out_dir) / "config.json")
