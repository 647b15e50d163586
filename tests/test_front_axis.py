"""front_axis="auto": the front of a mug (handle) or kettle (spout) found from its
geometry, at any yaw, and the errors when it cannot be told."""

import functools
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from shapegen_jax.errors import ConfigError, MeshLoadError
from shapegen_jax.shapes import procedural, sources
from shapegen_jax.shapes.mesh_io import load_mesh, load_shape, to_canonical_frame
from shapegen_jax.shapes.orientation import (MIN_CONFIDENCE, estimate_front,
                                             protrusion_classes)

SHARED_MESHES = Path(__file__).resolve().parents[1] / "../shared/meshes"
needs_shared = pytest.mark.skipif(not SHARED_MESHES.is_dir(),
                                  reason="shared/meshes is not beside the repository")
YAWS = np.random.default_rng(2).uniform(-np.pi, np.pi, 8)  # all four quadrants
# A few thousand samples are enough: the estimate moves by under 1 degree from 20000.
NUM_POINTS = 4000
TOLERANCE_DEG = 10.0


def angle_error_deg(a: float, b: float) -> float:
    """|a - b| on the circle, in degrees."""
    return float(np.degrees(abs(np.angle(np.exp(1j * (a - b))))))


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation between two rotation matrices [3, 3]."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))


def turned_about_z(mesh: trimesh.Trimesh, yaw: float) -> trimesh.Trimesh:
    turned = mesh.copy()
    turned.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]))
    return turned


def shared(*parts) -> list[Path]:
    folder = SHARED_MESHES.joinpath(*parts)
    return sorted(folder.iterdir()) if folder.is_dir() else []


@functools.lru_cache(maxsize=None)
def reference(path: Path, category: str) -> trimesh.Trimesh:
    """The shape loaded with its known axes (ShapeNet: y up, front toward -z)."""
    return load_shape(path, up_axis="y", front_axis="-z", category=category)[0]


@functools.lru_cache(maxsize=None)
def procedural_mesh(category: str, seed: int) -> trimesh.Trimesh:
    return procedural.make_shape(category, seed).mesh


def assert_equivariant(mesh, category, front, source):
    """The estimate of `mesh` turned by each yaw is `front` + yaw."""
    for yaw in YAWS:
        estimate = estimate_front(turned_about_z(mesh, yaw), category, NUM_POINTS)
        assert estimate.confidence >= MIN_CONFIDENCE
        error = angle_error_deg(estimate.angle, front + yaw)
        assert error < TOLERANCE_DEG, (source, np.degrees(yaw), error, estimate.detail)


# ----------------------------------------------------------------------------- real meshes


@needs_shared
@pytest.mark.parametrize("path,category", [pytest.param(p, c, id=p.stem[:18]) for c in
                                           ("mug", "kettle") for p in shared(c)])
def test_front_of_shapenet_meshes_at_any_yaw(path, category):
    mesh = reference(path, category)
    at_rest = estimate_front(mesh, category, NUM_POINTS)
    assert angle_error_deg(at_rest.angle, 0.0) < TOLERANCE_DEG, at_rest.detail
    assert_equivariant(mesh, category, 0.0, path.name)


@needs_shared
@pytest.mark.parametrize("path", shared("mug_mimicgen"), ids=lambda p: p.stem)
def test_mimicgen_mug_handles_along_y(path):
    mesh, _ = load_shape(path, up_axis="z", front_axis=None, category="mug")
    front = estimate_front(mesh, "mug", NUM_POINTS).angle
    assert min(angle_error_deg(front, np.pi / 2),
               angle_error_deg(front, -np.pi / 2)) < TOLERANCE_DEG, np.degrees(front)
    assert_equivariant(mesh, "mug", front, path.name)


@needs_shared
def test_axis_refit_when_the_handle_reaches_the_base():
    """mimicgen_c2eacc52's handle runs down to the base, so the loader's base section
    centre sits 15 mm toward it and the body's far side looks like protrusion. The
    refit axis finds the handle at +y (as a plot of the file shows)."""
    path = SHARED_MESHES / "mug_mimicgen" / "mimicgen_c2eacc52.obj"
    if not path.exists():
        pytest.skip("mimicgen_c2eacc52.obj is not in shared/meshes")
    mesh, _ = load_shape(path, up_axis="z", category="mug")
    estimate = estimate_front(mesh, "mug", NUM_POINTS)
    assert angle_error_deg(estimate.angle, np.pi / 2) < TOLERANCE_DEG, estimate.detail
    assert estimate.detail["axis_offset"][1] < -0.01


