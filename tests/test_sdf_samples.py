"""Signed distance on watertight and real non-watertight meshes, the grid and surface
samplers, the disk cache of samples and the content-hash cache it is built on.

Sign checks on the shared meshes use points whose answer follows from the geometry
alone, found with rays cast by the test itself (an independent open3d scene):
- far outside: the corners of [-0.05, 1.05]^3 and points 0.1 beyond the bounding box;
- inside the material of a double-walled mug: the midpoint between the first two
  surfaces a horizontal ray meets coming from outside toward the body axis (outer wall,
  then inner wall);
- inside a kettle's closed body: points between the first surface a ray from below
  (or from the side) meets and the next one;
- outside: the mug's cavity (on the body axis, between the inner bottom and the rim),
  and the hole between a handle and the body.
Rays run slightly off the exact symmetry axis: a ray through a shared vertex of a
triangle fan can miss it.
"""

import dataclasses
from pathlib import Path
import time

import numpy as np
import open3d as o3d
import pytest
import trimesh

from shapegen_jax.errors import ConfigError, ShapeGenError
from shapegen_jax.shapes import sample_cache, samplers
from shapegen_jax.shapes import signed_distance as signed_distance_module
from shapegen_jax.shapes.mesh_io import load_shape, normalize_to_unit_cube
from shapegen_jax.shapes.sample_cache import cache_key, cached_samples, training_samples
from shapegen_jax.shapes.samplers import (SDFSampleConfig, SDFSamples, grid_points, grid_samples,
                                          sample_surface, surface_samples)
from shapegen_jax.shapes.signed_distance import MeshSDF, signed_distance
from shapegen_jax.utils import cache as content_cache

SHARED_MESHES = Path(__file__).resolve().parents[1] / "../shared/meshes"
needs_shared = pytest.mark.skipif(not SHARED_MESHES.is_dir(),
                                  reason="shared/meshes is not beside the repository")
# Off-axis shift of the probing rays (unit-cube units).
OFF_AXIS = np.array([0.0113, 0.0071, 0.0])


def box_mesh():
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.8))
    box.apply_translation([0.5, 0.5, 0.5])
    return box


def box_sdf(points, centre=(0.5, 0.5, 0.5), half=(0.3, 0.2, 0.4)):
    q = np.abs(points - np.array(centre)) - np.array(half)
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def uniform_points(n, seed=0):
    return np.random.default_rng(seed).uniform(-0.05, 1.05, (n, 3)).astype(np.float32)


# ----------------------------------------------------------------------------- watertight


@pytest.mark.parametrize("method", ["auto", "parity", "robust"])
def test_box_equals_exact_sdf(method):
    points = uniform_points(50_000)
    field = MeshSDF(box_mesh(), method=method)
    assert field.watertight
    sdf = field(points)
    assert sdf.dtype == np.float32 and sdf.shape == (len(points),)
    np.testing.assert_allclose(sdf, box_sdf(points.astype(np.float64)), atol=2e-6)


def test_sphere_matches_analytic_sdf_up_to_faceting():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    sphere.apply_translation([0.5, 0.5, 0.5])
    points = uniform_points(50_000, seed=1)
    exact = np.linalg.norm(points - 0.5, axis=1) - 0.4
    sdf = signed_distance(sphere, points)
    # An icosphere's flat faces sit at most ~5e-4 inside the true sphere of radius 0.4.
    np.testing.assert_allclose(sdf, exact, atol=1e-3)
    clear = np.abs(exact) > 1e-3
    assert np.all(np.sign(sdf[clear]) == np.sign(exact[clear]))


def test_duplicated_faces_do_not_break_parity():
    box = box_mesh()
    doubled = trimesh.Trimesh(box.vertices, np.concatenate([box.faces, box.faces[:, ::-1]]),
                              process=False)
    points = uniform_points(5_000, seed=2)
    np.testing.assert_allclose(signed_distance(doubled, points),
                               box_sdf(points.astype(np.float64)), atol=2e-6)


