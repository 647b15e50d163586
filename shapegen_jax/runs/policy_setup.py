"""What the policy tables share: the CPU training budget, their data (the source demos
as a zarr, and ShapeGen's episodes generated from each), and the stages that turn a
task's data into trained, saved policies and closed-loop verdicts, each resumable.

    data = task_data(config, workspace, "hang_mug")      # zarrs, made if missing
    folders = trained_policies(config, workspace, "hang_mug", {"source": [...], ...})
    entry = cached_evaluation(folder, cases, views, shapes, layouts, cache_file, key)

Data. Every source demo <task>_<i> yields 15 generated episodes onto the category's
default library (5 shapes x 3 scales; runs/generate.py, the README's main command,
with the zarr at `stored_points` points per frame), into generated/policy_<task>_<i>
(generated/policy_<task>_<variant>_<i> for the ablations nofwa and nogac); the source
demos alone go through the same observation processing into
generated/policy_<task>_source (generation/source.py). "source" trains on the latter,
"shapegen" (or an ablation) on it plus every generated zarr of its variant.

Resuming. A zarr is remade when its recorded settings or generation code differ. A
policy folder is reused when its policy.json records this fit config, these zarrs and
their content (data_key; fields the record lacks count as their defaults). The members
that are not current are trained as one population (from its orbax checkpoint if one of
the same run exists); the current ones are kept. A member's result depends only on its
data and seed (training/fit_policy.py), so seeds added to a table train only those seeds.
The folder is per table, task, policy and seed, and per setting: policies trained with
the tables' own fit, observation and inference steps live in <policy>/seed_<s>, those
trained with any other in <policy>@<key>/seed_<s> (`setting_suffix`), so a scratch run
with another fit in the same workspace leaves the tables' policies alone. A rollout
cell's entry is cached beside
the results, keyed by the policy's record and the cell, so an interrupted table
resumes at the first cell not yet judged.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
import shutil
import time
from typing import Sequence

import jax

from shapegen_jax.demo import load_demo
from shapegen_jax.errors import ConfigError, DatasetError
from shapegen_jax.evaluation.closed_loop import (evaluate_policy, grasp_offset_summary,
                                                 stored_generation)
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.source import write_source_zarr
from shapegen_jax.models.policy import PolicyModelConfig
from shapegen_jax.policy.dataset import (ObservationConfig, load_episodes, read_zarr,
                                         zarr_table_margin)
from shapegen_jax.policy.population import Member, train_population
from shapegen_jax.policy.store import load_policy, policy_record, save_policy
from shapegen_jax.runs import generate, inputs
from shapegen_jax.runs.workspace import Workspace, quick_config
from shapegen_jax.training.fit_policy import PolicyFitConfig
from shapegen_jax.utils.cache import code_digest, content_key
from shapegen_jax.utils.config_flags import from_dict, save_json, to_dict

# The code that judges a rollout (its import closure keys the cached cells).
CLOSED_LOOP_MODULE = evaluate_policy.__module__

POLICIES = ("source", "shapegen")
# Generation variants a policy can train on: ShapeGen ("shapegen") and the paper's
# ablations (GenerationConfig.nofwa / nogac), each with the source demos.
GENERATED = {"shapegen": {}, "nofwa": {"nofwa": True}, "nogac": {"nogac": True}}

# The CPU budget (README, "Policies"): DP3's global max-pool encoder and a 2 x 64 DiTX
# with 128 points train at about 55 ms per step per policy on 2 cores (a population of
# 4), so 16 policies (4 tasks x 2 data x 2 seeds) of 2400 steps take about 35 minutes.
# Measured on hang_mug's source demos (open-loop EE error of the executed rows on the
# training windows, 2400 steps): sinusoidal point features 12.7 -> 9.0 mm, per-slot
# action limits -> 6.7 mm, the rate 1e-3 -> 3e-3 -> 6e-3: 3.9 and 3.1 mm (ManiFlow's
# 1e-4 needs its many more steps). Relative action chunks (the fit's default). The
# widths trained on are the ones the rollouts' driver executes (width_driver_band =
# gripper_deadband): on hang_mug it took the grasp height from a median -28.5 to -8.6 mm
# of the expert's on the test mugs (README). The paper's size is models/policy.PAPER_SIZE.
TABLE_FIT = PolicyFitConfig(
    steps=2400, steps_per_call=100, checkpoint_every=600, batch_size=64, learning_rate=6e-3,
    warmup_steps=200, slot_limits=True, width_driver_band=0.005,
    model=PolicyModelConfig(width=64, depth=2, heads=4, state_width=32, encoder="maxpool",
                            point_frequencies=7))

# --quick of every policy table (the `policy.` fields of its config): one demo, one
# seed, tiny policies.
QUICK_POLICY = {"policy.num_demos": 1, "policy.seeds": (0,), "policy.stored_points": 256,
                "policy.generation_scales": (1.0,), "policy.fit.steps": 40,
                "policy.fit.steps_per_call": 20, "policy.fit.checkpoint_every": 0,
                "policy.fit.batch_size": 8, "policy.fit.warmup_steps": 5,
                "policy.fit.model.width": 32, "policy.fit.model.depth": 1,
                "policy.fit.model.heads": 2, "policy.fit.model.state_width": 16,
                "policy.observation.num_points": 32}


@dataclasses.dataclass(frozen=True)
class PolicyDataConfig:
    """The data and training of a policy table."""

    num_demos: int = 5  # source demos <task>_0 .. (recorded if missing): the layouts.
    stored_points: int = 1024  # points per frame of the table's zarrs (generate.py's --num_points).
    table_margin: float = 0.005  # m: the zarrs and the rollouts drop the table top before sampling those points (GenerationConfig.table_margin); 0 keeps it (then 71-111 of 1024 lie above it).
    generation_scales: tuple[float, ...] = (0.8, 1.0, 1.2)  # bbox scales of the generated shapes.
    generation_grasp_shift: tuple[float, ...] = (0.0, 0.0)  # m (lo, hi): each generated episode's grasp moved along the approach axis, uniform (GenerationConfig.grasp_shift); not for nogac, which has no correction to move.
    generation_replay_filter: bool = False  # leave out the generated episodes that fail when replayed in the embedded world (generate.py --replay_filter).
    seeds: tuple[int, ...] = (0, 1)  # policies per data set, trained as one population.
    observation: ObservationConfig = ObservationConfig()  # what the policies see.
    fit: PolicyFitConfig = TABLE_FIT  # their training.
    inference_steps: int = 10  # Euler steps per chunk (ManiFlow's configs; measured closer to the demos than 2 at this budget).
    inference_noise: float = 0.0  # scale of each chunk's starting noise in the rollouts (policy/inference.py); 1: as trained, 0: x0 = 0, deterministic chunks.
    gripper_deadband: float = 0.005  # m, the rollouts' gripper driver (evaluation/closed_loop.py); 0: raw widths.

    def __post_init__(self):
        if self.fit.width_driver_band not in (0.0, self.gripper_deadband):
            raise ConfigError(f"fit.width_driver_band: {self.fit.width_driver_band} m, but the "
                              f"rollouts' gripper_deadband is {self.gripper_deadband} m; the "
                              "policies would train on widths their driver does not execute")


@dataclasses.dataclass(frozen=True)
class TaskData:
    """A task's source demos and the zarrs each policy trains on."""

    task: str
    demos: list[Path]
    zarrs: dict[str, list[Path]]


