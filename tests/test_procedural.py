"""Procedural mug and kettle families: meshes, keypoints, correspondence, metadata.

Shapes are built once per module (a few seconds each) from TEST_SEEDS.
"""

import numpy as np
import open3d as o3d
import pytest

from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.procedural import base, kettle, mug

SURFACE_TOL = 5e-4      # metres: on-surface points must be this close to the mesh


def _first_seed(category, key, value):
    """First test seed whose params have params[key] == value (cheap: no meshing)."""
    for seed in procedural.TEST_SEEDS:
        if procedural.sample_params(category, seed)[key] == value:
            return seed
    raise AssertionError(f"no {category} test seed with {key}={value}")


def _scene(mesh):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def _closest(scene, points):
    """(distance [N], face index [N]) of the closest mesh point."""
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    closest = ans["points"].numpy()
    return np.linalg.norm(closest - points, axis=1), ans["primitive_ids"].numpy()


@pytest.fixture(scope="module")
def shapes():
    """Two mugs (D and round handle) and two kettles (side and top handle)."""
    chosen = {
        "mug_D": ("mug", _first_seed("mug", "handle_style", "D")),
        "mug_round": ("mug", _first_seed("mug", "handle_style", "round")),
        "kettle_side": ("kettle", _first_seed("kettle", "handle_style", "side")),
        "kettle_top": ("kettle", _first_seed("kettle", "handle_style", "top")),
    }
    out = {}
    for key, (category, seed) in chosen.items():
        shape = procedural.make_shape(category, seed)
        out[key] = (shape, _scene(shape.mesh))
    return out


ALL = ["mug_D", "mug_round", "kettle_side", "kettle_top"]
MUGS = ["mug_D", "mug_round"]
KETTLES = ["kettle_side", "kettle_top"]


# --------------------------------------------------------------------------- registry


def test_registry_and_seed_ranges():
    assert procedural.CATEGORIES == ("mug", "kettle")
    assert procedural.family("mug") is mug and procedural.family("kettle") is kettle
    ranges = [set(procedural.LIBRARY_SEEDS), set(procedural.TEST_SEEDS),
              set(procedural.HELDOUT_SEEDS)]
    for i in range(3):
        for j in range(i + 1, 3):
            assert not ranges[i] & ranges[j]


def test_unknown_category_raises_config_error():
    with pytest.raises(ConfigError, match="unknown category 'teapot'; known: mug, kettle"):
        procedural.family("teapot")
    with pytest.raises(ConfigError):
        procedural.make_shape("teapot", 0)


@pytest.mark.parametrize("family", [mug, kettle])
def test_bad_params_raise_config_error(family):
    params = family.sample_params(1000)
    missing = dict(params)
    missing.pop("handle_style")
    with pytest.raises(ConfigError):
        family.build(missing)
    with pytest.raises(ConfigError):
        family.build(dict(params, handle_style="spiral"))
    thin = "wall_thickness" if family is mug else "spout_wall"
    with pytest.raises(ConfigError, match=thin):
        family.build(dict(params, **{thin: 1e-3}))


# --------------------------------------------------------------------------- params


@pytest.mark.parametrize("family", [mug, kettle])
def test_sample_params_deterministic_and_diverse(family):
    seeds = list(procedural.TEST_SEEDS)[:40]
    drawn = [family.sample_params(s) for s in seeds]
    assert family.sample_params(seeds[0]) == drawn[0]
    assert drawn[0] != drawn[1]
    assert len({tuple(sorted(p.items())) for p in drawn}) == len(drawn)
    for p in drawn:
        assert all(isinstance(v, (float, str)) for v in p.values()), p
    assert {p["handle_style"] for p in drawn} == set(family.HANDLE_STYLES)
    assert len({p["body_shape"] for p in drawn}) >= 3
    assert len({p["handle_section"] for p in drawn}) == 3
    if family is mug:
        heights = [p["height"] for p in drawn]
        assert 0.08 <= min(heights) and max(heights) <= 0.12
        assert max(heights) - min(heights) > 0.02
        assert min(p["wall_thickness"] for p in drawn) >= 2.5e-3
        assert min(p["handle_clearance"] for p in drawn) >= 1.2e-2
        tapers = [p["taper"] for p in drawn if p["body_shape"] == "tapered"]
        assert min(tapers) < 1.0 < max(tapers)      # top narrower and top wider both drawn
    else:
        angles = [p["spout_angle_deg"] for p in drawn]
        assert max(angles) - min(angles) > 15.0
        assert min(p["spout_wall"] for p in drawn) >= 2.5e-3


