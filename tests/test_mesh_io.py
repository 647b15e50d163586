"""Mesh loading, cleanup, bad-input errors, canonical frame, metric size and the
unit-cube normalization."""

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from shapegen_jax.errors import ConfigError, MeshLoadError
from shapegen_jax.shapes import mesh_io
from shapegen_jax.shapes.mesh_io import (CATEGORY_TYPICAL_SIZE, Normalization,
                                         canonical_rotation, clean_mesh, load_mesh,
                                         load_part_meshes, load_shape,
                                         normalize_to_unit_cube, to_canonical_frame)

SHARED_MESHES = Path(__file__).resolve().parents[1] / "../shared/meshes"
AXES = ("x", "y", "z", "-x", "-y", "-z")

needs_shared = pytest.mark.skipif(not SHARED_MESHES.is_dir(),
                                  reason="shared/meshes is not beside the repository")


def shared_mugs():
    return sorted((SHARED_MESHES / "mug").glob("*.obj"))


def shared_kettles():
    return sorted(p for p in (SHARED_MESHES / "kettle").iterdir() if p.is_dir())


def tall_box():
    """A y-up box: 0.2 wide (x), 1.0 tall (y), 0.4 deep (z), off the origin."""
    box = trimesh.creation.box(extents=(0.2, 1.0, 0.4))
    box.apply_translation([3.0, -2.0, 1.0])
    return box


# ----------------------------------------------------------------------------- loading


@pytest.mark.parametrize("extension", [".obj", ".ply", ".stl", ".off", ".glb"])
def test_formats_round_trip(tmp_path, extension):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / f"sphere{extension}"
    mesh.export(path)
    loaded = load_mesh(path)
    assert len(loaded.faces) == len(mesh.faces)
    np.testing.assert_allclose(loaded.bounds, mesh.bounds, atol=1e-6)


