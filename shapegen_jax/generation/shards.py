"""A generated dataset written as per-process shards, resumable, merged into one zarr.

    <out>.parts/
        plan.json             the run's episodes in their final order (a unit each), and
                              a fingerprint of the run; a rerun of another run is refused
        process_<p>.zarr      the episodes process p finished (EpisodeWriter layout)
        rejected_<p>.jsonl    the units process p judged and left out (a replay filter's
                              failures), one JSON line each, with why
    <out>                     the merged dataset, written once every unit is done

A unit is one episode of the plan: (source demo, ordinal of its (shape, scale) in that
demo's shapes-outer order). Process p generates the units `distributed.partition`
gives it and appends each to its own shard; an episode counts as finished once the
shard's meta/episode_ends covers it (written last), so nothing half-written is read as
an episode, and a rerun after a crash or a preemption skips every finished unit, in
whichever shard it is, and makes the rest. The merge orders episodes by their unit's
place in the plan, so the dataset is the same whatever the number of processes (or of
reruns). A rejected unit counts as finished, and the merge leaves it out. Then the
parts folder is removed.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
import shutil
from typing import Sequence

import numpy as np
import zarr

from shapegen_jax.errors import GenerationError
from shapegen_jax.generation.writer import EpisodeWriter, jsonable

PLAN_FILE = "plan.json"
REJECTED_PREFIX = "rejected_"


@dataclasses.dataclass(frozen=True)
class Unit:
    """One planned episode: the source demo's folder and the episode's ordinal there."""

    demo: str
    episode: int

    def key(self) -> str:
        return f"{self.demo}#{self.episode}"


def unit_of(metadata: dict) -> Unit:
    """The unit of a written episode, from its metadata (generation/episodes.py)."""
    return Unit(str(metadata["source_demo"]), int(metadata["episode"]))


class ShardedDataset:
    """The parts folder of one generation run (module docstring).

    dataset = ShardedDataset(out, units, fingerprint, writer_options)
    todo = [u for u in distributed.partition(units) if u.key() not in dataset.finished()]
    writer = dataset.writer(process_id)      ... writer.add_episode(...) per unit ...
    dataset.merge(append=False)              # once, by one process, after all are done
    """

    def __init__(self, out: Path | str, units: Sequence[Unit], fingerprint: str,
                 writer_options: dict):
        """out: the merged zarr's path; units: the plan, in the dataset's order;
        fingerprint: of everything that decides the episodes; writer_options:
        EpisodeWriter's keywords (num_points, action_is_next, state_key, action_mode)."""
        self.out = Path(out)
        self.parts = self.out.with_name(self.out.name + ".parts")
        self.units = list(units)
        self.fingerprint = fingerprint
        self.writer_options = dict(writer_options)
        self._order = {u.key(): i for i, u in enumerate(self.units)}
        if len(self._order) != len(self.units):
            raise GenerationError("the generation plan lists an episode twice")

    def open(self, create: bool) -> None:
        """Checks plan.json against this run's (writing it first when `create`): a parts
        folder of another run is refused rather than mixed in."""
        plan = self.parts / PLAN_FILE
        document = {"fingerprint": self.fingerprint, "units": [u.key() for u in self.units]}
        if create and not plan.exists():
            self.parts.mkdir(parents=True, exist_ok=True)
            scratch = plan.with_suffix(".tmp")
            scratch.write_text(json.dumps(document, indent=1) + "\n")
            scratch.replace(plan)
        try:
            found = json.loads(plan.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise GenerationError(f"{plan}: unreadable ({error}); delete {self.parts} to "
                                  "start over") from None
        if found.get("fingerprint") != self.fingerprint:
            raise GenerationError(
                f"{self.parts}: holds the unfinished parts of a different generation run "
                f"(fingerprint {found.get('fingerprint')}, this run {self.fingerprint}); "
                "rerun that command to finish it, or delete the folder")

    def shard_paths(self) -> list[Path]:
        return sorted(self.parts.glob("process_*.zarr"))

    def _shards(self) -> list[_Shard]:
        return [_Shard(path, self.writer_options["state_key"]) for path in self.shard_paths()]

    def finished(self) -> set[str]:
        """Keys of the units some shard holds completely, and of the rejected ones."""
        return ({unit_of(m).key() for shard in self._shards() for m in shard.metadata}
                | set(self.rejected()))

    def reject(self, process_id: int, record: dict) -> None:
        """Records a unit that process process_id judged and left out. record: the
        episode's metadata (its unit: "source_demo", "episode") and why; written at once
        (flushed, fsynced), so a rerun does not judge it again."""
        path = self.parts / f"{REJECTED_PREFIX}{process_id}.jsonl"
        line = json.dumps({"unit": unit_of(record).key()} | record, default=jsonable) + "\n"
        if path.is_file() and path.stat().st_size:
            with open(path, "rb") as log:
                log.seek(-1, os.SEEK_END)
                if log.read(1) != b"\n":
                    line = "\n" + line  # a line cut short by a crash stays alone, unread
        with open(path, "a") as log:
            log.write(line)
            log.flush()
            os.fsync(log.fileno())

    def rejected(self) -> dict[str, dict]:
        """The rejected units' records by unit key, from every process's log (a line cut
        short by a crash is not a record: that unit is judged again)."""
        records: dict[str, dict] = {}
        for path in sorted(self.parts.glob(f"{REJECTED_PREFIX}*.jsonl")):
            for line in path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue
                records.setdefault(record["unit"], record)
        return records

    def writer(self, process_id: int) -> EpisodeWriter:
        """Process process_id's shard, opened for appending (which cuts a partial last
        episode off: only the owner writes to its shard)."""
        return EpisodeWriter(self.parts / f"process_{process_id}.zarr", append=True,
                             **self.writer_options)

    def merge(self, append: bool = False) -> int:
        """Writes the merged zarr from the shards, in plan order, and removes the parts.
        append: add to the episodes `out` had when the run began (plan.json records
        that count, so a merge interrupted and run again does not add twice). Returns the
        number of episodes merged (the rejected units left out); a unit that is neither in
        a shard nor rejected raises GenerationError."""
        located: dict[str, tuple[_Shard, int]] = {}
        for shard in self._shards():
            for index, metadata in enumerate(shard.metadata):
                located.setdefault(unit_of(metadata).key(), (shard, index))
        rejected = self.rejected()
        missing = [u.key() for u in self.units
                   if u.key() not in located and u.key() not in rejected]
        if missing:
            raise GenerationError(f"{self.parts}: {len(missing)} of {len(self.units)} "
                                  f"episodes are not generated yet (first: {missing[0]})")
        plan = self.parts / PLAN_FILE
        document = json.loads(plan.read_text())
        if append:
            # How many episodes `out` had before this run: recorded at the first merge.
            base = document.setdefault("base_episodes", episode_count(self.out))
            plan.write_text(json.dumps(document, indent=1) + "\n")
            merged = EpisodeWriter(self.out, append=True, **self.writer_options)
            merged.truncate(base)
            target = self.out
        else:
            target = self.out.with_name(self.out.name + ".merging")
            shutil.rmtree(target, ignore_errors=True)
            merged = EpisodeWriter(target, **self.writer_options)
        kept = [unit for unit in self.units if unit.key() in located]
        for unit in kept:
            shard, index = located[unit.key()]
            merged.add_rows(*shard.episode(index))
        if not append:
            shutil.rmtree(self.out, ignore_errors=True)
            target.rename(self.out)
        shutil.rmtree(self.parts)
        return len(kept)


class _Shard:
    """A shard read as it stands, never written: its complete episodes only (those its
    meta/episode_ends covers; frames past the last end are a crash's partial tail)."""

    def __init__(self, path: Path, state_key: str):
        self.root = zarr.open_group(str(path), mode="r")
        self.state_key = state_key
        # A crash right after the store was created leaves it without its arrays.
        self.ends = (self.root["meta/episode_ends"][:] if "meta/episode_ends" in self.root
                     else np.zeros(0, np.int64))
        self.metadata = list(self.root.attrs.get("episodes", []))[:len(self.ends)]

    def episode(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """(points [L, N, 3], state [L, 10], action [L, 10], metadata) of episode index."""
        start, end = (int(self.ends[index - 1]) if index else 0), int(self.ends[index])
        data = self.root["data"]
        return (data["point_cloud"][start:end], data[self.state_key][start:end],
                data["action"][start:end], self.metadata[index])


def episode_count(path: Path) -> int:
    """Episodes in the zarr at path (0 when there is none)."""
    if not (path / ".zgroup").exists():
        return 0
    return int(zarr.open_group(str(path), mode="r")["meta/episode_ends"].shape[0])