def test_open_single_sheet_cup_cavity_is_outside():
    # A cylinder without its top cap: a single-sheet cup, open upward.
    cylinder = trimesh.creation.cylinder(radius=0.3, height=0.8, sections=48)
    keep = cylinder.face_normals[:, 2] < 0.5
    cup = trimesh.Trimesh(cylinder.vertices, cylinder.faces[keep], process=False)
    cup.apply_translation([0.5, 0.5, 0.5])
    cavity = np.array([[0.5, 0.5, z] for z in np.linspace(0.3, 0.85, 12)]) + OFF_AXIS
    far = np.array([[-0.05, -0.05, -0.05], [1.05, 1.05, 1.05], [0.5, 0.5, 1.05]])
    assert MeshSDF(cup).method == "robust"
    assert np.all(signed_distance(cup, cavity) > 0)
    assert np.all(signed_distance(cup, far) > 0)
    # Pure parity fills the cavity: most rays from it cross the sheet once.
    assert np.mean(MeshSDF(cup, method="parity").inside(cavity.astype(np.float32))) > 0.5


def test_small_hole_does_not_open_a_closed_box():
    # A box with one face pair (a 0.2 x 0.2 patch of the top) removed stays a solid:
    # openings narrower than about 2 * hole_radius are treated as closed.
    box = trimesh.creation.box(extents=(0.8, 0.8, 0.8))
    box = box.subdivide().subdivide()
    top = np.flatnonzero((box.triangles_center[:, 2] > 0.39)
                         & (np.abs(box.triangles_center[:, :2]).max(axis=1) < 0.1))
    assert len(top) > 0
    holed = trimesh.Trimesh(box.vertices, np.delete(box.faces, top, axis=0), process=False)
    holed.apply_translation([0.5, 0.5, 0.5])
    inside = np.array([[0.5, 0.5, z] for z in np.linspace(0.2, 0.7, 6)]) + OFF_AXIS
    assert not MeshSDF(holed).watertight
    assert np.all(signed_distance(holed, inside, hole_radius=0.1) < 0)


def test_bad_options_and_points():
    with pytest.raises(ConfigError):
        MeshSDF(box_mesh(), method="magic")
    with pytest.raises(ConfigError):
        MeshSDF(box_mesh(), n_rays=4)
    with pytest.raises(ConfigError):
        signed_distance(box_mesh(), np.zeros((5, 2)))


# ----------------------------------------------------------------------------- shared meshes


def _shared_unit(name):
    paths = {
        "mug_1a97": next((SHARED_MESHES / "mug").glob("shapenet_1a97*.obj")),
        "mug_1c9f": next((SHARED_MESHES / "mug").glob("shapenet_1c9f*.obj")),
        "mug_5d72": next((SHARED_MESHES / "mug").glob("shapenet_5d72*.obj")),
        "kettle_1": SHARED_MESHES / "kettle" / "kettle_1",
        "kettle_4": SHARED_MESHES / "kettle" / "kettle_4",
        "rack": SHARED_MESHES / "rack" / "syn_rack_1.obj",
    }
    mesh, _ = load_shape(paths[name], up_axis="y", front_axis="-z")
    unit, norm = normalize_to_unit_cube(mesh)
    # Canonical frame: the body axis is x = y = 0 in metres.
    axis_xy = norm.to_unit(np.zeros(3))[:2]
    return unit, axis_xy


class Rays:
    """All hits along rays, from an open3d scene of its own."""

    def __init__(self, mesh):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                 o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))

    def hits(self, origin, direction):
        """Sorted distances along the ray to every surface it crosses."""
        direction = np.asarray(direction, float) / np.linalg.norm(direction)
        ray = np.concatenate([origin, direction])[None].astype(np.float32)
        result = self.scene.list_intersections(o3d.core.Tensor(ray))
        return np.sort(result["t_hit"].numpy())


def far_points(mesh):
    corners = np.array([[x, y, z] for x in (-0.05, 1.05) for y in (-0.05, 1.05)
                        for z in (-0.05, 1.05)])
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2
    beyond = []
    for axis in range(3):
        for side, value in ((-1, lo[axis] - 0.1), (1, hi[axis] + 0.1)):
            point = centre.copy()
            point[axis] = value
            beyond.append(point)
    return np.concatenate([corners, beyond])


