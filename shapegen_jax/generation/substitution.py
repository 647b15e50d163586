"""Step 1 of generation: what replaces the source object in each episode.

For the source object S_a and a library shape j at a scale, a Substitution holds S_j's
mesh at that scale and W_aj of every annotated keypoint (and of x_g); pour_water's
static mug, the anchor object, gets one of its own from its own library. The warp is
anything with the PointMapper interface: a PluggedShape (ShapeGen) or a correspondence
baseline standing in for it.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Collection, Iterator, Protocol, Sequence

import numpy as np
import trimesh

from shapegen_jax.errors import GenerationError, ShapeGenError
from shapegen_jax.library import ShapeLibrary
from shapegen_jax.shapes.sources import ShapeRecord


class PointMapper(Protocol):
    """The correspondence interface generation needs: PluggedShape has it, and so do the
    baselines that stand in for the warp (evaluation/episodes.BaselineMapper).

    Attributes:
      library: the ShapeLibrary whose shapes j the points are mapped onto.
      record: the ShapeRecord of S_a (its mesh sets the relative scale).
    """

    library: ShapeLibrary
    record: ShapeRecord

    def map_points(self, points_a: np.ndarray, j) -> np.ndarray:
        """points_a [N, 3] (S_a's frame, m) -> [J, N, 3] on shapes j (a list), or [N, 3]
        for one index."""


@dataclasses.dataclass(frozen=True)
class Substitution:
    """What replaces the source object in one episode.

    Attributes:
      object_name: the demo object that is replaced.
      shape_name: S_j's name (library name, or anything for tests).
      mesh: S_j at its scale, metres, S_j's canonical frame.
      functional_points: per functional, W_aj[P_f] [P_f, 3] in S_j's (scaled) frame.
      gripper_keypoint: W_aj(x_g) [3], or None when the object is not gripped.
      scale: relative bbox-diagonal scale (0.8, 1.0, 1.2).
      scale_factor: the uniform factor applied to the library mesh.
      anchor: the substitution of the anchor object (pour_water's static mug), or None
        when the anchor object stays as recorded.
      anchor_points: per functional, W_am of its anchor points [Q_f, 3] in the anchor
        substitute's (scaled) frame, or None (no anchor, or the anchor is not substituted).
    """

    object_name: str
    shape_name: str
    mesh: trimesh.Trimesh
    functional_points: tuple[np.ndarray, ...]
    gripper_keypoint: np.ndarray | None
    scale: float = 1.0
    scale_factor: float = 1.0
    anchor: "Substitution | None" = None
    anchor_points: tuple = ()


def mapped_point_sets(demo, object_name: str, anchored_by: str | None = None
                      ) -> list[np.ndarray]:
    """The point sets of an object that its warp W maps, in order: every functional's
    keypoints, then x_g when gripped; for an anchor object (anchored_by: the object
    whose functionals anchor to it), its own functionals, then the anchor points of
    each of anchored_by's functionals that anchor to it. Each is [P, 3]."""
    annotation = demo.annotation.objects[object_name]
    sets = [np.asarray(f.points, np.float64) for f in annotation.functionals]
    if anchored_by is not None:
        sets += [np.asarray(f.anchor_points, np.float64)
                 for f in demo.annotation.objects[anchored_by].functionals
                 if f.anchor_object == object_name]
    elif annotation.gripper_keypoint is not None:
        sets.append(np.asarray(annotation.gripper_keypoint, np.float64)[None])
    return sets


def relative_scale_factor(mesh_j: trimesh.Trimesh, mesh_a: trimesh.Trimesh,
                          scale: float) -> float:
    """The uniform factor that makes mesh_j's bbox diagonal `scale` x mesh_a's."""
    return scale * float(np.linalg.norm(mesh_a.extents)) / float(
        np.linalg.norm(mesh_j.extents))


def scaled_substitution(plugged: PointMapper, j: int, scale: float, demo, object_name: str,
                        mapped: np.ndarray, anchored_by: str | None = None) -> Substitution:
    """Library shape j scaled so its bbox diagonal is `scale` x that of S_a, uniformly
    about its canonical origin (which keeps its base on z = 0 and its body axis); the
    mapped keypoints scale with it. mapped: [M, 3] W_aj of the stacked
    `mapped_point_sets(demo, object_name, anchored_by)`. For an anchor object the anchor
    points go to `anchor_points` of the returned substitution (`attach_anchor` joins it
    to the main one)."""
    library = plugged.library
    record = library.records[j]
    factor = relative_scale_factor(record.mesh, plugged.record.mesh, scale)
    mesh = record.mesh.copy()
    mesh.apply_scale(factor)
    sizes = [len(p) for p in mapped_point_sets(demo, object_name, anchored_by)]
    sets = np.split(np.asarray(mapped) * factor, np.cumsum(sizes)[:-1])
    functionals = demo.annotation.objects[object_name].functionals
    own, rest = tuple(sets[:len(functionals)]), sets[len(functionals):]
    grip = rest[0][0] if rest and anchored_by is None else None
    return Substitution(object_name=object_name, shape_name=record.name, mesh=mesh,
                        functional_points=own, gripper_keypoint=grip, scale=scale,
                        scale_factor=factor,
                        anchor_points=tuple(rest) if anchored_by is not None else ())


def attach_anchor(demo, main: Substitution, anchor: Substitution) -> Substitution:
    """main with its anchor object substituted: anchor_points per main functional (None
    where a functional anchors to nothing, or to another object)."""
    functionals = demo.annotation.objects[main.object_name].functionals
    mapped = iter(anchor.anchor_points)
    per_functional = tuple(next(mapped) if f.anchor_object == anchor.object_name else None
                           for f in functionals)
    return dataclasses.replace(main, anchor=anchor, anchor_points=per_functional)


def choose_object(demo, category: str, requested: str = "") -> str:
    """The annotated demo object to substitute."""
    annotated = demo.annotation.objects
    if requested:
        if requested not in annotated:
            raise GenerationError(f"{demo.root}: object '{requested}' is not annotated; "
                                  "annotated: " + ", ".join(annotated))
        return requested
    matches = [n for n, o in annotated.items() if o.category == category and o.functionals]
    if not matches:
        raise GenerationError(f"{demo.root}: no annotated object of category '{category}' "
                              "(the library's) with functionals; annotated: "
                              + ", ".join(f"{n} ({o.category})" for n, o in annotated.items()))
    gripped = [n for n in matches if annotated[n].gripped]
    return (gripped or matches)[0]


def resolve_shapes(library, names: Sequence[str], include_template: bool) -> list[int]:
    if list(names) in ([], ["all"]):
        return list(range(0 if include_template else 1, library.num_shapes))
    out = []
    for name in names:
        try:
            out.append(library.index(int(name) if str(name).isdigit() else name))
        except ShapeGenError as error:
            raise GenerationError(f"shapes: {error}") from None
    return out


@dataclasses.dataclass(frozen=True)
class AnchorSource:
    """An anchor object (pour_water's static mug) substituted from its own library.

    Episode k of a run gets anchor shape indices[k % n] at scales[(k // n) % len(scales)]
    (n = len(indices)), so every (anchor shape, scale) pair is used before any repeats.

    Attributes:
      plugged: the recorded anchor object plugged into its library.
      object_name: the anchor object's name in the demo.
      anchored_by: the object whose functionals anchor to it.
      indices: anchor-library shape indices; scales: relative bbox diagonals.
      library_dir: where the anchor library was loaded from (for metrics).
    """

    plugged: PointMapper
    object_name: str
    anchored_by: str
    indices: tuple[int, ...]
    scales: tuple[float, ...] = (1.0,)
    library_dir: str = ""

    def pick(self, episode: int) -> tuple[int, int, float]:
        """(row in indices, shape index, scale) of the k-th episode."""
        row = episode % len(self.indices)
        scale = self.scales[(episode // len(self.indices)) % len(self.scales)]
        return row, self.indices[row], scale


def anchor_objects(demo, object_name: str) -> list[str]:
    """Objects that object_name's functionals anchor to, in order of first use."""
    functionals = demo.annotation.objects[object_name].functionals
    return list(dict.fromkeys(f.anchor_object for f in functionals if f.anchor_object))


def substitutions(demo, plugged: PointMapper, object_name: str, indices: Sequence[int],
                  scales: Sequence[float], anchor: AnchorSource | None = None,
                  timings: dict | None = None,
                  episodes: Collection[int] | None = None) -> Iterator[Substitution]:
    """Step 1 for every (shape, scale), shapes outer: W_aj of all keypoints of all
    shapes in one vmapped call (and of the anchor's through its own library).

    episodes: the ordinals (in that shapes-outer order) to yield, None: all. An
    episode's substitution depends on its ordinal only, not on which others are made,
    so a run split over processes makes the same episodes as one process."""
    timings = timings if timings is not None else {}
    for scale in scales:
        if scale <= 0:
            raise GenerationError(f"scales: must be > 0, got {scale}")
    began = time.perf_counter()
    stacked = np.concatenate(mapped_point_sets(demo, object_name), 0)
    mapped_all = np.asarray(plugged.map_points(stacked, list(indices)))  # [J, M, 3]
    if anchor is not None:
        anchor_stacked = np.concatenate(mapped_point_sets(demo, anchor.object_name,
                                                          anchored_by=object_name), 0)
        anchor_mapped = np.asarray(anchor.plugged.map_points(anchor_stacked,
                                                             list(anchor.indices)))
    timings["correspondence"] = timings.get("correspondence", 0.0) + (
        time.perf_counter() - began)
    episode = -1
    for row, j in enumerate(indices):
        for scale in scales:
            episode += 1
            if episodes is not None and episode not in episodes:
                continue
            sub = scaled_substitution(plugged, j, scale, demo, object_name, mapped_all[row])
            if anchor is not None:
                anchor_row, m, anchor_scale = anchor.pick(episode)
                sub = attach_anchor(demo, sub, scaled_substitution(
                    anchor.plugged, m, anchor_scale, demo, anchor.object_name,
                    anchor_mapped[anchor_row], anchored_by=object_name))
            yield sub
