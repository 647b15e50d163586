"""Function-aware generation, the run behind `experiments/generate.py`.

    python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug \
        --out generated/hang_mug.zarr
    python experiments/generate.py --demo 'demos/hang_mug_*' --out generated/hang_mug.zarr
    bash launch/local.sh 2 .venv/bin/python experiments/generate.py --demo ...

For the source object S_a of each demo (the annotated object of the library's category)
and every library shape j at the appendix's scales (bounding-box diagonal 0.8, 1.0 and
1.2 x that of S_a), one episode is generated (shapegen_jax/generation/):

  1. correspondence: lib.plug(S_a), then W_aj of every annotated keypoint and of x_g;
  2. function-aware alignment: T~ per functional, interpolated; T_j(t) = T^_t T_t T~_t;
  3. gripper action correction: T^g_t and a_t' (translation by R_c2b t);
  4. novel observations: z-buffer composite, base frame, crop, N points;
  5. the episode is appended to the DP3/ManiFlow zarr (writer.py).

Ablations: nofwa (T~ = T^ = I: S_j only scaled, placed at T_t) and nogac (T^g = I).
--replay_filter replays each planned episode in the embedded world first and leaves out
the ones that fail (evaluation/replay_filter.py; demos recorded there, procedural
libraries).
A missing default demo or library is made first (runs/inputs.py), by process 0 alone.

The episodes (demo x shape x scale, the units) are split over the run's processes
(utils/distributed.py); each process appends its own to a shard under <out>.parts/, and
process 0 merges them into <out> in plan order once all are done (generation/shards.py).
A rerun of an interrupted run skips every finished episode. --share i/n makes one share
without a process group (a SLURM job-array task, launch/slurm/generate.sbatch); a plain
run afterwards finds every episode finished and merges.
"""

from __future__ import annotations

import dataclasses
import glob
import json
from pathlib import Path
import time

import zarr

from shapegen_jax.demo import SourceDemo, load_demo
from shapegen_jax.errors import GenerationError, MissingInputError
from shapegen_jax.evaluation.replay_filter import ReplayFilter, library_shapes
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.episodes import EpisodeScreen, generate_episodes
from shapegen_jax.generation.figures import episode_figure
from shapegen_jax.generation.shards import ShardedDataset, Unit, episode_count
from shapegen_jax.generation.substitution import (AnchorSource, anchor_objects, choose_object,
                                                  resolve_shapes)
from shapegen_jax.library import PluggedShape, ShapeLibrary
from shapegen_jax.runs import inputs
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.utils import distributed
from shapegen_jax.utils.cache import code_digest, content_key
from shapegen_jax.utils.config_flags import save_json, to_dict
from shapegen_jax.utils.distributed import ProcessGroup