def mug_points(mesh, axis_xy, count=6):
    """(wall material points, cavity points, handle-hole points) of a z-up mug whose
    handle points toward +x; about count^2 wall points."""
    rays = Rays(mesh)
    z0, z1 = mesh.bounds[:, 2]
    walls, cavity, hole = [], [], []
    for height in np.linspace(0.2, 0.8, count):
        z = z0 + height * (z1 - z0)
        # Horizontal rays from outside toward the axis, away from the handle (+x).
        for angle in np.radians(np.linspace(80.0, 280.0, count)):
            direction = -np.array([np.cos(angle), np.sin(angle), 0.0])
            target = np.array([axis_xy[0], axis_xy[1], z]) + OFF_AXIS
            origin = target - 2.0 * direction
            t = rays.hits(origin, direction)
            if len(t) >= 2 and t[1] - t[0] > 0.01:
                walls.append(origin + 0.5 * (t[0] + t[1]) * direction)
    # Cavity: down the axis from above; the first surface met is the inner bottom.
    top = np.array([axis_xy[0], axis_xy[1], 2.0]) + OFF_AXIS
    t_bottom = rays.hits(top, [0, 0, -1])[0]
    z_bottom = top[2] - t_bottom
    for z in np.linspace(z_bottom + 0.05, z1 - 0.05, 2 * count):
        cavity.append(np.array([top[0], top[1], z]))
    # Handle hole: from +x toward the body at the handle's height; the hole lies between
    # the second surface (handle, inner side) and the third (body, near wall).
    for height in np.linspace(0.4, 0.6, count):
        z = z0 + height * (z1 - z0)
        origin = np.array([2.0, axis_xy[1], z]) + OFF_AXIS * [0, 1, 0]
        t = rays.hits(origin, [-1, 0, 0])
        # The third surface must be the body's near wall, not one across the axis
        # (the ray may slip through a hole or seam in the body).
        if len(t) >= 4 and t[2] - t[1] > 0.05 and t[2] < origin[0] - axis_xy[0]:
            hole.append(origin + 0.5 * (t[1] + t[2]) * np.array([-1.0, 0, 0]))
    return np.array(walls), np.array(cavity), np.array(hole)


def kettle_points(mesh, axis_xy, count=6):
    """(points inside the closed body, handle-hole points) of a z-up kettle with the
    spout toward +x and the handle toward -x; about 2 count^2 body points."""
    rays = Rays(mesh)
    z0, z1 = mesh.bounds[:, 2]
    inside = []
    # From below, up the (shifted) axis: between the bottom and the next surface.
    origin = np.array([axis_xy[0], axis_xy[1], -1.0]) + OFF_AXIS
    t = rays.hits(origin, [0, 0, 1])
    for fraction in np.linspace(0.1, 0.9, 2 * count):
        inside.append(origin + (t[0] + fraction * (t[1] - t[0])) * np.array([0, 0, 1.0]))
    # From the sides (y, clear of spout and handle) at mid-heights.
    for height in np.linspace(0.25, 0.6, count):
        for sign in (-1.0, 1.0):
            direction = np.array([0.0, sign, 0.0])
            centre = np.array([axis_xy[0], axis_xy[1], z0 + height * (z1 - z0)]) + OFF_AXIS
            origin = centre - 2.0 * direction
            t = rays.hits(origin, direction)
            for fraction in np.linspace(0.1, 0.9, count):
                inside.append(origin + (t[0] + fraction * (t[1] - t[0])) * direction)
    hole = []
    for height in np.linspace(0.4, 0.6, count):
        origin = np.array([-1.0, axis_xy[1], z0 + height * (z1 - z0)]) + OFF_AXIS * [0, 1, 0]
        t = rays.hits(origin, [1, 0, 0])
        if len(t) >= 3 and t[2] - t[1] > 0.02 and t[2] < axis_xy[0] - origin[0]:
            hole.append(origin + 0.5 * (t[1] + t[2]) * np.array([1.0, 0, 0]))
    return np.array(inside), np.array(hole)


@needs_shared
@pytest.mark.parametrize("name", ["mug_1a97", "mug_1c9f"])
def test_double_walled_mug_signs(name):
    mesh, axis_xy = _shared_unit(name)
    field = MeshSDF(mesh)
    assert not field.watertight
    walls, cavity, hole = mug_points(mesh, axis_xy)
    assert len(walls) >= 25 and len(hole) >= 3, (len(walls), len(hole))
    assert np.all(field(far_points(mesh)) > 0)
    assert np.all(field(walls) < 0)
    assert np.all(field(cavity) > 0)
    assert np.all(field(hole) > 0)


