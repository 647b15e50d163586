"""Procedural mugs: a hollow body of revolution plus a handle swept along a planar curve.

Canonical frame: z up, base on z = 0, body axis on x = y = 0, handle toward +x (the
handle centreline lies in the plane y = 0). Metres.

Construction. The body is the revolution of one closed (r, z) profile: outer bottom,
outer-bottom fillet, outer wall R(z) (straight, tapered or barrel), a half-round rim of
the wall thickness, the inner wall (the outer wall offset inward along its normal by the
wall thickness, so the wall is uniform), the inner-bottom fillet and the inner bottom.
The handle is a superellipse tube along a superellipse-arc centreline: with junction
angle 90° and a boxy exponent it is a D handle, with a larger junction angle and an
elliptic arc it is a round (C / ring) handle whose ends curve back into the body. The
handle ends run on into the cup and are cut 0.5 mm inside the inner wall, so the inside
stays clean. The parts are joined with a 3 mm smooth union (fillets at the junctions).

Parts and (u, v) coordinates:
  0 "body": u along the profile with landmarks u = 0 bottom centre, 0.15 middle of the
     outer-bottom fillet, 0.5 top of the outer wall (rim start), 0.525 middle of the rim,
     0.55 top of the inner wall (rim end), 0.85 middle of the inner-bottom fillet,
     1 inner bottom centre; v = azimuth / 2π from +x (handle side) toward +y.
  1 "handle": u along the centreline from the upper junction (u = 0) to the lower
     junction (u = 1), by arclength; v = 0 on the outer side (away from the hole),
     v = 0.5 on the inner side (facing the hole), v = 0.25 on the T × N side, which is
     -y for this handle's orientation (T leaves the upper junction toward +x).

Keypoints (all on the surface except rim_center):
  handle_inner_upper  corner of the hole where the underside of the upper handle arm
                      meets the body (what rests on a rack peg): where a ray in y = 0
                      from the hole centre toward that corner first hits the surface
  handle_inner_lower  the same for the lower arm
  handle_outer_apex   outer handle surface at the centreline point farthest along +x
  handle_inner_apex   inner handle surface opposite handle_outer_apex
  handle_top_junction crease on the top side of the upper arm at the body
  handle_bottom_junction crease on the underside of the lower arm at the body
  rim_handle_side     middle of the rim at azimuth 0 (+x)
  rim_opposite_handle middle of the rim at azimuth π (-x)
  rim_grasp           middle of the rim at azimuth -π/2 (-y): where a parallel gripper
                      grasps the rim, fingers across the wall, away from the handle
  rim_center          centre of the rim circle, (0, 0, height): NOT on the surface
  bottom_center       centre of the outer bottom, (0, 0, 0)
  inner_bottom_center centre of the inner bottom, (0, 0, bottom_thickness)
  body_opposite_handle outer wall halfway (in u) from the bottom fillet to the rim,
                      azimuth π

Metadata:
  handle_centerline [64, 3]  handle tube centreline, upper junction → lower junction
  handle_loop [M, 3]         closed loop, implicitly (the last point joins the first):
                             the centreline from the upper to the lower junction, then
                             back up through the middle of the wall, in y = 0; a peg
                             through the hole links it once
  handle_hole_center [3]     centre of the largest circle in the hole (plane y = 0)
  handle_hole_radius         its radius: the thickest peg along y that passes the hole
  handle_style               "D" or "round"
  rim_center [3], rim_inner_radius, rim_outer_radius, height, wall_thickness,
  bottom_thickness, inner_depth, capacity (m³ of the cup up to the inner rim)
  base_polygon [64, 2]       xy support polygon on z = 0 (the flat disc of the base)
"""

from __future__ import annotations

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes.procedural import _sdf_primitives as prim
from shapegen_jax.shapes.procedural.base import (Part, ProceduralShape, SDFModel, assemble_shape,
                                                  fit_loop_handle)

CATEGORY = "mug"
PART_NAMES = ("body", "handle")
KEYPOINT_NAMES = (
    "handle_inner_upper", "handle_inner_lower", "handle_outer_apex", "handle_inner_apex",
    "handle_top_junction", "handle_bottom_junction", "rim_handle_side",
    "rim_opposite_handle", "rim_grasp", "rim_center", "bottom_center",
    "inner_bottom_center", "body_opposite_handle",
)
ON_SURFACE_KEYPOINTS = tuple(k for k in KEYPOINT_NAMES if k != "rim_center")
BODY_SHAPES = ("straight", "tapered", "barrel")
HANDLE_STYLES = ("D", "round")
HANDLE_SECTIONS = ("round", "elliptical", "flat")

