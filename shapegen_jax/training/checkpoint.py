"""Orbax checkpoints of stacked training state, with resume.

A training run writes `{params, opt_state}` pytrees under one directory, every N steps,
together with a fingerprint of everything that determines the run (config, data, keys).
Restarting with the same fingerprint continues from the latest step; a different
fingerprint is refused, because silently mixing two runs would give a wrong result.
`loop.train` drives it; `loop.Schedule.chunk_end` keeps chunks from crossing a save.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from shapegen_jax.errors import CheckpointError

_FINGERPRINT_FILE = "fingerprint.json"


def process_options(local: bool = True) -> ocp.options.MultiprocessingOptions:
    """Which processes an orbax call involves. local: this process alone (a library file,
    a fit on this process's own devices), so a multi-process run does not wait on peers
    that are doing something else; else every process of the run (a fit over a global
    mesh: each must save and restore, and process 0 writes what is shared)."""
    if not local or jax.process_count() == 1:
        return ocp.options.MultiprocessingOptions()
    me = jax.process_index()
    return ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me},
                                              barrier_sync_key_prefix=f"process{me}")


def local_checkpointer() -> ocp.StandardCheckpointer:
    """A StandardCheckpointer that involves this process alone (`process_options`)."""
    return ocp.StandardCheckpointer(multiprocessing_options=process_options(local=True))


def fingerprint(*parts: Any) -> str:
    """A short hash of JSON-able parts and numpy arrays (by their bytes)."""
    digest = hashlib.sha256()
    for part in parts:
        if isinstance(part, (np.ndarray, jax.Array)):
            array = np.asarray(part)
            digest.update(str((array.shape, array.dtype)).encode())
            digest.update(np.ascontiguousarray(array).tobytes())
        else:
            digest.update(json.dumps(part, sort_keys=True, default=str).encode())
    return digest.hexdigest()[:16]


class TrainingCheckpointer:
    """Saves and restores a training state pytree every `every` steps.

    Usage:
        ckpt = TrainingCheckpointer(directory, run_fingerprint, every=500)
        start, state = ckpt.restore_or(state)     # (0, state) on a fresh run
        ... ckpt.maybe_save(step, state) ...
        ckpt.close()
    """

    def __init__(self, directory: Path | str | None, run_fingerprint: str, every: int,
                 max_to_keep: int = 2, local: bool = True):
        """local: the run is this process's alone; else every process of a multi-process
        run constructs one, with equal arguments, and calls save and restore
        (`process_options`)."""
        self.directory = Path(directory).resolve() if directory else None
        self.every = every
        self._manager = None
        if self.directory is None or every <= 0:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        stamp = self.directory / _FINGERPRINT_FILE
        if stamp.exists():
            try:
                found = json.loads(stamp.read_text())["fingerprint"]
            except (json.JSONDecodeError, KeyError) as error:
                raise CheckpointError(f"{stamp}: unreadable fingerprint ({error})") from None
            if found != run_fingerprint:
                raise CheckpointError(
                    f"{self.directory}: holds a checkpoint of a different run (fingerprint "
                    f"{found}, this run {run_fingerprint}); delete it or pick another directory")
        elif local or jax.process_index() == 0:
            scratch = stamp.with_suffix(f".tmp{jax.process_index()}")
            scratch.write_text(json.dumps({"fingerprint": run_fingerprint}) + "\n")
            scratch.replace(stamp)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, enable_async_checkpointing=False,
            multiprocessing_options=process_options(local))
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    @property
    def enabled(self) -> bool:
        """Whether this run writes checkpoints (a directory was given and every > 0)."""
        return self._manager is not None

    def restore_or(self, state: Any) -> tuple[int, Any]:
        """The latest saved (step, state), or (0, state) if nothing was saved. state: a
        pytree of numpy arrays (host-side, like what is saved), the restore's target."""
        if self._manager is None:
            return 0, state
        step = self._manager.latest_step()
        if step is None:
            return 0, state
        try:
            restored = self._manager.restore(step, args=ocp.args.StandardRestore(state))
        except Exception as error:  # orbax raises many types; name the directory instead.
            raise CheckpointError(f"{self.directory}: checkpoint at step {step} is corrupt "
                                  f"({type(error).__name__}: {str(error)[:200]})") from None
        return int(step), restored

    def maybe_save(self, step: int, state: Any, force: bool = False) -> None:
        """Saves `state` as step `step` when it is a multiple of `every` (or forced)."""
        if self._manager is None:
            return
        if force or step % self.every == 0:
            if self._manager.latest_step() == step:
                return
            self._manager.save(step, args=ocp.args.StandardSave(state), force=True)
            self._manager.wait_until_finished()

    def close(self) -> None:
        if self._manager is not None:
            self._manager.close()
