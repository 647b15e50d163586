"""The real-mesh half of the correspondence benchmark (runs/eval_correspondence.py):
shapes nobody on the project made, as a user brings them.

Real mugs (`mug_dirs`: the 3 ShapeNet mugs of ../shared/meshes/mug, y up, and the 11 of
mug_mimicgen, z up). Every mug is loaded with front_axis "auto", as a user's scan would
be. The `mug_library` mugs (template first) form a library; every other mug is a source
S_a, plugged like a scan (its own W_a0) and mapped onto every library shape. The ground
truth is geometric (shapes/anatomy.py: rim points at four azimuths, handle apex and
junctions, bottom centre), computed on each mesh alone, never from a method; a keypoint
missing on either mesh (a bottomless mug) is skipped for that pair. Errors are in mm
rescaled to a 10 cm mug (S_j's largest extent taken as 10 cm).

Real kettles (`kettle_mesh_dir`, part directories): part-label transfer, both ways.
The surface samples of one kettle carry the labels of their faces; each method maps
them onto the other kettle, where the predicted label is that of the nearest face.
Balanced accuracy: the mean over the parts (body, handle, lid, spout) of the share of
a part's points that land on the same part. The shared-surface accuracy counts a point
as landed when its part is among the parts its image lies on, where an image lies on
every part whose surface is within `kettle_shared_surface` of its nearest surface: the
part files of a real model overlap (kettle_4's body has a top that covers its lid to
within 0.5 mm on 86% of the lid's area, so a point mapped exactly onto that lid has the
body's face nearest and counts as wrong by the nearest face).

ShapeGen uses a 2-shape library of the two
kettles (template S_0 = kettle_names[0], S_1 the other); for a -> b the source kettle a
is plugged like a scan (its own warp W_a0) and mapped with the composite warp W_ab. So
1 -> 0 is refine(W_10(x), S_0) and 0 -> 1 is refine(W_01(refine(W_00'(x), S_0)), S_1),
where the plugged W_00' is learned, not the identity.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import numpy as np

from shapegen_jax.correspondence.baselines import PreparedShape
from shapegen_jax.correspondence.methods import (PAPER_METHOD, MethodSetup, build_library,
                                                 pair_methods, paper_library_config,
                                                 warp_method)
from shapegen_jax.correspondence.metrics import (REFERENCE_SIZE, balanced_accuracy, point_errors,
                                                 shared_surface_accuracy)
from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes.anatomy import MUG_KEYPOINTS, mug_keypoints
from shapegen_jax.shapes.sources import ShapeRecord, from_path, list_mesh_dir


REAL_MUG_DIRS = ("../shared/meshes/mug:y", "../shared/meshes/mug_mimicgen:z")
# 5 of the 14 mugs, the other 9 are the plugged sources: a regular mimicgen mug as the
# template, one ShapeNet mug, and mimicgen mugs of both tall and squat proportions.
REAL_MUG_LIBRARY = ("mimicgen_34ae0b61", "shapenet_1a97f3c83016abca21d0de04f408950f",
                    "mimicgen_8012f52d", "mimicgen_d75af64a", "mimicgen_48e260a6")


@dataclasses.dataclass(frozen=True)
class RealConfig:
    """The real-mesh benchmark: real mugs (keypoints) and real kettles (parts)."""

    mug_dirs: tuple[str, ...] = REAL_MUG_DIRS  # dir:up_axis of each folder; () skips the mugs.
    mug_library: tuple[str, ...] = REAL_MUG_LIBRARY  # library mugs (file stems), template first.
    mug_max_sources: int = 0  # plug at most this many of the other mugs (0: all).
    kettle_mesh_dir: str = "../shared/meshes/kettle"  # real part-labelled kettles; "": skip.
    kettle_names: tuple[str, ...] = ("kettle_1", "kettle_4")  # the two kettles, template first.
    kettle_up_axis: str = "y"  # up axis of the kettle files.
    kettle_front_axis: str = "auto"  # the kettle files' spout axis ("auto": found from geometry).
    kettle_num_points: int = 5000  # labelled surface points per kettle for part transfer.
    # Parts within this distance (metres) of a point's nearest surface all count as its
    # part in the shared-surface accuracy: kettle_4's lid lies within 0.5 mm of its body's
    # top on 86% of its area, so the nearest face there is the body's, not the lid's.
    kettle_shared_surface: float = 0.0005


def load_real_mugs(config: RealConfig) -> list[ShapeRecord]:
    """Every mug of config.mug_dirs, canonical (front_axis auto), in metres."""
    records = []
    for entry in config.mug_dirs:
        directory, sep, up_axis = entry.rpartition(":")
        if not sep or not directory:
            raise ConfigError(f"real.mug_dirs: expected dir:up_axis, got '{entry}'")
        for path in list_mesh_dir(directory):
            records.append(from_path(path, up_axis=up_axis, front_axis="auto",
                                     category="mug"))
    return records


def real_mug_keypoints(config: RealConfig, setup: MethodSetup, progress: bool = True,
                       cache: Path | None = None) -> dict:
    """Keypoint transfer between real mugs (module docstring).

    Returns {"methods": {name: {kp_err_mm_10cm_mean, kp_err_mm_10cm_median,
    per_keypoint: {keypoint: mm at 10 cm}, num_pairs}}, "library": info, "sources",
    "pairs": [{source, target, method, mm_10cm: {keypoint: mm}}], "figure": a
    keypoint_figure row}.
    """
    records = load_real_mugs(config)
    by_name = {r.name: r for r in records}
    missing = [n for n in config.mug_library if n not in by_name]
    if missing or len(config.mug_library) < 2:
        raise ConfigError(f"real.mug_library: needs 2+ of the loaded mugs; not found: {missing}"
                          f" (loaded: {', '.join(sorted(by_name))})")
    sources = [r for r in records if r.name not in config.mug_library]
    if config.mug_max_sources:
        sources = sources[:config.mug_max_sources]
    library, info = build_library([by_name[n] for n in config.mug_library], setup.library,
                                  "mug", setup.seed, progress, cache)
    keypoints = {r.name: mug_keypoints(r.mesh, source=r.source)
                 for r in library.records + sources}
    prepared = {r.name: PreparedShape(r) for r in library.records}
    errors: dict[str, dict[str, list[float]]] = {n: {} for n in setup.names}
    pairs, figure, plug_seconds = [], {}, {}
    for source in sources:
        shape_a = PreparedShape(source)
        began = time.perf_counter()
        plugged = library.plug(source, name=source.name, progress=progress, sample_cache=cache)
        plug_seconds[source.name] = time.perf_counter() - began
        for j, target in enumerate(library.records):
            shared = [k for k in MUG_KEYPOINTS
                      if k in keypoints[source.name] and k in keypoints[target.name]]
            queries = np.stack([keypoints[source.name][k] for k in shared])
            truth = np.stack([keypoints[target.name][k] for k in shared])
            methods = pair_methods(setup.names, shape_a, prepared[target.name], library, j,
                                   warp_method(plugged, j), warp_method(plugged, j, refine=False),
                                   setup.cpd, setup.fpfh)
            for name, method in methods.items():
                predicted = method(queries)
                mm = 1000.0 * point_errors(predicted, truth) * REFERENCE_SIZE / target.metric_size
                for k, value in zip(shared, mm):
                    errors[name].setdefault(k, []).append(float(value))
                pairs.append({"source": source.name, "target": target.name, "method": name,
                              "mm_10cm": dict(zip(shared, mm.tolist()))})
                if source is sources[0] and j == 0:
                    figure.setdefault("predicted", {})[name] = predicted
            if source is sources[0] and j == 0:
                figure.update(category="real mug", source=shape_a, target=prepared[target.name],
                              keypoints_a=queries, truth=truth, names=shared)
            if progress:
                summary = " ".join(f"{p['method']}={np.mean(list(p['mm_10cm'].values())):.1f}"
                                   for p in pairs[-len(methods):])
                print(f"[real mug] {source.name} -> {target.name}: kp mm@10cm {summary}",
                      flush=True)
    info["plug_seconds"] = plug_seconds
    out = {}
    for name, per_kp in errors.items():
        every = np.concatenate([np.asarray(v) for v in per_kp.values()])
        out[name] = {"kp_err_mm_10cm_mean": float(every.mean()),
                     "kp_err_mm_10cm_median": float(np.median(every)),
                     "per_keypoint": {k: float(np.mean(v)) for k, v in per_kp.items()},
                     "num_pairs": len(sources) * len(library.records)}
    return {"methods": out, "library": info, "sources": [s.name for s in sources],
            "pairs": pairs, "figure": figure}


def kettle_part_transfer(config: RealConfig, setup: MethodSetup, progress: bool = True,
                         cache: Path | None = None) -> dict:
    """Part-label transfer between the two real kettles, both ways (module docstring).

    Returns {"methods": {name: {"balanced_acc", "balanced_acc_shared", "directions":
    {"a->b": {balanced_acc, per_part, balanced_acc_shared, per_part_shared, accuracy,
    seconds}}}}, "library": info}.
    """
    mesh_dir = Path(config.kettle_mesh_dir)
    if len(config.kettle_names) != 2:
        raise ConfigError(f"kettle_names: need exactly 2 kettles, got {config.kettle_names}")
    records = [from_path(mesh_dir / n, up_axis=config.kettle_up_axis,
                         front_axis=config.kettle_front_axis or None, category="kettle")
               for n in config.kettle_names]
    for r in records:
        if r.part_names is None:
            raise ConfigError(f"{r.source}: kettle part transfer needs a directory of part "
                              "meshes (body, handle, lid, spout)")
    part_names = list(records[0].part_names)
    if list(records[1].part_names) != part_names:
        raise ConfigError(f"kettles have different parts: {part_names} vs "
                          f"{list(records[1].part_names)}")
    names = setup.names
    library, info = build_library(records, setup.library, "kettle", setup.seed, progress,
                                   cache)
    paper_library = None
    if PAPER_METHOD in names:
        paper_config = paper_library_config(setup.library, setup.paper, library.records[0],
                                            cache)
        paper_library, info["paper"] = build_library(records, paper_config, "kettle",
                                                      setup.seed, progress, cache)
    prepared = [PreparedShape(r) for r in library.records]

    # Each direction a -> b plugs kettle a as the scan and maps with W_ab, as the
    # procedural benchmark does.
    warps, plug_seconds = {}, {}
    for tag, lib in (("", library), ("paper", paper_library)):
        if lib is None:
            continue
        for a, b in ((0, 1), (1, 0)):
            began = time.perf_counter()
            plugged = lib.plug(lib.records[a], name=f"{lib.records[a].name}_scan",
                               progress=progress, sample_cache=cache)
            plug_seconds[tag] = plug_seconds.get(tag, 0.0) + time.perf_counter() - began
            warps.setdefault(tag, {})[(a, b)] = (warp_method(plugged, b),
                                                 warp_method(plugged, b, refine=False))
    info["plug_seconds"] = plug_seconds

    out: dict = {name: {"directions": {}} for name in names}
    transfer_figure = {}
    for a, b in ((0, 1), (1, 0)):
        shape_a, shape_b = prepared[a], prepared[b]
        points_unit, _ = shape_a.surface_samples(config.kettle_num_points, setup.seed + a)
        points = shape_a.record.normalization.to_metric(points_unit)
        truth = shape_a.part_labels(points)
        refined, unrefined = warps[""][(a, b)]
        methods = pair_methods(names, shape_a, shape_b, library, b, refined, unrefined,
                               setup.cpd, setup.fpfh,
                               paper_warp=warps["paper"][(a, b)][0] if "paper" in warps else None)
        for name, method in methods.items():
            began = time.perf_counter()
            predicted = method(points)
            seconds = time.perf_counter() - began
            labels = shape_b.part_labels(predicted)
            acc, per_part = balanced_accuracy(labels, truth, labels=range(len(part_names)))
            shared, per_part_shared = shared_surface_accuracy(
                truth, shape_b.near_parts(predicted, config.kettle_shared_surface),
                labels=range(len(part_names)))
            key = f"{shape_a.name}->{shape_b.name}"
            out[name]["directions"][key] = {
                "balanced_acc": acc, "per_part": {part_names[k]: v for k, v in per_part.items()},
                "balanced_acc_shared": shared,
                "per_part_shared": {part_names[k]: v for k, v in per_part_shared.items()},
                "accuracy": float(np.mean(labels == truth)), "seconds": seconds}
            if a == 0:
                transfer_figure[name] = (predicted, labels)
            if progress:
                print(f"[kettle parts] {key} {name}: balanced acc {100 * acc:.1f}%", flush=True)
        if a == 0:
            transfer_figure["_truth"] = (points, truth)
    plug_of = {"shapegen": "", "shapegen_norefine": "", PAPER_METHOD: "paper"}
    for name in names:
        directions = out[name]["directions"].values()
        for metric in ("balanced_acc", "balanced_acc_shared"):
            out[name][metric] = float(np.mean([d[metric] for d in directions]))
        # The shapegen variants need the plug warps.
        out[name]["seconds"] = (float(sum(d["seconds"] for d in directions))
                                + plug_seconds.get(plug_of.get(name), 0.0))
    info["part_names"] = part_names
    return {"methods": out, "library": info, "figure": transfer_figure,
            "shapes": prepared}


def evaluate_real(config: RealConfig, setup: MethodSetup, progress: bool = True,
                  cache: Path | None = None) -> dict:
    """Both real sections; a section whose meshes are not configured is skipped.

    Returns {"methods": {name: {mug_kp_err_mm_10cm_mean, mug_per_keypoint,
    kettle_balanced_acc, kettle_balanced_acc_shared, kettle_directions}}, "mug": ...,
    "kettle": ...} (JSON-able, the figure data under the private keys "_mug_figure" and
    "_kettle")."""
    mug = real_mug_keypoints(config, setup, progress, cache) if config.mug_dirs else None
    kettle = None
    if config.kettle_mesh_dir:
        if not Path(config.kettle_mesh_dir).is_dir():
            raise ConfigError(f"{config.kettle_mesh_dir}: kettle mesh directory does not "
                              "exist (pass --real_kettle_mesh_dir='' to skip the real kettles)")
        kettle = kettle_part_transfer(config, setup, progress, cache)
    methods = {}
    for name in setup.names:
        entry = {}
        if mug:
            m = mug["methods"][name]
            entry.update(mug_kp_err_mm_10cm_mean=m["kp_err_mm_10cm_mean"],
                         mug_kp_err_mm_10cm_median=m["kp_err_mm_10cm_median"],
                         mug_per_keypoint=m["per_keypoint"])
        if kettle:
            k = kettle["methods"][name]
            entry.update(kettle_balanced_acc=k["balanced_acc"],
                         kettle_balanced_acc_shared=k["balanced_acc_shared"],
                         kettle_directions=k["directions"])
        methods[name] = entry
    out = {"methods": methods, "_kettle": kettle}
    if mug:
        out["mug"] = {key: mug[key] for key in ("library", "sources", "pairs")}
        out["_mug_figure"] = mug["figure"]
    if kettle:
        out["kettle"] = {"library": kettle["library"]}
    return out