BLEND_RADIUS = 3.0e-3          # fillet at the handle junctions
CAVITY_CLIP = 5.0e-4           # handle ends are cut this far inside the inner wall
# u landmarks of the body profile (see the module docstring).
BODY_LANDMARK_U = (0.0, 0.15, 0.5, 0.525, 0.55, 0.85, 1.0)
U_RIM_MIDDLE = 0.525
U_OUTER_WALL_MIDDLE = 0.325
MIN_WALL = 2.5e-3
MIN_HANDLE_SEMI_AXIS = 4.0e-3
MIN_HOLE_CLEARANCE = 1.2e-2
MAX_FACES = 280_000


# --------------------------------------------------------------------------- params


def sample_params(seed: int) -> dict:
    """Draws a mug's params with numpy.random.default_rng(seed).

    Ranges (metres unless said): height 0.08–0.12; mean outer radius / height 0.32–0.5;
    body "straight" | "tapered" (top/bottom radius 0.78–0.92 or 1.08–1.3) | "barrel"
    (bulge 6–16 % of the radius); wall 2.5–6 mm; bottom 4–12 mm; outer-bottom fillet
    2–7 mm; inner-bottom fillet 3–10 mm; handle "D" (corner exponent 2.6–5) | "round"
    (junction angle 100–130°); handle top 0.72–0.88 of the height (kept ≥ 6 mm below
    the rim); vertical span 0.42–0.7 of the height; apex at 0.4–0.6 of the span;
    horizontal hole clearance 14–30 mm; cross-section "round" | "elliptical" (width
    1.2–1.8 × thickness) | "flat" (width 1.4–2.2 ×, exponent 3–4.5) with in-plane
    semi-axis 4–6.5 mm. `_fit_handle` then keeps rings inside the mug's height and every
    handle from bending tighter than its thickness.
    """
    rng = np.random.default_rng(seed)
    height = rng.uniform(0.08, 0.12)
    body_shape = BODY_SHAPES[rng.integers(len(BODY_SHAPES))]
    taper, bulge = 1.0, 0.0
    if body_shape == "straight":
        taper = rng.uniform(0.97, 1.03)
    elif body_shape == "tapered":
        taper = rng.uniform(0.78, 0.92) if rng.random() < 0.4 else rng.uniform(1.08, 1.3)
    else:
        taper = rng.uniform(0.92, 1.08)
        bulge = rng.uniform(0.06, 0.16)
    wall = rng.uniform(MIN_WALL, 6.0e-3)
    handle_style = HANDLE_STYLES[rng.integers(len(HANDLE_STYLES))]
    section = HANDLE_SECTIONS[rng.integers(len(HANDLE_SECTIONS))]
    thickness = rng.uniform(MIN_HANDLE_SEMI_AXIS, 6.5e-3)
    if section == "round":
        width, section_exponent = thickness, 2.0
    elif section == "elliptical":
        width, section_exponent = thickness * rng.uniform(1.2, 1.8), 2.0
    else:
        width, section_exponent = thickness * rng.uniform(1.4, 2.2), rng.uniform(3.0, 4.5)
    width = min(width, 1.2e-2)
    top = rng.uniform(0.72, 0.88)
    top = min(top, (height - 6.0e-3 - thickness) / height)
    span = rng.uniform(0.42, 0.7)
    # The lower arm stays clear of the base fillet; the hole stays ≥ 2 cm tall.
    bottom = max(top - span, (8.0e-3 + thickness) / height)
    if (top - bottom) * height - 2.0 * thickness < 2.0e-2:
        bottom = top - (2.0e-2 + 2.0 * thickness) / height
    junction_deg = 90.0 if handle_style == "D" else rng.uniform(100.0, 130.0)
    apex_fraction = rng.uniform(0.4, 0.6)
    params = {
        "height": height,
        "radius_ratio": rng.uniform(0.32, 0.5),
        "body_shape": body_shape,
        "taper": taper,
        "bulge": bulge,
        "wall_thickness": wall,
        "bottom_thickness": rng.uniform(4.0e-3, 1.2e-2),
        "bottom_fillet": rng.uniform(2.0e-3, 7.0e-3),
        "inner_fillet": rng.uniform(3.0e-3, 1.0e-2),
        "handle_style": handle_style,
        "handle_corner_exponent": rng.uniform(2.6, 5.0) if handle_style == "D" else 2.0,
        "handle_junction_angle_deg": junction_deg,
        "handle_top": top,
        "handle_bottom": bottom,
        "handle_apex_fraction": apex_fraction,
        "handle_clearance": rng.uniform(1.4e-2, 3.0e-2),
        "handle_section": section,
        "handle_thickness": thickness,
        "handle_width": width,
        "handle_section_exponent": section_exponent,
    }
    _fit_handle(params)
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in params.items()}