# --------------------------------------------------------------------------- meshes


@pytest.mark.parametrize("key", ALL)
def test_mesh_is_watertight_metric_and_canonical(shapes, key):
    shape, _ = shapes[key]
    mesh = shape.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0.0
    assert len(mesh.faces) < 300_000
    lo, hi = mesh.bounds
    assert abs(lo[2]) < 1e-4                        # sits on z = 0
    height = hi[2]
    if shape.category == "mug":
        assert 0.075 < height < 0.125
        assert hi[0] > -lo[0] + 0.01                # the handle sticks out toward +x
    else:
        assert 0.12 < height < 0.32
        assert hi[0] >= shape.metadata["spout_orifice_center"][0]     # spout toward +x
        assert abs(shape.metadata["height"] - height) < 2e-3
    # Centred on the body axis: the base disc is centred at the origin.
    base = shape.metadata["base_polygon"]
    assert np.allclose(base.mean(0), 0.0, atol=1e-9)
    assert abs(hi[1] + lo[1]) < 2e-3                # symmetric in y
    assert shape.face_parts.shape == (len(mesh.faces),)
    assert set(np.unique(shape.face_parts)) == set(range(len(shape.part_names)))


def test_part_names_and_labels(shapes):
    for key in MUGS:
        shape, _ = shapes[key]
        assert shape.part_names == ("body", "handle")
        handle_faces = shape.mesh.triangles_center[shape.face_parts == 1]
        assert handle_faces[:, 0].min() > 0.0       # handle faces all on the +x side
    for key in KETTLES:
        shape, _ = shapes[key]
        assert shape.part_names == ("body", "handle", "lid", "spout")
        centres = shape.mesh.triangles_center
        spout = centres[shape.face_parts == 3]
        lid = centres[shape.face_parts == 2]
        assert spout[:, 0].min() > 0.0
        assert lid[:, 2].min() > shape.metadata["body_height"] - 5e-3
    side, _ = shapes["kettle_side"]
    assert side.mesh.triangles_center[side.face_parts == 1][:, 0].max() < 0.0


def test_same_seed_same_shape(shapes):
    for key in ("kettle_top",):
        shape, _ = shapes[key]
        again = procedural.make_shape(shape.category, shape.seed)
        assert again.name == shape.name
        assert again.params == shape.params
        np.testing.assert_array_equal(again.mesh.vertices, shape.mesh.vertices)
        np.testing.assert_array_equal(again.mesh.faces, shape.mesh.faces)
        np.testing.assert_array_equal(again.face_parts, shape.face_parts)
        for name, point in shape.keypoints.items():
            np.testing.assert_array_equal(again.keypoints[name], point)


def test_different_seeds_differ(shapes):
    a, _ = shapes["mug_D"]
    b, _ = shapes["mug_round"]
    assert a.seed != b.seed and a.params != b.params
    assert a.name != b.name and a.name.startswith("mug_")


# --------------------------------------------------------------------------- keypoints


@pytest.mark.parametrize("key", ALL)
def test_keypoints_on_surface(shapes, key):
    shape, scene = shapes[key]
    family = procedural.family(shape.category)
    assert set(shape.keypoints) == set(family.KEYPOINT_NAMES)
    assert len(shape.keypoints) >= 8
    assert set(shape.on_surface_keypoints) == set(family.ON_SURFACE_KEYPOINTS)
    names = list(shape.on_surface_keypoints)
    points = np.stack([shape.keypoints[k] for k in names])
    assert points.shape == (len(names), 3)
    assert np.all(np.abs(shape.sdf(points)) < 1e-5)
    distance, _ = _closest(scene, points)
    worst = int(np.argmax(distance))
    assert distance[worst] < SURFACE_TOL, (names[worst], distance[worst])


