"""Finding the front (mug handle, kettle spout) of a z-up mesh from its geometry, for
`front_axis="auto"`: scans and models come with any yaw, and a handle or spout is what
breaks the symmetry of a mug's or kettle's body of revolution. On surface samples:

  1. Body axis, refit (a handle reaching the base pulls the loader's base-section
     centre aside): circles, one centre and one radius per height bin, through the
     outermost sample of each (height, azimuth) bin where the body is a closed ring,
     leaving out samples outside the body; used when over AXIS_MOVE * R away.
  2. Body radius per height bin: the median over azimuth bins of the largest radius (a
     handle or spout fills only a few azimuth bins).
  3. Protrusion: samples over PROTRUSION_MARGIN * R outside the body at their height
     and outside R, the widest body radius (which drops a top handle's arch and a lid
     knob: above the body a height bin has no body to compare with).
  4. Front. Mug: the circular mean azimuth of the protrusion, weighted by how far it
     sticks out. Kettle: clusters of protrusion azimuth (runs of occupied bins); of the
     two largest, the spout's farthest samples sit at the top of its height span (a
     tube rising to its tip), the handle's mid-way (a loop held at two heights). A lone
     cluster is a top-handle kettle's spout, or, if it looks like a handle, the front
     is opposite it.

Confidence in [0, 1] multiplies the resultant length of the front's protrusion
azimuths (near 0 when spread round the body, e.g. a box's corners), the amount of
protrusion and, for kettles, how clearly spout and handle differ. Below MIN_CONFIDENCE
MeshLoadError is raised: a wrong front silently turns every grasp, so no guess.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from shapegen_jax.errors import ConfigError, MeshLoadError

CATEGORIES = ("mug", "kettle")
HEIGHT_BINS = 20
AZIMUTH_BINS = 36
# Protrusion: farther outside the body than this fraction of the widest body radius.
PROTRUSION_MARGIN = 0.15
# Part classes (`protrusion_classes`): a sample this fraction of the widest body radius
# outside the body at its height is a handle's or spout's. Measured on the shared
# kettles (0.1): kettle_1 83 / 7 / 10 % body / front / back, kettle_4 93 / 4 / 3 %.
PART_MARGIN = 0.1
# Fewer protruding samples than this is no protrusion at all (a cylinder, a sphere).
MIN_PROTRUDING = 10
# Axis refit: a closed ring fills this share of its azimuth bins; shell samples over
# AXIS_OUTLIER * R outside the median radius are handle or spout.
FULL_RING = 0.9
AXIS_OUTLIER = 0.05
AXIS_ITERATIONS = 3
AXIS_MOVE = 0.1
# The amount factor saturates at this share of samples (handles, spouts: 2 to 20 %).
PROTRUSION_SHARE_FULL = 0.01
# Kettle: a cluster whose tip (samples within TIP_BAND * R of its farthest radius)
# sits above SPOUT_TIP of its height span is a spout. Measured: spouts 0.81 to 0.99,
# kettle handles 0.43 to 0.58, mug handles 0.08 to 0.71. Clarity saturates TIP_MARGIN
# from SPOUT_TIP for a lone cluster, or at a gap of 2 * TIP_MARGIN between two.
SPOUT_TIP = 0.75
TIP_MARGIN = 0.1
TIP_BAND = 0.05
# Measured at 8 yaws, 4000 and 20000 samples: ShapeNet and procedural mugs and kettles
# >= 0.56 (lowest: top-handle kettles), shapes with no front (a box, an elliptic body,
# two opposite handles, a kettle read as a mug) <= 0.26. 0.4 splits the gap.
MIN_CONFIDENCE = 0.4


@dataclasses.dataclass(frozen=True)
class FrontEstimate:
    """The front of a z-up mesh.

    Attributes:
      angle: radians, azimuth of the front in the mesh's xy plane (0 = +x).
      confidence: float in [0, 1] (module docstring).
      detail: JSON-able numbers behind it (protrusion share, resultant length, cluster
        angles and tip heights, which cluster is the spout, axis offset).
    """

    angle: float
    confidence: float
    detail: dict


def _bins(points: np.ndarray, center: np.ndarray):
    """Radius [N], azimuth [N], height bin [N] and azimuth bin [N] about `center` [2]."""
    xy = points[:, :2] - center
    radius = np.hypot(xy[:, 0], xy[:, 1])
    azimuth = np.arctan2(xy[:, 1], xy[:, 0])
    top = max(float(points[:, 2].max()), 1e-12)
    height_bin = np.clip((points[:, 2] / top * HEIGHT_BINS).astype(int), 0, HEIGHT_BINS - 1)
    azimuth_bin = ((azimuth + np.pi) / (2 * np.pi) * AZIMUTH_BINS).astype(int) % AZIMUTH_BINS
    return radius, azimuth, height_bin, azimuth_bin


def _shell(radius, height_bin, azimuth_bin):
    """Largest radius per (height, azimuth) bin [HEIGHT_BINS, AZIMUTH_BINS] (0 = empty)
    and the mask [N] of the samples that attain it."""
    largest = np.zeros((HEIGHT_BINS, AZIMUTH_BINS))
    np.maximum.at(largest, (height_bin, azimuth_bin), radius)
    return largest, radius >= largest[height_bin, azimuth_bin]


def _refit_axis(points: np.ndarray) -> np.ndarray:
    """Body axis xy [2] (see the module docstring), starting from the origin."""
    center = np.zeros(2)
    for _ in range(AXIS_ITERATIONS):
        radius, _, height_bin, azimuth_bin = _bins(points, center)
        largest, on_shell = _shell(radius, height_bin, azimuth_bin)
        ring = (largest > 0).mean(axis=1) >= FULL_RING
        body = np.median(largest, axis=1)
        keep = (on_shell & ring[height_bin]
                & (radius <= body[height_bin] + AXIS_OUTLIER * body.max()))
        if keep.sum() < 3 * HEIGHT_BINS:
            return center
        # |p|^2 = 2 c.p + k_h (a circle of centre c per height bin h) is linear in c
        # and k; subtracting each bin's means eliminates k, leaving 2 x 2 equations.
        xy, rows = points[keep, :2], height_bin[keep]
        count = np.maximum(np.bincount(rows, minlength=HEIGHT_BINS), 1)
        values = np.concatenate([xy, (xy ** 2).sum(axis=1, keepdims=True)], axis=1)
        means = np.stack([np.bincount(rows, v, HEIGHT_BINS) for v in values.T], 1) / count[:, None]
        centred = values - means[rows]
        normal = 2.0 * centred[:, :2].T @ centred[:, :2]
        center = np.linalg.lstsq(normal, centred[:, :2].T @ centred[:, 2], rcond=None)[0]
    # The given axis is exact geometry, the refit is of samples (noise ~2 % of R): keep
    # the given one unless the refit is clearly elsewhere (a shift under AXIS_MOVE * R
    # only tilts the body's radius by that much, which PROTRUSION_MARGIN absorbs).
    if np.hypot(*center) < AXIS_MOVE * body.max():
        return np.zeros(2)
    return center


def _body_profile(points: np.ndarray):
    """Steps 1-2 of the module docstring on z-up samples [N, 3] with the base at z = 0:
    (the refit axis xy [2]; radius [N], azimuth [N] and azimuth bin [N] about it;
    excess [N] = radius - the body radius at the sample's height; R, the widest body
    radius)."""
    center = _refit_axis(points)
    radius, azimuth, height_bin, azimuth_bin = _bins(points, center)
    largest, _ = _shell(radius, height_bin, azimuth_bin)
    body = np.median(largest, axis=1)
    return (center, radius, azimuth, azimuth_bin, radius - body[height_bin],
            float(body.max()))


def protrusion_classes(points: np.ndarray) -> np.ndarray:
    """Which geometric part each surface sample [N, 3] of a canonical mug or kettle (z
    up, front +x, body axis near x = y = 0; any unit) belongs to, from its shape alone:
    0 the body, 1 what sticks out of it in front (a kettle's spout, a mug's handle), 2
    what sticks out behind (a kettle's handle). A sample sticks out when it is over
    PART_MARGIN * R outside the body radius at its height. Returns int [N]."""
    points = np.asarray(points, np.float64).copy()
    points[:, 2] -= points[:, 2].min()
    _, _, azimuth, _, excess, reach = _body_profile(points)
    out = excess > PART_MARGIN * reach
    return np.where(out, np.where(np.abs(azimuth) < np.pi / 2, 1, 2), 0)


def _resultant(azimuth: np.ndarray, weight: np.ndarray) -> tuple[float, float]:
    """Weighted circular mean angle and resultant length in [0, 1]."""
    total = np.sum(weight * np.exp(1j * azimuth))
    return float(np.angle(total)), float(abs(total) / max(float(weight.sum()), 1e-30))


def _clusters(azimuth_bin: np.ndarray) -> np.ndarray:
    """Cluster label [N] of protrusion samples: runs of occupied azimuth bins, cut at
    the empty ones, joined across -pi/pi. Bins with under 1 % of the samples count as
    empty (stray samples must not bridge two parts)."""
    counts = np.bincount(azimuth_bin, minlength=AZIMUTH_BINS)
    occupied = counts >= max(1, 0.01 * len(azimuth_bin))
    if occupied.all():
        return np.zeros(len(azimuth_bin), int)
    start = int(np.flatnonzero(~occupied)[0])  # roll so that a run never wraps
    order = np.roll(np.arange(AZIMUTH_BINS), -start)
    run_starts = occupied[order] & ~np.roll(occupied[order], 1)
    label_of_bin = np.empty(AZIMUTH_BINS, int)
    label_of_bin[order] = np.cumsum(run_starts) - 1
    label_of_bin[~occupied] = -1
    return label_of_bin[azimuth_bin]


def _tip_height(z: np.ndarray, radius: np.ndarray, reach: float) -> float:
    """Where a cluster's farthest samples sit in its height span: 0 bottom, 1 top."""
    tip = radius >= radius.max() - TIP_BAND * reach
    span = max(float(z.max() - z.min()), 1e-12)
    return float((z[tip].mean() - z.min()) / span)


def _kettle_front(z: np.ndarray, radius: np.ndarray, azimuth: np.ndarray,
                  excess: np.ndarray, azimuth_bin: np.ndarray, reach: float):
    """Front angle, confidence factor, detail and summary from a kettle's protrusion
    samples [P]: the spout cluster's direction, or opposite a lone handle's."""
    labels = _clusters(azimuth_bin)
    biggest = np.argsort(np.bincount(labels[labels >= 0]))[::-1][:2]
    clusters = []
    for label in biggest:  # at most two clusters, not a loop over points
        member = labels == label
        angle, length = _resultant(azimuth[member], excess[member])
        clusters.append({"angle": angle, "resultant_length": length,
                         "share": float(member.mean()),
                         "tip_height": _tip_height(z[member], radius[member], reach)})
    tips = [c["tip_height"] for c in clusters]
    if len(tips) == 2:
        spout = int(np.argmax(tips))
        clarity = min(1.0, abs(tips[0] - tips[1]) / (2 * TIP_MARGIN))
        angle = clusters[spout]["angle"]
    else:  # one cluster: the spout of a top-handle kettle, or a lone side handle
        spout = 0 if tips[0] >= SPOUT_TIP else None
        clarity = min(1.0, abs(tips[0] - SPOUT_TIP) / TIP_MARGIN)
        angle = clusters[0]["angle"] + (0.0 if spout == 0 else np.pi)
    front = clusters[spout if spout is not None else 0]
    # Protrusion outside the two clusters (stray samples, a third part) lowers it.
    factor = front["resultant_length"] * sum(c["share"] for c in clusters) * clarity
    found = ", ".join(f"cluster at {np.degrees(c['angle']):.0f} deg with tip height "
                      f"{c['tip_height']:.2f}" for c in clusters)
    return angle, factor, {"clusters": clusters, "spout_cluster": spout,
                           "clarity": clarity}, found


def estimate_front(mesh: trimesh.Trimesh, category: str, num_points: int = 20000,
                   seed: int = 0, source: str = "<mesh>") -> FrontEstimate:
    """Azimuth of the front of a mug or kettle that is z up, base on z = 0, body axis
    near x = y = 0 (what `to_canonical_frame(mesh, up_axis)` returns). Scale-free: the
    mesh may be in any unit.

    Raises ConfigError for another category; MeshLoadError ("<source>: front_axis auto:
    ...") when the confidence is below MIN_CONFIDENCE, or nothing sticks out.
    """
    if category not in CATEGORIES:
        raise ConfigError(f"front_axis auto: no front finder for category '{category}'; "
                          "known: " + ", ".join(CATEGORIES))
    points = np.asarray(trimesh.sample.sample_surface(mesh, num_points, seed=seed)[0])
    points[:, 2] -= points[:, 2].min()
    center, radius, azimuth, azimuth_bin, excess, reach = _body_profile(points)
    protrudes = (excess > PROTRUSION_MARGIN * reach) & (radius > reach)
    share = float(protrudes.mean())
    detail = {"axis_offset": center.tolist(), "body_radius": reach, "protrusion_share": share}

    def too_symmetric(found: str) -> MeshLoadError:
        return MeshLoadError(
            f"{source}: front_axis auto: {found}; the shape is too symmetric to tell its "
            "front; pass --front_axis with an axis name")

    if protrudes.sum() < MIN_PROTRUDING:
        raise too_symmetric(f"{int(protrudes.sum())} of {num_points} surface samples stick "
                            f"out of the body (radius {reach:.3g}) by over "
                            f"{PROTRUSION_MARGIN:.0%} of it")
    amount = min(1.0, share / PROTRUSION_SHARE_FULL)
    azimuth, excess = azimuth[protrudes], excess[protrudes]
    if category == "mug":
        angle, length = _resultant(azimuth, excess)
        factor, found = length, f"resultant length {length:.2f} of the protrusion azimuths"
        detail["resultant_length"] = length
    else:
        angle, factor, kettle, found = _kettle_front(
            points[protrudes, 2], radius[protrudes], azimuth, excess,
            azimuth_bin[protrudes], reach)
        detail.update(kettle)
    angle, confidence = float(np.angle(np.exp(1j * angle))), float(factor * amount)
    detail.update(angle_deg=float(np.degrees(angle)), confidence=confidence)
    if confidence < MIN_CONFIDENCE:
        raise too_symmetric(f"confidence {confidence:.2f} < {MIN_CONFIDENCE} ({share:.1%} "
                            f"of the surface sticks out; {found})")
    return FrontEstimate(angle=angle, confidence=confidence, detail=detail)


__all__ = ["CATEGORIES", "FrontEstimate", "MIN_CONFIDENCE", "PART_MARGIN", "estimate_front",
           "protrusion_classes"]
