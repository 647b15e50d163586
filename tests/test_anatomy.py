"""Geometric mug keypoints (shapes/anatomy.py): the real-mesh benchmark's ground truth."""

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from shapegen_jax.errors import MeshLoadError
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.anatomy import MUG_KEYPOINTS, mug_keypoints
from shapegen_jax.shapes.sources import from_path

ROOT = Path(__file__).resolve().parents[1]
SHARED_MUGS = ROOT / ".." / "shared" / "meshes" / "mug"

# anatomy keypoint -> the procedural family's parametric keypoint it must agree with, and
# how closely (metres). The junctions sit at the handle's root ring, nearest to the
# family's inner corners.
PARAMETRIC = {"rim_opposite": ("rim_opposite_handle", 0.003),
              "rim_handle_side": ("rim_handle_side", 0.003),
              "rim_right": ("rim_grasp", 0.003),
              "handle_apex": ("handle_outer_apex", 0.004),
              "handle_top_junction": ("handle_inner_upper", 0.008),
              "handle_bottom_junction": ("handle_inner_lower", 0.008),
              "bottom_centre": ("bottom_center", 0.002)}


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_geometric_keypoints_agree_with_the_procedural_ground_truth(seed):
    shape = procedural.make_shape("mug", seed)
    found = mug_keypoints(shape.mesh, num_samples=100_000)
    assert set(found) == set(MUG_KEYPOINTS)
    for name, (truth, tolerance) in PARAMETRIC.items():
        assert np.linalg.norm(found[name] - shape.keypoints[truth]) < tolerance, name


def test_keypoints_lie_on_the_surface_and_move_with_the_sampling_by_little():
    shape = procedural.make_shape("mug", 4)
    a = mug_keypoints(shape.mesh, seed=0)
    b = mug_keypoints(shape.mesh, seed=1)
    points = np.stack([a[k] for k in MUG_KEYPOINTS])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(shape.mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(shape.mesh.faces, np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert distance.max() < 1e-5
    moved = np.array([np.linalg.norm(a[k] - b[k]) for k in MUG_KEYPOINTS])
    assert moved.max() < 0.0025


def test_a_mug_without_a_handle_toward_x_is_refused():
    shape = procedural.make_shape("mug", 0)
    turned = shape.mesh.copy()
    turned.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [0, 0, 1]))
    with pytest.raises(MeshLoadError, match="no handle sticks out"):
        mug_keypoints(turned, source="turned.obj")


@pytest.mark.skipif(not SHARED_MUGS.exists(), reason="shared meshes not present")
def test_real_mugs_have_every_keypoint_where_the_anatomy_says():
    for path in sorted(SHARED_MUGS.glob("*.obj")):
        record = from_path(path, up_axis="y", front_axis="-z", category="mug")
        found = mug_keypoints(record.mesh, num_samples=50_000, source=str(path))
        top = record.mesh.bounds[1, 2]
        for name in ("rim_opposite", "rim_handle_side", "rim_left", "rim_right"):
            assert found[name][2] > top - 0.01, (path.name, name)
        assert found["rim_opposite"][0] < 0 < found["rim_handle_side"][0]
        assert found["handle_apex"][0] > found["rim_handle_side"][0]
        assert found["handle_top_junction"][2] > found["handle_bottom_junction"][2]
