"""Procedural kettles: a solid body of revolution, a lid with a knob, a tapered hollow
spout toward +x, and a handle either at the side (-x) or arched over the lid (along x).

Canonical frame: z up, base on z = 0, body axis on x = y = 0, spout toward +x, handle
toward -x (side) or over the lid (top). Metres. The spout and handle centrelines lie in
the plane y = 0.

Construction. The body profile in (r, z) is a flat base, a rounded bottom edge, the wall
R(z) ("cylinder", "cone" narrowing upward, "flared" widening upward, or "bulbous" with a
belly), a rounded shoulder and a flat top. The lid is one profile of revolution: a short
lip of radius r_lid standing on the top, a dome, a stem and a ball knob, all filleted.
The spout is a tube of circular section tapering from base to tip along a cubic Bézier
that leaves the body at spout_base_angle and ends at spout_angle above horizontal; a
bore 2–3 cm deep opens its tip (the orifice). The handle is a superellipse tube: at the
side, the same D / C arc as a mug handle; on top, a superellipse arch whose feet stand
on the flat top between the lid and the shoulder. Parts are joined with a 4 mm smooth
union.

Parts and (u, v) coordinates (part order = PART_NAMES, as real part-segmented kettles):
  0 "body": u along the profile, landmarks u = 0 base centre, 0.12 bottom-edge fillet,
     0.5 wall at mid-height, 0.8 shoulder fillet, 1 top centre (under the lid);
     v = azimuth / 2π from +x (spout side) toward +y.
  1 "handle": u along the centreline, by arclength between the junctions: side handle
     from the upper junction (u = 0) to the lower one; top handle from the back foot
     (-x, u = 0) to the front foot (+x). v = 0 on the outer side (away from the hole or
     the lid), v = 0.5 inner side; v = 0.25 is the T × N side (+y for a side handle,
     -y for a top handle).
  2 "lid": u along the lid profile, landmarks u = 0 centre of its buried underside,
     0.15 where the lip leaves the body top, 0.3 lip edge, 0.4 foot of the dome,
     0.7 foot of the knob stem, 0.8 neck of the knob ball, 1 knob top; v = azimuth / 2π.
  3 "spout": u along the centreline from where it leaves the body (u = 0) to 1 mm
     short of the rounded tip lip (u = 1), by arclength, on the outer surface; v = 0 on
     top (the in-plane normal with +z component), v = 0.25 toward -y. The lip, the tip
     face and the bore are labelled spout but have no (u, v).

Keypoints (on the surface unless said):
  spout_orifice        centre of the tip opening: NOT on the surface
  spout_tip_top        top of the spout just behind the rounded tip lip (u = 1, v = 0)
  spout_base           top of the spout where it meets the body (fillet)
  spout_base_bottom    underside of the spout where it meets the body (fillet)
  handle_grasp         handle surface at mid-grip (u = 0.5) on its +y face: where the
                       fingers of a parallel gripper closing along y touch
  handle_grasp_center  handle centreline at mid-grip: NOT on the surface (inside)
  handle_apex          outer handle surface at the centreline point farthest from the
                       body (-x-most for a side handle, highest for a top handle)
  handle_start_junction, handle_end_junction  outer side of the handle where its u = 0
                       and u = 1 ends meet the body (fillets)
  base_center          centre of the base, (0, 0, 0)
  lid_top              top of the knob
  lid_rim              lid lip edge at azimuth π/2 (+y)
  body_front           body wall at azimuth 0 (+x, under the spout) at 0.15 body height
  body_back            body wall at azimuth π (-x) at 0.15 body height

Metadata:
  spout_orifice_center [3], spout_orifice_normal [3] (unit, the direction water leaves),
  spout_orifice_radius (bore radius at the tip), spout_centerline [64, 3] (body → tip),
  handle_centerline [64, 3] (u = 0 → 1), handle_style ("side" | "top"),
  base_polygon [64, 2] (xy support polygon on z = 0), lid_center [3] (centre of the lid
  seat, on the body top), lid_radius, lid_top [3], height (top of the shape),
  body_height, body_max_radius, max_water_level (the fill line, FILL_FRACTION of the
  body height; the orifice rim is kept ≥ 5 mm above it).
"""

from __future__ import annotations

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes.procedural import _sdf_primitives as prim
from shapegen_jax.shapes.procedural.base import (Part, ProceduralShape, SDFModel, assemble_shape,
                                                  fit_loop_handle)