def _source_current(path: Path, points: int, num_demos: int, table_margin: float) -> bool:
    if not (path / ".zgroup").is_file():
        return False
    clouds, _, _, ends = read_zarr(path)
    return (int(clouds.shape[1]) == points and len(ends) == num_demos
            and zarr_table_margin(path) == table_margin)


def _generated_current(path: Path, request: generate.GenerateConfig) -> bool:
    """Whether the zarr at `path` was written by generate.run with `request` (its
    results' config.json records every field but one: save_config writes the run's
    Workspace over GenerationConfig.workspace, the workspace box, which is a default
    here; comparing that key too made every table run regenerate every zarr) and by
    today's generation code (the zarr's .zattrs record it)."""
    recorded = Path(request.out_dir) / "config.json"
    if (generate.recorded_generation_code(path) != generate.generation_code()
            or not recorded.is_file()):
        return False
    fields = json.loads(recorded.read_text())
    wanted = json.loads(json.dumps(to_dict(request)))
    for either in (fields, wanted):
        either.pop("workspace", None)
    return fields == wanted


def task_data(config: PolicyDataConfig, workspace: Workspace, task: str,
              progress: bool = True, variants: Sequence[str] = ("shapegen",)) -> TaskData:
    """The task's demos and zarrs (module docstring) for "source" and each of
    `variants` (keys of GENERATED), each made when missing or made with other
    settings."""
    demos = inputs.source_demos(workspace, task, config.num_demos, progress=progress)
    source = workspace.generated(f"policy_{task}_source")
    if not _source_current(source, config.stored_points, len(demos), config.table_margin):
        write_source_zarr([load_demo(d) for d in demos], source,
                          GenerationConfig(num_points=config.stored_points,
                                           table_margin=config.table_margin))
    zarrs = {"source": [source]}
    for variant in variants:
        name = f"policy_{task}" if variant == "shapegen" else f"policy_{task}_{variant}"
        zarrs[variant] = [source] + generated_zarrs(config, workspace, demos, name, progress,
                                                    **GENERATED[variant])
    return TaskData(task, demos, zarrs)


