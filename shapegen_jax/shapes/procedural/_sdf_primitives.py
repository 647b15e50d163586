"""Analytic SDF building blocks for the procedural families (numpy, vectorized, metres).

Every SDF here is negative inside. The values are exact (body of revolution) or
first-order exact near the zero set (swept superellipse tubes), and never grossly
overestimate the distance, which is what narrow-band meshing and Newton projection
need.

Two primitives carry a surface parametrization, so that (u, v) names "the same point"
on every member of a family:

- `RevolvedProfile`: a solid of revolution about the z axis, given by an open profile
  polyline in the (r, z) half-plane that starts and ends on the axis. u runs along the
  profile, piecewise-linearly in arclength between named landmarks (so u = 0.5 is the
  rim on every mug, not "half the arclength"); v = azimuth / 2π from +x toward +y.
- `SweptTube`: a tube with a superellipse cross-section swept along a 3D centreline,
  with semi-axes varying along it and flat (optionally rounded) end caps. u runs along
  the centreline between two arclength marks; v = cross-section angle / 2π from the frame normal N
  (v = 0.25 is toward the binormal B = T × N).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

# Spacing of the dense polylines that carry profiles; the chord error of a 1.25 mm
# fillet at this spacing is 6 µm, far below the meshing voxel.
POLYLINE_SPACING = 2.5e-4
# Spacing of tube centrelines, whose curvature radii are a centimetre or more.
CENTERLINE_SPACING = 5.0e-4


# --------------------------------------------------------------------------- polylines


def line_points(p0: np.ndarray, p1: np.ndarray, spacing: float = POLYLINE_SPACING) -> np.ndarray:
    """Points on the segment p0→p1, both ends included. Returns [K, D]."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    count = max(int(np.ceil(np.linalg.norm(p1 - p0) / spacing)), 1)
    t = np.linspace(0.0, 1.0, count + 1)[:, None]
    return p0 + t * (p1 - p0)


def arc_points(
    center: np.ndarray, radius: float, angle0: float, angle1: float,
    spacing: float = POLYLINE_SPACING,
) -> np.ndarray:
    """Points on a 2D circular arc from angle0 to angle1 (radians, either direction).

    Returns [K, 2], both ends included.
    """
    count = max(int(np.ceil(abs(angle1 - angle0) * radius / spacing)), 2)
    angles = np.linspace(angle0, angle1, count + 1)
    return np.asarray(center, float) + radius * np.stack([np.cos(angles), np.sin(angles)], -1)


