"""Loads a source-demo folder into a SourceDemo, validating every field first
(schema.py describes the folder and what is checked), in canonical object frames."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterable

import numpy as np
import trimesh

from shapegen_jax.demo.annotation import parse_annotation, read_json
from shapegen_jax.demo.schema import (ACTIONS_FILE, ANNOTATION_FILE, CENTERS, CameraMeta,
                                      DEFAULT_CENTER, DEFAULT_FRONT_AXIS, DEFAULT_UP_AXIS,
                                      DEPTH_DIR, DEPTH_MODES, DemoObject, EMPTY_DEPTH_FILE,
                                      GRIPPER_FILE, MASKS_DIR, MASK_MODES, MESHES_DIR,
                                      META_FILE, POSES_DIR, RGB_DIR, RGB_MODES,
                                      RIGIDITY_TOLERANCE, SNAP_TRANSLATION, SourceDemo,
                                      check_image, check_images, check_keypoints,
                                      frame_count, parse_meta_objects, read_depth,
                                      rigidity_errors)
from shapegen_jax.errors import ConfigError, DemoFormatError, MeshLoadError
from shapegen_jax.geometry import transforms
from shapegen_jax.shapes import mesh_io

def _load_array(path: Path, shape: tuple[int, ...]) -> np.ndarray:
    """A .npy of `shape` (-1 matches anything) with finite values, as float64."""
    if not path.is_file():
        raise DemoFormatError(f"{path}: file missing")
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as error:  # noqa: BLE001 - numpy's errors vary by corruption
        raise DemoFormatError(f"{path}: cannot be read as .npy ({type(error).__name__})") from None
    if array.ndim != len(shape) or any(s != -1 and a != s for a, s in zip(array.shape, shape)):
        wanted = "[" + ", ".join("L" if s == -1 else str(s) for s in shape) + "]"
        raise DemoFormatError(f"{path}: shape {list(array.shape)}, expected {wanted}")
    if not np.issubdtype(array.dtype, np.number):
        raise DemoFormatError(f"{path}: dtype {array.dtype} is not numeric")
    array = array.astype(np.float64)
    finite = np.isfinite(array).reshape(len(array), -1).all(axis=1)
    if not finite.all():
        raise DemoFormatError(f"{path}: frame {int(np.argmin(finite))} contains NaN or inf")
    return array


def _load_transforms(path: Path, count: int, reference: str) -> np.ndarray:
    """[L, 4, 4] rigid transforms; L must equal `count`."""
    transforms = _load_array(path, (-1, 4, 4))
    if len(transforms) != count:
        raise DemoFormatError(f"{path}: {len(transforms)} frames, but {reference} has {count}")
    errors = rigidity_errors(transforms)
    if not np.all(errors < RIGIDITY_TOLERANCE):
        t = int(np.argmax(errors))
        raise DemoFormatError(f"{path}: frame {t} is not a rigid transform (rigidity error "
                              f"{errors[t]:.3g} > {RIGIDITY_TOLERANCE:g})")
    return transforms


def _mesh_path(root: Path, name: str) -> Path:
    for extension in mesh_io.MESH_EXTENSIONS:
        path = root / MESHES_DIR / f"{name}{extension}"
        if path.is_file():
            return path
    raise DemoFormatError(f"{root / MESHES_DIR / name}.obj: file missing (mesh of object "
                          f"'{name}' of {META_FILE})")


def load_canonical_mesh(path: Path, up_axis: str = DEFAULT_UP_AXIS,
                        front_axis: str = DEFAULT_FRONT_AXIS, center: str = DEFAULT_CENTER
                        ) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A scanned mesh in its canonical frame, unscaled (module docstring).

    Returns:
      mesh: trimesh, metres, canonical frame.
      file_to_canonical: [4, 4] float64 rigid transform F, file -> canonical.
    """
    if center not in CENTERS:
        raise DemoFormatError(f"{path}: center '{center}' unknown; use " + ", ".join(CENTERS))
    try:
        mesh, info = mesh_io.load_shape(path, up_axis=up_axis, front_axis=front_axis,
                                        center="bbox" if center == "bbox" else "base")
    except (MeshLoadError, ConfigError) as error:
        raise DemoFormatError(str(error)) from None
    transform = np.array(info.file_to_metric, dtype=np.float64)
    shift = transform[:3, 3].copy()
    if center == "none" or np.linalg.norm(shift) < SNAP_TRANSLATION:
        transform[:3, 3] = 0.0
        mesh.apply_translation(-shift)
    # The rotation is a signed axis permutation; rounding it makes it exactly orthonormal.
    transform[:3, :3] = np.round(transform[:3, :3])
    return mesh, transform


def load_demo(path: str | os.PathLike,
              library_categories: Iterable[str] | None = None) -> SourceDemo:
    """Reads and validates a source-demo folder (module docstring) into canonical frames.

    Args:
      path: the demo folder.
      library_categories: categories the Shape Library(ies) can substitute; when given,
        every annotated object with functionals (the ones function-aware generation
        replaces) must have one of them.

    Returns a SourceDemo. Raises DemoFormatError (one line naming file and field) for
    anything that generation could not use; nothing is generated from a demo that fails.
    """
    recording = load_recording(path)
    annotation_path = recording.root / ANNOTATION_FILE
    return with_annotation(recording, read_json(annotation_path), annotation_path,
                           library_categories)