CATEGORY = "kettle"
PART_NAMES = ("body", "handle", "lid", "spout")
KEYPOINT_NAMES = (
    "spout_orifice", "spout_tip_top", "spout_base", "spout_base_bottom", "handle_grasp",
    "handle_grasp_center", "handle_apex", "handle_start_junction", "handle_end_junction",
    "base_center", "lid_top", "lid_rim", "body_front", "body_back",
)
NOT_ON_SURFACE = ("spout_orifice", "handle_grasp_center")
ON_SURFACE_KEYPOINTS = tuple(k for k in KEYPOINT_NAMES if k not in NOT_ON_SURFACE)
BODY_SHAPES = ("cylinder", "cone", "flared", "bulbous")
HANDLE_STYLES = ("side", "top")
HANDLE_SECTIONS = ("round", "elliptical", "flat")

BLEND_RADIUS = 4.0e-3
FILL_FRACTION = 0.8            # max_water_level / body_height
BODY_LANDMARK_U = (0.0, 0.12, 0.5, 0.8, 1.0)
LID_LANDMARK_U = (0.0, 0.15, 0.3, 0.4, 0.7, 0.8, 1.0)
U_BODY_FEATURE_HEIGHT = 0.15   # body_front / body_back height, fraction of body height
LID_SINK = 3.0e-3              # the lid's underside is buried this deep in the body
MIN_WALL = 2.5e-3
MAX_FACES = 280_000


# --------------------------------------------------------------------------- params


def _wall_shape(params: dict):
    """R(z) of the body wall, z: [N] in [0, body_height]."""
    height = params["body_height"]
    zeta = np.linspace(0.0, 1.0, 2001)

    def raw(t):
        # The belly peaks below mid-height for bulge_shift > 0 (a low, pear-like belly).
        t = np.clip(t, 0.0, 1.0)
        return (1.0 + (params["top_ratio"] - 1.0) * t
                + params["bulge"] * np.sin(np.pi * (t + params["bulge_shift"] * t * (1.0 - t))))

    scale = params["width_ratio"] * height / raw(zeta).max()
    return lambda z: scale * raw(np.asarray(z) / height)


def _flat_top_radius(params: dict) -> float:
    """Radius where the shoulder fillet meets the flat top."""
    profile = _body_profile(params)[0]
    top = profile[np.abs(profile[:, 1] - params["body_height"]) < 1e-9]
    return float(top[:, 0].max())


