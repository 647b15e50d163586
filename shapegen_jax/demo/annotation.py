"""annotation.json: the paper's annotation schema (appendix "Annotation Procedure").

    {"objects": {"mug_pink": {
        "category": "mug", "gripped": true,
        "gripper_keypoint": [[x, y, z]],                  # or [x, y, z]; may be null if not gripped
        "functionals": [
            {"tstamp": 0,   "keypoints": {"mode": "simple", "points": [[x, y, z]]}},
            {"tstamp": 100, "keypoints": "ditto"},
            {"tstamp": 115, "keypoints": {"mode": "rigid", "points": [[...], [...], [...]]},
             "anchor": {"object": "mug_static", "points": [[x, y, z]]}}]}},
     "other_foreground_objects": ["tree"]}

Points are in metres, in the object's mesh frame (meshes/<name>.obj, the frame the
annotator clicks in). `load_demo` moves them into the object's canonical frame.

"ditto" reuses the previous entry's mode, points and anchor (the paper: "using the
same keypoints entry as the previous one"); interpolating between an entry and its
ditto copy holds the alignment constant.

Extension (not in the paper): a functional may carry "anchor": {"object", "points"},
points in the anchor object's own mesh frame. pour_water uses it to align the kettle's
spout to a rim point of the static mug in camera space (the paper's T-hat).

"other_foreground_objects" may be omitted (taken as []).

Every problem raises DemoFormatError with one line "<source>: <field>: <problem>",
e.g. "demo/annotation.json: objects.mug.functionals[1].tstamp: 40 is not after 50".
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from shapegen_jax.errors import DemoFormatError
from shapegen_jax.geometry import transforms as T

MODES = ("simple", "rigid")
# Kabsch needs three points that span a plane; fewer leave a rotation undetermined.
RIGID_MIN_POINTS = 3
# Three rigid points closer than this (metres) to one line leave the rotation about that
# line undetermined: second singular value of the centred points over sqrt(P).
RIGID_MIN_SPREAD = 1e-4


@dataclasses.dataclass(frozen=True)
class Functional:
    """One entry of `functionals`.

    Attributes:
      tstamp: frame index t_i in [0, L-1].
      mode: one of MODES.
      points: [P, 3] float64 metres, the keypoints P_{t_i} in the object's frame.
      ditto: True when the file said "ditto" (mode/points/anchor copied from the
        previous entry).
      anchor_object: name of the annotated object the anchor points belong to, or None.
      anchor_points: [Q, 3] float64 metres in the anchor object's frame, or None.
    """

    tstamp: int
    mode: str
    points: np.ndarray
    ditto: bool
    anchor_object: str | None = None
    anchor_points: np.ndarray | None = None

    def to_json(self) -> dict:
        """The file entry: "ditto" entries are written back as "ditto"."""
        if self.ditto:
            return {"tstamp": int(self.tstamp), "keypoints": "ditto"}
        entry: dict[str, Any] = {
            "tstamp": int(self.tstamp),
            "keypoints": {"mode": self.mode, "points": _to_lists(self.points)}}
        if self.anchor_object is not None:
            entry["anchor"] = {"object": self.anchor_object,
                               "points": _to_lists(self.anchor_points)}
        return entry


@dataclasses.dataclass(frozen=True)
class ObjectAnnotation:
    """`objects.<name>`.

    Attributes:
      name: the object's name (key in meta.json objects, poses/, masks/, meshes/).
      category: e.g. "mug".
      gripped: whether the gripper holds it during the demo.
      gripper_keypoint: [3] float64 metres in the object's frame, or None (allowed only
        when not gripped).
      functionals: entries in strictly increasing tstamp order.
    """

    name: str
    category: str
    gripped: bool
    gripper_keypoint: np.ndarray | None
    functionals: tuple[Functional, ...]

    def to_json(self) -> dict:
        return {
            "category": self.category,
            "gripped": bool(self.gripped),
            "gripper_keypoint": (None if self.gripper_keypoint is None
                                 else [_to_lists(self.gripper_keypoint)]),
            "functionals": [f.to_json() for f in self.functionals],
        }


@dataclasses.dataclass(frozen=True)
class Annotation:
    """The whole annotation.json.

    Attributes:
      objects: name -> ObjectAnnotation, in file order.
      other_foreground_objects: names of foreground things that are neither the arm nor
        an annotated object (informational).
    """

    objects: dict[str, ObjectAnnotation]
    other_foreground_objects: tuple[str, ...]

    def to_json(self) -> dict:
        """The paper's schema, JSON-able (lists, floats, bools)."""
        return {"objects": {name: obj.to_json() for name, obj in self.objects.items()},
                "other_foreground_objects": list(self.other_foreground_objects)}

    def transformed(self, transforms: dict[str, np.ndarray]) -> "Annotation":
        """A copy with every point of object `name` mapped by transforms[name] [4, 4]
        (functional points, gripper_keypoint, and anchor points by the ANCHOR object's
        transform). Objects missing from `transforms` keep their points."""
        def apply(name: str, points: np.ndarray | None) -> np.ndarray | None:
            if points is None or name not in transforms:
                return points
            return T.apply(np.asarray(transforms[name], dtype=np.float64), points)

        objects = {}
        for name, obj in self.objects.items():
            functionals = tuple(dataclasses.replace(
                f, points=apply(name, f.points),
                anchor_points=(None if f.anchor_object is None
                               else apply(f.anchor_object, f.anchor_points)))
                for f in obj.functionals)
            keypoint = (None if obj.gripper_keypoint is None
                        else apply(name, obj.gripper_keypoint[None])[0])
            objects[name] = dataclasses.replace(obj, gripper_keypoint=keypoint,
                                                functionals=functionals)
        return Annotation(objects=objects,
                          other_foreground_objects=self.other_foreground_objects)