def generated_zarrs(config: PolicyDataConfig, workspace: Workspace, demos: Sequence[Path],
                    name: str, progress: bool = True, **request) -> list[Path]:
    """generated/<name>_<i>: ShapeGen's episodes from each demo (generate.run with
    `request`'s GenerateConfig fields, at config's points and scales unless given),
    each made when missing or made with other settings."""
    request = {"scales": config.generation_scales, "table_margin": config.table_margin,
               "replay_filter": config.generation_replay_filter,
               **({} if request.get("nogac") else
                  {"grasp_shift": config.generation_grasp_shift}), **request}
    generated = []
    for index, demo in enumerate(demos):
        path = workspace.generated(f"{name}_{index}")
        wanted = generate.GenerateConfig(
            demo=str(demo), num_points=config.stored_points, out=str(path), figure=False,
            out_dir=str(workspace.results(f"generate_{name}_{index}")), **request)
        if not _generated_current(path, wanted):
            generate.run(wanted, workspace, progress=progress)
        generated.append(path)
    return generated


def _changed(value: dict, reference: dict) -> dict:
    """The entries of `value` that differ from `reference`'s, nested dicts compared
    entry by entry (so a field added later with its default changes nothing)."""
    out = {}
    for name, item in value.items():
        other = reference.get(name)
        if isinstance(item, dict) and isinstance(other, dict):
            item = _changed(item, other)
            if item:
                out[name] = item
        elif item != other:
            out[name] = item
    return out


def quick_policy_config() -> PolicyDataConfig:
    """PolicyDataConfig as --quick sets it (QUICK_POLICY, relative to the tables' config)."""
    return quick_config(PolicyDataConfig(), {k.removeprefix("policy."): v
                                             for k, v in QUICK_POLICY.items()})


def _setting(config: PolicyDataConfig) -> dict:
    """What names a policy's setting, as its JSON record reads back (tuples as lists)."""
    return json.loads(json.dumps({"fit": to_dict(config.fit),
                                  "observation": to_dict(config.observation),
                                  "inference_steps": config.inference_steps}))


def setting_suffix(config: PolicyDataConfig, quick: bool = False) -> str:
    """"" for the tables' own fit, observation and inference steps (PolicyDataConfig's
    defaults, `quick_policy_config` under --quick), else "@" and a key of the fields
    that differ from them."""
    default = quick_policy_config() if quick else PolicyDataConfig()
    changed = _changed(_setting(config), _setting(default))
    return "@" + content_key(json.dumps(changed, sort_keys=True), length=10) if changed else ""


