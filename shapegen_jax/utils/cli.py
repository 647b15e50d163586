"""Entry-point plumbing shared by the experiment scripts."""

from __future__ import annotations

import os
from pathlib import Path
import sys
import traceback
from typing import Callable

from absl import app, flags

from shapegen_jax.errors import DistributedError, ShapeGenError
from shapegen_jax.utils import distributed
from shapegen_jax.utils.config_flags import define_flags, from_flags
from shapegen_jax.utils.xla_cache import enable_compilation_cache


def run(main: Callable[[list[str]], None], multi_process: bool = False) -> None:
    """absl's app.run, but a ShapeGenError ends the program with its one line on stderr
    and exit code 1, not a traceback: bad input is the user's to fix, not a crash.

    Every script also takes the process flags of utils/distributed.ProcessConfig
    (--coordinator, --num_processes, --process_id, --cpu_devices, ...): the process group
    is set up before anything else touches JAX, and left when main returns. In a
    multi-process run a failing process tells the others why before it exits, so they
    stop naming it instead of waiting on it. A script whose work is not split over
    processes (multi_process False) refuses to run as several, rather than run N times
    into the same outputs. JAX's persistent compilation cache is on
    (utils/xla_cache.py)."""
    if "cluster" not in flags.FLAGS:
        define_flags(distributed.ProcessConfig)

    def guarded(argv):
        try:
            config = from_flags(distributed.ProcessConfig)
            if not multi_process and distributed.several(config):
                raise DistributedError(
                    f"{Path(sys.argv[0]).name} runs as one process; of the experiment "
                    "scripts, train_library.py and generate.py split their work over "
                    "several")
            process_group = distributed.setup(config)
        except ShapeGenError as error:
            print(f"{type(error).__name__}: {error}", file=sys.stderr)
            sys.exit(1)
        enable_compilation_cache()
        try:
            result = main(argv)
        except ShapeGenError as error:
            message = f"{type(error).__name__}: {error}"
            print(message, file=sys.stderr)
            _leave_failed(process_group, message, 1)
        except Exception as error:
            traceback.print_exc()
            _leave_failed(process_group, f"{type(error).__name__}: {error}", 1)
        distributed.shutdown()
        return result

    app.run(guarded)


def _leave_failed(process_group: distributed.ProcessGroup, message: str, code: int) -> None:
    """Exits with `code`. In a multi-process run the others are told `message` first, and
    the exit skips JAX's exit-time shutdown, a barrier the others will never reach."""
    if not process_group.multi:
        sys.exit(code)
    distributed.report_failure(message)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
