"""Keypoints of a real mug computed from its geometry alone: the ground truth of the
real-mesh correspondence benchmark (runs/eval_correspondence.py), where no parametric
truth exists.

The mug is in the canonical frame (mesh_io: z up, base on z = 0, body axis at x = y = 0,
handle toward +x). Everything comes from dense area-weighted surface samples and a body
radius profile:

  body radius r(z)  at each height, the median over azimuths of the outermost surface
                    (horizontal rays toward the axis, `body_radius_profile`). The handle
                    covers a few azimuths, so the median is the body's outer wall
                    whatever the handle does.
  handle points     samples in the front half-space (|azimuth| < 90 deg) whose radius is
                    more than HANDLE_MARGIN of the largest body radius beyond r(z).

Each keypoint is well defined on any mug that has a body of revolution-like section and
a side handle (every ShapeNet mug here):

  rim_opposite     the top of the lip at azimuth 180 deg: of the body samples (not the
  rim_handle_side  handle) within RIM_SECTOR of the azimuth, those within LIP_BAND of
  rim_left         the highest; the keypoint is the one nearest their centroid, mid-lip.
  rim_right        The lip is the top of the body, so the band is a small patch at each
                   azimuth. Azimuths 180, 0, +90, -90 deg (left = +y).
  handle_apex      the outermost point of the loop: the handle sample nearest the centroid
                   of the handle samples within APEX_BAND of the largest radius (the
                   farthest sample on a curved handle, the middle of the outer edge of a
                   D-shaped one).
  handle_top_junction, handle_bottom_junction
                   where the handle meets the body: the handle's root is the ring of
                   handle-sector samples just outside the body (protrusion between
                   ROOT_BAND[0] and ROOT_BAND[1] of the largest body radius); the upper
                   and lower halves of that ring (split at the handle's mid-height) are
                   the two junctions, and each keypoint is the sample nearest the
                   centroid of its half. Both are averages of many samples, so they
                   move by far less than the sample spacing when the sampling changes.
  bottom_centre    the first surface hit of a ray up the body axis from below, where
                   the mesh has a bottom (the hit is in the lowest BOTTOM_BAND of the
                   height); absent otherwise.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from shapegen_jax.errors import MeshLoadError

MUG_KEYPOINTS = ("rim_opposite", "rim_handle_side", "rim_left", "rim_right", "handle_apex",
                 "handle_top_junction", "handle_bottom_junction", "bottom_centre")
HEIGHT_BINS = 24
AZIMUTH_BINS = 72
HANDLE_MARGIN = 0.15  # handle: radius beyond r(z) by this share of the largest body radius.
ROOT_BAND = (0.02, 0.10)  # handle root ring: protrusion between these shares.
RIM_SECTOR = np.radians(4.0)  # half-width of the azimuth sector of a rim keypoint.
LIP_BAND = 0.01  # rim keypoint: sector samples this share of the height below its top.
APEX_BAND = 0.03  # handle apex: the samples this share of the body radius from the farthest.
BOTTOM_BAND = 0.15  # a bottom hit must lie in this lowest share of the height.
MIN_RING = 0.75  # a height has a body where rays at this share of the azimuths hit.
NUM_SAMPLES = 200_000


def _scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def body_radius_profile(mesh: trimesh.Trimesh,
                        scene: o3d.t.geometry.RaycastingScene | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The body's outer radius r(z) of a canonical mesh, from rays cast horizontally at
    the body axis from outside, HEIGHT_BINS heights x AZIMUTH_BINS azimuths: the first
    hit of each ray is the outermost surface at that azimuth, and the median over
    azimuths is the body (the handle covers a few azimuths). Rays, not samples, so the
    profile does not change with the surface sampling.

    Returns heights [HEIGHT_BINS] and radii [HEIGHT_BINS] (0 where no ray hits)."""
    scene = scene or _scene(mesh)
    bounds = np.asarray(mesh.bounds, np.float64)
    far = 2.0 * float(np.max(mesh.extents)) + float(np.abs(bounds[:, :2]).max())
    heights = bounds[0, 2] + (np.arange(HEIGHT_BINS) + 0.5) / HEIGHT_BINS * (bounds[1, 2]
                                                                            - bounds[0, 2])
    azimuths = np.arange(AZIMUTH_BINS) * 2.0 * np.pi / AZIMUTH_BINS
    z, a = np.meshgrid(heights, azimuths, indexing="ij")
    direction = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=-1)
    origins = far * direction
    origins[..., 2] = z
    rays = np.concatenate([origins, -direction], axis=-1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))
    radius = (far - hit["t_hit"].numpy().reshape(z.shape)).astype(np.float64)
    radius = np.where(np.isfinite(radius), radius, 0.0)
    # Where the body is not a closed ring (a handle rising over the rim, a foot) the
    # median is not the body's: such heights take the radius of the nearest ring, so a
    # handle above the rim still sticks out of the body.
    ring = np.flatnonzero((radius > 0).mean(axis=1) >= MIN_RING)
    if len(ring) == 0:
        return heights, np.zeros(HEIGHT_BINS)
    median = np.ma.median(np.ma.masked_less_equal(radius, 0.0), axis=1).filled(0.0)
    nearest = ring[np.argmin(np.abs(np.arange(HEIGHT_BINS)[:, None] - ring[None]), axis=1)]
    return heights, median[nearest]