@needs_shared
def test_single_sheet_mug_cavity_is_outside():
    mesh, axis_xy = _shared_unit("mug_5d72")
    field = MeshSDF(mesh)
    # A single sheet: the first two hits of a ray toward the axis are the two opposite
    # walls, not the two sides of one wall.
    walls, cavity, _ = mug_points(mesh, axis_xy)
    assert len(walls) == 0 or np.all(np.linalg.norm(walls[:, :2] - axis_xy, axis=1) < 0.05)
    assert np.all(field(far_points(mesh)) > 0)
    assert np.all(field(cavity) > 0)


@needs_shared
@pytest.mark.parametrize("name", ["kettle_1", "kettle_4"])
def test_kettle_body_is_solid(name):
    mesh, axis_xy = _shared_unit(name)
    field = MeshSDF(mesh)
    assert not field.watertight
    inside, hole = kettle_points(mesh, axis_xy)
    assert np.all(field(far_points(mesh)) > 0)
    assert np.all(field(inside) < 0)
    assert len(hole) >= 1 and np.all(field(hole) > 0)


@needs_shared
def test_watertight_rack_equals_parity_and_trimesh():
    mesh, _ = _shared_unit("rack")
    field = MeshSDF(mesh)
    assert field.watertight and field.method == "parity"
    points = uniform_points(2_000, seed=3)
    sdf = field(points)
    np.testing.assert_array_equal(sdf, MeshSDF(mesh, method="robust")(points))
    # Independent reference for a closed mesh: the winding number is +-1 inside, 0 out.
    winding = winding_number(mesh, points)
    clear = np.abs(sdf) > 1e-4
    np.testing.assert_array_equal((sdf < 0)[clear], (np.abs(winding) > 0.5)[clear])