def concat_pieces(pieces: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Joins polyline pieces whose ends meet, dropping the duplicated joint vertices.

    Returns (points [K, D], piece_start_index [len(pieces) + 1]): the vertex index where
    each piece starts, plus the index of the last vertex.
    """
    out = [pieces[0]]
    starts = [0]
    count = len(pieces[0])
    for piece in pieces[1:]:
        starts.append(count - 1)
        out.append(piece[1:])
        count += len(piece) - 1
    starts.append(count - 1)
    return np.concatenate(out, 0), np.asarray(starts)


def resample_polyline(points: np.ndarray, spacing: float = POLYLINE_SPACING) -> np.ndarray:
    """Resamples a polyline [K, D] uniformly in arclength, ends kept. Returns [K', D]."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arclength = np.concatenate([[0.0], np.cumsum(seg)])
    count = max(int(np.ceil(arclength[-1] / spacing)), 1)
    s_new = np.linspace(0.0, arclength[-1], count + 1)
    return np.stack([np.interp(s_new, arclength, points[:, d]) for d in range(points.shape[1])], -1)


def cumulative_arclength(points: np.ndarray) -> np.ndarray:
    """Arclength at each vertex of a polyline [K, D]. Returns [K]."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def interp_polyline(points: np.ndarray, arclength: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Point at arclength s along a polyline. points: [K, D], s: [N]. Returns [N, D]."""
    return np.stack([np.interp(s, arclength, points[:, d]) for d in range(points.shape[1])], -1)


class PolylineNearest:
    """Closest points on a dense polyline.

    The KD-tree finds the nearest vertex and the closest point is searched on its two
    segments. Elsewhere than next to the nearest vertex the polyline is at most
    spacing² / (8 d) nearer, so distances are exact to micrometres where they matter,
    and signs are right: a farther sheet that is nearly as near sees the query from the
    same side as the nearest one.

    vertices: [K, D] polyline.
    """

    def __init__(self, vertices: np.ndarray):
        self.vertices = np.asarray(vertices, float)
        self._tree = cKDTree(self.vertices)

    def nearest_vertex(self, queries: np.ndarray, bound: float = np.inf):
        """Distance to the nearest vertex (inf beyond bound) and its index, [N] each."""
        return self._tree.query(queries, k=1, distance_upper_bound=bound, workers=-1)

    def closest(self, queries: np.ndarray, nearest: np.ndarray | None = None):
        """queries: [N, D]; nearest: [N] nearest-vertex index if already known.

        Returns (segment [N] int, t [N] in [0, 1] along it, foot [N, D]).
        """
        if nearest is None:
            _, nearest = self.nearest_vertex(queries)
        last_segment = len(self.vertices) - 2
        best_segment = np.clip(nearest - 1, 0, last_segment)
        best_t = np.zeros(len(queries))
        best_foot = np.zeros_like(queries)
        best_dist2 = np.full(len(queries), np.inf)
        for segment in (best_segment, np.clip(nearest, 0, last_segment)):
            start = self.vertices[segment]
            edge = self.vertices[segment + 1] - start
            t = np.clip(np.einsum("nd,nd->n", queries - start, edge)
                        / np.maximum(np.einsum("nd,nd->n", edge, edge), 1e-30), 0.0, 1.0)
            foot = start + t[:, None] * edge
            offset = queries - foot
            dist2 = np.einsum("nd,nd->n", offset, offset)
            better = dist2 < best_dist2
            best_segment = np.where(better, segment, best_segment)
            best_t = np.where(better, t, best_t)
            best_foot = np.where(better[:, None], foot, best_foot)
            best_dist2 = np.where(better, dist2, best_dist2)
        return best_segment, best_t, best_foot


# --------------------------------------------------------------------------- combinators


def smooth_min(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Polynomial smooth union; equals min(a, b) where |a - b| > radius and is at most
    radius / 4 below it elsewhere (a fillet of about that radius at a junction)."""
    if radius <= 0.0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / radius, 0.0, 1.0)
    return b + (a - b) * h - radius * h * (1.0 - h)


def smooth_max(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Polynomial smooth intersection (rounds the edge where two surfaces cut)."""
    return -smooth_min(-a, -b, radius)


def box_gaps(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance to an axis-aligned box (0 inside) and the largest per-axis gap.

    Column-wise on purpose: reductions over a length-3 axis are slow in numpy.
    points: [N, 3]. Returns (distance [N], max_gap [N]); max_gap <= 0 inside.
    """
    gaps = [np.maximum(lo[d] - points[:, d], points[:, d] - hi[d]) for d in range(3)]
    clipped = [np.maximum(g, 0.0) for g in gaps]
    distance = np.sqrt(clipped[0] ** 2 + clipped[1] ** 2 + clipped[2] ** 2)
    return distance, np.maximum(np.maximum(gaps[0], gaps[1]), gaps[2])


class Culled:
    """An SDF evaluated only within margin of the box [lo, hi] that holds its solid;
    elsewhere the distance to the box, a lower bound, is returned. (A class, not a
    closure, so that shapes pickle.)"""

    def __init__(self, sdf, lo: np.ndarray, hi: np.ndarray, margin: float):
        self.sdf = sdf
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.margin = float(margin)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        out, max_gap = box_gaps(points, self.lo, self.hi)
        near = max_gap <= self.margin
        if near.any():
            out[near] = self.sdf(points[near])
        return out


class Subtracted:
    """solid minus (cutter grown by offset), optionally with a rounded cut edge.

    value = smooth_max(solid(p), offset - cutter(p), radius). Points [N, 3] -> [N].
    """

    def __init__(self, solid, cutter, offset: float = 0.0, radius: float = 0.0):
        self.solid, self.cutter = solid, cutter
        self.offset, self.radius = float(offset), float(radius)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return smooth_max(self.solid(points), self.offset - self.cutter(points), self.radius)


def superellipse_sdf(x: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray,
                     exponent: float) -> np.ndarray:
    """Approximate 2D SDF of |x/a|^n + |y/b|^n <= 1 (first-order exact at the curve).

    Uses (G - 1) / |∇G| with the degree-1 homogeneous gauge G; its growth along rays is
    at most 1, so outside it does not overestimate the distance, and inside it is clamped
    to -min(a, b), the depth of the centre. x, y, a, b: [N]. Returns [N].
    """
    n = float(exponent)
    gx, gy = np.abs(x) / a, np.abs(y) / b
    gauge = (gx ** n + gy ** n) ** (1.0 / n)
    safe = np.maximum(gauge, 1e-12)
    ux = np.where(gauge > 1e-12, gx / safe, 2.0 ** (-1.0 / n))
    uy = np.where(gauge > 1e-12, gy / safe, 2.0 ** (-1.0 / n))
    grad_norm = np.sqrt((ux ** (n - 1.0) / a) ** 2 + (uy ** (n - 1.0) / b) ** 2)
    return np.maximum((gauge - 1.0) / grad_norm, -np.minimum(a, b))


def superellipse_point(angle: np.ndarray, a: np.ndarray, b: np.ndarray,
                       exponent: float) -> tuple[np.ndarray, np.ndarray]:
    """Point on the superellipse |x/a|^n + |y/b|^n = 1 at parameter angle. Returns (x, y)."""
    c, s = np.cos(angle), np.sin(angle)
    power = 2.0 / float(exponent)
    return a * np.sign(c) * np.abs(c) ** power, b * np.sign(s) * np.abs(s) ** power


def superellipse_perimeter(a: np.ndarray, b: np.ndarray, exponent: float) -> np.ndarray:
    """Perimeter of the superellipse, numerically (for area weighting). a, b: [N]."""
    angle = np.linspace(0.0, 2.0 * np.pi, 129)
    x, y = superellipse_point(angle[None, :], np.asarray(a)[:, None], np.asarray(b)[:, None],
                              exponent)
    return np.sum(np.hypot(np.diff(x, axis=1), np.diff(y, axis=1)), axis=1)


# --------------------------------------------------------------------------- revolution


class RevolvedProfile:
    """Solid of revolution about the z axis from an open (r, z) profile polyline.

    The profile starts and ends on the axis (r = 0) and is traversed with the solid on
    its left, so (dz, -dr) is the outward normal. Because the revolved surface is smooth
    across the axis, the end vertices take the normal of their one segment.

    Args:
      profile: [K, 2] (r, z) polyline, dense (spacing ≲ POLYLINE_SPACING).
      landmark_index: [L] vertex indices of named landmarks, first 0, last K - 1.
      landmark_u: [L] increasing u values at those landmarks, first 0, last 1.
      table_spacing: spacing of the (r, z) lookup table that sdf() interpolates.
      table_pad: how far beyond the profile the table reaches (exact beyond).
    """

    def __init__(self, profile: np.ndarray, landmark_index: np.ndarray,
                 landmark_u: np.ndarray, table_spacing: float = 2.0e-4,
                 table_pad: float = 2.0e-2):
        self.profile = np.asarray(profile, float)
        self.arclength = cumulative_arclength(self.profile)
        self.landmark_s = self.arclength[np.asarray(landmark_index)]
        self.landmark_u = np.asarray(landmark_u, float)
        edge = np.diff(self.profile, axis=0)
        seg_normal = np.stack([edge[:, 1], -edge[:, 0]], -1)
        seg_normal /= np.maximum(np.linalg.norm(seg_normal, axis=1, keepdims=True), 1e-30)
        vertex_normal = np.concatenate([seg_normal[:1], seg_normal[:-1] + seg_normal[1:],
                                        seg_normal[-1:]], 0)
        vertex_normal /= np.maximum(np.linalg.norm(vertex_normal, axis=1, keepdims=True), 1e-30)
        self._seg_normal = seg_normal
        self._vertex_normal = vertex_normal
        self._nearest = PolylineNearest(self.profile)
        r_max = self.profile[:, 0].max()
        self.bounds = (np.array([-r_max, -r_max, self.profile[:, 1].min()]),
                       np.array([r_max, r_max, self.profile[:, 1].max()]))
        self._build_table(table_spacing, table_pad)

    def _build_table(self, spacing: float, pad: float) -> None:
        """Tabulates the (r, z) SDF for bilinear lookup.

        Exact values on a fine grid within 3 mm of the profile, where the SDF is smooth
        and bilinear interpolation is exact to ~spacing² / (8 · fillet radius), a few
        micrometres; farther away, a coarse exact grid (8× the spacing) interpolated,
        which keeps the sign and the distance to ~0.05 mm, except across medial ridges
        (mid-wall, mid-hole), where linear interpolation of the min of two distances
        can only underestimate it: a safe direction for narrow-band meshing.
        """
        ratio = 8
        coarse = ratio * spacing
        lo = np.array([0.0, self.profile[:, 1].min() - pad])
        hi = np.array([self.profile[:, 0].max() + pad, self.profile[:, 1].max() + pad])
        shape_c = np.ceil((hi - lo) / coarse).astype(int) + 2
        grid_c = np.stack(np.meshgrid(*[lo[d] + coarse * np.arange(shape_c[d]) for d in (0, 1)],
                                      indexing="ij"), -1)
        table_c = self.sdf_rz(grid_c.reshape(-1, 2)).reshape(shape_c)
        shape_f = (shape_c - 1) * ratio + 1
        fine_pos = np.meshgrid(np.arange(shape_f[0]) / ratio, np.arange(shape_f[1]) / ratio,
                               indexing="ij")
        table_f = ndimage.map_coordinates(table_c, fine_pos, order=1, mode="nearest")
        band = np.nonzero(np.abs(table_f) < 3.0e-3 + coarse)
        table_f[band] = self.sdf_rz(lo + spacing * np.stack(band, -1))
        self._table_lo, self._table_spacing = lo, spacing
        self._table = table_f
        self._table_hi = lo + spacing * (np.array(shape_f) - 1)

    def _lookup(self, rz: np.ndarray) -> np.ndarray:
        """Bilinear table lookup; exact evaluation outside the table. rz: [N, 2]."""
        inside = np.all((rz >= self._table_lo) & (rz <= self._table_hi), axis=1)
        out = np.empty(len(rz))
        if not inside.all():
            out[~inside] = self.sdf_rz(rz[~inside])
        pos = ((rz[inside] - self._table_lo) / self._table_spacing).T
        out[inside] = ndimage.map_coordinates(self._table, pos, order=1, mode="nearest")
        return out

    def sdf_rz(self, rz: np.ndarray) -> np.ndarray:
        """Exact signed distance in the (r, z) half-plane. rz: [N, 2]. Returns [N]."""
        segment, t, foot = self._nearest.closest(rz)
        normal = np.where((t <= 1e-9)[:, None], self._vertex_normal[segment],
                          np.where((t >= 1.0 - 1e-9)[:, None],
                                   self._vertex_normal[segment + 1], self._seg_normal[segment]))
        offset = rz - foot
        sign = np.where(np.einsum("nd,nd->n", offset, normal) < 0.0, -1.0, 1.0)
        return sign * np.linalg.norm(offset, axis=1)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """points: [N, 3] metres. Returns [N] signed distance (exact to micrometres)."""
        points = np.asarray(points, float)
        rz = np.stack([np.hypot(points[:, 0], points[:, 1]), points[:, 2]], -1)
        return self._lookup(rz)

    def u_to_arclength(self, u: np.ndarray) -> np.ndarray:
        return np.interp(u, self.landmark_u, self.landmark_s)

    def profile_point(self, u: np.ndarray) -> np.ndarray:
        """(r, z) at profile coordinate u: [N]. Returns [N, 2]."""
        return interp_polyline(self.profile, self.arclength, self.u_to_arclength(u))

    def surface_point(self, uv: np.ndarray) -> np.ndarray:
        """uv: [N, 2]. Returns [N, 3] on this solid's own surface."""
        rz = self.profile_point(uv[:, 0])
        angle = 2.0 * np.pi * uv[:, 1]
        return np.stack([rz[:, 0] * np.cos(angle), rz[:, 0] * np.sin(angle), rz[:, 1]], -1)

    def u_density(self, u: np.ndarray) -> np.ndarray:
        """Surface area per unit u (circumference × ds/du). u: [G]. Returns [G]."""
        ds_du = np.gradient(self.u_to_arclength(u), u)
        return 2.0 * np.pi * self.profile_point(u)[:, 0] * ds_du


# --------------------------------------------------------------------------- swept tube


def rotation_minimizing_frames(centerline: np.ndarray, normal0: np.ndarray):
    """Tangents and rotation-minimizing normals along a polyline (double reflection).

    centerline: [K, 3]; normal0: [3], projected to be normal to the first tangent.
    Returns (tangent [K, 3], normal [K, 3], binormal [K, 3] = tangent × normal).
    """
    tangent = np.gradient(centerline, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    if np.all(np.abs(centerline[:, 1]) < 1e-12) and abs(normal0[1]) < 1e-12:
        # A curve in the plane y = 0 keeps an in-plane normal: rotate the tangent.
        normal = np.stack([-tangent[:, 2], np.zeros(len(tangent)), tangent[:, 0]], -1)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        normal *= 1.0 if np.dot(normal[0], normal0) >= 0.0 else -1.0
        return tangent, normal, np.cross(tangent, normal)
    normal = np.zeros_like(centerline)
    n0 = normal0 - np.dot(normal0, tangent[0]) * tangent[0]
    normal[0] = n0 / np.linalg.norm(n0)
    for i in range(len(centerline) - 1):
        v1 = centerline[i + 1] - centerline[i]
        c1 = np.dot(v1, v1)
        r_left = normal[i] - (2.0 / c1) * np.dot(v1, normal[i]) * v1
        t_left = tangent[i] - (2.0 / c1) * np.dot(v1, tangent[i]) * v1
        v2 = tangent[i + 1] - t_left
        c2 = np.dot(v2, v2)
        r_next = r_left - (2.0 / c2) * np.dot(v2, r_left) * v2 if c2 > 1e-20 else r_left
        r_next -= np.dot(r_next, tangent[i + 1]) * tangent[i + 1]
        normal[i + 1] = r_next / np.linalg.norm(r_next)
    binormal = np.cross(tangent, normal)
    return tangent, normal, binormal


class SweptTube:
    """Tube with a superellipse cross-section along a centreline, capped at both ends.

    The cross-section at arclength s is |x/a(s)|^n + |y/b(s)|^n <= 1 in the normal plane,
    with x along the frame normal N and y along the binormal B = T × N.

    Args:
      centerline: [K, 3] dense polyline (resampled here to CENTERLINE_SPACING).
      semi_axis_n: callable s_fraction [K] -> a [K] (semi-axis along N), s_fraction in [0, 1].
      semi_axis_b: callable s_fraction -> b (semi-axis along B).
      exponent: superellipse exponent n (2 = ellipse, larger = boxier).
      normal0: [3] direction of N at the start.
      param_range: (s0, s1) arclengths that u = 0 and u = 1 map to.
      end_rounding: radii of the rounded edges of the start and end caps (0: sharp).
    """

    # Beyond reach + FAR_MARGIN from the centreline only a bound is returned; it stays above
    # the finest narrow-band threshold of meshing (~6 mm), so no needed voxel is lost.
    FAR_MARGIN = 0.01

    def __init__(self, centerline: np.ndarray, semi_axis_n, semi_axis_b, exponent: float,
                 normal0: np.ndarray, param_range: tuple[float, float] | None = None,
                 end_rounding: tuple[float, float] = (0.0, 0.0)):
        self.centerline = resample_polyline(np.asarray(centerline, float), CENTERLINE_SPACING)
        self.arclength = cumulative_arclength(self.centerline)
        self.length = self.arclength[-1]
        fraction = self.arclength / self.length
        self.a = np.broadcast_to(semi_axis_n(fraction), fraction.shape).astype(float)
        self.b = np.broadcast_to(semi_axis_b(fraction), fraction.shape).astype(float)
        self.exponent = float(exponent)
        self.tangent, self.normal, self.binormal = rotation_minimizing_frames(
            self.centerline, np.asarray(normal0, float))
        self.param_range = param_range if param_range is not None else (0.0, self.length)
        self.end_rounding = tuple(float(r) for r in end_rounding)
        self._nearest = PolylineNearest(self.centerline)
        # Farthest the surface gets from the centreline (a superellipse corner).
        self.reach = float(max(self.a.max(), self.b.max()) if self.exponent <= 2.0
                           else np.hypot(self.a.max(), self.b.max()))
        self.far_field = self.reach + self.FAR_MARGIN
        self._plane_table = None
        if np.all(np.abs(self.centerline[:, 1]) < 1e-12):
            spacing = 1.0e-3
            lo = self.centerline[:, [0, 2]].min(0) - self.far_field - 2.0 * spacing
            hi = self.centerline[:, [0, 2]].max(0) + self.far_field + 2.0 * spacing
            shape = np.ceil((hi - lo) / spacing).astype(int) + 1
            grid = np.stack(np.meshgrid(*[lo[d] + spacing * np.arange(shape[d]) for d in (0, 1)],
                                        indexing="ij"), -1).reshape(-1, 2)
            distance, _ = cKDTree(self.centerline[:, [0, 2]]).query(grid, k=1, workers=-1)
            self._plane_table = (lo, spacing, distance.reshape(shape))
        self.bounds = (self.centerline.min(0) - self.reach, self.centerline.max(0) + self.reach)

    def _frame_at(self, segment: np.ndarray, t: np.ndarray):
        t = t[:, None]

        def lerp(values):
            return values[segment] * (1.0 - t) + values[segment + 1] * t

        tangent = lerp(self.tangent)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = lerp(self.normal)
        normal -= np.einsum("nd,nd->n", normal, tangent)[:, None] * tangent
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        a, b = lerp(self.a[:, None])[:, 0], lerp(self.b[:, None])[:, 0]
        return tangent, normal, np.cross(tangent, normal), a, b

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """points: [N, 3]. Returns [N] approximate signed distance.

        Farther than reach + FAR_MARGIN from the centreline (tested cheaply with the
        KD-tree's distance bound) the value is the lower bound FAR_MARGIN: such points
        are only ever used for their sign.
        """
        points = np.asarray(points, float)
        out = np.full(len(points), self.FAR_MARGIN)
        candidates = np.arange(len(points))
        if self._plane_table is not None:
            # Planar centreline (in y = 0): the tabulated xz distance, less its bilinear
            # error, combined with |y| bounds the 3D distance from below.
            lo, spacing, table = self._plane_table
            pos = (points[:, [0, 2]] - lo) / spacing
            in_table = np.all((pos >= 0.0) & (pos <= np.array(table.shape) - 1.0), axis=1)
            planar = ndimage.map_coordinates(table, pos[in_table].T, order=1, mode="nearest")
            bound = np.hypot(np.maximum(planar - spacing, 0.0), points[in_table, 1])
            candidates = candidates[in_table][bound <= self.far_field]
        nearest_distance, nearest = self._nearest.nearest_vertex(points[candidates],
                                                                 self.far_field)
        near = np.isfinite(nearest_distance)
        if near.any():
            out[candidates[near]] = self._near_sdf(points[candidates[near]], nearest[near])
        return out

    def _near_sdf(self, points: np.ndarray, nearest: np.ndarray) -> np.ndarray:
        segment, t, foot = self._nearest.closest(points, nearest)
        tangent, normal, binormal, a, b = self._frame_at(segment, t)
        rel = points - foot
        x = np.einsum("nd,nd->n", rel, normal)
        y = np.einsum("nd,nd->n", rel, binormal)
        cross = superellipse_sdf(x, y, a, b, self.exponent)
        axial = np.einsum("nd,nd->n", rel, tangent)
        at_start = (segment == 0) & (t <= 1e-9)
        at_end = (segment == len(self.centerline) - 2) & (t >= 1.0 - 1e-9)
        # Signed distance past each cap plane: beyond an end the closest centreline point
        # is the end vertex and the axial offset counts; before it, the arclength left.
        seg_start = self.arclength[segment]
        s_foot = seg_start + t * (self.arclength[segment + 1] - seg_start)
        past_start = np.where(at_start, -axial, -s_foot)
        past_end = np.where(at_end, axial, s_foot - self.length)

        def capped(past, rounding):
            # Capped tube shrunk by the rounding radius and grown back: a rounded edge.
            c, h = cross + rounding, past + rounding
            outside = np.hypot(np.maximum(c, 0.0), np.maximum(h, 0.0))
            return outside + np.minimum(np.maximum(c, h), 0.0) - rounding

        return np.maximum(capped(past_start, self.end_rounding[0]),
                          capped(past_end, self.end_rounding[1]))

    def u_to_arclength(self, u: np.ndarray) -> np.ndarray:
        s0, s1 = self.param_range
        return s0 + np.asarray(u, float) * (s1 - s0)

    def frame_at_arclength(self, s: np.ndarray):
        """(center [N,3], tangent, normal, binormal, a [N], b [N]) at arclengths s: [N]."""
        s = np.clip(s, 0.0, self.length)
        segment = np.clip(np.searchsorted(self.arclength, s, side="right") - 1, 0,
                          len(self.centerline) - 2)
        seg_len = self.arclength[segment + 1] - self.arclength[segment]
        t = np.clip((s - self.arclength[segment]) / np.maximum(seg_len, 1e-30), 0.0, 1.0)
        w = t[:, None]
        center = self.centerline[segment] * (1.0 - w) + self.centerline[segment + 1] * w
        tangent, normal, binormal, a, b = self._frame_at(segment, t)
        return center, tangent, normal, binormal, a, b

    def surface_point(self, uv: np.ndarray) -> np.ndarray:
        """uv: [N, 2]. Returns [N, 3] on the tube's side surface."""
        s = self.u_to_arclength(uv[:, 0])
        center, _, normal, binormal, a, b = self.frame_at_arclength(s)
        x, y = superellipse_point(2.0 * np.pi * uv[:, 1], a, b, self.exponent)
        return center + x[:, None] * normal + y[:, None] * binormal

    def u_density(self, u: np.ndarray) -> np.ndarray:
        """Side area per unit u (perimeter × ds/du). u: [G]. Returns [G]."""
        *_, a, b = self.frame_at_arclength(self.u_to_arclength(u))
        s0, s1 = self.param_range
        return superellipse_perimeter(a, b, self.exponent) * (s1 - s0)

    def centerline_crossings(self, inside_sdf) -> np.ndarray:
        """Arclengths where the centreline crosses the zero set of inside_sdf, sorted.

        inside_sdf: callable points [N, 3] -> [N]. Returns [C] (linear interpolation).
        """
        values = inside_sdf(self.centerline)
        flips = np.nonzero(np.sign(values[:-1]) != np.sign(values[1:]))[0]
        v0, v1 = values[flips], values[flips + 1]
        frac = v0 / (v0 - v1)
        return self.arclength[flips] + frac * (self.arclength[flips + 1] - self.arclength[flips])


# --------------------------------------------------------------------------- 2D helpers


def fillet_arc(corner: np.ndarray, d_in: np.ndarray, d_out: np.ndarray, radius: float,
               spacing: float = POLYLINE_SPACING) -> np.ndarray:
    """Arc of a given radius tangent to both lines through a 2D polyline corner.

    The incoming line arrives at corner with direction d_in, the outgoing one leaves it
    with d_out. Returns [K, 2] from the tangent point on the incoming line to the one on
    the outgoing line (first and last rows).
    """
    d_in = np.asarray(d_in, float) / np.linalg.norm(d_in)
    d_out = np.asarray(d_out, float) / np.linalg.norm(d_out)
    turn = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    angle = np.arccos(np.clip(np.dot(d_in, d_out), -1.0, 1.0))
    reach = radius * np.tan(angle / 2.0)
    start = np.asarray(corner, float) - d_in * reach
    side = np.array([-d_in[1], d_in[0]]) if turn > 0 else np.array([d_in[1], -d_in[0]])
    center = start + radius * side
    a0 = np.arctan2(start[1] - center[1], start[0] - center[0])
    return arc_points(center, radius, a0, a0 + np.sign(turn) * angle, spacing)


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd inside test. points: [N, 2]; polygon: [K, 2], implicitly closed. [N] bool."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[None, :, 0], polygon[None, :, 1]
    x1, y1 = np.roll(polygon, -1, 0)[None, :, 0], np.roll(polygon, -1, 0)[None, :, 1]
    straddles = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.sum(straddles & (x < x_cross), axis=1) % 2 == 1


def round_corner(poly: np.ndarray, index: int, radius: float,
                 spacing: float = POLYLINE_SPACING) -> np.ndarray:
    """Replaces the corner at vertex `index` of a dense 2D polyline by a fillet arc.

    The arc is tangent to the polyline's directions just before and after the corner,
    so next to a curved piece it leaves a kink of about curvature × reach² / 2 (tens of
    micrometres for the fillets used here). Returns the new polyline [K', 2].
    """
    arclength = cumulative_arclength(poly)
    s_corner = arclength[index]
    probe = min(5e-4, 0.5 * radius)
    before = interp_polyline(poly, arclength, np.array([s_corner - probe]))[0]
    after = interp_polyline(poly, arclength, np.array([s_corner + probe]))[0]
    arc = fillet_arc(poly[index], poly[index] - before, after - poly[index], radius, spacing)
    reach = np.linalg.norm(arc[0] - poly[index])
    if reach >= min(s_corner, arclength[-1] - s_corner):
        raise ValueError("round_corner: the fillet is longer than the pieces it joins")
    return np.concatenate([poly[arclength < s_corner - reach], arc,
                           poly[arclength > s_corner + reach]], 0)


def nearest_vertex(poly: np.ndarray, point: np.ndarray) -> int:
    """Index of the polyline vertex nearest to a point. poly: [K, D]; point: [D]."""
    return int(np.argmin(np.linalg.norm(poly - np.asarray(point), axis=1)))


def loop_handle_centerline(radius, *, z_top: float, z_bottom: float, apex_fraction: float,
                           clearance: float, semi_n: float, junction_deg: float,
                           exponent: float, extension: float, side: float = 1.0,
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Centreline of a handle on the side of a body of revolution, in the plane y = 0.

    A superellipse arc |x'/A|^n + |z'/C|^n = 1 from the upper junction (z_top) through
    the apex to the lower junction (z_bottom). With junction_deg = 90 the arc ends at
    its own extreme height, running horizontally into the body (a D handle); with
    larger angles the ends curve back toward the body (a round, C-shaped handle). The
    horizontal semi-axis puts the centreline apex `clearance + semi_n` beyond the body
    surface R(z_apex), so the hole is `clearance` wide there. Both ends run on into the
    body along their tangents by `extension`.

    radius: callable z -> body outer radius; side: +1 for a handle toward +x, -1 for -x.
    Returns (centreline [K, 3] from the upper end inside the body to the lower one,
    hole_guess [3], a point inside the hole to orient cross-section frames).
    """
    junction = np.radians(junction_deg)
    z_apex = z_bottom + apex_fraction * (z_top - z_bottom)
    power = 2.0 / exponent
    sin_j = np.abs(np.sin(junction)) ** power
    cos_j = np.sign(np.cos(junction)) * np.abs(np.cos(junction)) ** power
    up, down = (z_top - z_apex) / sin_j, (z_apex - z_bottom) / sin_j
    reach = clearance + semi_n
    r_ref = float(radius(np.array(z_apex)))
    semi_x = reach / (1.0 - cos_j)
    x_centre = r_ref + reach - semi_x
    t = np.linspace(junction, -junction, 6000)
    x = x_centre + semi_x * np.sign(np.cos(t)) * np.abs(np.cos(t)) ** power
    z = z_apex + np.where(t > 0, up, down) * np.sign(np.sin(t)) * np.abs(np.sin(t)) ** power
    curve = np.stack([side * x, np.zeros_like(x), z], -1)
    centerline = extend_ends(curve, extension)
    hole_guess = np.array([side * (r_ref + 0.5 * clearance), 0.0, z_apex])
    return centerline, hole_guess


def extend_ends(curve: np.ndarray, extension: float, at_start: bool = True,
                at_end: bool = True) -> np.ndarray:
    """Continues a dense 3D polyline straight along its end tangents. Returns [K', 3]."""
    parts = [curve]
    if at_start:
        direction = curve[0] - curve[20]
        direction /= np.linalg.norm(direction)
        parts.insert(0, line_points(curve[0] + extension * direction, curve[0])[:-1])
    if at_end:
        direction = curve[-1] - curve[-21]
        direction /= np.linalg.norm(direction)
        parts.append(line_points(curve[-1], curve[-1] + extension * direction)[1:])
    return np.concatenate(parts, 0)


def in_plane_normal(tangent: np.ndarray, away_from: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Unit normal to a tangent within the plane y = 0, pointing away from a point. [3]."""
    normal = np.array([-tangent[2], 0.0, tangent[0]])
    normal /= np.linalg.norm(normal)
    return normal if np.dot(normal, at - away_from) >= 0.0 else -normal


def min_curvature_radius(curve: np.ndarray, return_point: bool = False):
    """Smallest radius of curvature along a 3D polyline in the plane y = 0 (metres),
    and optionally where it is ([3]). A tube whose in-plane semi-axis exceeds it folds
    on its inner side there.
    """
    xz = resample_polyline(curve[:, [0, 2]], 2.5e-4)
    d1 = np.gradient(xz, axis=0)
    d2 = np.gradient(d1, axis=0)
    cross = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    speed = np.linalg.norm(d1, axis=1)
    curvature = (cross / np.maximum(speed ** 3, 1e-30))[2:-2]
    worst = int(np.argmax(curvature))
    radius = float(1.0 / max(curvature[worst], 1e-12))
    if not return_point:
        return radius
    return radius, np.array([xz[worst + 2, 0], 0.0, xz[worst + 2, 1]])