def sample_params(seed: int) -> dict:
    """Draws a kettle's params with numpy.random.default_rng(seed).

    Ranges (metres unless said): body height 0.11–0.19 with a side handle, 0.085–0.14
    with a top handle (overall heights then ~15–25 cm); max radius / body height
    0.38–0.62 with a side handle, 0.5–0.72 with a top handle (widened until the arch's
    feet fit; at most 0.11 radius); body "cylinder" (top/bottom radius 0.95–1.05) |
    "cone" (0.5–0.75) | "flared" (1.08–1.2) | "bulbous" (0.6–0.9, belly 20–40 % of
    the base radius, peak shifted down by 0–0.6); bottom fillet 4–12 mm; shoulder
    fillet 8–30 mm (≤ 0.3 of the top radius); lid radius 0.55–0.85 of the flat top
    (≥ 18 mm), lip 5–8 mm, dome inset 5–9 mm and height 0.15–0.45 of its radius, knob
    ball radius 8–14 mm (≤ half the dome radius) on a 5–12 mm stem; spout base at
    0.3–0.6 of the body height, base radius 14–26 mm, tip radius 7–11 mm, wall 3–4 mm,
    chord 35–60° above horizontal (leaving 8–25° flatter, ending 0–15° steeper), length
    set so the orifice rim clears the fill line by 5–35 mm (≤ 0.15, steepened beyond);
    handle "side" (junctions at 0.82–0.97 and 0.2–0.45 of the body height, D arc with
    corner exponent 2.5–4.5 or C arc with junction angle 98–112°, hole 25–45 mm; corners
    and hole adjusted by base.fit_loop_handle where the arc would bend tighter than
    1.3 × the handle thickness) |
    "top" (arch 35–55 mm over the knob, exponent 2–3.5, feet between lid and
    shoulder); handle section "round" | "elliptical" (width 1.15–1.6 × thickness) |
    "flat" (1.3–1.8 ×, exponent 3–4), in-plane semi-axis 6–11 mm (6–9 mm on top).
    """
    rng = np.random.default_rng(seed)
    handle_style = HANDLE_STYLES[rng.integers(len(HANDLE_STYLES))]
    body_shape = BODY_SHAPES[rng.integers(len(BODY_SHAPES))]
    # Squat bodies under an arch (stovetop kettles), so that both styles stand 15–25 cm.
    body_height = rng.uniform(0.11, 0.19) if handle_style == "side" else rng.uniform(0.085, 0.14)
    bulge, bulge_shift = 0.0, 0.0
    if body_shape == "cylinder":
        top_ratio = rng.uniform(0.95, 1.05)
    elif body_shape == "cone":
        top_ratio = rng.uniform(0.5, 0.75)
        bulge = rng.uniform(0.0, 0.05)
    elif body_shape == "flared":
        top_ratio = rng.uniform(1.08, 1.2)
    else:
        top_ratio = rng.uniform(0.6, 0.9)
        bulge, bulge_shift = rng.uniform(0.2, 0.4), rng.uniform(0.0, 0.6)
    if handle_style == "top":
        # An arch needs room on the top for its feet beside the lid.
        top_ratio = max(top_ratio, 0.7)
        width_ratio = rng.uniform(0.5, 0.72)
    else:
        width_ratio = rng.uniform(0.38, 0.62)
    width_ratio = min(width_ratio, 0.11 / body_height)     # at most 22 cm across
    params = {
        "body_shape": body_shape,
        "body_height": body_height,
        "width_ratio": width_ratio,
        "top_ratio": top_ratio,
        "bulge": bulge,
        "bulge_shift": bulge_shift,
        "bottom_fillet": rng.uniform(4.0e-3, 1.2e-2),
    }
    shoulder = rng.uniform(8.0e-3, 3.0e-2)
    section = HANDLE_SECTIONS[rng.integers(len(HANDLE_SECTIONS))]
    thickness = rng.uniform(6.0e-3, 1.1e-2 if handle_style == "side" else 9.0e-3)
    for _ in range(30):
        wall = _wall_shape(params)
        params["shoulder_fillet"] = float(min(shoulder, 0.3 * float(wall(body_height))))
        flat_top = _flat_top_radius(params)
        # An arch's feet stand between a lid of >= 18 mm radius and the shoulder.
        if handle_style == "side" or flat_top >= 3.4e-2 + 2.0 * thickness:
            break
        params["width_ratio"] *= 1.05

    if section == "round":
        width, section_exponent = thickness, 2.0
    elif section == "elliptical":
        width, section_exponent = thickness * rng.uniform(1.15, 1.6), 2.0
    else:
        width, section_exponent = thickness * rng.uniform(1.3, 1.8), rng.uniform(3.0, 4.0)
    width = min(width, 1.6e-2)

    lid_radius = rng.uniform(0.55, 0.85) * flat_top
    if handle_style == "top":
        lid_radius = min(lid_radius, flat_top - 2.0 * thickness - 1.6e-2)
    lid_radius = max(lid_radius, 1.8e-2)
    dome_inset = rng.uniform(5.0e-3, 9.0e-3)
    knob_radius = min(rng.uniform(8.0e-3, 1.4e-2), 0.5 * (lid_radius - dome_inset))
    params.update({
        "lid_radius": lid_radius,
        "lid_lip": rng.uniform(5.0e-3, 8.0e-3),
        "lid_dome_inset": dome_inset,
        "lid_dome_ratio": rng.uniform(0.15, 0.45),
        "knob_radius": knob_radius,
        "knob_stem_height": rng.uniform(5.0e-3, 1.2e-2),
        "knob_stem_radius": 0.55 * knob_radius,
    })

    # Spout: keep the body_front keypoint below it and the orifice rim above the fill
    # line by a sampled margin; the length follows from the height it has to climb.
    base_radius = rng.uniform(1.4e-2, 2.6e-2)
    tip_radius = rng.uniform(7.0e-3, 1.1e-2)
    spout_height = max(rng.uniform(0.3, 0.6),
                       U_BODY_FEATURE_HEIGHT + (base_radius + 1.0e-2) / body_height)
    chord = rng.uniform(35.0, 60.0)
    spout = {
        "spout_height": spout_height,
        "spout_base_radius": base_radius,
        "spout_tip_radius": tip_radius,
        "spout_wall": rng.uniform(3.0e-3, min(4.0e-3, tip_radius - 3.5e-3)),
        "spout_chord_angle_deg": chord,
        "spout_base_angle_deg": chord - rng.uniform(8.0, 25.0),
        "spout_angle_deg": min(chord + rng.uniform(0.0, 15.0), 75.0),
        "spout_length": 0.05,
    }
    margin = rng.uniform(5.0e-3, 3.5e-2)
    for _ in range(40):
        params.update(spout)
        missing = margin - _orifice_clearance(params)
        if missing <= 1e-4:
            break
        grown = spout["spout_length"] + missing / np.sin(np.radians(spout["spout_chord_angle_deg"]))
        if grown <= 0.15:
            spout["spout_length"] = grown
        else:
            spout["spout_length"] = 0.15
            spout["spout_chord_angle_deg"] = min(spout["spout_chord_angle_deg"] + 3.0, 70.0)
            spout["spout_angle_deg"] = min(spout["spout_angle_deg"] + 3.0, 78.0)
    params.update(spout)

    params.update({
        "handle_style": handle_style,
        "handle_section": section,
        "handle_thickness": thickness,
        "handle_width": width,
        "handle_section_exponent": section_exponent,
    })
    if handle_style == "side":
        arc_style = "D" if rng.random() < 0.6 else "round"
        top = rng.uniform(0.82, 0.97)
        lowest = U_BODY_FEATURE_HEIGHT + (thickness + BLEND_RADIUS + 8.0e-3) / body_height
        bottom = max(rng.uniform(0.2, 0.45), lowest)
        params.update({
            "handle_top": top,
            "handle_bottom": bottom,
            "handle_apex_fraction": rng.uniform(0.4, 0.65),
            "handle_clearance": rng.uniform(2.5e-2, 4.5e-2),
            "handle_corner_exponent": rng.uniform(2.5, 4.5) if arc_style == "D" else 2.0,
            "handle_junction_angle_deg": 90.0 if arc_style == "D" else rng.uniform(98.0, 112.0),
        })
        fit_loop_handle(params, lambda p: _side_handle_curve(p, _wall_shape(p)),
                        min_clearance=2.5e-2, max_clearance=5.0e-2, min_thickness=6.0e-3)
    else:
        params.update({
            "handle_arch_clearance": rng.uniform(3.5e-2, 5.5e-2),
            "handle_arch_exponent": rng.uniform(2.0, 3.5),
            "handle_foot_position": rng.uniform(0.2, 0.8),
        })
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in params.items()}