def winding_number(mesh, points):
    """Sum of the signed solid angles of the triangles over 4 pi (Van Oosterom and
    Strackee), brute force. points: [N, 3] -> [N]."""
    a, b, c = (np.asarray(mesh.triangles, float)[None, :, i] - points[:, None]
               for i in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
    numerator = np.einsum("ntk,ntk->nt", a, np.cross(b, c))
    denominator = (la * lb * lc + np.einsum("ntk,ntk->nt", a, b) * lc
                   + np.einsum("ntk,ntk->nt", b, c) * la + np.einsum("ntk,ntk->nt", c, a) * lb)
    return (2.0 * np.arctan2(numerator, denominator)).sum(axis=1) / (4.0 * np.pi)


# ----------------------------------------------------------------------------- samplers


def test_grid_samples_shape_clip_and_bounds():
    box = box_mesh()
    samples = grid_samples(box, res=24, clip=0.1)
    assert samples.points.dtype == np.float32 and samples.sdf.dtype == np.float32
    assert samples.points.shape == (len(samples), 3) and samples.sdf.shape == (len(samples),)
    assert np.all(np.abs(samples.sdf) <= 0.1)
    assert np.all(samples.points >= -0.05 - 1e-6) and np.all(samples.points <= 1.05 + 1e-6)
    # Exactly the grid points within the band, none lost to the coarse culling.
    grid = grid_points(24)
    exact = box_sdf(grid.astype(np.float64))
    expected = np.abs(exact) <= 0.1
    assert abs(len(samples) - int(expected.sum())) <= 2  # float32 ties at the band edge
    np.testing.assert_allclose(samples.sdf, box_sdf(samples.points.astype(np.float64)),
                               atol=2e-6)
    assert np.any(samples.sdf < 0) and np.any(samples.sdf > 0)


def test_grid_samples_in_chunks(monkeypatch):
    monkeypatch.setattr(samplers, "CHUNK_SIZE", 1000)
    monkeypatch.setattr(signed_distance_module, "CHUNK_SIZE", 1000)
    small = grid_samples(box_mesh(), res=16)
    monkeypatch.undo()
    np.testing.assert_array_equal(small.points, grid_samples(box_mesh(), res=16).points)


def test_surface_samples_mix_and_determinism():
    box = box_mesh()
    samples = surface_samples(box, 6_000, sigmas=(0.0025, 0.025), uniform_fraction=0.2, seed=7)
    assert len(samples) == 6_000
    np.testing.assert_allclose(samples.sdf, box_sdf(samples.points.astype(np.float64)),
                               atol=2e-6)
    near_small = np.abs(samples.sdf[:2400])
    near_large = np.abs(samples.sdf[2400:4800])
    assert np.median(near_small) < 0.003 < np.median(near_large) < 0.03
    again = surface_samples(box, 6_000, sigmas=(0.0025, 0.025), uniform_fraction=0.2, seed=7)
    np.testing.assert_array_equal(samples.points, again.points)
    other = surface_samples(box, 6_000, sigmas=(0.0025, 0.025), uniform_fraction=0.2, seed=8)
    assert not np.array_equal(samples.points, other.points)


def test_sample_surface_points_on_surface_with_outward_normals():
    box = box_mesh()
    flipped = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)
    for mesh in (box, flipped):
        points, normals = sample_surface(mesh, 2_000, seed=0)
        assert points.shape == normals.shape == (2_000, 3)
        np.testing.assert_allclose(box_sdf(points.astype(np.float64)), 0.0, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
        # Outward: stepping along the normal leaves the box.
        assert np.all(box_sdf(points + 0.01 * normals) > 0)


def test_sheet_wall_zeroes_the_normals_of_a_single_sheet_only():
    # An open single-sheet cup (radius 0.3): an inward ray crosses the cavity, 0.6 wide.
    # A closed box (0.6 x 0.4 x 0.8): an inward ray meets the opposite face within 0.8.
    cylinder = trimesh.creation.cylinder(radius=0.3, height=0.8, sections=48)
    cup = trimesh.Trimesh(cylinder.vertices,
                          cylinder.faces[cylinder.face_normals[:, 2] < 0.5], process=False)
    cup.apply_translation([0.5, 0.5, 0.5])
    _, sheet = sample_surface(cup, 500, seed=0, sheet_wall=0.15)
    side = np.abs(sheet[:, 2]) < 0.5  # the wall, not the bottom
    assert np.all(sheet[side] == 0.0)
    _, closed = sample_surface(box_mesh(), 500, seed=0, sheet_wall=0.85)
    np.testing.assert_allclose(np.linalg.norm(closed, axis=1), 1.0, atol=1e-5)
    _, thin = sample_surface(box_mesh(), 500, seed=0, sheet_wall=0.3)
    assert np.all(np.linalg.norm(thin, axis=1)[np.abs(closed[:, 2]) > 0.5] == 0.0)


def test_samples_save_load(tmp_path):
    samples = surface_samples(box_mesh(), 500, seed=0)
    path = samples.save(tmp_path / "s.npz", metadata={"res": 3})
    loaded = SDFSamples.load(path)
    np.testing.assert_array_equal(loaded.points, samples.points)
    np.testing.assert_array_equal(loaded.sdf, samples.sdf)
    assert SDFSamples.load_metadata(path) == {"res": 3}
    assert not list(tmp_path.glob("*.tmp"))
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    with pytest.raises(ShapeGenError, match="bad.npz"):
        SDFSamples.load(tmp_path / "bad.npz")


# ----------------------------------------------------------------------------- cache


def test_cache_hits_and_keys(tmp_path, monkeypatch):
    box = box_mesh()
    calls = []
    real = sample_cache.SAMPLERS["grid"]

    def counting(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setitem(sample_cache.SAMPLERS, "grid", counting)
    first = cached_samples(box, kind="grid", cache_dir=tmp_path, res=16)
    second = cached_samples(box, kind="grid", cache_dir=tmp_path, res=16)
    assert len(calls) == 1
    np.testing.assert_array_equal(first.points, second.points)
    # A default spelled out is the same key; another value is another key.
    assert cache_key(box, "grid", res=16) == cache_key(box, "grid", res=16, clip=0.2)
    assert cache_key(box, "grid", res=16) != cache_key(box, "grid", res=17)
    assert cache_key(box, "grid", res=16) != cache_key(box, "surface")
    moved = box.copy()
    moved.apply_translation([1e-3, 0, 0])
    assert cache_key(box, "grid", res=16) != cache_key(moved, "grid", res=16)
    cached_samples(box, kind="grid", cache_dir=tmp_path, res=17)
    assert len(calls) == 2
    entries = tmp_path / sample_cache.NAMESPACE
    assert len(list(entries.glob("*.npz"))) == 2
    assert SDFSamples.load_metadata(entries / f"{cache_key(box, 'grid', res=16)}.npz")[
        "version"] == sample_cache.SDF_SAMPLES_VERSION
    with pytest.raises(ConfigError):
        cached_samples(box, kind="grid", cache_dir=tmp_path, resolution=16)
    with pytest.raises(ConfigError):
        cached_samples(box, kind="voxels", cache_dir=tmp_path)


def test_cache_recomputes_corrupt_file_and_env_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(content_cache.CACHE_ENV_VAR, str(tmp_path))
    assert content_cache.default_root() == tmp_path
    box = box_mesh()
    samples = cached_samples(box, kind="surface", n=300)
    (path,) = (tmp_path / "sdf_samples").glob("*.npz")
    path.write_bytes(b"truncated")
    again = cached_samples(box, kind="surface", n=300)
    np.testing.assert_array_equal(samples.points, again.points)
    assert SDFSamples.load(path).points.shape == (300, 3)
    start = time.perf_counter()
    cached_samples(box, kind="surface", n=300)
    assert time.perf_counter() - start < 1.0


def test_training_samples_grid_plus_surface_and_held_out(tmp_path):
    config = SDFSampleConfig(grid_resolution=12, num_surface=800, num_held_out=300)
    box = box_mesh()
    train = training_samples(box, config, cache_dir=tmp_path)
    grid = grid_samples(box, res=12)
    assert len(train) == len(grid) + 800
    np.testing.assert_array_equal(train.points[:len(grid)], grid.points)
    held = training_samples(box, config, held_out=True, cache_dir=tmp_path)
    assert len(held) == 300 and np.all(np.abs(held.sdf) < 0.2)
    assert not np.isin(held.points[:, 0], train.points[:, 0]).any()
    assert len(list((tmp_path / "sdf_samples").glob("*.npz"))) == 3
    # config.cache_dir is the fallback root when no cache_dir is given.
    again = training_samples(box, dataclasses.replace(config, cache_dir=str(tmp_path)))
    np.testing.assert_array_equal(again.points, train.points)
    assert len(list((tmp_path / "sdf_samples").glob("*.npz"))) == 3
    uncached = training_samples(
        box, SDFSampleConfig(grid_resolution=12, num_surface=800, use_cache=False))
    np.testing.assert_array_equal(uncached.points, train.points)
    with pytest.raises(ConfigError):
        SDFSampleConfig(sign_method="guess")


def test_content_cache_hit_key_and_failed_build(tmp_path):
    cache = content_cache.ContentCache(tmp_path, "things")
    builds = []

    def build(path):
        builds.append(path)
        np.save(path, np.arange(5))

    key = content_cache.content_key("thing", np.arange(3), {"res": 16})
    first, hit = cache.file(key, ".npy", build)
    assert not hit and first == tmp_path / "things" / f"{key}.npy"
    second, hit = cache.file(key, ".npy", build)
    assert hit and second == first and len(builds) == 1
    np.testing.assert_array_equal(np.load(second), np.arange(5))
    assert cache.json("doc", lambda: {"a": 1}) == cache.json("doc", lambda: {"a": 2})
    # A changed part is a different key, and so is an array of another dtype.
    assert content_cache.content_key("thing", np.arange(3), {"res": 17}) != key
    assert content_cache.content_key("thing", np.arange(3.0), {"res": 16}) != key

    def broken(folder):
        (folder / "half.npz").write_bytes(b"partial")
        raise RuntimeError("interrupted")

    def broken_file(path):
        path.write_bytes(b"partial")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        cache.folder("broken", broken)
    with pytest.raises(RuntimeError, match="interrupted"):
        cache.file("broken", ".npz", broken_file)
    assert sorted(p.name for p in (tmp_path / "things").iterdir()) == [f"{key}.npy",
                                                                       "doc.json"]
    folder, hit = cache.folder("broken", lambda f: (f / "x.txt").write_text("ok"))
    assert not hit and (folder / "x.txt").read_text() == "ok"