def _to_lists(points: np.ndarray) -> list:
    return np.asarray(points, dtype=np.float64).tolist()


# ----------------------------------------------------------------------------- parsing


def _fail(source: str, field: str, problem: str) -> DemoFormatError:
    return DemoFormatError(f"{source}: {field}: {problem}")


def _points(value: Any, source: str, field: str, single: bool = False) -> np.ndarray:
    """[[x,y,z], ...] -> [P, 3] float64 (P >= 1). With `single`, also [x,y,z], and
    exactly one point is required."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(source, field, "must be a list of [x, y, z] points") from None
    if single and array.shape == (3,):
        array = array[None]
    if array.ndim != 2 or array.shape[1] != 3 or len(array) == 0:
        expected = "[[x, y, z]] or [x, y, z]" if single else "a non-empty list of [x, y, z]"
        raise _fail(source, field, f"must be {expected}, got shape {array.shape}")
    if single and len(array) != 1:
        raise _fail(source, field, f"must be ONE point, got {len(array)}")
    if not np.all(np.isfinite(array)):
        raise _fail(source, field, "contains NaN or inf")
    return array


def _keys(value: Any, source: str, field: str, required: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise _fail(source, field, f"must be an object, got {type(value).__name__}")
    for key in required:
        if key not in value:
            raise _fail(source, f"{field}.{key}", "missing")
    return value


def _parse_functionals(value: Any, source: str, field: str,
                       num_frames: int | None) -> tuple[Functional, ...]:
    if not isinstance(value, list):
        raise _fail(source, field, f"must be a list, got {type(value).__name__}")
    entries: list[Functional] = []
    for i, raw in enumerate(value):
        here = f"{field}[{i}]"
        raw = _keys(raw, source, here, ("tstamp", "keypoints"))
        tstamp = raw["tstamp"]
        # bool is an int subclass in Python; true/false is never a frame index.
        if isinstance(tstamp, bool) or not isinstance(tstamp, int):
            raise _fail(source, f"{here}.tstamp", f"must be an integer, got {tstamp!r}")
        if tstamp < 0 or (num_frames is not None and tstamp > num_frames - 1):
            limit = "" if num_frames is None else f", {num_frames - 1}"
            raise _fail(source, f"{here}.tstamp", f"{tstamp} is outside [0{limit}]"
                        + ("" if num_frames is None else f" (the demo has {num_frames} frames)"))
        if entries and tstamp <= entries[-1].tstamp:
            raise _fail(source, f"{here}.tstamp",
                        f"{tstamp} is not after the previous entry's {entries[-1].tstamp} "
                        "(tstamps must strictly increase)")
        keypoints = raw["keypoints"]
        if keypoints == "ditto":
            if not entries:
                raise _fail(source, f"{here}.keypoints",
                            '"ditto" in the first entry has no previous entry to copy')
            if "anchor" in raw:
                raise _fail(source, f"{here}.anchor",
                            'a "ditto" entry copies the previous anchor; remove this one')
            entries.append(dataclasses.replace(entries[-1], tstamp=tstamp, ditto=True))
            continue
        if isinstance(keypoints, str):
            raise _fail(source, f"{here}.keypoints",
                        f'must be {{"mode", "points"}} or "ditto", got "{keypoints}"')
        keypoints = _keys(keypoints, source, f"{here}.keypoints", ("mode", "points"))
        mode = keypoints["mode"]
        if mode not in MODES:
            raise _fail(source, f"{here}.keypoints.mode",
                        f"unknown mode {mode!r}; known: " + ", ".join(MODES))
        points = _points(keypoints["points"], source, f"{here}.keypoints.points")
        if mode == "rigid":
            if len(points) < RIGID_MIN_POINTS:
                raise _fail(source, f"{here}.keypoints.points",
                            f'"rigid" needs at least {RIGID_MIN_POINTS} points, got {len(points)}')
            spread = np.linalg.svd(points - points.mean(0), compute_uv=False)[1]
            if spread / np.sqrt(len(points)) < RIGID_MIN_SPREAD:
                raise _fail(source, f"{here}.keypoints.points",
                            '"rigid" points are collinear; the rotation about their line '
                            "is undetermined")
        anchor_object, anchor_points = None, None
        if "anchor" in raw and raw["anchor"] is not None:
            anchor = _keys(raw["anchor"], source, f"{here}.anchor", ("object", "points"))
            anchor_object = anchor["object"]
            if not isinstance(anchor_object, str) or not anchor_object:
                raise _fail(source, f"{here}.anchor.object",
                            f"must be an object name, got {anchor_object!r}")
            anchor_points = _points(anchor["points"], source, f"{here}.anchor.points")
        entries.append(Functional(tstamp=tstamp, mode=mode, points=points, ditto=False,
                                  anchor_object=anchor_object, anchor_points=anchor_points))
    return tuple(entries)


def parse_annotation(data: Any, source: str = "annotation.json",
                     num_frames: int | None = None) -> Annotation:
    """Validates the paper-schema dict `data` (see the module docstring).

    Args:
      data: the parsed JSON.
      source: names the file in error messages.
      num_frames: L; when given, tstamps must lie in [0, L-1].

    Raises DemoFormatError ("<source>: <field>: <problem>") for a missing or mistyped
    field, an unknown mode, a "ditto" first entry, tstamps not strictly increasing or out
    of range, "rigid" with fewer than 3 (or collinear) points, a gripped object without
    gripper_keypoint, an anchor naming an object that is not annotated (or itself), and
    other_foreground_objects that is not a list of strings.
    """
    source = str(source)
    data = _keys(data, source, "<top level>", ("objects",))
    if not isinstance(data["objects"], dict) or not data["objects"]:
        raise _fail(source, "objects", "must be a non-empty object of name -> annotation")
    objects: dict[str, ObjectAnnotation] = {}
    for name, raw in data["objects"].items():
        field = f"objects.{name}"
        raw = _keys(raw, source, field, ("category", "gripped", "functionals"))
        category = raw["category"]
        if not isinstance(category, str) or not category:
            raise _fail(source, f"{field}.category", f"must be a string, got {category!r}")
        gripped = raw["gripped"]
        if not isinstance(gripped, bool):
            raise _fail(source, f"{field}.gripped", f"must be true or false, got {gripped!r}")
        keypoint = raw.get("gripper_keypoint")
        if keypoint is None or (isinstance(keypoint, list) and not keypoint):
            if gripped:
                raise _fail(source, f"{field}.gripper_keypoint",
                            "missing, but the object is gripped (the gripper action "
                            "correction needs it)")
            keypoint = None
        else:
            keypoint = _points(keypoint, source, f"{field}.gripper_keypoint", single=True)[0]
        functionals = _parse_functionals(raw["functionals"], source, f"{field}.functionals",
                                         num_frames)
        objects[name] = ObjectAnnotation(name=name, category=category, gripped=gripped,
                                         gripper_keypoint=keypoint, functionals=functionals)
    for name, obj in objects.items():
        for i, functional in enumerate(obj.functionals):
            if functional.ditto or functional.anchor_object is None:
                continue
            field = f"objects.{name}.functionals[{i}].anchor.object"
            if functional.anchor_object == name:
                raise _fail(source, field, "an anchor must be another object")
            if functional.anchor_object not in objects:
                raise _fail(source, field, f"'{functional.anchor_object}' is not an annotated "
                            "object; known: " + ", ".join(objects))
    others = data.get("other_foreground_objects", [])
    if not isinstance(others, list) or not all(isinstance(o, str) for o in others):
        raise _fail(source, "other_foreground_objects",
                    f"must be a list of strings, got {others!r}")
    return Annotation(objects=objects, other_foreground_objects=tuple(others))


def read_json(path: str | os.PathLike) -> Any:
    """Parses a JSON file; a missing file or bad JSON is one DemoFormatError line."""
    path = Path(path)
    if not path.is_file():
        raise DemoFormatError(f"{path}: file missing")
    try:
        with open(path, encoding="utf-8") as handle:
            return json.load(handle)
    except json.JSONDecodeError as error:
        raise DemoFormatError(
            f"{path}: invalid JSON at line {error.lineno} column {error.colno}: {error.msg}"
        ) from None
    except (OSError, UnicodeDecodeError) as error:
        raise DemoFormatError(f"{path}: cannot be read ({error})") from None


def load_annotation(path: str | os.PathLike, num_frames: int | None = None) -> Annotation:
    """Reads and validates annotation.json (see parse_annotation). Points stay in the
    mesh files' frames; load_demo is what moves them to canonical frames."""
    return parse_annotation(read_json(path), source=str(path), num_frames=num_frames)


__all__ = ["MODES", "Annotation", "Functional", "ObjectAnnotation", "load_annotation",
           "parse_annotation", "read_json"]
