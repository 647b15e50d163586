"""The plug-and-play Shape Library: build, add_shape, plug, composite map, persistence."""

import dataclasses

import jax
import numpy as np
import pytest
import trimesh

from shapegen_jax.errors import CheckpointError, ConfigError, MeshLoadError
from shapegen_jax.library import LibraryConfig, ShapeLibrary
from shapegen_jax.models.sdf import SDFModelConfig
from shapegen_jax.models.warp import WarpModelConfig
from shapegen_jax.shapes.samplers import SDFSampleConfig
from shapegen_jax.shapes.signed_distance import signed_distance
from shapegen_jax.shapes.sources import as_record, resolve_shapes
from shapegen_jax.training.fit_sdf import SDFFitConfig
from shapegen_jax.training.fit_warp import WarpFitConfig

TINY = LibraryConfig(
    samples=SDFSampleConfig(grid_resolution=24, num_surface=8000, num_held_out=1000,
                            use_cache=False),
    sdf=SDFFitConfig(model=SDFModelConfig(num_levels=4, log2_table_size=10, min_resolution=8,
                                          max_resolution=32, hidden_dim=16),
                     steps=60, batch_size=512, steps_per_call=30, checkpoint_every=0),
    warp=WarpFitConfig(model=WarpModelConfig(hidden_size=16, steps=4), steps=20,
                       batch_size=256, steps_per_call=10, checkpoint_every=0,
                       coverage_points=64),
    warp_surface_points=4000)


def box(size):
    mesh = trimesh.creation.box(extents=size)
    mesh.apply_translation([0, 0, size[2] / 2])
    return mesh


def ellipsoid(radii):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.apply_scale(radii)
    mesh.apply_translation([0, 0, radii[2]])
    return mesh


@pytest.fixture(scope="module")
def library():
    meshes = [ellipsoid([0.05, 0.05, 0.05]), ellipsoid([0.06, 0.04, 0.05]),
              box([0.08, 0.06, 0.1])]
    return ShapeLibrary.build(meshes, template=0, config=TINY, category="blob", seed=0,
                              progress=False)


def test_build_orders_template_first_and_stacks(library):
    assert library.num_shapes == 3
    assert library.names[0] == "shape_0"
    for leaf in jax.tree_util.tree_leaves(library.sdf_params):
        assert leaf.shape[0] == 3
    for leaf in jax.tree_util.tree_leaves(library.warp_params):
        assert leaf.shape[0] == 3


PLUGGED_BLOB = [0.05, 0.055, 0.05]


@pytest.fixture(scope="module")
def plug_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("plugs")


@pytest.fixture(scope="module")
def plugged(library, plug_cache):
    """One plugged shape for every test that maps points (a plug trains a warp)."""
    return library.plug(ellipsoid(PLUGGED_BLOB), progress=False, cache_dir=plug_cache)


def test_map_points_vmapped_over_j_equals_single_calls(library, plugged):
    points = plugged.record.mesh.vertices[:50]
    both = plugged.map_points(points, [1, 2])
    for j in (1, 2):
        np.testing.assert_allclose(both[j - 1], plugged.map_points(points, j), atol=1e-6)
    # The result is in metres, near shape j's surface (refined onto its zero level set).
    out, converged = plugged.map_points(points, 2, return_converged=True)
    assert out.shape == (50, 3) and converged.shape == (50,)
    assert np.all(np.isfinite(out))
    distance = np.abs(signed_distance(library.records[2].mesh, out))
    assert np.median(distance) < 0.005


def test_add_shape_leaves_other_parameters_bit_identical(library):
    lib = dataclasses.replace(library, records=list(library.records),
                              fit_metrics=list(library.fit_metrics))
    before_sdf = jax.tree_util.tree_map(np.asarray, lib.sdf_params)
    before_warp = jax.tree_util.tree_map(np.asarray, lib.warp_params)
    index = lib.add_shape(box([0.07, 0.07, 0.09]), name="new_box", progress=False)
    assert index == 3 and lib.names[3] == "new_box" and library.num_shapes == 3
    for old, new in zip(jax.tree_util.tree_leaves(before_sdf),
                        jax.tree_util.tree_leaves(lib.sdf_params)):
        assert new.shape[0] == 4
        np.testing.assert_array_equal(old, np.asarray(new[:3]))
    for old, new in zip(jax.tree_util.tree_leaves(before_warp),
                        jax.tree_util.tree_leaves(lib.warp_params)):
        np.testing.assert_array_equal(old, np.asarray(new[:3]))


