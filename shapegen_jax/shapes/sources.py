"""One record per shape, whatever it came from: a procedural family member, a mesh file,
a directory of part files, or a trimesh already in memory.

Everything downstream (SDF fitting, warps, the Shape Library) takes `ShapeRecord`s, so
the only place that knows about sources is here.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterable, Union

import numpy as np
import trimesh

from shapegen_jax.errors import ConfigError, MeshLoadError
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.mesh_io import (MESH_EXTENSIONS, Normalization, load_shape,
                                         normalize_to_unit_cube, validate_mesh)
from shapegen_jax.shapes.procedural import ProceduralShape


@dataclasses.dataclass(eq=False)
class ShapeRecord:
    """A shape ready for fitting.

    Attributes:
      name: unique, file-name-safe name ("mug_00003", a file stem, ...).
      source: where it came from ("procedural:mug:3", a path, or "<memory>").
      mesh: trimesh in metres, canonical object frame.
      normalization: metres -> unit cube (u = scale * x + offset).
      mesh_unit: the same mesh in the unit cube.
      face_parts: [F] int part label per face of `mesh`, or None.
      part_names: names of the part labels, or None.
      procedural: the ProceduralShape (ground truth keypoints, correspondence), or None.
    """

    name: str
    source: str
    mesh: trimesh.Trimesh
    normalization: Normalization
    mesh_unit: trimesh.Trimesh
    face_parts: np.ndarray | None = None
    part_names: tuple[str, ...] | None = None
    procedural: ProceduralShape | None = None

    @property
    def metric_size(self) -> float:
        """Largest bounding-box extent in metres."""
        return float(np.max(self.mesh.extents))


def _record(name: str, source: str, mesh: trimesh.Trimesh, **kwargs) -> ShapeRecord:
    mesh_unit, normalization = normalize_to_unit_cube(mesh)
    return ShapeRecord(name=name, source=source, mesh=mesh, normalization=normalization,
                       mesh_unit=mesh_unit, **kwargs)


PROCEDURAL_PREFIX = "procedural"


def procedural_identity(source: str) -> tuple[str, int] | None:
    """(category, seed) of a record's source "procedural:<category>:<seed>", or None for
    any other source (a path, "<memory>")."""
    prefix, _, rest = source.partition(":")
    category, _, seed = rest.partition(":")
    if prefix != PROCEDURAL_PREFIX or not category or not seed.isdigit():
        return None
    return category, int(seed)


def from_procedural(shape: ProceduralShape) -> ShapeRecord:
    """Record of a procedural family member (already metric and canonical)."""
    return _record(shape.name, f"{PROCEDURAL_PREFIX}:{shape.category}:{shape.seed}", shape.mesh,
                   face_parts=shape.face_parts, part_names=tuple(shape.part_names),
                   procedural=shape)


def from_path(path: str | os.PathLike, up_axis: str = "z", front_axis: str | None = "auto",
              metric_size: float | None = None, category: str | None = None) -> ShapeRecord:
    """Record of a mesh file or part directory, moved to metres and the canonical frame.
    front_axis "auto" (the default) finds the handle or spout from the geometry and
    needs the category (mesh_io.load_shape)."""
    path = Path(path)
    mesh, info = load_shape(path, up_axis=up_axis, front_axis=front_axis,
                            metric_size=metric_size, category=category)
    parts = tuple(info.part_names) if info.part_names is not None else None
    return _record(path.stem if path.is_file() else path.name, str(path), mesh,
                   face_parts=info.face_parts, part_names=parts)


def from_trimesh(mesh: trimesh.Trimesh, name: str) -> ShapeRecord:
    """Record of an in-memory mesh, taken as already metric and canonical."""
    validate_mesh(mesh, source=f"<mesh {name}>")
    return _record(name, "<memory>", mesh)


ShapeLike = Union[ShapeRecord, ProceduralShape, trimesh.Trimesh, str, os.PathLike]


def as_record(item: ShapeLike, name: str | None = None, up_axis: str = "z",
              front_axis: str | None = "auto", metric_size: float | None = None,
              category: str | None = None) -> ShapeRecord:
    """Any accepted shape input as a ShapeRecord."""
    if isinstance(item, ShapeRecord):
        return item
    if isinstance(item, ProceduralShape):
        return from_procedural(item)
    if isinstance(item, trimesh.Trimesh):
        return from_trimesh(item, name or "mesh")
    if isinstance(item, (str, os.PathLike)):
        return from_path(item, up_axis=up_axis, front_axis=front_axis,
                         metric_size=metric_size, category=category)
    raise ConfigError(f"cannot use {type(item).__name__} as a shape: give a path, a "
                      "trimesh.Trimesh, a ProceduralShape or a ShapeRecord")


def list_mesh_dir(mesh_dir: str | os.PathLike) -> list[Path]:
    """Shapes in a directory: mesh files, and sub-directories of part files, sorted."""
    mesh_dir = Path(mesh_dir)
    if not mesh_dir.is_dir():
        raise MeshLoadError(f"{mesh_dir}: mesh directory does not exist")
    entries = []
    for entry in sorted(mesh_dir.iterdir()):
        if entry.is_file() and entry.suffix.lower() in MESH_EXTENSIONS:
            entries.append(entry)
        elif entry.is_dir() and any(p.suffix.lower() in MESH_EXTENSIONS for p in entry.iterdir()):
            entries.append(entry)
    if not entries:
        raise MeshLoadError(f"{mesh_dir}: no mesh files ({', '.join(MESH_EXTENSIONS)}) or "
                            "part directories in it")
    return entries


def procedural_records(category: str, seeds: Iterable[int]) -> list[ShapeRecord]:
    """Records of procedural family members."""
    return [from_procedural(procedural.make_shape(category, int(s))) for s in seeds]


def resolve_shapes(category: str, num_shapes: int, first_seed: int = 0, mesh_dir: str = "",
                   up_axis: str = "z", front_axis: str | None = "auto",
                   metric_size: float | None = None, where: str = "") -> list[ShapeRecord]:
    """The shapes an experiment runs on: the first `num_shapes` of `mesh_dir` if given,
    else procedural members with seeds first_seed, first_seed + 1, ... (only those whose
    params match `where`, see `matching_seeds`)."""
    if num_shapes <= 0:
        raise ConfigError(f"num_shapes must be positive, got {num_shapes}")
    if mesh_dir:
        paths = list_mesh_dir(mesh_dir)[:num_shapes]
        return [from_path(p, up_axis=up_axis, front_axis=front_axis, metric_size=metric_size,
                          category=category) for p in paths]
    procedural.family(category)  # unknown categories fail here, with the known ones named
    return procedural_records(category, matching_seeds(category, num_shapes, first_seed, where))


def matching_seeds(category: str, count: int, first_seed: int = 0, where: str = "",
                   max_scan: int = 1000) -> list[int]:
    """The first `count` seeds from first_seed on whose params match `where`.

    where: "" (every seed) or "key=value[,key=value]" on procedural.sample_params, e.g.
      "handle_style=side": a side-handled kettle library, since a gripper trajectory
      that holds a side handle cannot transfer to a top handle by translation.
    """
    if not where:
        return list(range(first_seed, first_seed + count))
    wanted = {}
    for clause in where.split(","):
        key, sep, value = clause.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"where: expected key=value[,key=value], got '{where}'")
        wanted[key.strip()] = value.strip()
    example = procedural.sample_params(category, first_seed)
    unknown = sorted(set(wanted) - set(example))
    if unknown:
        raise ConfigError(f"where: {category} params have no {', '.join(unknown)}; they "
                          f"have {', '.join(sorted(example))}")
    seeds = []
    for seed in range(first_seed, first_seed + max_scan):
        params = procedural.sample_params(category, seed)
        if all(str(params[k]) == v for k, v in wanted.items()):
            seeds.append(seed)
            if len(seeds) == count:
                return seeds
    raise ConfigError(f"where: only {len(seeds)} of seeds {first_seed}..{first_seed + max_scan - 1} "
                      f"match '{where}' for {category}, {count} needed")