def policy_folder(workspace: Workspace, table: str, task: str, policy: str, seed: int,
                  config: PolicyDataConfig) -> Path:
    """Where `table` keeps `policy`'s seed `seed` for `task`, trained as `config` says
    (module docstring: one folder per setting)."""
    return Path(workspace.root, "policies", *(("quick",) if workspace.quick else ()), table,
                task, policy + setting_suffix(config, workspace.quick), f"seed_{seed}")


def data_key(zarrs: Sequence[Path]) -> str:
    """What identifies a policy's training data: every zarr's states, actions and
    episode ends, and its clouds' shape and first and last frames (a zarr regenerated
    at the same path gets a new key, also when only its clouds changed, as a new crop
    above the table changes them; so does the orbax run its training resumes)."""
    def identity(path):
        points, state, action, ends = read_zarr(path)
        return points.shape, points[0], points[points.shape[0] - 1], state, action, ends

    return content_key(*[identity(p) for p in zarrs])


def recorded_config(cls, recorded):
    """The config of class `cls` that a policy record's dict describes, fields it lacks
    at their defaults (a record written before a field existed was trained as that
    field's default, since a new field's default keeps the old behaviour; so adding an
    option leaves finished policies current); None when the record is not one."""
    if not isinstance(recorded, dict):
        return None
    try:
        return from_dict(cls, recorded)
    except (KeyError, TypeError, ConfigError):  # a field since removed, or a bad value
        return None


def _current(folder: Path, config: PolicyDataConfig, sources: Sequence[Path],
             key: str) -> bool:
    try:
        record = policy_record(folder)
    except DatasetError:  # missing or unreadable: trained again
        return False
    return (recorded_config(PolicyFitConfig, record.get("fit")) == config.fit
            and record.get("sources") == [str(p) for p in sources]
            and record.get("data_key") == key
            and recorded_config(ObservationConfig, record.get("observation"))
            == config.observation
            and record.get("inference_steps") == config.inference_steps)


def trained_policies(config: PolicyDataConfig, workspace: Workspace, table: str,
                     data: TaskData, policies: Sequence[str] = POLICIES,
                     progress: bool = True) -> tuple[dict[tuple[str, int], Path], float]:
    """Every (policy, seed) of `policies` for data.task; those not current (module
    docstring) are trained as one population. Returns ({(policy, seed): folder}, seconds
    of training, 0 when every one was reused)."""
    folders = {(name, seed): policy_folder(workspace, table, data.task, name, seed, config)
               for name in policies for seed in config.seeds}
    keys_of = {name: data_key(data.zarrs[name]) for name in policies}
    keys = [(name, seed) for name, seed in folders
            if not _current(folders[(name, seed)], config, data.zarrs[name], keys_of[name])]
    if not keys:
        return folders, 0.0
    names = list(dict.fromkeys(name for name, _ in keys))
    episodes = {name: load_episodes(data.zarrs[name], config.observation,
                                    cache_dir=workspace.cache()) for name in names}
    checkpoint_dir = None
    if config.fit.checkpoint_every:
        # One folder per training run (its fit, data, observation and members), so an
        # interrupted run resumes and a changed one starts afresh; other runs' are stale.
        root = folders[keys[0]].parent.parent.with_suffix(".ckpt")
        run = content_key(to_dict(config.fit), to_dict(config.observation),
                          [[name, seed] for name, seed in keys],
                          [keys_of[name] for name in names])
        checkpoint_dir = root / run
        for stale in (root.iterdir() if root.is_dir() else ()):
            if stale.name == run:
                continue
            if stale.is_dir():
                shutil.rmtree(stale)
            else:
                stale.unlink()
    began = time.perf_counter()
    trained, _ = train_population(
        [Member(episodes[name], seed) for name, seed in keys], config.fit, config.observation,
        config.inference_steps, checkpoint_dir=checkpoint_dir, progress=progress,
        names=[f"{data.task} {name} {seed}" for name, seed in keys])
    seconds = time.perf_counter() - began
    for (name, seed), policy in zip(keys, trained):
        save_policy(folders[(name, seed)], policy, config.observation,
                    episodes[name].state.shape[1], seed, [str(p) for p in data.zarrs[name]],
                    {"fit": to_dict(config.fit), "stored_points": config.stored_points,
                     "table_margin": config.table_margin,
                     "data_key": keys_of[name],
                     # The population's training time, shared out: what a table reports
                     # when it reuses the policy.
                     "seconds_train": seconds / len(keys)})
    return folders, seconds


