"""One process group for every entry script: `jax.distributed`, set up from flags, the
environment or the cluster, with a watchdog that names a lost peer.

    python experiments/train_library.py --category mug \
        --coordinator 10.0.0.1:61234 --num_processes 2 --process_id 0     # on host A
    ... --process_id 1                                                    # on host B
    bash launch/local.sh 2 python experiments/generate.py ...             # one machine
    srun python experiments/train_library.py ...                          # SLURM: auto

Where the layout comes from, first match wins:
  1. flags --coordinator, --num_processes, --process_id;
  2. the environment: SHAPEGEN_COORDINATOR, SHAPEGEN_NUM_PROCESSES, SHAPEGEN_PROCESS_ID
     (what launch/local.sh sets);
  3. cluster auto-detection by `jax.distributed.initialize()` (SLURM, Open MPI, Cloud
     TPU, Kubernetes) when --cluster auto and such a job with more than one task is found.
Otherwise the run is a single process and nothing is initialised.

JAX's runtime blocks a process whose peer died in a collective until its own heartbeat
timeout, then aborts it with SIGABRT, which Python cannot catch. So every process also
beats on the coordinator's key-value store once a second, and a watchdog thread ends the
process (exit code PEER_LOST_EXIT) with one line naming the peer that stopped beating,
or the peer that failed and why (`report_failure`), well before that abort.

Work is split over processes with `partition` (round-robin over a fixed order), so which
process does a unit never changes what the unit computes.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import sys
import threading
import time
from typing import Sequence, TypeVar

import jax

from shapegen_jax.errors import DistributedError

ENV_COORDINATOR = "SHAPEGEN_COORDINATOR"
ENV_NUM_PROCESSES = "SHAPEGEN_NUM_PROCESSES"
ENV_PROCESS_ID = "SHAPEGEN_PROCESS_ID"
PEER_LOST_EXIT = 75  # the exit code of a process stopped by its watchdog (EX_TEMPFAIL).
_KEY = "shapegen"  # key-value store prefix of the heartbeats and failure reports.
_T = TypeVar("_T")


@dataclasses.dataclass(frozen=True)
class ProcessConfig:
    """How this process joins a multi-process run (flags of every entry script)."""

    coordinator: str = ""  # host:port of process 0's coordinator; "": $SHAPEGEN_COORDINATOR or the cluster's.
    num_processes: int = 0  # processes in the run; 0: $SHAPEGEN_NUM_PROCESSES, the cluster's, or 1.
    process_id: int = -1  # this process's index; -1: $SHAPEGEN_PROCESS_ID or the cluster's.
    cluster: str = "auto"  # auto: detect SLURM / Open MPI / TPU / Kubernetes jobs; none: never.
    cpu_devices: int = 0  # CPU devices this process exposes (jax_num_cpu_devices); 0: JAX's default.
    peer_timeout: float = 30.0  # seconds without a peer's heartbeat before this process gives up on it.
    init_timeout: int = 120  # seconds to wait for every process to join.


@dataclasses.dataclass(frozen=True)
class ProcessGroup:
    """This process's place in the run. A single process is ProcessGroup(0, 1)."""

    process_id: int = 0
    num_processes: int = 1
    coordinator: str = ""

    @property
    def is_primary(self) -> bool:
        """Process 0 writes what exists once (merged datasets, run metrics)."""
        return self.process_id == 0

    @property
    def multi(self) -> bool:
        return self.num_processes > 1


_GROUP = ProcessGroup()
_WATCHDOG: "_Watchdog | None" = None


def group() -> ProcessGroup:
    """The process group set up by `setup` (a single process when it was not called)."""
    return _GROUP


def _env_int(name: str) -> int | None:
    value = os.environ.get(name, "")
    if not value:
        return None
    try:
        return int(value)
    except ValueError:
        raise DistributedError(f"${name}: '{value}' is not an integer") from None