def test_save_load_round_trip_gives_identical_map_points(library, plugged, tmp_path):
    points = plugged.record.mesh.vertices[:40]
    expected = plugged.map_points(points, [0, 1, 2])
    library.save(tmp_path / "lib")
    loaded = ShapeLibrary.load(tmp_path / "lib")
    assert loaded.names == library.names and loaded.category == "blob"
    reloaded = dataclasses.replace(plugged, library=loaded)
    np.testing.assert_array_equal(reloaded.map_points(points, [0, 1, 2]), expected)
    np.testing.assert_array_equal(
        loaded.map_from_template(points, 2), library.map_from_template(points, 2))


def test_cpd_start_library_saves_loads_and_plugs(tmp_path):
    """Warps with a CPD start (model.start_centres) carry their fitted field through
    save and load, and plug warps get one too."""
    config = dataclasses.replace(TINY, warp=dataclasses.replace(
        TINY.warp, model=dataclasses.replace(TINY.warp.model, start_centres=48),
        start_iterations=10, coverage_weight=0.0))
    meshes = [ellipsoid([0.05, 0.05, 0.05]), box([0.08, 0.06, 0.1])]
    built = ShapeLibrary.build(meshes, config=config, category="blob", progress=False)
    start = built.warp_params["prealign"]
    assert start["centres"].shape == (2, 48, 3)
    assert np.abs(np.asarray(start["weights"][1])).max() > 0  # CPD moved the template
    np.testing.assert_array_equal(np.asarray(start["weights"][0]), 0)  # slot 0: identity
    plugged = built.plug(ellipsoid(PLUGGED_BLOB), progress=False)
    assert np.abs(np.asarray(plugged.warp_params["prealign"]["weights"])).max() > 0
    points = plugged.record.mesh.vertices[:30]
    built.save(tmp_path / "lib")
    loaded = ShapeLibrary.load(tmp_path / "lib")
    np.testing.assert_array_equal(
        dataclasses.replace(plugged, library=loaded).map_points(points, [0, 1]),
        plugged.map_points(points, [0, 1]))


def test_plug_cache_reuses_the_warp_and_misses_on_another_shape(library, plugged,
                                                                 plug_cache):
    again = library.plug(ellipsoid(PLUGGED_BLOB), progress=False, cache_dir=plug_cache)
    assert not plugged.cached and again.cached
    assert [p.name for p in (plug_cache / "plugs").iterdir()] == [
        library._plug_key(plugged.record)]
    points = plugged.record.mesh.vertices[:40]
    np.testing.assert_array_equal(again.map_points(points, [1, 2]),
                                  plugged.map_points(points, [1, 2]))
    key = library._plug_key(plugged.record)
    other = as_record(ellipsoid([0.06, 0.05, 0.05]), name=plugged.record.name,
                      category="blob")
    assert library._plug_key(other) != key
    renamed = as_record(ellipsoid(PLUGGED_BLOB), name="another", category="blob")
    assert library._plug_key(renamed) != key


def test_plug_shapes_fits_many_scans_as_single_plugs(library, plugged):
    """K scans plugged in one vmapped fit: each W_a0 is the one `plug` trains alone
    (a scan's batches depend on its own key and samples only)."""
    other = ellipsoid([0.06, 0.05, 0.045])
    many = library.plug_shapes([ellipsoid(PLUGGED_BLOB), other],
                               names=[plugged.record.name, "other"], progress=False)
    alone = library.plug(other, name="other", progress=False)
    points = plugged.record.mesh.vertices[:40]
    for single, batched in ((plugged, many[0]), (alone, many[1])):
        assert batched.record.name == single.record.name
        for a, b in zip(jax.tree_util.tree_leaves(single.warp_params),
                        jax.tree_util.tree_leaves(batched.warp_params)):
            assert a.shape == b.shape
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
        np.testing.assert_allclose(batched.map_points(points, [1, 2]),
                                   single.map_points(points, [1, 2]), atol=1e-4)
    with pytest.raises(ConfigError, match="2 meshes but 1 names"):
        library.plug_shapes([other, other], names=["x"])


def test_not_a_library_and_corrupt_checkpoint(library, tmp_path):
    with pytest.raises(CheckpointError, match="not a shape library"):
        ShapeLibrary.load(tmp_path)
    path = library.save(tmp_path / "lib")
    for f in (path / "params").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="corrupt"):
        ShapeLibrary.load(path)


def test_bad_library_inputs():
    with pytest.raises(ConfigError, match="at least 2 shapes"):
        ShapeLibrary.build([ellipsoid([0.05] * 3)], config=TINY, progress=False)
    with pytest.raises(ConfigError, match="template 'teapot' is not among"):
        ShapeLibrary.build([ellipsoid([0.05] * 3), box([0.1] * 3)], template="teapot",
                           config=TINY, progress=False)


def test_empty_mesh_dir_is_reported(tmp_path):
    with pytest.raises(MeshLoadError, match="no mesh files"):
        resolve_shapes("mug", 3, mesh_dir=str(tmp_path))