def _validate(params: dict) -> None:
    numeric = {
        "body_height": (0.05, 0.4), "width_ratio": (0.2, 1.2), "top_ratio": (0.3, 2.0),
        "bulge": (0.0, 0.6), "bulge_shift": (0.0, 1.0), "bottom_fillet": (1e-3, 0.03),
        "shoulder_fillet": (1e-3, 0.06), "lid_radius": (0.01, 0.15),
        "lid_lip": (1e-3, 0.02), "lid_dome_inset": (1e-3, 0.03),
        "lid_dome_ratio": (0.05, 1.0), "knob_radius": (4e-3, 0.03),
        "knob_stem_height": (1e-3, 0.03), "knob_stem_radius": (2e-3, 0.03),
        "spout_height": (0.05, 0.9), "spout_base_radius": (5e-3, 0.04),
        "spout_tip_radius": (5e-3, 0.03), "spout_wall": (MIN_WALL, 0.01),
        "spout_length": (0.02, 0.3), "spout_base_angle_deg": (-30.0, 60.0),
        "spout_angle_deg": (0.0, 85.0), "spout_chord_angle_deg": (0.0, 85.0),
        "handle_thickness": (4e-3, 0.03),
        "handle_width": (4e-3, 0.03), "handle_section_exponent": (2.0, 8.0),
    }
    if params.get("handle_style") == "side":
        numeric.update({
            "handle_top": (0.2, 1.3), "handle_bottom": (0.05, 1.0),
            "handle_apex_fraction": (0.1, 0.9), "handle_clearance": (0.015, 0.1),
            "handle_corner_exponent": (2.0, 8.0), "handle_junction_angle_deg": (90.0, 150.0),
        })
    elif params.get("handle_style") == "top":
        numeric.update({
            "handle_arch_clearance": (0.015, 0.15), "handle_arch_exponent": (2.0, 8.0),
            "handle_foot_position": (0.0, 1.0),
        })
    for key, allowed in (("body_shape", BODY_SHAPES), ("handle_style", HANDLE_STYLES),
                         ("handle_section", HANDLE_SECTIONS)):
        if params.get(key) not in allowed:
            raise ConfigError(f"kettle params: '{key}' = {params.get(key)!r}; known: "
                              + ", ".join(allowed))
    for key, (lo, hi) in numeric.items():
        if key not in params:
            raise ConfigError(f"kettle params: missing '{key}'")
        value = params[key]
        if not isinstance(value, (int, float)) or not lo <= value <= hi:
            raise ConfigError(f"kettle params: '{key}' = {value!r} is outside [{lo}, {hi}]")
    if params["spout_tip_radius"] - params["spout_wall"] < 3.0e-3:
        raise ConfigError("kettle params: the spout bore would be narrower than 3 mm")