def test_mug_keypoint_semantics(shapes):
    for key in MUGS:
        shape, _ = shapes[key]
        kp, md = shape.keypoints, shape.metadata
        assert set(kp) - set(shape.on_surface_keypoints) == {"rim_center"}
        np.testing.assert_allclose(kp["rim_center"], [0.0, 0.0, md["height"]])
        np.testing.assert_allclose(kp["bottom_center"], 0.0, atol=1e-5)
        for rim in ("rim_handle_side", "rim_opposite_handle", "rim_grasp"):
            assert abs(kp[rim][2] - md["height"]) < 1e-3
        assert kp["rim_handle_side"][0] > 0 > kp["rim_opposite_handle"][0]
        assert kp["rim_grasp"][1] < 0                    # -y side of the rim
        # The peg point is in the hole's upper corner, above the hole centre and next to
        # the body; the outer apex is the farthest handle point along +x.
        hole = md["handle_hole_center"]
        assert kp["handle_inner_upper"][2] > hole[2] > kp["handle_inner_lower"][2]
        assert kp["handle_inner_upper"][0] < hole[0]
        assert kp["handle_outer_apex"][0] > kp["handle_inner_apex"][0] > hole[0]
        assert abs(kp["handle_outer_apex"][0] - shape.mesh.bounds[1, 0]) < 1e-3


def test_kettle_keypoint_semantics(shapes):
    for key in KETTLES:
        shape, _ = shapes[key]
        kp, md = shape.keypoints, shape.metadata
        assert set(kp) - set(shape.on_surface_keypoints) == {"spout_orifice",
                                                               "handle_grasp_center"}
        np.testing.assert_allclose(kp["spout_orifice"], md["spout_orifice_center"])
        assert kp["spout_orifice"][0] > kp["spout_base"][0] > 0.0
        assert abs(kp["lid_top"][2] - md["lid_top"][2]) < 1e-5
        assert kp["body_front"][0] > 0 > kp["body_back"][0]
        assert shape.sdf(kp["handle_grasp_center"][None])[0] < 0.0    # inside the handle
        assert kp["handle_grasp"][1] > 0.0
    top, _ = shapes["kettle_top"]
    assert top.keypoints["handle_apex"][2] > top.keypoints["lid_top"][2] + 0.03


# --------------------------------------------------------------------------- correspondence


@pytest.mark.parametrize("key", ALL)
def test_surface_points_repeatable_and_on_mesh(shapes, key):
    shape, scene = shapes[key]
    rng = np.random.default_rng(0)
    part = rng.integers(0, len(shape.part_names), 600)
    uv = rng.random((600, 2))
    points, valid = shape.surface_points(part, uv)
    again, valid_again = shape.surface_points(part, uv)
    np.testing.assert_array_equal(points, again)
    np.testing.assert_array_equal(valid, valid_again)
    assert points.shape == (600, 3) and valid.dtype == bool
    assert valid.mean() > 0.8
    distance, face = _closest(scene, points[valid])
    assert distance.max() < SURFACE_TOL
    assert np.mean(shape.face_parts[face] == part[valid]) > 0.97


def test_surface_points_buried_are_invalid(shapes):
    shape, _ = shapes["mug_D"]
    # Body points at the handle junction centre lie inside the handle.
    junction = shape.metadata["handle_centerline"][0]
    u = np.linspace(0.15, 0.5, 400)
    points, valid = shape.surface_points(np.zeros(400, int), np.stack([u, np.zeros(400)], -1))
    near = np.linalg.norm(shape.model.parts[0].surface_point(
        np.stack([u, np.zeros(400)], -1)) - junction, axis=1) < 2e-3
    assert near.any() and not valid[near].any()
    # A kettle body's top centre is under the lid.
    kettle_shape, _ = shapes["kettle_side"]
    _, valid_top = kettle_shape.surface_points(np.zeros(1, int), np.array([[1.0, 0.0]]))
    assert not valid_top[0]