@needs_shared
def test_load_shape_auto_undoes_a_yawed_file(tmp_path):
    path = shared("mug")[0]
    yaw = float(YAWS[0])
    # The file is y up: a yaw turns it about y.
    turn = trimesh.transformations.rotation_matrix(yaw, [0, 1, 0])
    yawed = load_mesh(path)
    yawed.apply_transform(turn)
    yawed_path = tmp_path / "yawed_mug.obj"
    yawed.export(yawed_path)

    mesh, info = load_shape(yawed_path, up_axis="y", front_axis="auto", category="mug")
    # file_to_metric maps the file (as loaded and cleaned) onto the returned mesh.
    file_vertices = load_mesh(yawed_path).vertices
    moved = trimesh.transformations.transform_points(file_vertices, info.file_to_metric)
    np.testing.assert_allclose(moved, mesh.vertices, rtol=0, atol=1e-8)  # metres
    # A similarity with a proper rotation, equal (within the tolerance) to the known
    # axes' rotation after undoing the yaw.
    linear = info.file_to_metric[:3, :3] / info.metric_scale
    np.testing.assert_allclose(linear @ linear.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(linear) > 0
    _, known = load_shape(path, up_axis="y", front_axis="-z", category="mug")
    expected = known.file_to_metric[:3, :3] / known.metric_scale @ turn[:3, :3].T
    assert rotation_angle_deg(linear, expected) < TOLERANCE_DEG
    assert np.isclose(mesh.bounds[0, 2], 0.0)
    assert MIN_CONFIDENCE <= info.front_confidence <= 1.0
    json.dumps(info.front_detail)
    assert known.front_confidence is None and known.front_detail is None
    record = sources.from_path(yawed_path, up_axis="y", front_axis="auto", category="mug")
    np.testing.assert_allclose(record.mesh.vertices, mesh.vertices)


@needs_shared
@pytest.mark.parametrize("directory", shared("kettle"), ids=lambda p: p.name)
def test_load_shape_auto_turns_a_kettle_like_its_known_axes(directory):
    mesh, info = load_shape(directory, up_axis="y", front_axis="auto", category="kettle")
    _, known = load_shape(directory, up_axis="y", front_axis="-z", category="kettle")
    assert rotation_angle_deg(info.file_to_metric[:3, :3] / info.metric_scale,
                              known.file_to_metric[:3, :3] / known.metric_scale) < TOLERANCE_DEG
    assert info.front_detail["spout_cluster"] is not None
    centres = mesh.triangles_center
    part_x = {n: centres[info.face_parts == i, 0].mean() for i, n in enumerate(info.part_names)}
    assert part_x["spout"] > 0.05 and part_x["handle"] < -0.05, part_x


# ----------------------------------------------------------------------------- procedural


@pytest.mark.parametrize("category,seed", [("mug", 0), ("mug", 3), ("kettle", 1),
                                           ("kettle", 6), ("kettle", 0), ("kettle", 2)])
def test_front_of_procedural_shapes(category, seed):
    """Procedural shapes are canonical (front at +x); kettle 1 and 6 have side handles,
    0 and 2 top handles (only the spout sticks out)."""
    mesh = procedural_mesh(category, seed)
    assert angle_error_deg(estimate_front(mesh, category, NUM_POINTS).angle, 0.0) < 2.0
    yaw = float(YAWS[seed % len(YAWS)])
    turned = estimate_front(turned_about_z(mesh, yaw), category, NUM_POINTS)
    assert angle_error_deg(turned.angle, yaw) < 2.0


@pytest.mark.parametrize("category,seed", [("mug", 0), ("kettle", 1)])
def test_protrusion_classes_follow_the_parts(category, seed):
    """The part classes that L_cov pairs by (WarpFitConfig.coverage_pairing "parts"),
    from the geometry alone, against the procedural shapes' own part labels: the body
    (and a kettle's lid) is class 0, a mug's handle and a kettle's spout (in front, +x)
    1, a side handle (behind) 2. Measured: body 100 %, mug handle 94 %, spout 88 %, kettle
    handle 83 % (its roots on the body wall are body). Free of unit and height."""
    shape = procedural.make_shape(category, seed)
    points, faces = trimesh.sample.sample_surface(shape.mesh, 8000, seed=0)
    classes = protrusion_classes(points)
    part = shape.face_parts[faces]
    names = list(shape.part_names)

    def share(name, label):
        return float(np.mean(classes[part == names.index(name)] == label))

    assert share("body", 0) > 0.99
    if category == "mug":
        assert share("handle", 1) > 0.85
    else:
        assert share("lid", 0) > 0.99 and share("spout", 1) > 0.8 and share("handle", 2) > 0.75
    moved = points * 100.0 + np.array([0.0, 0.0, 3.0])
    np.testing.assert_array_equal(protrusion_classes(moved), classes)


# ----------------------------------------------------------------------------- errors


def standing(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return mesh


@pytest.mark.parametrize("category", ["mug", "kettle"])
def test_shapes_without_a_front_raise(category, tmp_path):
    cylinder = standing(trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64))
    cup = standing(trimesh.creation.annulus(r_min=0.035, r_max=0.04, height=0.1))
    for mesh in (cylinder, cup):
        with pytest.raises(MeshLoadError, match="cup.obj: front_axis auto: .*too symmetric"):
            estimate_front(mesh, category, NUM_POINTS, source="cup.obj")
    path = tmp_path / "cylinder.ply"
    cylinder.export(path)
    with pytest.raises(MeshLoadError, match=r"cylinder\.ply: .*too symmetric"):
        load_shape(path, up_axis="z", front_axis="auto", category=category)


def test_two_opposite_handles_are_too_symmetric():
    """Protrusion that points both ways (a mug with two opposite handles) has no front."""
    mug = procedural_mesh("mug", 0)
    twin = trimesh.util.concatenate([mug, turned_about_z(mug, np.pi)])
    with pytest.raises(MeshLoadError, match="too symmetric"):
        estimate_front(twin, "mug", NUM_POINTS)


def test_auto_needs_a_known_category(tmp_path):
    box = standing(trimesh.creation.box(extents=(0.08, 0.08, 0.1)))
    path = tmp_path / "box.obj"
    box.export(path)
    with pytest.raises(ConfigError, match="needs the category"):
        load_shape(path, up_axis="z", front_axis="auto")
    with pytest.raises(ConfigError, match="needs the category"):
        to_canonical_frame(box, up_axis="z", front_axis="auto")
    with pytest.raises(ConfigError, match="mug, kettle"):
        load_shape(path, up_axis="z", front_axis="auto", category="hammer")
    with pytest.raises(ConfigError, match="mug, kettle"):
        estimate_front(box, "teapot")