@dataclasses.dataclass(frozen=True)
class GenerateConfig(GenerationConfig):
    """python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug"""

    demo: str = ""  # source-demo folder(s): comma-separated, globs allowed; "": the built-in synthetic demo of `task` (made if missing).
    task: str = "hang_mug"  # built-in demo's task when demo is "".
    library: str = ""  # Shape Library folder; "": <workdir>/libraries/<category of the demo's object>.
    anchor_library: str = ""  # library that substitutes anchor objects (pour_water's static mug); "": <workdir>/libraries/<their category>; "none": keep them as recorded.
    out: str = ""  # output zarr; "": <workdir>/generated/<demo folder name>.zarr (<first>_plus_<n-1> for n demos).
    out_dir: str = ""  # metrics, config, figures; "": <workdir>/results/generate_<demo folder name>.
    plug_cache: bool = True  # reuse W_a0 of an already plugged S_a from <workdir>/cache/plugs; false: always train.
    append: bool = False  # add episodes to an existing zarr instead of replacing it.
    object: str = ""  # demo object to substitute; "": the annotated one of the library's category.
    shapes: tuple[str, ...] = ("all",)  # library shape names or indices; "all": every non-template shape.
    scales: tuple[float, ...] = (0.8, 1.0, 1.2)  # bbox diagonals relative to S_a's (appendix).
    include_template: bool = False  # also substitute the library's template shape.
    action_is_next: bool = True  # zarr action[t] = pose at t+1 (DP3), else the pose at t.
    state_key: str = "state"  # zarr state array: state | agent_pos (DemoGen, DP3 real-robot datasets).
    action_mode: str = "absolute"  # zarr actions: absolute poses | delta (change to the next pose; generation/writer.py).
    replay_filter: bool = False  # replay each planned episode open loop in the embedded world and leave out the ones that fail (MimicGen's filter; needs demos with world.json and libraries of procedural shapes).
    figure: bool = True  # write a PNG/GIF of generated point clouds beside the source's.
    share: str = ""  # "i/n": make only the i-th of n round-robin shares of the episodes into <out>.parts/, no merge (job arrays; a plain rerun merges); "": this run's process group's share, then merge.

    def share_of(self, process_group: ProcessGroup) -> tuple[int, int]:
        """(index, count) of the share of the episodes this process makes."""
        if not self.share:
            return process_group.process_id, process_group.num_processes
        index, _, count = self.share.partition("/")
        if not (index.isdigit() and count.isdigit() and 0 <= int(index) < int(count)):
            raise GenerationError(f"share: '{self.share}' is not i/n with 0 <= i < n")
        if process_group.multi:
            raise GenerationError("share: a run of several processes splits the episodes "
                                  "itself; give --share to single-process runs only")
        return int(index), int(count)

    def demo_patterns(self) -> list[str]:
        return [p.strip() for p in self.demo.split(",") if p.strip()]

    def demo_name(self) -> str:
        patterns = self.demo_patterns()
        if not patterns:
            return f"{self.task}_0"
        folders = expand_demos(patterns)
        name = folders[0].name
        return name if len(folders) == 1 else f"{name}_plus_{len(folders) - 1}"

    def zarr_path(self, workspace: Workspace) -> Path:
        return Path(self.out) if self.out else workspace.generated(self.demo_name())

    def results_dir(self, workspace: Workspace) -> Path:
        return (Path(self.out_dir) if self.out_dir
                else workspace.results(f"generate_{self.demo_name()}"))

    def plug_cache_dir(self, workspace: Workspace) -> Path | None:
        return workspace.cache() if self.plug_cache else None


STATS_PREFIX = "stats_"  # <out>.parts/stats_<process>.json: each process's share of the metrics

# --quick: tiny settings for tests and smoke checks (explicit flags still win).
QUICK = {
    "num_points": 1024,
    "scales": (0.8, 1.2),
    "max_frames": 40,
}


def expand_demos(patterns: list[str]) -> list[Path]:
    """The demo folders of --demo's comma-separated entries, globs expanded (sorted),
    duplicates dropped. An entry that names nothing raises MissingInputError."""
    folders: list[Path] = []
    for pattern in patterns:
        matches = sorted(glob.glob(pattern)) if glob.has_magic(pattern) else [pattern]
        if not matches:
            raise MissingInputError(f"--demo {pattern}: matches no demo folder")
        folders += [Path(m) for m in matches if Path(m) not in folders]
    return folders


def substitution_inputs(config: GenerateConfig, workspace: Workspace, progress: bool = True,
                        folder: str = ""):
    """(demo, library folder, library) of a generation run from one demo (`folder`, or
    the config's single --demo): the demo and the library of its gripped object's
    category, each made first if it is a missing default."""
    demo = load_demo(inputs.demo_folder(workspace, config.task, folder or config.demo,
                                        config.seed, progress))
    category = inputs.categories_to_substitute(demo)[0] if not config.library else ""
    library_dir = inputs.library_folder(workspace, category, config.library, progress)
    return demo, library_dir, ShapeLibrary.load(library_dir)