# --------------------------------------------------------------------------- geometry


def _body_profile(params: dict):
    """Body (r, z) profile [K, 2] and its landmark vertex indices."""
    height = params["body_height"]
    wall = _wall_shape(params)
    z = np.linspace(0.0, height, int(np.ceil(height / prim.POLYLINE_SPACING)) + 1)
    sharp = np.concatenate([
        prim.line_points([0.0, 0.0], [float(wall(0.0)), 0.0])[:-1],
        np.stack([wall(z), z], -1),
        prim.line_points([float(wall(height)), height], [0.0, height])[1:],
    ], 0)
    bottom_corner = np.array([float(wall(0.0)), 0.0])
    shoulder_corner = np.array([float(wall(height)), height])
    profile = prim.round_corner(sharp, prim.nearest_vertex(sharp, bottom_corner),
                                params["bottom_fillet"])
    profile = prim.round_corner(profile, prim.nearest_vertex(profile, shoulder_corner),
                                params["shoulder_fillet"])
    landmarks = [0, prim.nearest_vertex(profile, bottom_corner),
                 prim.nearest_vertex(profile, [float(wall(height / 2)), height / 2]),
                 prim.nearest_vertex(profile, shoulder_corner), len(profile) - 1]
    return profile, np.asarray(landmarks)


def _lid_profile(params: dict):
    """Lid + knob (r, z) profile [K, 2], its landmark indices and the knob top z."""
    seat = params["body_height"]
    r_lid, lip = params["lid_radius"], params["lid_lip"]
    r_dome = r_lid - params["lid_dome_inset"]
    r_stem, r_ball = params["knob_stem_radius"], params["knob_radius"]
    if r_stem >= r_dome - 3.0e-3 or r_stem >= r_ball:
        raise ConfigError("kettle params: the knob does not fit on the lid")
    z_lip = seat + lip
    # The dome is a spherical cap (an ellipse quadrant would bend tighter than the mesh
    # resolves where it meets the lip).
    dome_height = params["lid_dome_ratio"] * r_dome
    sphere = (r_dome ** 2 + dome_height ** 2) / (2.0 * dome_height)
    centre_z = z_lip + dome_height - sphere
    phi = np.linspace(np.arctan2(z_lip - centre_z, r_dome), np.arccos(r_stem / sphere),
                      int(np.ceil(r_dome * 1.6 / prim.POLYLINE_SPACING)) + 2)
    dome = np.stack([sphere * np.cos(phi), centre_z + sphere * np.sin(phi)], -1)
    stem_foot = dome[-1]
    neck = np.array([r_stem, stem_foot[1] + params["knob_stem_height"]])
    z_ball = neck[1] + np.sqrt(r_ball ** 2 - r_stem ** 2)
    ball = prim.arc_points([0.0, z_ball], r_ball, np.arctan2(neck[1] - z_ball, r_stem),
                           np.pi / 2.0)
    pieces = [
        prim.line_points([0.0, seat - LID_SINK], [r_lid, seat - LID_SINK]),
        prim.line_points([r_lid, seat - LID_SINK], [r_lid, z_lip]),
        prim.line_points([r_lid, z_lip], [r_dome, z_lip]),
        dome,
        prim.line_points(stem_foot, neck),
        ball,
    ]
    sharp, _ = prim.concat_pieces(pieces)
    lip_edge, dome_foot = np.array([r_lid, z_lip]), np.array([r_dome, z_lip])
    profile = sharp
    # Fillets of 2 mm or more: marching cubes at ~1.2 mm cuts tighter ones by > 0.3 mm.
    for corner, radius in ((lip_edge, min(2.5e-3, 0.4 * lip)), (dome_foot, 2.0e-3),
                           (stem_foot, 2.0e-3), (neck, 2.0e-3)):
        profile = prim.round_corner(profile, prim.nearest_vertex(profile, corner), radius)
    landmarks = [0, prim.nearest_vertex(profile, [r_lid, seat]),
                 prim.nearest_vertex(profile, lip_edge), prim.nearest_vertex(profile, dome_foot),
                 prim.nearest_vertex(profile, stem_foot), prim.nearest_vertex(profile, neck),
                 len(profile) - 1]
    return profile, np.asarray(landmarks), float(z_ball + r_ball)