def test_scene_parts_are_merged_with_their_transforms(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(extents=(1, 1, 1)), node_name="a",
                       transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    scene.add_geometry(trimesh.creation.box(extents=(1, 1, 1)), node_name="b",
                       transform=trimesh.transformations.translation_matrix([-5, 0, 0]))
    path = tmp_path / "two_boxes.glb"
    scene.export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 24
    np.testing.assert_allclose(mesh.bounds, [[-5.5, -0.5, -0.5], [5.5, 0.5, 0.5]], atol=1e-6)


def test_obj_with_missing_material_loads_geometry(tmp_path):
    path = tmp_path / "textured.obj"
    box = trimesh.creation.box()
    lines = ["mtllib does_not_exist.mtl", "usemtl missing"]
    lines += [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    path.write_text("\n".join(lines) + "\n")
    assert len(load_mesh(path).faces) == 12


def test_textured_obj_loads_with_or_without_a_readable_texture(tmp_path):
    from PIL import Image
    Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(tmp_path / "wood.png")
    (tmp_path / "wood.mtl").write_text("newmtl wood\nKd 1 1 1\nmap_Kd wood.png\n")
    box = trimesh.creation.box()
    lines = ["mtllib wood.mtl", "usemtl wood"] + [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += ["vt 0 0", "vt 1 0", "vt 0 1"]
    lines += [f"f {a + 1}/1 {b + 1}/2 {c + 1}/3" for a, b, c in box.faces]
    path = tmp_path / "textured.obj"
    path.write_text("\n".join(lines) + "\n")
    mesh = load_mesh(path)
    assert len(mesh.faces) == 12 and mesh.is_watertight
    (tmp_path / "wood.png").write_bytes(b"not a png")
    assert len(load_mesh(path).faces) == 12


def test_cleanup_merges_vertices_and_drops_duplicate_flipped_and_degenerate_faces():
    box = trimesh.creation.box()
    # Every face twice (once flipped, as double-sided models store them), vertices
    # unshared, plus one zero-area face.
    triangles = np.concatenate([box.triangles, box.triangles[:, ::-1]])
    vertices = triangles.reshape(-1, 3)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    vertices = np.concatenate([vertices, [[0, 0, 0], [1, 1, 1], [2, 2, 2]]])
    faces = np.concatenate([faces, [[len(vertices) - 3, len(vertices) - 2, len(vertices) - 1]]])
    messy = trimesh.Trimesh(vertices, faces, process=False)
    cleaned, kept = clean_mesh(messy)
    assert len(cleaned.vertices) == 8 and len(cleaned.faces) == 12
    assert cleaned.is_watertight
    np.testing.assert_array_equal(kept, np.arange(12))
    np.testing.assert_allclose(cleaned.bounds, box.bounds)


# ----------------------------------------------------------------------------- bad input


def _write(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def _obj(vertices, faces):
    lines = [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in faces]
    return "\n".join(lines) + "\n"


TETRA = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TETRA_FACES = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]

BAD_FILES = {
    "empty.obj": ("", "file is empty"),
    "text.obj": ("this is a shopping list\nmilk\neggs\n", "contains no triangles"),
    "random.ply": (np.random.default_rng(0).bytes(4096), "cannot be read as a mesh"),
    "random.glb": (np.random.default_rng(1).bytes(512), "cannot be read as a mesh"),
    "mesh.xyz2": (_obj(TETRA, TETRA_FACES), "unknown mesh extension"),
    "nan.obj": (_obj(np.where(np.arange(12).reshape(4, 3) == 4, np.nan, TETRA), TETRA_FACES),
                "vertices contain NaN or inf"),
    "inf.obj": (_obj(np.where(np.arange(12).reshape(4, 3) == 7, np.inf, TETRA), TETRA_FACES),
                "vertices contain NaN or inf"),
    "zero_area.obj": (_obj([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]],
                           [[0, 1, 2], [1, 2, 3], [0, 2, 3], [0, 1, 3]]), "zero area"),
    "same_point.obj": (_obj([[1, 1, 1]] * 4, TETRA_FACES), "identical"),
    "coplanar.obj": (_obj([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 0]],
                          [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]), "coplanar"),
    "two_faces.obj": (_obj(TETRA, TETRA_FACES[:2]), "too small to sample"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_files_fail_with_one_clear_line(tmp_path, name):
    content, problem = BAD_FILES[name]
    path = _write(tmp_path, name, content)
    with pytest.raises(MeshLoadError) as info:
        load_mesh(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: "), message
    assert problem in message, message
    # Errors are raised fresh, not chained onto a trimesh traceback.
    assert info.value.__cause__ is None


def test_error_message_format(tmp_path):
    path = _write(tmp_path, "x.obj", BAD_FILES["nan.obj"][0])
    with pytest.raises(MeshLoadError) as info:
        load_mesh(path)
    assert f"{type(info.value).__name__}: {info.value}" == \
        f"MeshLoadError: {path}: vertices contain NaN or inf"


def test_missing_file_and_directory_errors(tmp_path):
    with pytest.raises(MeshLoadError, match="does not exist"):
        load_mesh(tmp_path / "nope.obj")
    with pytest.raises(MeshLoadError, match="is a directory"):
        load_mesh(tmp_path)
    with pytest.raises(MeshLoadError, match="no part mesh files"):
        load_part_meshes(tmp_path)
    (tmp_path / "notes.txt").write_text("not a mesh")
    with pytest.raises(MeshLoadError, match=str(tmp_path)):
        load_part_meshes(tmp_path)
    with pytest.raises(MeshLoadError, match="does not exist"):
        load_part_meshes(tmp_path / "missing_dir")


def test_bad_part_file_names_that_part(tmp_path):
    trimesh.creation.box().export(tmp_path / "body.obj")
    bad = _write(tmp_path, "lid.obj", "garbage\n")
    with pytest.raises(MeshLoadError, match=str(bad)):
        load_part_meshes(tmp_path)


# ----------------------------------------------------------------------------- frames


@pytest.mark.parametrize("up", AXES)
@pytest.mark.parametrize("front", [None, *AXES])
def test_canonical_rotation_is_proper(up, front):
    if front is not None and front.lstrip("-") == up.lstrip("-"):
        with pytest.raises(ConfigError):
            canonical_rotation(up, front)
        return
    rotation = canonical_rotation(up, front)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(rotation), 1.0)
    np.testing.assert_allclose(rotation @ mesh_io.axis_vector(up), [0, 0, 1], atol=1e-12)
    if front is not None:
        np.testing.assert_allclose(rotation @ mesh_io.axis_vector(front), [1, 0, 0], atol=1e-12)


def test_y_up_mesh_height_ends_along_z_with_base_on_zero():
    canonical, transform = to_canonical_frame(tall_box(), up_axis="y", front_axis="-z")
    extents = canonical.extents
    # Height (file y) -> z; depth (file z, front toward -z) -> x; width -> y.
    np.testing.assert_allclose(extents, [0.4, 0.2, 1.0], atol=1e-9)
    assert np.isclose(canonical.bounds[0, 2], 0.0)
    np.testing.assert_allclose(canonical.bounds.mean(axis=0)[:2], 0.0, atol=1e-9)
    assert np.isclose(np.linalg.det(transform[:3, :3]), 1.0)
    # The transform is what moved the vertices.
    moved = trimesh.transform_points(tall_box().vertices, transform)
    np.testing.assert_allclose(moved, canonical.vertices, atol=1e-9)


def test_front_axis_points_handle_toward_plus_x():
    body = trimesh.creation.cylinder(radius=0.4, height=1.0)
    handle = trimesh.creation.box(extents=(0.2, 0.2, 0.5))
    handle.apply_translation([0.55, 0.0, 0.0])
    mug = trimesh.util.concatenate([body, handle])  # z-up, handle toward +x
    # Express it like ShapeNet: y up, handle toward -z.
    to_shapenet = np.eye(4)
    to_shapenet[:3, :3] = np.linalg.inv(canonical_rotation("y", "-z"))
    mug.apply_transform(to_shapenet)
    canonical, _ = to_canonical_frame(mug, up_axis="y", front_axis="-z")
    assert canonical.bounds[1, 0] > 0.6 and canonical.bounds[0, 0] > -0.45
    # "base" centring finds the body axis, not the bbox centre that the handle shifts.
    np.testing.assert_allclose(mesh_io.body_axis_xy(canonical), [0.0, 0.0], atol=0.02)
    bbox, _ = to_canonical_frame(mug, up_axis="y", front_axis="-z", center="bbox")
    np.testing.assert_allclose(bbox.bounds.mean(axis=0)[:2], 0.0, atol=1e-9)


def test_metric_size_and_category_size():
    mesh, info = _shape_from_mesh(tall_box(), metric_size=0.12)
    assert np.isclose(mesh.extents.max(), 0.12)
    mesh, _ = _shape_from_mesh(tall_box(), category="kettle")
    assert np.isclose(mesh.extents.max(), CATEGORY_TYPICAL_SIZE["kettle"])
    mesh, _ = _shape_from_mesh(tall_box())
    assert np.isclose(mesh.extents.max(), 1.0)  # file units taken as metres
    with pytest.raises(ConfigError, match="--metric_size"):
        _shape_from_mesh(tall_box(), category="spaceship")
    with pytest.raises(ConfigError):
        _shape_from_mesh(tall_box(), metric_size=-1.0)


def _shape_from_mesh(mesh, **kwargs):
    directory = Path(tempfile.mkdtemp())
    path = directory / "shape.ply"
    mesh.export(path)
    out = load_shape(path, up_axis="y", **kwargs)
    # The similarity maps file vertices onto the loaded ones.
    np.testing.assert_allclose(
        trimesh.transform_points(load_mesh(path).vertices, out[1].file_to_metric),
        out[0].vertices, atol=1e-9)
    return out


# ----------------------------------------------------------------------------- unit cube


def test_normalization_round_trip_and_unit_cube():
    mesh, _ = _shape_from_mesh(tall_box(), metric_size=0.1)
    unit, norm = normalize_to_unit_cube(mesh)
    assert np.isclose(unit.extents.max(), 1.0)
    np.testing.assert_allclose(unit.bounds.mean(axis=0), [0.5, 0.5, 0.5], atol=1e-12)
    assert np.all(unit.bounds[0] >= -1e-12) and np.all(unit.bounds[1] <= 1 + 1e-12)
    points = np.random.default_rng(0).normal(size=(100, 3)) * 0.1
    np.testing.assert_allclose(norm.to_metric(norm.to_unit(points)), points, atol=1e-12)
    np.testing.assert_allclose(norm.to_unit(mesh.vertices), unit.vertices, atol=1e-12)
    # JSON round trip.
    restored = Normalization.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert restored == norm
    np.testing.assert_allclose(restored.to_unit(points), norm.to_unit(points))
    assert np.isclose(norm.distance_to_metric(norm.scale * 0.03), 0.03)
    with pytest.raises(ConfigError):
        Normalization.from_dict({"scale": 1.0})


# ----------------------------------------------------------------------------- shared meshes


@needs_shared
def test_shared_mugs_load_into_canonical_frame():
    for path in shared_mugs():
        mesh, info = load_shape(path, up_axis="y", front_axis="-z", category="mug")
        assert np.isclose(mesh.extents.max(), CATEGORY_TYPICAL_SIZE["mug"])
        assert np.isclose(mesh.bounds[0, 2], 0.0)
        # Handle toward +x: the body is centred, so +x reaches farther than -x.
        assert mesh.bounds[1, 0] > -mesh.bounds[0, 0] + 0.01, path.name
        # Symmetric about the xz plane.
        assert np.isclose(mesh.bounds[1, 1], -mesh.bounds[0, 1], atol=2e-3), path.name
        assert info.face_parts is None


@needs_shared
def test_shared_kettle_parts():
    for directory in shared_kettles():
        mesh, face_parts, names = load_part_meshes(directory)
        assert names == ["body", "handle", "lid", "spout"]
        assert face_parts.shape == (len(mesh.faces),)
        assert set(np.unique(face_parts)) == {0, 1, 2, 3}
        counts = np.bincount(face_parts)
        assert counts.sum() == len(mesh.faces) and np.all(counts >= 4)
        canonical, info = load_shape(directory, up_axis="y", front_axis="-z",
                                     category="kettle")
        np.testing.assert_array_equal(info.face_parts, face_parts)
        centres = canonical.triangles_center
        part_x = {n: centres[face_parts == i, 0].mean() for i, n in enumerate(names)}
        # Convention: spout toward +x, handle toward -x.
        assert part_x["spout"] > 0.05 and part_x["handle"] < -0.05, part_x


def test_load_mesh_reuses_a_read_file_until_it_changes(tmp_path):
    """load_mesh keeps what it read: a caller that moves its mesh leaves the next load as
    the file is, and a rewritten file is read again."""
    path = tmp_path / "box.obj"
    trimesh.creation.box((1.0, 1.0, 1.0)).export(path)
    first = mesh_io.load_mesh(path)
    first.apply_translation((5.0, 0.0, 0.0))
    again = mesh_io.load_mesh(path)
    np.testing.assert_allclose(again.bounds, [[-0.5] * 3, [0.5] * 3])
    trimesh.creation.box((2.0, 2.0, 2.0)).export(path)
    np.testing.assert_allclose(mesh_io.load_mesh(path).bounds, [[-1.0] * 3, [1.0] * 3])