def load_recording(path: str | os.PathLike) -> SourceDemo:
    """The demo folder without annotation.json (which may not exist yet: the annotation
    tool opens a demo before it is annotated): everything load_demo checks but the
    annotation. Returns a SourceDemo whose `annotation` is None."""
    root = Path(path)
    if not root.is_dir():
        raise DemoFormatError(f"{root}: demo folder does not exist")

    # Cheap checks first (JSON, headers, small arrays), the mesh loads last.
    meta_path = root / META_FILE
    meta = read_json(meta_path)
    if not isinstance(meta, dict):
        raise DemoFormatError(f"{meta_path}: must be a JSON object")
    camera = CameraMeta.from_json(meta, str(meta_path))
    meta_objects = parse_meta_objects(meta, str(meta_path))
    task = meta.get("task")
    if task is not None and not isinstance(task, str):
        raise DemoFormatError(f"{meta_path}: task: must be a string, got {task!r}")

    depth_dir = root / DEPTH_DIR
    num_frames = frame_count(depth_dir, None, None)
    reference = f"{depth_dir}/"
    check_images(depth_dir, num_frames, camera, DEPTH_MODES, "a uint16 depth PNG")
    if (root / RGB_DIR).exists():
        frame_count(root / RGB_DIR, num_frames, reference)
        check_images(root / RGB_DIR, num_frames, camera, RGB_MODES, "an 8-bit RGB PNG")

    file_poses = {}
    for name in meta_objects:
        mask_dir = root / MASKS_DIR / name
        frame_count(mask_dir, num_frames, reference)
        check_images(mask_dir, num_frames, camera, MASK_MODES, "an 8-bit 0/255 mask PNG")
        file_poses[name] = _load_transforms(root / POSES_DIR / f"{name}.npy", num_frames,
                                            reference)
        _mesh_path(root, name)  # exists: fail before the slow loads below
    actions = _load_transforms(root / ACTIONS_FILE, num_frames, reference)
    gripper = _load_array(root / GRIPPER_FILE, (-1,))
    if len(gripper) != num_frames:
        raise DemoFormatError(f"{root / GRIPPER_FILE}: {len(gripper)} frames, but "
                              f"{reference} has {num_frames}")
    if np.any(gripper < 0):
        raise DemoFormatError(f"{root / GRIPPER_FILE}: frame {int(np.argmax(gripper < 0))} "
                              "has a negative width")
    empty_path = root / EMPTY_DEPTH_FILE
    check_image(empty_path, camera, DEPTH_MODES, "a uint16 depth PNG")
    empty_depth = read_depth(empty_path, camera)

    objects: dict[str, DemoObject] = {}
    for name, entry in meta_objects.items():
        mesh_path = _mesh_path(root, name)
        mesh, file_to_canonical = load_canonical_mesh(mesh_path, entry["up_axis"],
                                                      entry["front_axis"], entry["center"])
        objects[name] = DemoObject(
            name=name, category=entry["category"], mesh=mesh,
            poses=file_poses[name] @ transforms.invert(file_to_canonical),
            file_to_canonical=file_to_canonical, mesh_path=mesh_path,
            up_axis=entry["up_axis"], front_axis=entry["front_axis"], center=entry["center"])
    return SourceDemo(root=root, camera=camera, num_frames=num_frames, objects=objects,
                      actions=actions, gripper=gripper, empty_depth=empty_depth,
                      annotation=None, task=task)


def with_annotation(recording: SourceDemo, data, source: str | os.PathLike,
                    library_categories: Iterable[str] | None = None) -> SourceDemo:
    """`recording` (load_recording) with the annotation `data` (the parsed JSON, points
    in the mesh files' frames) validated against it and moved to canonical frames.

    This is THE annotation validator: load_demo reads annotation.json through it, and
    the annotation tool saves through it. Raises DemoFormatError ("<source>: <field>:
    <problem>") for everything parse_annotation checks, an annotated object absent from
    meta.json, a category mismatch, a category the library lacks, and keypoints more
    than KEYPOINT_TOLERANCE from the scanned mesh.
    """
    source = str(source)
    annotation = parse_annotation(data, source, recording.num_frames)
    names = list(recording.objects)
    for name, obj in annotation.objects.items():
        if name not in recording.objects:
            raise DemoFormatError(
                f"{source}: objects.{name}: not an object of {META_FILE} (it has no "
                f"pose, mesh or mask); {META_FILE} objects: " + ", ".join(names))
        if obj.category != recording.objects[name].category:
            raise DemoFormatError(
                f"{source}: objects.{name}.category: '{obj.category}', but "
                f"{META_FILE} says '{recording.objects[name].category}'")
    if library_categories is not None:
        available = sorted(set(library_categories))
        for name, obj in annotation.objects.items():
            if obj.functionals and obj.category not in available:
                raise DemoFormatError(
                    f"{source}: objects.{name}.category: the Shape Library has no "
                    f"'{obj.category}' (library categories: {', '.join(available) or 'none'})")
    annotation = annotation.transformed(
        {name: obj.file_to_canonical for name, obj in recording.objects.items()})
    check_keypoints(annotation, recording.objects, source)
    return dataclasses.replace(recording, annotation=annotation)