def _nearest_to_centroid(points: np.ndarray, index: np.ndarray) -> np.ndarray:
    """The sample among points[index] nearest their centroid: an average of many samples
    (stable under resampling) that still lies on the surface. Returns [3]."""
    chosen = points[index]
    return chosen[np.argmin(np.linalg.norm(chosen - chosen.mean(axis=0), axis=1))]


def mug_keypoints(mesh: trimesh.Trimesh, num_samples: int = NUM_SAMPLES, seed: int = 0,
                  source: str = "<mesh>") -> dict[str, np.ndarray]:
    """The MUG_KEYPOINTS of a canonical mug mesh (module docstring), [3] each, in the
    mesh's units; bottom_centre only where the mesh has a bottom.

    Raises MeshLoadError when no handle sticks out of the body (not a handled mug in
    the canonical frame)."""
    points, _ = trimesh.sample.sample_surface(mesh, num_samples, seed=seed)
    points = np.asarray(points, np.float64)
    height = float(mesh.bounds[1, 2] - mesh.bounds[0, 2])
    radius = np.linalg.norm(points[:, :2], axis=1)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    scene = _scene(mesh)
    heights, profile = body_radius_profile(mesh, scene)
    r_body = np.interp(points[:, 2], heights, profile)
    scale = float(np.max(r_body))
    protrusion = (radius - r_body) / scale
    front = np.abs(azimuth) < np.pi / 2
    handle = front & (protrusion > HANDLE_MARGIN)
    if handle.sum() < 50:
        raise MeshLoadError(f"{source}: no handle sticks out of the body toward +x "
                            f"({int(handle.sum())} samples beyond {HANDLE_MARGIN:.0%} of the "
                            "body radius); is the mug in the canonical frame?")
    out: dict[str, np.ndarray] = {}
    # Not the handle; a body axis off by a few per cent must not empty a sector.
    inside = protrusion <= 0.5 * HANDLE_MARGIN
    for name, angle in (("rim_opposite", np.pi), ("rim_handle_side", 0.0),
                        ("rim_left", np.pi / 2), ("rim_right", -np.pi / 2)):
        offset = np.abs(np.angle(np.exp(1j * (azimuth - angle))))
        sector = np.flatnonzero((offset < RIM_SECTOR) & inside)
        # A lip is flat on top: its highest sample could be anywhere across its width.
        # The samples within LIP_BAND of the top, averaged, sit mid-lip at the azimuth.
        top = sector[points[sector, 2] > points[sector, 2].max() - LIP_BAND * height]
        out[name] = _nearest_to_centroid(points, top)
    handle_index = np.flatnonzero(handle)
    # Many handles are D-shaped, with a straight outer edge: the farthest sample could lie
    # anywhere along it. The middle of the outermost band is unique either way.
    outermost = handle_index[radius[handle_index] > radius[handle_index].max()
                             - APEX_BAND * scale]
    out["handle_apex"] = _nearest_to_centroid(points, outermost)
    # The root ring lies in the handle's azimuth sector and height span.
    handle_azimuth = azimuth[handle_index]
    lo_az, hi_az = np.percentile(handle_azimuth, [2, 98])
    z_lo, z_hi = np.percentile(points[handle_index, 2], [1, 99])
    root = (front & (azimuth >= lo_az) & (azimuth <= hi_az) & (points[:, 2] >= z_lo)
            & (points[:, 2] <= z_hi) & (protrusion > ROOT_BAND[0])
            & (protrusion < ROOT_BAND[1]))
    middle = 0.5 * (z_lo + z_hi)
    for name, half in (("handle_top_junction", points[:, 2] > middle),
                       ("handle_bottom_junction", points[:, 2] <= middle)):
        ring = np.flatnonzero(root & half)
        if len(ring) < 10:
            raise MeshLoadError(f"{source}: the handle's {name.split('_')[1]} junction has "
                                f"only {len(ring)} samples; the handle does not meet the body")
        out[name] = _nearest_to_centroid(points, ring)
    start = float(mesh.bounds[0, 2]) - 0.1 * height
    ray = o3d.core.Tensor(np.array([[0.0, 0.0, start, 0.0, 0.0, 1.0]], np.float32))
    hit = float(scene.cast_rays(ray)["t_hit"].numpy()[0])
    if np.isfinite(hit) and start + hit - mesh.bounds[0, 2] < BOTTOM_BAND * height:
        out["bottom_centre"] = np.array([0.0, 0.0, start + hit])
    return out