@pytest.mark.parametrize("pair", [("mug_D", "mug_round"), ("kettle_side", "kettle_top")])
def test_corresponding_points_match_parts(shapes, pair):
    (a, scene_a), (b, scene_b) = shapes[pair[0]], shapes[pair[1]]
    points_a, points_b, part, uv = procedural.sample_corresponding_points(a, b, 400, seed=3)
    assert points_a.shape == points_b.shape == (400, 3)
    assert part.shape == (400,) and uv.shape == (400, 2)
    assert set(np.unique(part)) == set(range(len(a.part_names)))     # every part sampled
    for shape, scene, points in ((a, scene_a, points_a), (b, scene_b, points_b)):
        distance, face = _closest(scene, points)
        assert distance.max() < SURFACE_TOL
        assert np.mean(shape.face_parts[face] == part) > 0.98
    # Same coordinates, same points; same seed, same sample.
    np.testing.assert_array_equal(a.surface_points(part, uv)[0], points_a)
    again = procedural.sample_corresponding_points(a, b, 400, seed=3)
    np.testing.assert_array_equal(again[3], uv)


def test_corresponding_points_need_one_category(shapes):
    with pytest.raises(ConfigError):
        procedural.sample_corresponding_points(shapes["mug_D"][0], shapes["kettle_top"][0],
                                               10, seed=0)


# --------------------------------------------------------------------------- metadata