def _cluster_job() -> bool:
    """Whether a cluster job of more than one task launched this process, where
    jax.distributed.initialize() finds its layout by itself."""
    for variable in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        value = os.environ.get(variable, "")
        if value.isdigit() and int(value) > 1 and (variable != "SLURM_NTASKS"
                                                    or "SLURM_STEP_NODELIST" in os.environ):
            return True
    return "TPU_WORKER_HOSTNAMES" in os.environ or "JOBSET_NAME" in os.environ


def resolve(config: ProcessConfig) -> tuple[str, int, int] | None:
    """(coordinator, num_processes, process_id) from flags, then the environment; None
    when neither names more than one process. Contradictions raise DistributedError."""
    coordinator = config.coordinator or os.environ.get(ENV_COORDINATOR, "")
    num = config.num_processes or _env_int(ENV_NUM_PROCESSES) or 0
    pid = config.process_id if config.process_id >= 0 else _env_int(ENV_PROCESS_ID)
    if num == 1 or (num == 0 and not coordinator):
        if pid not in (None, 0):
            raise DistributedError(f"--process_id {pid} given for a single-process run; "
                                   "pass --num_processes and --coordinator too")
        return None
    if num < 1:
        raise DistributedError(f"--coordinator {coordinator} given, but --num_processes is "
                               f"{num}; a multi-process run needs at least 2")
    if pid is None:
        raise DistributedError(f"--num_processes {num}: --process_id (or ${ENV_PROCESS_ID}) "
                               "is missing")
    if not 0 <= pid < num:
        raise DistributedError(f"--process_id {pid} is out of range 0..{num - 1}")
    if not coordinator:
        raise DistributedError(f"--num_processes {num}: --coordinator host:port (or "
                               f"${ENV_COORDINATOR}) is missing")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise DistributedError(f"--coordinator '{coordinator}': expected host:port")
    return coordinator, num, pid


def several(config: ProcessConfig) -> bool:
    """Whether `config` (or the environment, or the cluster) asks for several processes."""
    return resolve(config) is not None or (config.cluster == "auto" and _cluster_job())


def setup(config: ProcessConfig = ProcessConfig()) -> ProcessGroup:
    """Joins the run described by `config` (module docstring). Must come before any JAX
    computation. Returns the group, also kept for `group()`."""
    global _GROUP, _WATCHDOG
    if config.cpu_devices > 0:
        jax.config.update("jax_num_cpu_devices", config.cpu_devices)
    layout = resolve(config)
    options = {"initialization_timeout": config.init_timeout,
               # JAX's own abort comes after the watchdog has had its chance to explain.
               "heartbeat_timeout_seconds": int(3 * config.peer_timeout + 10)}
    try:
        if layout is not None:
            coordinator, num, pid = layout
            jax.distributed.initialize(coordinator_address=coordinator, num_processes=num,
                                       process_id=pid, **options)
        elif config.cluster == "auto" and _cluster_job():
            jax.distributed.initialize(**options)
        else:
            return _GROUP
    except RuntimeError as error:  # e.g. the port is taken, or a peer never came
        raise DistributedError(f"jax.distributed.initialize failed ({str(error)[:300]})") \
            from None
    _GROUP = ProcessGroup(jax.process_index(), jax.process_count(),
                          layout[0] if layout else os.environ.get("JAX_COORDINATOR_ADDRESS", ""))
    _WATCHDOG = _Watchdog(_GROUP, config.peer_timeout)
    log(f"joined {_GROUP.num_processes} processes on {socket.gethostname()} (pid "
        f"{os.getpid()}): local devices {[d.id for d in jax.local_devices()]}, "
        f"{jax.device_count()} in all")
    return _GROUP


def log(message: str) -> None:
    """One line on stderr, prefixed with the process index in multi-process runs."""
    prefix = f"[process {_GROUP.process_id}/{_GROUP.num_processes}] " if _GROUP.multi else ""
    print(prefix + message, file=sys.stderr, flush=True)