def _spout_curve(params: dict):
    """Spout centreline from inside the body to the tip [K, 3] and the arclength where
    the Bézier (the part outside the body) starts."""
    height = params["body_height"]
    wall = _wall_shape(params)
    z_base = params["spout_height"] * height
    start = np.array([float(wall(z_base)), 0.0, z_base])
    b0, b1 = np.radians(params["spout_base_angle_deg"]), np.radians(params["spout_angle_deg"])
    d0 = np.array([np.cos(b0), 0.0, np.sin(b0)])
    d1 = np.array([np.cos(b1), 0.0, np.sin(b1)])
    chord = np.radians(params["spout_chord_angle_deg"])
    length = params["spout_length"]
    tip = start + length * np.array([np.cos(chord), 0.0, np.sin(chord)])
    control = np.stack([start, start + d0 * length / 3.0, tip - d1 * length / 3.0, tip])
    t = np.linspace(0.0, 1.0, 4000)[:, None]
    bezier = ((1 - t) ** 3 * control[0] + 3 * (1 - t) ** 2 * t * control[1]
              + 3 * (1 - t) * t ** 2 * control[2] + t ** 3 * control[3])
    buried = prim.line_points(start - d0 * (params["spout_base_radius"] + 1.0e-2), start)
    centerline = np.concatenate([buried[:-1], bezier], 0)
    return centerline, float(prim.cumulative_arclength(buried)[-1])


def _orifice_clearance(params: dict) -> float:
    """Height of the orifice's lowest rim point above the fill line (metres)."""
    tip = _spout_curve(params)[0][-1]
    lowest = tip[2] - params["spout_tip_radius"] * np.cos(np.radians(params["spout_angle_deg"]))
    return float(lowest - FILL_FRACTION * params["body_height"])


def _spout_parts(params: dict):
    """Spout tube, bore tube, and the spout's radius function of arclength."""
    centerline, s_bezier = _spout_curve(params)
    total = prim.cumulative_arclength(centerline)[-1]
    r_base, r_tip = params["spout_base_radius"], params["spout_tip_radius"]

    def radius_at(s):
        f = np.clip((np.asarray(s) - s_bezier) / (total - s_bezier), 0.0, 1.0)
        return r_base + (r_tip - r_base) * f ** 0.6

    up = np.array([0.0, 0.0, 1.0])
    d_start = centerline[1] - centerline[0]
    normal0 = up - np.dot(up, d_start) / np.dot(d_start, d_start) * d_start
    wall = params["spout_wall"]
    tube = prim.SweptTube(centerline, lambda f: radius_at(f * total),
                          lambda f: radius_at(f * total), 2.0, normal0,
                          end_rounding=(0.0, min(1.5e-3, 0.45 * wall)))
    depth = min(3.0e-2, 0.45 * (total - s_bezier))
    arclength = prim.cumulative_arclength(centerline)
    bore_line = prim.extend_ends(centerline[arclength >= total - depth], 1.0e-2,
                                 at_start=False)
    bore_length = prim.cumulative_arclength(bore_line)[-1]

    def bore_radius(f):
        return radius_at(total - depth + f * bore_length) - wall

    # A rounded bottom: sharp concave ends are where marching cubes errs most.
    bore = prim.SweptTube(bore_line, bore_radius, bore_radius, 2.0, tube.normal[-1],
                          end_rounding=(0.9 * float(bore_radius(0.0)), 0.0))
    return tube, bore, radius_at


def _side_handle_curve(params: dict, wall_radius) -> tuple[np.ndarray, np.ndarray]:
    """Side handle centreline toward -x [K, 3] (ends run on into the body) and a point
    in its hole [3]."""
    height = params["body_height"]
    semi_n, semi_b = params["handle_thickness"], params["handle_width"]
    return prim.loop_handle_centerline(
        wall_radius, z_top=params["handle_top"] * height,
        z_bottom=params["handle_bottom"] * height,
        apex_fraction=params["handle_apex_fraction"], clearance=params["handle_clearance"],
        semi_n=semi_n, junction_deg=params["handle_junction_angle_deg"],
        exponent=params["handle_corner_exponent"],
        extension=2.0 * max(semi_n, semi_b) + 1.0e-2, side=-1.0)


