"""Correspondence baselines, the benchmark's metrics, and eval_correspondence.py --quick."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from shapegen_jax.correspondence import (CPDConfig, FPFHConfig, PreparedShape, cpd, fpfh_nn,
                                         nonrigid_cpd, uniform_scaling)
from shapegen_jax.correspondence.metrics import (SUMMARY_KEYS, balanced_accuracy,
                                                 part_correct, point_errors,
                                                 shared_surface_accuracy)
from shapegen_jax.runs import eval_correspondence
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.sources import from_procedural, from_trimesh

ROOT = Path(__file__).resolve().parents[1]
SHARED_KETTLES = ROOT / ".." / "shared" / "meshes" / "kettle"


@pytest.fixture(scope="module")
def mug():
    # A TEST_SEEDS mug: not rotationally symmetric (the handle), with part labels.
    return PreparedShape(from_procedural(procedural.make_shape("mug", procedural.TEST_SEEDS[0])))


@pytest.fixture(scope="module")
def queries(mug):
    # Surface points of the mesh itself, so the closest point of a query is the query.
    points, _ = trimesh.sample.sample_surface(mug.record.mesh, 200, seed=3)
    return np.asarray(points, np.float64)


def test_uniform_scaling_maps_a_shape_onto_itself_exactly(mug, queries):
    mapped = uniform_scaling(queries, mug, mug)
    assert point_errors(mapped, queries).max() < 1e-6  # float32 closest-point queries


def test_uniform_scaling_on_a_scaled_copy_gives_the_scaled_points(mug, queries):
    scaled = mug.record.mesh.copy()
    scaled.apply_scale(1.7)  # about the origin, the base centre of the canonical frame
    mapped = uniform_scaling(queries, mug, from_trimesh(scaled, "scaled_mug"))
    assert point_errors(mapped, 1.7 * queries).max() < 1e-6


def test_uniform_scaling_uses_the_given_refiner(mug, queries):
    seen = []

    def refine(unit):
        seen.append(unit)
        return unit  # a perfect SDF at surface points leaves them where they are

    mapped = uniform_scaling(queries, mug, mug, refine_b=refine)
    assert len(seen) == 1 and np.allclose(seen[0], mug.record.normalization.to_unit(queries))
    assert point_errors(mapped, queries).max() < 1e-9


def test_cpd_maps_a_shape_onto_itself_with_small_error(mug, queries):
    mapped = cpd(queries, mug, mug, CPDConfig(num_points=300, max_iterations=20))
    # Identical sample sets: the drift is ~0 and the snap puts points back on the mesh.
    assert np.mean(point_errors(mapped, queries)) < 1e-4


def test_nonrigid_cpd_recovers_a_smooth_deformation():
    rng = np.random.default_rng(0)
    source = rng.random((200, 3))
    target = source * np.array([1.2, 0.9, 1.0]) + 0.05
    field = nonrigid_cpd(source, target, CPDConfig(max_iterations=60))
    before = np.abs(source - target).mean()
    assert np.abs(field.transform(source) - target).mean() < 0.1 * before


def test_fpfh_maps_a_shape_onto_itself_with_small_error(mug, queries):
    mapped = fpfh_nn(queries, mug, mug, FPFHConfig(num_points=1500))
    # Same samples, same descriptors: a query lands on its nearest sample (a few mm
    # away at 1500 samples), unless two samples share a descriptor (a mug is
    # rotationally symmetric away from the handle).
    errors = point_errors(mapped, queries)
    assert np.median(errors) < 5e-3 and np.mean(errors < 1e-2) > 0.9


def test_point_errors_part_correct_and_balanced_accuracy_on_hand_built_cases():
    predicted = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 4.0]])
    truth = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(point_errors(predicted, truth), [0.0, 1.0, 5.0])
    np.testing.assert_array_equal(part_correct([0, 1, 1, 2], [0, 1, 2, 2]),
                                  [True, True, False, True])
    # 4 body points (3 right), 1 handle point (right): plain accuracy 0.8, balanced 0.875.
    acc, per_part = balanced_accuracy([0, 0, 0, 1, 1], [0, 0, 0, 0, 1])
    assert acc == pytest.approx(0.875) and per_part == {0: 0.75, 1: 1.0}
    # A part with no true point is skipped, not counted as 0.
    acc, per_part = balanced_accuracy([0, 1], [0, 1], labels=[0, 1, 2])
    assert acc == 1.0 and set(per_part) == {0, 1}


def test_shared_surface_accuracy_counts_a_lid_under_the_body_top():
    """A box (part 0) whose top covers a thin lid (part 1) 0.2 mm under it, as kettle_4's
    body top covers its lid. A lid point mapped exactly onto the outer surface above it
    has the box's face nearest: nearest-face labels call it wrong, the shared surface
    does not. A point on the box's side is the box's alone."""
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    lid = trimesh.creation.box((0.06, 0.06, 0.001))
    lid.apply_translation((0, 0, 0.05 - 0.0002 - 0.0005))             # lid top at 0.0498
    mesh = trimesh.util.concatenate([box, lid])
    record = dataclasses.replace(from_trimesh(mesh, "boxed"), part_names=("box", "lid"),
                                 face_parts=np.repeat([0, 1], [len(box.faces), len(lid.faces)]))
    shape = PreparedShape(record)
    lid_xy = np.array([[0.01, 0.0], [-0.02, 0.01]])
    on_side = np.array([[0.05, 0.0, 0.0], [0.0, -0.05, 0.02]])
    points = np.concatenate([np.c_[lid_xy, np.full(2, 0.0498)], on_side])
    images = np.concatenate([np.c_[lid_xy, np.full(2, 0.05)], on_side])  # the outer surface
    truth = shape.part_labels(points)
    assert truth.tolist() == [1, 1, 0, 0]
    assert shape.part_labels(images).tolist() == [0, 0, 0, 0]
    near = shape.near_parts(images, tolerance=0.0005)
    assert near.tolist() == [[True, True]] * 2 + [[True, False]] * 2
    assert shape.near_parts(images, tolerance=0.0001)[:2].tolist() == [[True, False]] * 2
    nearest, _ = balanced_accuracy(shape.part_labels(images), truth)
    shared, per_part = shared_surface_accuracy(truth, near, labels=(0, 1))
    assert nearest == 0.5 and shared == 1.0 and per_part == {0: 1.0, 1: 1.0}
    # Mapped onto the box's side, a lid point is wrong under both.
    assert shared_surface_accuracy(truth, near[[2, 3, 2, 3]], labels=(0, 1))[1][1] == 0.0


def test_eval_correspondence_quick_writes_metrics(tmp_path, run_quick, monkeypatch):
    monkeypatch.chdir(ROOT)  # the real meshes' default folders are relative to the checkout
    given = ({} if SHARED_KETTLES.exists()
             else {"real__kettle_mesh_dir": "", "real__mug_dirs": ()})
    returned = run_quick(eval_correspondence, eval_correspondence.CorrespondenceConfig,
                         tmp_path / "work", out_dir=str(tmp_path), categories=("mug",), **given)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    names = ("shapegen", "shapegen_norefine", "uniform_scaling", "cpd", "fpfh_nn")
    assert tuple(metrics["methods"]) == names
    for name in names:
        entry = metrics["methods"][name]
        assert entry["kp_err_mm_mean"] > 0 and entry["kp_err_pct_mean"] > 0
        assert entry["dense_err_mm_mean"] > 0 and entry["seconds"] >= 0
        assert 0 <= entry["part_correct_rate"] <= 1
        summary = entry["per_category"]["mug"]
        assert set(SUMMARY_KEYS) <= set(summary)
        assert summary["kp_err_mm_median"] > 0 and summary["num_pairs"] == 1
        assert summary["kp_err_mm_mean"] == pytest.approx(entry["kp_err_mm_mean"])
        assert "handle_outer_apex" in entry["per_keypoint"]["mug"]
        if SHARED_KETTLES.exists():
            assert 0 <= entry["kettle_part_transfer_acc"] <= 1
            real = metrics["real"]["methods"][name]
            assert real["kettle_balanced_acc"] == entry["kettle_part_transfer_acc"]
            # A part a point's nearest face has is among the parts it lies on: sharing
            # surfaces only ever adds to a part's accuracy.
            for direction in real["kettle_directions"].values():
                for part, value in direction["per_part"].items():
                    assert direction["per_part_shared"][part] >= value - 1e-12, part
            # 1 source x 2 library mugs; every keypoint the meshes have is scored.
            assert real["mug_kp_err_mm_10cm_mean"] > 0
            assert {"rim_opposite", "handle_apex"} <= set(real["mug_per_keypoint"])
    if SHARED_KETTLES.exists():
        assert metrics["real"]["mug"]["library"]["shapes"] == ["mimicgen_34ae0b61",
                                                               "mimicgen_8012f52d"]
        assert len(metrics["real"]["mug"]["sources"]) == 1
    # Even a 20-step warp lands within centimetres: a lost map is a whole mug off.
    assert metrics["methods"]["shapegen"]["kp_err_mm_mean"] < 40
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["categories"] == ["mug"] and config["num_sources"] == 1
    assert (tmp_path / "correspondence.png").stat().st_size > 10000
    table = eval_correspondence.format_table(returned)      # what the script prints
    assert "shapegen" in table and "kp mm" in table