@dataclasses.dataclass
class SourceJob:
    """One source demo of a run: what its episodes substitute, and from which library.
    plugged and anchor are set by `plug_job`, replay by source_jobs (--replay_filter)."""

    demo: SourceDemo
    library_dir: Path
    library: ShapeLibrary
    object_name: str
    indices: list[int]
    plugged: PluggedShape | None = None
    anchor: AnchorSource | None = None
    replay: ReplayFilter | None = None  # --replay_filter's judge (made by source_jobs)

    @property
    def root(self) -> str:
        return str(self.demo.root)

    def num_episodes(self, config: GenerateConfig) -> int:
        return len(self.indices) * len(config.scales)


def source_jobs(config: GenerateConfig, workspace: Workspace,
                progress: bool = True) -> list[SourceJob]:
    """The SourceJob of every --demo folder (its inputs made first if missing defaults)."""
    jobs = []
    # No --demo: the one built-in demo of --task ("" to substitution_inputs).
    for folder in [str(f) for f in expand_demos(config.demo_patterns())] or [""]:
        demo, library_dir, library = substitution_inputs(config, workspace, progress, folder)
        job = SourceJob(demo, library_dir, library,
                        choose_object(demo, library.category, config.object),
                        resolve_shapes(library, config.shapes, config.include_template))
        if config.replay_filter:  # what it cannot judge fails here, before any episode
            job.replay = ReplayFilter.for_demo(demo, job.object_name, library_shapes(library))
        jobs.append(job)
    return jobs


def plug_job(job: SourceJob, config: GenerateConfig, workspace: Workspace,
             progress: bool = True) -> None:
    """Plugs the job's S_a (and its anchor object) into their libraries."""
    job.plugged = job.library.plug(job.demo.objects[job.object_name].mesh,
                                   name=f"{job.object_name}_scan", progress=progress,
                                   cache_dir=config.plug_cache_dir(workspace),
                                   sample_cache=workspace.cache())
    job.anchor = anchor_source(job.demo, job.object_name, config, workspace, progress)


# The modules whose code decides an episode, with all they import from the package (the
# library and the warps' training among them): generation_code() keys what was written.
GENERATION_MODULES = ("shapegen_jax.generation.episodes", "shapegen_jax.generation.writer")


def generation_code() -> str:
    """A digest of GENERATION_MODULES' code, recorded in a merged zarr's .zattrs
    ("generation_code"), so that a zarr made by other code is not taken as current."""
    return code_digest(*GENERATION_MODULES)


def recorded_generation_code(path: Path) -> str | None:
    """The generation_code the zarr at `path` records (None: no zarr, or none recorded)."""
    if not (path / ".zgroup").is_file():
        return None
    return zarr.open_group(str(path), mode="r").attrs.get("generation_code")


def run_fingerprint(config: GenerateConfig, jobs: list[SourceJob]) -> str:
    """What decides the episodes: every generation setting, each demo's annotation, each
    library's manifest (a rebuilt library is another run) and the generation code (a
    parts folder left by other code is not finished with this one)."""
    settings = {k: v for k, v in to_dict(config).items()
                if k not in ("out_dir", "figure", "append", "plug_cache", "share")}
    texts = []
    for job in jobs:
        texts += [(Path(job.root) / "annotation.json").read_bytes(),
                  (job.library_dir / "manifest.json").read_bytes()]
    return content_key(settings, texts, generation_code())


