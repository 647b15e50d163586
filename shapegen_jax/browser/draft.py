"""The annotation being edited in the annotation tool: plain data with an undo history.

The draft holds what annotation.json will hold (the paper's schema, points in metres in
each mesh FILE's frame), and nothing is validated while editing: a half-made annotation
(a "rigid" entry with one point so far) is a normal state. Validation happens on save,
through the project's one validator (demo.with_annotation), so the tool can never write
a file that load_demo would refuse.

    draft = AnnotationDraft.from_json(read_json("demo/annotation.json"))
    draft.set_gripper_keypoint("mug", [0.04, 0.0, 0.05])
    i = draft.add_functional("mug", tstamp=120, mode="simple")
    draft.add_point("mug", i, [0.0, 0.0, 0.1])
    draft.undo()                                 # the point is gone again
    draft.to_json()                              # the paper's schema

Every edit is one undo step; undo restores the whole previous state (annotations are a
few kilobytes, so snapshots are simpler and safer than inverse operations).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, Sequence

import numpy as np

from shapegen_jax.demo.annotation import MODES
from shapegen_jax.errors import DemoFormatError

DITTO = "ditto"
ENTRY_MODES = (*MODES, DITTO)


@dataclasses.dataclass
class EntryDraft:
    """One functional entry being edited.

    Attributes:
      tstamp: frame index.
      mode: "simple", "rigid" or "ditto".
      points: [[x, y, z], ...] metres, the object's mesh-file frame (unused for ditto).
      anchor_object: the anchor object's name, or None.
      anchor_points: [[x, y, z], ...] in the anchor object's mesh-file frame.
    """

    tstamp: int
    mode: str
    points: list = dataclasses.field(default_factory=list)
    anchor_object: str | None = None
    anchor_points: list = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        if self.mode == DITTO:
            return {"tstamp": int(self.tstamp), "keypoints": DITTO}
        entry: dict[str, Any] = {"tstamp": int(self.tstamp),
                                 "keypoints": {"mode": self.mode,
                                               "points": [list(p) for p in self.points]}}
        if self.anchor_object is not None:
            entry["anchor"] = {"object": self.anchor_object,
                               "points": [list(p) for p in self.anchor_points]}
        return entry

    def label(self, index: int) -> str:
        """What the entry list shows: '#1 t=120 rigid, 3 points, anchor mug_static'."""
        if self.mode == DITTO:
            return f"#{index} t={self.tstamp} ditto"
        text = f"#{index} t={self.tstamp} {self.mode}, {len(self.points)} point" + (
            "" if len(self.points) == 1 else "s")
        if self.anchor_object is not None:
            text += f", anchor {self.anchor_object} ({len(self.anchor_points)})"
        return text


@dataclasses.dataclass
class ObjectDraft:
    """`objects.<name>` being edited (gripper_keypoint: [x, y, z] or None). An object
    without a keypoint writes "gripper_keypoint": null only if its file did
    (`keypoint_listed`), so a round trip leaves the file as it was."""

    category: str
    gripped: bool
    gripper_keypoint: list | None = None
    functionals: list = dataclasses.field(default_factory=list)
    keypoint_listed: bool = False

    def to_json(self) -> dict:
        out: dict[str, Any] = {"category": self.category, "gripped": bool(self.gripped)}
        if self.gripper_keypoint is not None or self.keypoint_listed:
            out["gripper_keypoint"] = (None if self.gripper_keypoint is None
                                       else [list(self.gripper_keypoint)])
        out["functionals"] = [f.to_json() for f in self.functionals]
        return out


def _point(value: Sequence[float]) -> list:
    point = [float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1)]
    if len(point) != 3 or not np.all(np.isfinite(point)):
        raise DemoFormatError(f"a point must be 3 finite numbers, got {value!r}")
    return point


def _object_draft(raw: dict) -> ObjectDraft:
    """One `objects.<name>` entry of the file as an ObjectDraft."""
    keypoint = raw.get("gripper_keypoint")
    if keypoint is not None and len(keypoint) == 0:
        keypoint = None
    if keypoint is not None:
        keypoint = _point(np.asarray(keypoint, dtype=np.float64).reshape(-1, 3)[0])
    entries = []
    for entry in raw.get("functionals", []):
        keypoints = entry["keypoints"]
        if keypoints == DITTO:
            entries.append(EntryDraft(int(entry["tstamp"]), DITTO))
            continue
        anchor = entry.get("anchor") or {}
        entries.append(EntryDraft(
            int(entry["tstamp"]), str(keypoints["mode"]),
            [_point(p) for p in keypoints.get("points", [])],
            anchor.get("object"), [_point(p) for p in anchor.get("points", [])]))
    return ObjectDraft(str(raw.get("category", "")), bool(raw.get("gripped", False)),
                       keypoint, entries, keypoint_listed="gripper_keypoint" in raw)


class AnnotationDraft:
    """An editable annotation (module docstring). `objects` maps name -> ObjectDraft in
    file order; `other_foreground_objects` is kept as read."""

    def __init__(self, objects: dict[str, ObjectDraft],
                 other_foreground_objects: Sequence[str] = ()):
        self.objects = dict(objects)
        self.other_foreground_objects = list(other_foreground_objects)
        self._history: list[tuple[dict, list]] = []

    # ------------------------------------------------------------------ reading, writing

    @classmethod
    def from_json(cls, data: Any) -> "AnnotationDraft":
        """A draft of annotation.json's parsed `data`. Reads the file's own structure
        (ditto entries stay ditto); it need not be valid, so a broken file can be opened
        and mended. Raises DemoFormatError where the structure is not the schema's."""
        if not isinstance(data, dict) or not isinstance(data.get("objects"), dict):
            raise DemoFormatError("annotation.json: objects: missing or not an object")
        objects = {}
        for name, raw in data["objects"].items():
            try:
                objects[name] = _object_draft(raw)
            except (KeyError, TypeError, ValueError, AttributeError, IndexError) as error:
                raise DemoFormatError(f"annotation.json: objects.{name}: cannot be opened "
                                      f"for editing ({type(error).__name__}: {error})") from None
        return cls(objects, data.get("other_foreground_objects", []))

    @classmethod
    def empty(cls, categories: dict[str, str]) -> "AnnotationDraft":
        """A new annotation of a demo's objects (name -> category), none gripped yet."""
        return cls({name: ObjectDraft(category, False) for name, category in categories.items()})

    def to_json(self) -> dict:
        """The paper's schema (new lists and numbers, so later edits do not change it;
        not yet validated)."""
        return {"objects": {name: obj.to_json() for name, obj in self.objects.items()},
                "other_foreground_objects": list(self.other_foreground_objects)}

    # ------------------------------------------------------------------------- editing

    def _checkpoint(self) -> None:
        self._history.append((copy.deepcopy(self.objects),
                              list(self.other_foreground_objects)))

    @property
    def can_undo(self) -> bool:
        return bool(self._history)

    def undo(self) -> bool:
        """Restores the state before the last edit; False when there is nothing to undo."""
        if not self._history:
            return False
        self.objects, self.other_foreground_objects = self._history.pop()
        return True

    def _object(self, name: str) -> ObjectDraft:
        if name not in self.objects:
            raise DemoFormatError(f"annotation: no object '{name}'; objects: "
                                  + ", ".join(self.objects))
        return self.objects[name]

    def _entry(self, name: str, index: int) -> EntryDraft:
        entries = self._object(name).functionals
        if not 0 <= index < len(entries):
            raise DemoFormatError(f"annotation: objects.{name}.functionals[{index}]: no such "
                                  f"entry ({len(entries)} entries)")
        return entries[index]

    def add_object(self, name: str, category: str) -> None:
        """Starts annotating an object the file did not list (not gripped, no entries)."""
        if name in self.objects:
            raise DemoFormatError(f"annotation: objects.{name}: already annotated")
        self._checkpoint()
        self.objects[name] = ObjectDraft(category, False)

    def set_gripped(self, name: str, gripped: bool) -> None:
        self._object(name)
        self._checkpoint()
        self.objects[name].gripped = bool(gripped)

    def set_gripper_keypoint(self, name: str, point: Sequence[float] | None) -> None:
        """Sets x_g (None clears it). A gripper keypoint makes the object gripped."""
        self._object(name)
        value = None if point is None else _point(point)
        self._checkpoint()
        self.objects[name].gripper_keypoint = value
        if value is not None:
            self.objects[name].gripped = True

    def add_functional(self, name: str, tstamp: int, mode: str = "simple") -> int:
        """A new entry at frame `tstamp`, placed in tstamp order. Returns its index."""
        if mode not in ENTRY_MODES:
            raise DemoFormatError(f"annotation: mode {mode!r} unknown; known: "
                                  + ", ".join(ENTRY_MODES))
        entries = self._object(name).functionals
        self._checkpoint()
        index = sum(1 for e in entries if e.tstamp <= tstamp)
        entries.insert(index, EntryDraft(int(tstamp), mode))
        return index

    def delete_functional(self, name: str, index: int) -> None:
        self._entry(name, index)
        self._checkpoint()
        del self.objects[name].functionals[index]

    def move_functional(self, name: str, index: int, tstamp: int) -> int:
        """Gives entry `index` a new tstamp and re-sorts. Returns its new index."""
        entry = self._entry(name, index)
        self._checkpoint()
        entries = self.objects[name].functionals
        entry = entries.pop(index)
        entry.tstamp = int(tstamp)
        new_index = sum(1 for e in entries if e.tstamp <= tstamp)
        entries.insert(new_index, entry)
        return new_index

    def set_mode(self, name: str, index: int, mode: str) -> None:
        if mode not in ENTRY_MODES:
            raise DemoFormatError(f"annotation: mode {mode!r} unknown; known: "
                                  + ", ".join(ENTRY_MODES))
        self._entry(name, index)
        self._checkpoint()
        self.objects[name].functionals[index].mode = mode

    def set_anchor(self, name: str, index: int, anchor_object: str | None) -> None:
        """Anchors entry `index` to another object (None removes the anchor and its
        points)."""
        self._entry(name, index)
        if anchor_object is not None:
            self._object(anchor_object)
        self._checkpoint()
        entry = self.objects[name].functionals[index]
        if anchor_object != entry.anchor_object:
            entry.anchor_points = []
        entry.anchor_object = anchor_object

    def add_point(self, name: str, index: int, point: Sequence[float],
                  anchor: bool = False) -> None:
        """Appends a point to entry `index`'s points (or to its anchor points)."""
        entry = self._entry(name, index)
        if anchor and entry.anchor_object is None:
            raise DemoFormatError(f"annotation: objects.{name}.functionals[{index}]: has no "
                                  "anchor object to add anchor points to")
        value = _point(point)
        self._checkpoint()
        entry = self.objects[name].functionals[index]
        (entry.anchor_points if anchor else entry.points).append(value)

    def remove_last_point(self, name: str, index: int, anchor: bool = False) -> bool:
        """Removes entry `index`'s last point (or anchor point); False if it has none."""
        entry = self._entry(name, index)
        if not (entry.anchor_points if anchor else entry.points):
            return False
        self._checkpoint()
        entry = self.objects[name].functionals[index]
        (entry.anchor_points if anchor else entry.points).pop()
        return True

    def labels(self, name: str) -> list[str]:
        """The entry list of object `name`, one label per entry."""
        return [e.label(i) for i, e in enumerate(self._object(name).functionals)]


__all__ = ["DITTO", "ENTRY_MODES", "AnnotationDraft", "EntryDraft", "ObjectDraft"]