@pytest.mark.parametrize("key", MUGS)
def test_mug_handle_hole_is_open(shapes, key):
    shape, scene = shapes[key]
    md = shape.metadata
    centre = md["handle_hole_center"]
    assert md["handle_hole_radius"] >= 6e-3          # a 12 mm peg passes
    assert abs(centre[1]) < 1e-9
    # A peg along y through the hole centre meets nothing.
    rays = np.array([[centre[0], -0.2, centre[2], 0.0, 1.0, 0.0],
                     [centre[0], 0.2, centre[2], 0.0, -1.0, 0.0]], np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    assert np.all(np.isinf(hits))
    # The hole centre is enclosed by the handle loop (xz plane), which links the peg.
    loop = md["handle_loop"][:, [0, 2]]
    edges = np.stack([loop, np.roll(loop, -1, 0)], 1)
    straddle = (edges[:, 0, 1] > centre[2]) != (edges[:, 1, 1] > centre[2])
    dz = np.where(straddle, edges[:, 1, 1] - edges[:, 0, 1], 1.0)
    x_cross = edges[:, 0, 0] + (centre[2] - edges[:, 0, 1]) * (edges[:, 1, 0] - edges[:, 0, 0]) / dz
    assert np.sum(straddle & (x_cross > centre[0])) % 2 == 1


@pytest.mark.parametrize("key", MUGS)
def test_mug_metadata(shapes, key):
    shape, _ = shapes[key]
    md = shape.metadata
    body_radius = -shape.mesh.bounds[0, 0]
    assert md["handle_centerline"].shape == (64, 3)
    assert np.allclose(md["handle_centerline"][:, 1], 0.0)
    loop = md["handle_loop"]
    assert loop.ndim == 2 and loop.shape[1] == 3 and len(loop) > 64
    assert np.linalg.norm(loop[-1] - loop[0]) < 1e-2        # the closing step is short
    assert 0.0 < md["rim_inner_radius"] < md["rim_outer_radius"] <= body_radius + 1e-4
    assert md["rim_outer_radius"] - md["rim_inner_radius"] >= 2.5e-3
    np.testing.assert_allclose(md["rim_center"], [0.0, 0.0, md["height"]])
    assert abs(md["height"] - shape.mesh.bounds[1, 2]) < 1e-3
    assert md["base_polygon"].shape[1] == 2
    assert np.linalg.norm(md["base_polygon"], axis=1).max() < body_radius
    assert 5e-5 < md["capacity"] < 1e-3                      # 50 ml .. 1 l


@pytest.mark.parametrize("key", KETTLES)
def test_kettle_metadata(shapes, key):
    shape, _ = shapes[key]
    md = shape.metadata
    assert abs(np.linalg.norm(md["spout_orifice_normal"]) - 1.0) < 1e-9
    assert md["spout_orifice_normal"][0] > 0 and md["spout_orifice_normal"][2] > 0
    assert 3e-3 <= md["spout_orifice_radius"] < 1e-2
    centre = md["spout_orifice_center"]
    assert shape.sdf(centre[None])[0] > 0.0                  # the opening is open
    assert shape.part_sdf(centre[None])[0, 0] > 1e-2         # and clear of the body
    assert centre[2] - md["spout_orifice_radius"] > md["max_water_level"]
    assert md["handle_centerline"].shape == (64, 3)
    assert md["spout_centerline"].shape == (64, 3)
    np.testing.assert_allclose(md["spout_centerline"][-1], centre, atol=1e-6)
    assert md["lid_center"][2] == md["body_height"] < md["height"]
    assert md["handle_style"] == shape.params["handle_style"]
    assert np.linalg.norm(md["base_polygon"], axis=1).max() < md["body_max_radius"]


def test_shape_pickles(shapes):
    import pickle

    shape, _ = shapes["kettle_top"]
    copy = pickle.loads(pickle.dumps(shape))
    np.testing.assert_array_equal(copy.mesh.faces, shape.mesh.faces)
    assert copy.mesh.is_watertight
    points = shape.mesh.vertices[::997]
    np.testing.assert_array_equal(copy.sdf(points), shape.sdf(points))


def test_matching_seeds_filters_by_params():
    from shapegen_jax.errors import ConfigError
    from shapegen_jax.shapes.sources import matching_seeds

    side = matching_seeds("kettle", 3, 0, "handle_style=side")
    assert len(side) == 3 and side == sorted(side)
    assert all(procedural.sample_params("kettle", s)["handle_style"] == "side" for s in side)
    skipped = [s for s in range(side[0], side[-1]) if s not in side]
    assert all(procedural.sample_params("kettle", s)["handle_style"] != "side" for s in skipped)
    assert matching_seeds("mug", 3, 5) == [5, 6, 7]
    with pytest.raises(ConfigError, match="have no colour"):
        matching_seeds("kettle", 1, 0, "colour=red")
    with pytest.raises(ConfigError, match="key=value"):
        matching_seeds("kettle", 1, 0, "handle_style")
    with pytest.raises(ConfigError, match="match"):
        matching_seeds("kettle", 2, 0, "handle_style=none", max_scan=20)


def test_cached_mesh_is_the_freshly_meshed_one(tmp_path, monkeypatch):
    """make_shape reads its mesh from the content cache once made: the same vertices,
    faces and part labels as the marching cubes run that made it."""
    monkeypatch.setenv("SHAPEGEN_CACHE", str(tmp_path))
    marched = []
    mesh_sdf = base.mesh_sdf
    monkeypatch.setattr(base, "mesh_sdf", lambda *a, **k: marched.append(mesh_sdf(*a, **k))
                        or marched[-1])
    shape = procedural.make_shape("mug", 1003)
    again = procedural.make_shape("mug", 1003)
    assert len(marched) == 1  # the second came from the cache
    assert len(list((tmp_path / base.MESH_CACHE_NAMESPACE).glob("*.npz"))) == 1
    fresh = marched[0]  # snapped in place by the build
    for made in (shape, again):
        np.testing.assert_array_equal(made.mesh.vertices, fresh.vertices)
        np.testing.assert_array_equal(made.mesh.faces, fresh.faces)
        np.testing.assert_array_equal(made.face_parts, base.label_faces(fresh, shape.model))
    procedural.make_shape("mug", 1004)  # other params: another entry
    assert len(marched) == 2