def partition(units: Sequence[_T], process_id: int | None = None,
              num_processes: int | None = None) -> list[_T]:
    """This process's share of `units`: every num_processes-th, from its index
    (round-robin, so neighbouring units, often of similar cost, are spread out)."""
    pid = _GROUP.process_id if process_id is None else process_id
    num = _GROUP.num_processes if num_processes is None else num_processes
    return list(units[pid::num])


def barrier(name: str, timeout_s: float = 3600.0) -> None:
    """Waits until every process reaches the barrier `name` (no-op for one process)."""
    if not _GROUP.multi:
        return
    client = _client()
    try:
        client.wait_at_barrier(f"{_KEY}/{name}", int(timeout_s * 1000))
    except Exception as error:  # jaxlib raises its own XlaRuntimeError
        raise DistributedError(f"barrier '{name}': {str(error)[:300]}") from None


def report_failure(message: str) -> None:
    """Tells the other processes that this one is failing, and why, so their watchdogs
    stop them with that reason instead of waiting out a heartbeat."""
    if _GROUP.multi and _WATCHDOG is not None:
        _WATCHDOG.stop()
        try:
            _client().key_value_set(f"{_KEY}/failed/{_GROUP.process_id}", message[:500])
        except Exception:  # the coordinator may be gone already; the exit still happens
            pass


def shutdown() -> None:
    """Stops the watchdog and leaves the run (a barrier: every process waits for all)."""
    global _GROUP, _WATCHDOG
    if _WATCHDOG is not None:
        _WATCHDOG.stop()
        _WATCHDOG = None
    if _GROUP.multi:
        jax.distributed.shutdown()
    _GROUP = ProcessGroup()


def _client():
    # jax keeps its coordination-service client here; it has no public accessor.
    from jax._src import distributed as jax_distributed  # private API, only in multi-process runs
    return jax_distributed.global_state.client


class _Watchdog:
    """Beats once a second on the coordinator's store and ends this process when a peer
    reports a failure or stops beating for `timeout` seconds (module docstring)."""

    def __init__(self, process_group: ProcessGroup, timeout: float):
        self._group, self._timeout = process_group, timeout
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, name="shapegen-watchdog",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopped.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        client, me = _client(), self._group.process_id
        last_beat: dict[int, str] = {}
        last_change = {p: time.monotonic() for p in range(self._group.num_processes)
                       if p != me}
        beat = 0
        while not self._stopped.wait(1.0):
            beat += 1
            try:
                client.key_value_set(f"{_KEY}/alive/{me}", str(beat), allow_overwrite=True)
                failed = _entries(client, "failed")
                alive = _entries(client, "alive")
            except Exception as error:  # the store itself is gone: process 0 died
                self._exit(f"lost the coordinator (process 0 at {self._group.coordinator}): "
                           f"{str(error)[:200]}")
                return
            for peer, reason in failed.items():
                if peer != me:
                    self._exit(f"process {peer} failed: {reason}")
            now = time.monotonic()
            for peer in last_change:
                if alive.get(peer) != last_beat.get(peer):
                    last_beat[peer], last_change[peer] = alive.get(peer), now
                elif now - last_change[peer] > self._timeout:
                    self._exit(f"process {peer} stopped answering (no heartbeat for "
                               f"{now - last_change[peer]:.0f} s): it was killed, crashed or "
                               "lost its network")

    def _exit(self, reason: str) -> None:
        if self._stopped.is_set():
            return
        log(f"DistributedError: {reason}; stopping this process (exit {PEER_LOST_EXIT})")
        os._exit(PEER_LOST_EXIT)


def _entries(client, kind: str) -> dict[int, str]:
    """{process index: value} of the store's <_KEY>/<kind>/<index> keys."""
    return {int(key.rpartition("/")[2]): value
            for key, value in client.key_value_dir_get(f"{_KEY}/{kind}/")}
