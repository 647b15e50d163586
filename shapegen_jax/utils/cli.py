"""Entry-point plumbing shared by the experiment scripts."""

from __future__ import annotations

import sys
from typing import Callable

from absl import app

from shapegen_jax.errors import ShapeGenError
from shapegen_jax.utils.xla_cache import enable_compilation_cache


def run(main: Callable[[list[str]], None]) -> None:
    """absl's app.run, but a ShapeGenError ends the program with its one line on stderr
    and exit code 1, not a traceback: bad input is the user's to fix, not a crash.
    JAX's persistent compilation cache is on (utils/xla_cache.py)."""

    def guarded(argv):
        enable_compilation_cache()
        try:
            return main(argv)
        except ShapeGenError as error:
            print(f"{type(error).__name__}: {error}", file=sys.stderr)
            sys.exit(1)

    app.run(guarded)