def cached_evaluation(folder: Path, cases, views, shape_names: Sequence, layout_names:
                      Sequence, cache_file: Path, seed: int = 0,
                      gripper_deadband: float = 0.0, inference_noise: float = 1.0) -> dict:
    """evaluate_policy's entry for the policy in `folder` on a cell, from cache_file
    when it was judged for this policy record, cell, gripper driver and starting noise
    (inference_noise), by this closed loop's code (evaluation/closed_loop.py and all it
    imports: a changed driver or world rule judges the cell again instead of reprinting
    the old verdicts)."""
    record = policy_record(folder)
    key = content_key(json.dumps(record, sort_keys=True),
                      [str(s) for s in shape_names], [str(d) for d in layout_names],
                      [c.max_steps for c in cases], seed, float(gripper_deadband),
                      code_digest(CLOSED_LOOP_MODULE), float(inference_noise))
    if cache_file.is_file():
        cached = json.loads(cache_file.read_text())
        if cached.get("key") == key:
            return cached["entry"]
    policy, observation = load_policy(folder, inference_noise=inference_noise)
    entry, _ = evaluate_policy(policy, observation, stored_generation(record), cases, views,
                               shape_names, layout_names, jax.random.PRNGKey(seed),
                               gripper_deadband=gripper_deadband)
    save_json({"key": key, "entry": entry}, cache_file)
    return entry


def evaluated_cell(folders: dict[tuple[str, int], Path], policy: str,
                   config: PolicyDataConfig, cases, views, shape_names: Sequence,
                   layout_names: Sequence, rollouts_dir: Path, stem: str,
                   progress: bool = True) -> tuple[dict, list[dict]]:
    """Every seed's `policy` (folders from trained_policies) on one table cell, each
    judged through cached_evaluation (cache rollouts_dir/<stem>_<policy>_<seed>.json).
    Returns (the cell summed over seeds: {success, total, per_instance, per_seed,
    reasons: failure reason -> count, grasp_offset_mm: closed_loop.grasp_offset_summary
    over every seed's rollouts}, each seed's entry)."""
    entries = []
    for seed in config.seeds:
        entry = cached_evaluation(folders[(policy, seed)], cases, views, shape_names,
                                  layout_names, rollouts_dir / f"{stem}_{policy}_{seed}.json",
                                  gripper_deadband=config.gripper_deadband,
                                  inference_noise=config.inference_noise)
        entries.append(entry)
        if progress:
            print(f"{stem} {policy} seed {seed}: {entry['success']}/{entry['total']}, "
                  f"per instance {entry['per_instance']}, failures {entry['reasons']}",
                  flush=True)
    failed = [r["reason"] for e in entries for r in e["rollouts"] if not r["success"]]
    cell = {"success": int(sum(e["success"] for e in entries)),
            "total": int(sum(e["total"] for e in entries)),
            "per_instance": [int(sum(v)) for v in zip(*(e["per_instance"] for e in entries))],
            "per_seed": [int(e["success"]) for e in entries],
            "reasons": {k: failed.count(k) for k in sorted(set(failed))}}
    rollouts = [r for e in entries for r in e["rollouts"]]
    if all("grasp_offset_mm" in r for r in rollouts):  # cells judged before it had none
        cell["grasp_offset_mm"] = grasp_offset_summary([r["grasp_offset_mm"] for r in rollouts])
    return cell, entries