def _fit_handle(params: dict) -> None:
    """Adjusts sampled handle params in place until the handle is physically sensible.

    A ring bulges past its junctions (by 1 / sin of the junction angle): its top is kept
    4 mm under the rim and its bottom 4 mm over the table, apex height fixed. No handle
    may bend tighter than 1.3 × its in-plane thickness (see base.fit_loop_handle). The
    two fixes can undo each other, so they alternate until both hold.
    """
    height = params["height"]
    radius, _ = _outer_radius(params)
    for _ in range(10):
        if params["handle_style"] == "round":
            semi_n = params["handle_thickness"]
            sin_j = np.sin(np.radians(params["handle_junction_angle_deg"]))
            z_top, z_bottom = params["handle_top"] * height, params["handle_bottom"] * height
            z_apex = z_bottom + params["handle_apex_fraction"] * (z_top - z_bottom)
            z_top = min(z_top, z_apex + (height - 4.0e-3 - semi_n - z_apex) * sin_j)
            z_bottom = max(z_bottom, z_apex - (z_apex - 4.0e-3 - semi_n) * sin_j)
            params["handle_top"], params["handle_bottom"] = z_top / height, z_bottom / height
            params["handle_apex_fraction"] = (z_apex - z_bottom) / (z_top - z_bottom)
        fit_loop_handle(params, lambda p: _handle_curve(p, radius), min_clearance=1.4e-2,
                        max_clearance=3.0e-2, min_thickness=MIN_HANDLE_SEMI_AXIS)
        curve = _handle_curve(params, radius)[0]
        outside = curve[curve[:, 0] > radius(curve[:, 2])]
        semi_n = params["handle_thickness"]
        if (outside[:, 2].min() - semi_n >= 3.0e-3
                and outside[:, 2].max() + semi_n <= height - 3.0e-3):
            return


def _validate(params: dict) -> None:
    numeric = {
        "height": (0.03, 0.3), "radius_ratio": (0.15, 1.0), "taper": (0.5, 2.0),
        "bulge": (0.0, 0.4), "wall_thickness": (MIN_WALL, 0.02),
        "bottom_thickness": (MIN_WALL, 0.05), "bottom_fillet": (5e-4, 0.03),
        "inner_fillet": (5e-4, 0.03), "handle_corner_exponent": (2.0, 8.0),
        "handle_junction_angle_deg": (90.0, 150.0), "handle_top": (0.1, 1.0),
        "handle_bottom": (0.0, 0.95), "handle_apex_fraction": (0.1, 0.9),
        "handle_clearance": (MIN_HOLE_CLEARANCE, 0.1),
        "handle_thickness": (MIN_HANDLE_SEMI_AXIS, 0.03),
        "handle_width": (MIN_HANDLE_SEMI_AXIS, 0.03), "handle_section_exponent": (2.0, 8.0),
    }
    for key, (lo, hi) in numeric.items():
        if key not in params:
            raise ConfigError(f"mug params: missing '{key}'")
        value = params[key]
        if not isinstance(value, (int, float)) or not lo <= value <= hi:
            raise ConfigError(f"mug params: '{key}' = {value!r} is outside [{lo}, {hi}]")
    for key, allowed in (("body_shape", BODY_SHAPES), ("handle_style", HANDLE_STYLES),
                         ("handle_section", HANDLE_SECTIONS)):
        if params.get(key) not in allowed:
            raise ConfigError(f"mug params: '{key}' = {params.get(key)!r}; known: "
                              + ", ".join(allowed))
    if params["handle_bottom"] >= params["handle_top"]:
        raise ConfigError("mug params: 'handle_bottom' must be below 'handle_top'")


# --------------------------------------------------------------------------- geometry