def run(config: GenerateConfig, workspace: Workspace = Workspace(), progress: bool = True,
        process_group: ProcessGroup = ProcessGroup()) -> dict:
    """Loads (or makes) the demos and the libraries, generates this process's share of
    the episodes into its shard, and (process 0, once all are done) merges the zarr and
    writes metrics.json, config.json and a figure. Returns the metrics (on other
    processes: this process's own share of them)."""
    pid, num = config.share_of(process_group)
    out_dir = config.results_dir(workspace)
    began = time.perf_counter()
    if process_group.is_primary:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(config, workspace, out_dir)
        jobs = source_jobs(config, workspace, progress)  # makes the missing defaults
    distributed.barrier("generate/inputs")
    if not process_group.is_primary:
        jobs = source_jobs(config, workspace, progress=False)
    units = [Unit(job.root, k) for job in jobs for k in range(job.num_episodes(config))]
    zarr_path = config.zarr_path(workspace)
    dataset = ShardedDataset(zarr_path, units, run_fingerprint(config, jobs),
                             dict(num_points=config.num_points,
                                  action_is_next=config.action_is_next,
                                  state_key=config.state_key, action_mode=config.action_mode,
                                  table_margin=config.table_margin))
    if process_group.is_primary:
        dataset.open(create=True)
        if not config.share:  # an interrupted run's reports; this run writes its own
            for stale in dataset.parts.glob(f"{STATS_PREFIX}*.json"):
                stale.unlink()
    distributed.barrier("generate/plan")
    dataset.open(create=False)
    finished = dataset.finished()
    mine = [u for u in distributed.partition(units, pid, num) if u.key() not in finished]
    distributed.log(f"generating {len(mine)} of {len(units)} episodes "
                    f"({len(finished)} finished before)")
    t_loaded = time.perf_counter()

    needed = [job for job in jobs if any(u.demo == job.root for u in mine)]
    if process_group.multi and config.plug_cache:
        # Each plug is trained once, by one process, into the shared plug cache; then
        # every process reads the ones its episodes need.
        for job in distributed.partition(jobs, pid, num):
            plug_job(job, config, workspace, progress)
        distributed.barrier("generate/plugs")
    for job in needed:
        if job.plugged is None:
            plug_job(job, config, workspace, progress)
    t_plugged = time.perf_counter()

    writer = dataset.writer(pid)
    results = []
    for job in needed:
        results.append(generate_episodes(
            job.demo, job.plugged, job.object_name, job.indices, config.scales, writer, config,
            progress=progress, anchor=job.anchor,
            episodes=[u.episode for u in mine if u.demo == job.root],
            screen=replay_screen(job, dataset, pid) if config.replay_filter else None))
        for episode in results[-1]["episodes"]:
            episode["demo"] = job.root
    share = {"process": pid, "episodes": [e for r in results for e in r["episodes"]],
             "timings": _summed([r["timings"] for r in results]),
             "seconds_load": t_loaded - began, "seconds_plug": t_plugged - t_loaded,
             "seconds_generate": time.perf_counter() - t_plugged,
             "plug_cached": all(job.plugged.cached for job in needed)}
    (dataset.parts / f"{STATS_PREFIX}{pid}.json").write_text(json.dumps(share) + "\n")
    distributed.barrier("generate/episodes")
    if not process_group.is_primary or config.share:
        return share
    shares = [json.loads(p.read_text())
              for p in sorted(dataset.parts.glob(f"{STATS_PREFIX}*.json"))]
    t_merge = time.perf_counter()
    rejected = list(dataset.rejected().values())  # the merge removes the parts folder
    code = generation_code()
    # Appended to episodes of other (or unrecorded) code, the zarr is of no one code.
    before = (recorded_generation_code(zarr_path) if config.append and episode_count(zarr_path)
              else code)
    merged = dataset.merge(append=config.append)
    zarr.open_group(str(zarr_path), mode="a").attrs["generation_code"] = (
        code if before == code else "mixed")
    seconds_merge = time.perf_counter() - t_merge
    return _write_metrics(config, workspace, jobs, zarr_path, merged, shares, seconds_merge,
                          num, rejected)


def replay_screen(job: SourceJob, dataset: ShardedDataset, process_id: int) -> EpisodeScreen:
    """--replay_filter's screen of a plugged job: its episodes judged in the demo's
    recorded world, the failures recorded as done in this process's rejection log."""
    judge = job.replay
    if job.anchor is not None:
        judge = dataclasses.replace(judge, shapes=judge.shapes
                                    | library_shapes(job.anchor.plugged.library))
    return EpisodeScreen(judge=judge, reject=lambda record: dataset.reject(process_id, record))


def _summed(timings: list[dict]) -> dict:
    out: dict = {}
    for entry in timings:
        for key, value in entry.items():
            out[key] = out.get(key, 0.0) + value
    return out