def _top_handle_curve(params: dict, lid_top: float, semi_n: float,
                      wall_radius) -> tuple[np.ndarray, np.ndarray]:
    """Arch over the lid in y = 0, back foot (-x) to front foot (+x), feet running on
    down into the body. Returns (centreline [K, 3], a point under the arch [3])."""
    height = params["body_height"]
    flat_top = _flat_top_radius(params)
    near = params["lid_radius"] + semi_n + 4.0e-3
    depth = semi_n + 1.2e-2
    z = np.linspace(height - depth, height, 50)
    far = min(flat_top, float(wall_radius(z).min())) - semi_n - 2.0e-3
    if far < near:
        raise ConfigError("kettle params: no room on the body top for the handle feet")
    foot = near + params["handle_foot_position"] * (far - near)
    rise = lid_top - height + params["handle_arch_clearance"] + semi_n
    power = 2.0 / params["handle_arch_exponent"]
    t = np.linspace(-np.pi / 2.0, np.pi / 2.0, 6000)
    x = foot * np.sign(np.sin(t)) * np.abs(np.sin(t)) ** power
    zc = height + rise * np.abs(np.cos(t)) ** power
    curve = np.stack([x, np.zeros_like(x), zc], -1)
    return prim.extend_ends(curve, depth), np.array([0.0, 0.0, height + 0.5 * rise])


