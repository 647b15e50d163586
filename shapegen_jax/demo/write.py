"""Writes a source-demo folder (the embedded world's recorder and importers of real
recordings use it), and validates it by loading it back."""

from __future__ import annotations

import json
import os
from pathlib import Path
import re
import shutil
from typing import Any, Mapping

import cv2
import numpy as np
import trimesh

from shapegen_jax.demo.annotation import Annotation, parse_annotation
from shapegen_jax.demo.load import load_demo
from shapegen_jax.demo.schema import (ACTIONS_FILE, ANNOTATION_FILE, CameraMeta,
                                      DEFAULT_FRONT_AXIS, DEFAULT_UP_AXIS, DEMO_ENTRIES,
                                      DEPTH_DIR, EMPTY_DEPTH_FILE, GRIPPER_FILE, MASKS_DIR,
                                      MESHES_DIR, META_FILE, POSES_DIR, RGB_DIR)
from shapegen_jax.errors import DemoFormatError

def _json_default(value: Any) -> Any:
    """numpy arrays and scalars in an annotation dict become JSON lists and numbers."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON-serializable")


# An innermost list of numbers: "[\n  1.0,\n  2.0\n]" as json.dumps(indent=2) writes it.
_NUMBER_LIST = re.compile(r"\[\s*(-?[\d.eE+-]+(?:,\s*-?[\d.eE+-]+)*)\s*\]")


def _write_json(path: Path, data: Any) -> None:
    """Indented JSON with each point or matrix row on one line, so a person can read
    meta.json's K and T_c2b and annotation.json's points."""
    text = json.dumps(data, indent=2, default=_json_default)
    compact = _NUMBER_LIST.sub(
        lambda m: "[" + ", ".join(m.group(1).replace(",", " ").split()) + "]", text)
    # A string value that looks like a number list must not be rewritten.
    if json.loads(compact) == json.loads(text):
        text = compact
    # Atomic: a reader (or a crash) never sees half a file.
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(text + "\n", encoding="utf-8")
    os.replace(temporary, path)


def write_annotation(path: str | os.PathLike, data: Any) -> Path:
    """Writes annotation.json `data` (the paper's schema, JSON-able) atomically, in the
    layout write_demo uses. Validate first (load.with_annotation): this only writes."""
    path = Path(path)
    _write_json(path, data)
    return path


def _expect(name: str, array: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(array)
    if array.shape != shape:
        raise DemoFormatError(f"write_demo: {name}: shape {list(array.shape)}, "
                              f"expected {list(shape)}")
    return array


def _depth_to_png(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """[H, W] metres -> uint16 units. NaN, inf, <= 0 and out-of-range values become 0
    (the sensor convention for "no reading") rather than being clipped to a false depth."""
    with np.errstate(invalid="ignore", divide="ignore"):
        units = np.round(np.asarray(depth, np.float64) / depth_scale)
    valid = np.isfinite(units) & (units > 0) & (units <= np.iinfo(np.uint16).max)
    return np.where(valid, units, 0).astype(np.uint16)


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise DemoFormatError(f"{path}: could not be written")


def _clear_previous(root: Path) -> None:
    """Removes the entries of an earlier demo in `root`, so no stale frames survive a
    shorter rewrite. Only DEMO_ENTRIES, and only in a folder that holds a meta.json:
    anything else is never deleted."""
    if not root.exists():
        return
    present = [root / entry for entry in DEMO_ENTRIES if (root / entry).exists()]
    if present and not (root / META_FILE).is_file():
        raise DemoFormatError(f"{root}: holds {present[0].name} but no {META_FILE}; not "
                              "overwriting a folder that is not a demo")
    for entry in present:
        if entry.is_dir():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def write_demo(path: str | os.PathLike, camera: CameraMeta, depth: np.ndarray,
               masks: Mapping[str, np.ndarray],
               objects: Mapping[str, tuple[str, trimesh.Trimesh, np.ndarray]],
               actions: np.ndarray, gripper: np.ndarray, empty_depth: np.ndarray,
               annotation: dict | Annotation, rgb: np.ndarray | None = None,
               task: str | None = None, *, validate: bool = True) -> Path:
    """Writes a demo folder (module docstring) that load_demo reads back.

    Meshes are written as given, with up_axis "z", front_axis "x" and center "none":
    pass them in the canonical frame, so the file frame IS the canonical frame and
    poses and annotation points come back unchanged. Only geometry is written to the
    .obj (no materials).

    Args:
      path: the folder; created, or an earlier demo in it replaced (see _clear_previous).
      camera: CameraMeta.
      depth: [L, H, W] metres (0, NaN or inf = no reading).
      masks: name -> [L, H, W] bool, one per object.
      objects: name -> (category, mesh (trimesh, metres, canonical), poses [L, 4, 4]
        canonical object -> camera).
      actions: [L, 4, 4] end-effector poses in the base frame.
      gripper: [L] widths in metres.
      empty_depth: [H, W] metres.
      annotation: the paper-schema dict (points in the meshes' frames), or an Annotation.
      rgb: [L, H, W, 3] uint8 or None.
      task: meta.json "task", or None.
      validate: load the written folder with load_demo (all checks) before returning.

    Returns the folder's Path. Raises DemoFormatError ("write_demo: <argument>: ...") on
    inconsistent inputs, before anything is written.
    """
    root = Path(path)
    H, W = camera.height, camera.width
    depth = np.asarray(depth)
    if depth.ndim != 3:
        raise DemoFormatError(f"write_demo: depth: shape {list(depth.shape)}, expected [L, H, W]")
    L = len(depth)
    _expect("depth", depth, (L, H, W))
    if set(masks) != set(objects):
        raise DemoFormatError(f"write_demo: masks: names {sorted(masks)} differ from "
                              f"objects {sorted(objects)}")
    masks = {name: _expect(f"masks[{name}]", m, (L, H, W)) for name, m in masks.items()}
    for name, entry in objects.items():
        if len(entry) != 3 or not isinstance(entry[1], trimesh.Trimesh):
            raise DemoFormatError(f"write_demo: objects[{name}]: must be (category, "
                                  "trimesh mesh, poses [L, 4, 4])")
        _expect(f"objects[{name}] poses", entry[2], (L, 4, 4))
    actions = _expect("actions", actions, (L, 4, 4))
    gripper = _expect("gripper", gripper, (L,))
    empty_depth = _expect("empty_depth", empty_depth, (H, W))
    if rgb is not None:
        rgb = _expect("rgb", rgb, (L, H, W, 3))
        if rgb.dtype != np.uint8:
            raise DemoFormatError(f"write_demo: rgb: dtype {rgb.dtype}, expected uint8")
    annotation_json = annotation.to_json() if isinstance(annotation, Annotation) else annotation
    # Round-trip through JSON so numpy values are checked exactly as the file will be.
    parsed = parse_annotation(json.loads(json.dumps(annotation_json, default=_json_default)),
                              "write_demo: annotation", L)
    for name, entry in parsed.objects.items():
        if name not in objects:
            raise DemoFormatError(f"write_demo: annotation: objects.{name} is not in objects "
                                  f"({', '.join(objects)})")
        if entry.category != objects[name][0]:
            raise DemoFormatError(f"write_demo: annotation: objects.{name}.category "
                                  f"'{entry.category}' differs from objects[{name}]'s "
                                  f"'{objects[name][0]}'")

    _clear_previous(root)
    for folder in (DEPTH_DIR, POSES_DIR, MESHES_DIR):
        (root / folder).mkdir(parents=True, exist_ok=True)
    meta = camera.to_json()
    # "none": the meshes are canonical already; re-centring them by load_shape's
    # body-axis rule could move them by millimetres (module docstring).
    meta["objects"] = {name: {"category": entry[0], "up_axis": DEFAULT_UP_AXIS,
                              "front_axis": DEFAULT_FRONT_AXIS, "center": "none"}
                       for name, entry in objects.items()}
    if task is not None:
        meta["task"] = task
    _write_json(root / META_FILE, meta)
    _write_json(root / ANNOTATION_FILE, annotation_json)

    for t in range(L):
        _write_png(root / DEPTH_DIR / f"{t:06d}.png", _depth_to_png(depth[t], camera.depth_scale))
    _write_png(root / EMPTY_DEPTH_FILE, _depth_to_png(empty_depth, camera.depth_scale))
    if rgb is not None:
        (root / RGB_DIR).mkdir()
        for t in range(L):
            _write_png(root / RGB_DIR / f"{t:06d}.png", np.ascontiguousarray(rgb[t, ..., ::-1]))
    for name, stack in masks.items():
        folder = root / MASKS_DIR / name
        folder.mkdir(parents=True)
        images = np.where(stack.astype(bool), 255, 0).astype(np.uint8)
        for t in range(L):
            _write_png(folder / f"{t:06d}.png", images[t])
    for name, (_, mesh, poses) in objects.items():
        np.save(root / POSES_DIR / f"{name}.npy", np.asarray(poses, np.float64))
        geometry = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces),
                                   process=False)
        geometry.export(root / MESHES_DIR / f"{name}.obj", file_type="obj")
    np.save(root / ACTIONS_FILE, np.asarray(actions, np.float64))
    np.save(root / GRIPPER_FILE, np.asarray(gripper, np.float64))
    if validate:
        load_demo(root)
    return root