def _write_metrics(config: GenerateConfig, workspace: Workspace, jobs: list[SourceJob],
                   zarr_path: Path, merged: int, shares: list[dict], seconds_merge: float,
                   num_processes: int, rejected: list[dict]) -> dict:
    """metrics.json (and the figure) of a finished run, from every process's share and
    the rejection records of the replay filter."""
    out_dir = config.results_dir(workspace)
    order = {job.root: i for i, job in enumerate(jobs)}
    episodes = sorted((e for share in shares for e in share["episodes"]),
                      key=lambda e: (order[e["demo"]], e["episode"]))
    frames = sum(e["frames"] for e in episodes)
    # The processes generate side by side: the slowest one's time is the run's.
    seconds_generate = max(share["seconds_generate"] for share in shares)
    figure = None
    if config.figure and merged:  # the replay filter may have left nothing to show
        figure = episode_figure(jobs[0].demo, zarr_path, episode_count(zarr_path) - merged, out_dir,
                                config)
    first = jobs[0]
    metrics = {
        "demo": ",".join(job.root for job in jobs), "library": str(first.library_dir),
        "object": first.object_name,
        "anchor_object": first.anchor.object_name if first.anchor else None,
        "anchor_library": first.anchor.library_dir if first.anchor else None,
        "zarr": str(zarr_path), "episodes": merged, "episodes_generated": len(episodes),
        "frames": frames, "num_points": config.num_points, "sampling": config.sampling,
        "nofwa": config.nofwa, "nogac": config.nogac, "num_processes": num_processes,
        "replay_filter": config.replay_filter, "episodes_rejected": len(rejected),
        "rejected": [{"demo": r["source_demo"], "episode": r["episode"], "shape": r["shape"],
                      "scale": r["scale"], "reason": r["verdict"]["reason"],
                      "message": r["verdict"]["message"]} for r in rejected],
        "seconds_load": max(s["seconds_load"] for s in shares),
        "seconds_plug": max(s["seconds_plug"] for s in shares),
        "plug_cached": all(s["plug_cached"] for s in shares),
        "seconds_generate": seconds_generate, "seconds_merge": seconds_merge,
        "fps": frames / max(seconds_generate, 1e-9),
        "timings": _summed([s["timings"] for s in shares]),
        "per_process": [{k: s[k] for k in ("process", "seconds_generate", "seconds_plug")}
                        | {"episodes": len(s["episodes"]),
                           "frames": sum(e["frames"] for e in s["episodes"])}
                        for s in shares],
        "per_episode": episodes,
        "figure": figure,
    }
    save_json(metrics, out_dir / "metrics.json")
    return metrics


def anchor_source(demo, object_name: str, config: GenerateConfig, workspace: Workspace,
                  progress: bool = True) -> AnchorSource | None:
    """The anchor object of object_name's functionals, plugged into its own library
    (built if missing, like the main one), or None (no anchor, or anchor_library
    "none"). Only one anchor object is supported: the paper's pour_water has one."""
    names = anchor_objects(demo, object_name)
    if not names or config.anchor_library == "none":
        return None
    if len(names) > 1:
        raise GenerationError(f"{demo.root}: {object_name}'s functionals anchor to "
                              f"{names}; only one anchor object is supported")
    name = names[0]
    category = demo.annotation.objects[name].category
    library_dir = inputs.library_folder(workspace, category, config.anchor_library, progress)
    library = ShapeLibrary.load(library_dir)
    if library.category != category:
        raise GenerationError(f"anchor_library: {library_dir} holds {library.category} "
                              f"shapes, but anchor object '{name}' is a {category}")
    plugged = library.plug(demo.objects[name].mesh, name=f"{name}_scan", progress=progress,
                           cache_dir=config.plug_cache_dir(workspace),
                           sample_cache=workspace.cache())
    return AnchorSource(plugged=plugged, object_name=name, anchored_by=object_name,
                        indices=tuple(resolve_shapes(library, ("all",), False)),
                        scales=tuple(config.scales), library_dir=str(library_dir))