def build(params: dict, *, seed: int | None = None, name: str | None = None,
          voxel: float | None = None) -> ProceduralShape:
    """Builds the kettle that params describe (see sample_params for the keys).

    voxel: marching-cubes spacing in metres; default height / 200, coarsened where the
    face count would pass MAX_FACES.
    """
    _validate(params)
    height = params["body_height"]
    wall_radius = _wall_shape(params)
    if _orifice_clearance(params) < 4.0e-3:
        raise ConfigError("kettle params: the spout orifice is not above the fill line "
                          f"({FILL_FRACTION} of the body height)")
    body_profile, body_landmarks = _body_profile(params)
    body = prim.RevolvedProfile(body_profile, body_landmarks, BODY_LANDMARK_U)
    lid_profile, lid_landmarks, lid_top_z = _lid_profile(params)
    lid = prim.RevolvedProfile(lid_profile, lid_landmarks, LID_LANDMARK_U)

    # Spout.
    spout, bore, spout_radius = _spout_parts(params)
    crossings = spout.centerline_crossings(body.sdf)
    if not len(crossings):
        raise ConfigError("kettle params: the spout does not leave the body")
    # u ends 1 mm short of the tip's rounded lip, which (like the tip face and the bore)
    # has no (u, v): a tube-side parametrization does not describe it.
    spout.param_range = (float(crossings.max()),
                         float(spout.length - spout.end_rounding[1] - 1.0e-3))

    # Smooth: the orifice's inner edge is rounded like the outer one.
    spout_sdf = prim.Subtracted(spout.sdf, prim.Culled(bore.sdf, *bore.bounds, 2.0e-3),
                                radius=1.5e-3)

    # Handle.
    semi_n, semi_b = params["handle_thickness"], params["handle_width"]
    if params["handle_style"] == "side":
        centerline, inside_guess = _side_handle_curve(params, wall_radius)
    else:
        centerline, inside_guess = _top_handle_curve(params, lid_top_z, semi_n, wall_radius)
    if prim.min_curvature_radius(centerline) < 1.1 * semi_n:
        raise ConfigError("kettle params: the handle bends tighter than its thickness")
    normal0 = prim.in_plane_normal(centerline[1] - centerline[0], inside_guess, centerline[0])
    handle = prim.SweptTube(centerline, lambda f: semi_n, lambda f: semi_b,
                            params["handle_section_exponent"], normal0)
    apex_index = (np.argmin(handle.centerline[:, 0]) if params["handle_style"] == "side"
                  else np.argmax(handle.centerline[:, 2]))
    s_apex = handle.arclength[apex_index]
    crossings = handle.centerline_crossings(body.sdf)
    before, after = crossings[crossings < s_apex], crossings[crossings > s_apex]
    if not len(before) or not len(after):
        raise ConfigError("kettle params: the handle does not meet the body at both ends")
    handle.param_range = (float(before.max()), float(after.min()))

    parts = [
        Part("body", body.sdf, body.surface_point, body.u_density, body.bounds),
        Part("handle", handle.sdf, handle.surface_point, handle.u_density, handle.bounds),
        Part("lid", lid.sdf, lid.surface_point, lid.u_density, lid.bounds),
        Part("spout", spout_sdf, spout.surface_point, spout.u_density, spout.bounds),
    ]
    model = SDFModel(parts, BLEND_RADIUS)
    grid = np.stack(np.meshgrid(np.linspace(0.05, 0.95, 100), np.linspace(0.0, 1.0, 24),
                                indexing="ij"), -1).reshape(-1, 2)
    handle_surface = handle.surface_point(grid)
    if lid.sdf(handle_surface).min() < 3.0e-3 or spout.sdf(handle_surface).min() < 5.0e-3:
        raise ConfigError("kettle params: the handle runs into the lid or the spout")

    # Keypoints.
    def tube_point(tube, u, v):
        return tube.surface_point(np.array([[u, v]]))[0]

    def crease_point(tube, s_junction, inward, side):
        """Where a ray in y = 0 from beside the tube (side +1: the N side, -1: the
        opposite one), a little way along it from the junction, toward the centreline
        junction point hits the surface: the fillet between tube and body."""
        centre, _, normal, _, a, _ = tube.frame_at_arclength(
            np.array([s_junction, s_junction + inward * 2.5 * tube.reach]))
        start = centre[1] + side * (a[1] + 1.5e-2) * normal[1]
        return model.ray_hit(start, centre[0] - start)

    h0, h1 = handle.param_range
    grasp_center = handle.frame_at_arclength(np.array([0.5 * (h0 + h1)]))[0][0]
    grasp_pp, grasp_mm = tube_point(handle, 0.5, 0.25), tube_point(handle, 0.5, 0.75)
    s0, s1 = spout.param_range
    tip_centre, tip_tangent = spout.centerline[-1], spout.tangent[-1]
    z_feature = U_BODY_FEATURE_HEIGHT * height
    r_feature = float(wall_radius(z_feature))
    keypoints = {
        "spout_orifice": tip_centre,
        "spout_tip_top": tube_point(spout, 1.0, 0.0),
        "spout_base": crease_point(spout, s0, 1.0, 1.0),
        "spout_base_bottom": crease_point(spout, s0, 1.0, -1.0),
        "handle_grasp": grasp_pp if grasp_pp[1] > grasp_mm[1] else grasp_mm,
        "handle_grasp_center": grasp_center,
        "handle_apex": handle.centerline[apex_index] + semi_n * handle.normal[apex_index],
        "handle_start_junction": crease_point(handle, h0, 1.0, 1.0),
        "handle_end_junction": crease_point(handle, h1, -1.0, 1.0),
        "base_center": np.zeros(3),
        "lid_top": np.array([0.0, 0.0, lid_top_z]),
        "lid_rim": lid.surface_point(np.array([[LID_LANDMARK_U[2], 0.25]]))[0],
        "body_front": np.array([r_feature, 0.0, z_feature]),
        "body_back": np.array([-r_feature, 0.0, z_feature]),
    }

    angles = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    base_radius = float(body_profile[np.abs(body_profile[:, 1]) < 1e-12][:, 0].max())
    part_tops = [lid_top_z, float(handle.centerline[:, 2].max() + semi_n),
                 float(spout.centerline[:, 2].max() + spout_radius(spout.length)), height]
    metadata = {
        "spout_orifice_center": tip_centre,
        "spout_orifice_normal": tip_tangent / np.linalg.norm(tip_tangent),
        "spout_orifice_radius": float(spout_radius(spout.length) - params["spout_wall"]),
        "spout_centerline": spout.frame_at_arclength(np.linspace(s0, spout.length, 64))[0],
        "handle_centerline": handle.frame_at_arclength(np.linspace(h0, h1, 64))[0],
        "handle_style": params["handle_style"],
        "base_polygon": base_radius * np.stack([np.cos(angles), np.sin(angles)], -1),
        "lid_center": np.array([0.0, 0.0, height]),
        "lid_radius": float(params["lid_radius"]),
        "lid_top": np.array([0.0, 0.0, lid_top_z]),
        "height": float(max(part_tops)),
        "body_height": float(height),
        "body_max_radius": float(body_profile[:, 0].max()),
        "max_water_level": float(FILL_FRACTION * height),
    }

    if voxel is None:
        u = np.linspace(0.0, 1.0, 513)
        area = sum(np.trapezoid(p.u_density(u), u) for p in parts)
        voxel = max(metadata["height"] / 200.0, np.sqrt(3.2 * area / MAX_FACES))
    return assemble_shape(
        name=name or (f"kettle_{seed:05d}" if seed is not None else "kettle_custom"),
        category=CATEGORY, seed=seed, params=params, model=model, voxel=voxel,
        keypoints=keypoints, on_surface_keypoints=ON_SURFACE_KEYPOINTS, metadata=metadata)


def make(seed: int) -> ProceduralShape:
    """The kettle of a seed: build(sample_params(seed))."""
    return build(sample_params(seed), seed=seed)