def _outer_radius(params: dict):
    """R(z) and R'(z) of the outer wall (callables of z [N])."""
    height, r_mean = params["height"], params["radius_ratio"] * params["height"]
    r_bottom = 2.0 * r_mean / (1.0 + params["taper"])
    r_top = params["taper"] * r_bottom
    bulge = params["bulge"] * r_mean

    def radius(z):
        return r_bottom + (r_top - r_bottom) * z / height + bulge * np.sin(np.pi * z / height)

    def slope(z):
        return (r_top - r_bottom) / height + bulge * np.pi / height * np.cos(np.pi * z / height)

    return radius, slope


def _body_profiles(params: dict):
    """Body profile (with landmarks), cavity profile and named profile points."""
    height, wall = params["height"], params["wall_thickness"]
    floor = params["bottom_thickness"]
    radius, slope = _outer_radius(params)

    def inward(z):                                  # unit inward normal of the outer wall
        length = np.hypot(1.0, slope(z))
        return np.stack([-np.ones_like(z), slope(z)], -1) / length[..., None]

    def inner(z):                                   # inner wall: outer offset by the wall
        return np.stack([radius(z), z], -1) + wall * inward(z)

    # The rim's half-round top must land on z = height.
    z_rim = height - wall / 2.0
    for _ in range(4):
        z_rim = height - wall / 2.0 - wall / 2.0 * inward(np.array(z_rim))[1]
    outer_top = np.array([radius(z_rim), z_rim])
    inner_top = inner(np.array(z_rim))
    rim_centre = (outer_top + inner_top) / 2.0
    a_out = np.arctan2(-inward(np.array(z_rim))[1], 1.0)
    rim = prim.arc_points(rim_centre, wall / 2.0, a_out, a_out + np.pi)

    bottom_arc = prim.fillet_arc(np.array([radius(0.0), 0.0]), [1.0, 0.0],
                                 [slope(0.0), 1.0], params["bottom_fillet"])
    bottom = prim.line_points([0.0, 0.0], bottom_arc[0])
    z_wall = np.linspace(bottom_arc[-1][1], z_rim,
                         int(np.ceil((z_rim - bottom_arc[-1][1]) / prim.POLYLINE_SPACING)) + 1)
    outer_wall = np.stack([radius(z_wall), z_wall], -1)
    outer_wall[0], outer_wall[-1] = bottom_arc[-1], outer_top

    # Inner corner: where the inner wall reaches the floor height.
    z_corner = floor
    for _ in range(6):
        z_corner = z_corner + (floor - inner(np.array(z_corner))[1])
    dz = 1e-5
    down = inner(np.array(z_corner - dz)) - inner(np.array(z_corner + dz))
    inner_arc = prim.fillet_arc(inner(np.array(z_corner)), down, [-1.0, 0.0],
                                params["inner_fillet"])
    z_end = z_corner
    for _ in range(6):
        z_end = z_end + (inner_arc[0][1] - inner(np.array(z_end))[1])
    z_inner = np.linspace(z_rim, z_end, int(np.ceil((z_rim - z_end) / prim.POLYLINE_SPACING)) + 1)
    inner_wall = inner(z_inner)
    inner_wall[0], inner_wall[-1] = inner_top, inner_arc[0]
    inner_floor = prim.line_points(inner_arc[-1], [0.0, floor])

    pieces = [bottom, bottom_arc, outer_wall, rim, inner_wall, inner_arc, inner_floor]
    profile, starts = prim.concat_pieces(pieces)
    landmarks = [0, starts[1] + len(bottom_arc) // 2, starts[3], starts[3] + len(rim) // 2,
                 starts[4], starts[5] + len(inner_arc) // 2, len(profile) - 1]
    if inner_arc[-1][0] <= 1e-3 or np.any(np.diff(profile[starts[4]:starts[5] + 1, 1]) > 1e-9):
        raise ConfigError("mug params: the inner fillet or wall does not fit inside the cup")

    # The cavity (for clipping the handle ends) runs on a little above the rim.
    cavity_top = height + 0.01
    cavity_pieces = [inner_floor[::-1], inner_arc[::-1], inner_wall[::-1],
                     prim.line_points(inner_top, [inner_top[0], cavity_top]),
                     prim.line_points([inner_top[0], cavity_top], [0.0, cavity_top])]
    cavity_profile, cavity_starts = prim.concat_pieces(cavity_pieces)
    # Capacity: revolve the cup's cross-section below the inner rim (frustum sum).
    cup = np.concatenate([cavity_profile[:cavity_starts[3] + 1], [[0.0, inner_top[1]]]], 0)
    r0, r1 = cup[:, 0], np.roll(cup[:, 0], -1)
    dz = np.roll(cup[:, 1], -1) - cup[:, 1]
    capacity = abs(np.pi / 3.0 * np.sum((r0 ** 2 + r0 * r1 + r1 ** 2) * dz))
    named = {"outer_top": outer_top, "inner_top": inner_top, "base_radius": bottom_arc[0][0],
             "capacity": capacity}
    return profile, np.asarray(landmarks), cavity_profile, named


def _handle_curve(params: dict, radius) -> tuple[np.ndarray, np.ndarray]:
    """Handle centreline [K, 3] (ends run on into the cup) and a point in the hole [3]."""
    height = params["height"]
    semi_n, semi_b = params["handle_thickness"], params["handle_width"]
    return prim.loop_handle_centerline(
        radius, z_top=params["handle_top"] * height, z_bottom=params["handle_bottom"] * height,
        apex_fraction=params["handle_apex_fraction"], clearance=params["handle_clearance"],
        semi_n=semi_n, junction_deg=params["handle_junction_angle_deg"],
        exponent=params["handle_corner_exponent"],
        # Both ends run on into the cup; the cavity clip hides what pokes through.
        extension=params["wall_thickness"] + 2.0 * max(semi_n, semi_b) + 6.0e-3)


def _hole_centre(model: SDFModel, loop_xz: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest circle in the handle hole (plane y = 0)."""
    lo, hi = loop_xz.min(0), loop_xz.max(0)
    centre, step = None, 5e-4
    for _ in range(3):
        if centre is None:
            gx = np.arange(lo[0], hi[0], step)
            gz = np.arange(lo[1], hi[1], step)
        else:
            gx = centre[0] + np.arange(-6, 7) * step
            gz = centre[2] + np.arange(-6, 7) * step
        grid = np.stack(np.meshgrid(gx, gz, indexing="ij"), -1).reshape(-1, 2)
        grid = grid[prim.points_in_polygon(grid, loop_xz)]
        points = np.stack([grid[:, 0], np.zeros(len(grid)), grid[:, 1]], -1)
        values = model.sdf(points)
        centre = points[np.argmax(values)]
        step /= 5.0
    return centre, float(model.sdf(centre[None])[0])


def build(params: dict, *, seed: int | None = None, name: str | None = None,
          voxel: float | None = None) -> ProceduralShape:
    """Builds the mug that params describe (see sample_params for the keys).

    voxel: marching-cubes spacing in metres; default height / 145, coarsened where the
    face count would pass MAX_FACES.
    """
    _validate(params)
    height, wall = params["height"], params["wall_thickness"]
    radius, _ = _outer_radius(params)
    profile, landmarks, cavity_profile, named = _body_profiles(params)
    body = prim.RevolvedProfile(profile, landmarks, BODY_LANDMARK_U)
    cavity = prim.RevolvedProfile(cavity_profile, [0, len(cavity_profile) - 1], [0.0, 1.0])

    semi_n, semi_b = params["handle_thickness"], params["handle_width"]
    centerline, hole_guess = _handle_curve(params, radius)
    if prim.min_curvature_radius(centerline) < 1.1 * semi_n:
        raise ConfigError("mug params: the handle bends tighter than its thickness")
    normal0 = prim.in_plane_normal(centerline[1] - centerline[0], hole_guess, centerline[0])
    tube = prim.SweptTube(centerline, lambda f: semi_n, lambda f: semi_b,
                          params["handle_section_exponent"], normal0)
    # u runs between the junctions: where the centreline crosses the outer body surface.
    crossings = tube.centerline_crossings(lambda p: np.minimum(body.sdf(p), cavity.sdf(p)))
    s_apex = tube.arclength[np.argmax(tube.centerline[:, 0])]
    before, after = crossings[crossings < s_apex], crossings[crossings > s_apex]
    if not len(before) or not len(after):
        raise ConfigError("mug params: the handle does not meet the body at both ends")
    tube.param_range = (float(before.max()), float(after.min()))

    handle_sdf = prim.Subtracted(tube.sdf, cavity.sdf, offset=CAVITY_CLIP)
    parts = [
        Part("body", body.sdf, body.surface_point, body.u_density, body.bounds),
        Part("handle", handle_sdf, tube.surface_point, tube.u_density, tube.bounds),
    ]
    model = SDFModel(parts, BLEND_RADIUS)

    # Handle metadata: visible centreline and the loop closed through the wall middle.
    s0, s1 = tube.param_range
    handle_centerline = tube.frame_at_arclength(np.linspace(s0, s1, 64))[0]
    visible = tube.frame_at_arclength(np.linspace(s0, s1, 400))[0][:, 2]
    if visible.min() - semi_n < 2.0e-3 or visible.max() + semi_n > height - 2.0e-3:
        raise ConfigError("mug params: the handle reaches below the base or above the rim")
    z_low, z_high = handle_centerline[-1, 2], handle_centerline[0, 2]
    z_wall = np.linspace(z_low, z_high, 24)
    wall_mid = np.stack([radius(z_wall) - wall / 2.0, np.zeros_like(z_wall), z_wall], -1)
    handle_loop = np.concatenate([handle_centerline, wall_mid], 0)
    hole_centre, hole_radius = _hole_centre(model, handle_loop[:, [0, 2]])
    if 2.0 * hole_radius < MIN_HOLE_CLEARANCE:
        raise ConfigError(f"mug params: the handle hole is only {2e3 * hole_radius:.1f} mm wide")

    # Keypoints.
    def body_point(u, v):
        return body.surface_point(np.array([[u, v]]))[0]

    centre, _, normal, _, a_n, _ = tube.frame_at_arclength(np.array([s0, s1]))
    k_apex = np.argmax(tube.centerline[:, 0])
    apex, apex_normal = tube.centerline[k_apex], tube.normal[k_apex]

    def corner_hit(start, target_z):
        target = np.array([float(radius(np.array(target_z))), 0.0, target_z])
        return model.ray_hit(start, target - start)

    inner_upper_z = (centre[0] - a_n[0] * normal[0])[2]
    inner_lower_z = (centre[1] - a_n[1] * normal[1])[2]
    outer_upper = centre[0] + (a_n[0] + 6e-3) * normal[0]
    outer_lower = centre[1] + (a_n[1] + 6e-3) * normal[1]
    keypoints = {
        "handle_inner_upper": corner_hit(hole_centre, inner_upper_z),
        "handle_inner_lower": corner_hit(hole_centre, inner_lower_z),
        "handle_outer_apex": apex + semi_n * apex_normal,
        "handle_inner_apex": apex - semi_n * apex_normal,
        "handle_top_junction": corner_hit(outer_upper, (centre[0] + a_n[0] * normal[0])[2]),
        "handle_bottom_junction": corner_hit(outer_lower, (centre[1] + a_n[1] * normal[1])[2]),
        "rim_handle_side": body_point(U_RIM_MIDDLE, 0.0),
        "rim_opposite_handle": body_point(U_RIM_MIDDLE, 0.5),
        "rim_grasp": body_point(U_RIM_MIDDLE, 0.75),
        "rim_center": np.array([0.0, 0.0, height]),
        "bottom_center": np.zeros(3),
        "inner_bottom_center": np.array([0.0, 0.0, params["bottom_thickness"]]),
        "body_opposite_handle": body_point(U_OUTER_WALL_MIDDLE, 0.5),
    }

    angles = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    base_radius = named["base_radius"]
    metadata = {
        "handle_centerline": handle_centerline,
        "handle_loop": handle_loop,
        "handle_hole_center": hole_centre,
        "handle_hole_radius": hole_radius,
        "handle_style": params["handle_style"],
        "rim_center": np.array([0.0, 0.0, height]),
        "rim_inner_radius": float(named["inner_top"][0]),
        "rim_outer_radius": float(named["outer_top"][0]),
        "height": float(height),
        "wall_thickness": float(wall),
        "bottom_thickness": float(params["bottom_thickness"]),
        "inner_depth": float(height - params["bottom_thickness"]),
        "capacity": float(named["capacity"]),
        "base_polygon": base_radius * np.stack([np.cos(angles), np.sin(angles)], -1),
    }

    if voxel is None:
        u = np.linspace(0.0, 1.0, 513)
        area = sum(np.trapezoid(p.u_density(u), u) for p in parts)
        voxel = max(height / 145.0, np.sqrt(3.2 * area / MAX_FACES))
    return assemble_shape(
        name=name or (f"mug_{seed:05d}" if seed is not None else "mug_custom"),
        category=CATEGORY, seed=seed, params=params, model=model, voxel=voxel,
        keypoints=keypoints, on_surface_keypoints=ON_SURFACE_KEYPOINTS, metadata=metadata)


def make(seed: int) -> ProceduralShape:
    """The mug of a seed: build(sample_params(seed))."""
    return build(sample_params(seed), seed=seed)
