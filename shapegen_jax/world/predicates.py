"""Success predicates of the paper's evaluation protocol, computed geometrically in the
embedded kinematic world (appendix "Evaluation Protocol").

The world has no physics: a grasped object is rigidly attached to the end effector and
a released one stays where it was let go (replay.py). So every predicate asks a
geometric question whose answer decides what gravity and contact would have done:

  not_grasped  the fingers close on nothing (no object surface between the pads), or
               an open finger sinks more than FINGER_PENETRATION_TOL into the object
               before the fingers close (it would have knocked the object away).
  dropped      the grasp does not survive transport: a pad's contact patch is too
               small to hold the object's weight (see `holding_extent`: a fingertip
               edge or a corner, about which the object pivots out of the pads); or,
               for pour_water, whose grasp is never meant to open, the kettle is let
               go anywhere but standing on the table. An
               object stopped by a prop while held (pulled out of the pads) first
               interpenetrates that prop, which `collision` reports earlier in time.
  collision    the object interpenetrates the table, rack, block or a static object by
               more than PENETRATION_TOL at any frame (both directions are sampled:
               object surface points against the props' analytic SDFs, and the props'
               thin features (peg and post axes, box edges) and the static objects'
               surface points against the object's analytic SDF).
  not_hung     (hang tasks) after release the peg does not thread the handle: the
               linking number of the handle loop (centreline closed through the body
               wall) with the peg axis line is 0, or the line crosses the loop outside
               the peg, [0, peg_length] from its root.
  unstable     (serve_kettle) after release the kettle does not rest on the block: its
               lowest point is more than REST_GAP from the block top, its centre of
               mass projects outside the top face, or it tilts more than MAX_TILT_DEG.
  missed_mug   (pour_water) at the deepest tilt while held, the vertical projection of
               the spout orifice centre falls outside the static mug's rim inner circle
               (dated at the end of the pour, so an earlier drop or collision wins).

Each check returns a `Check` (ok, reason, frame, details); replay.py collects them and
reports the earliest failure in time (ties broken in REASONS order).

Objects are `replay.ReplayObject`s (duck-typed here: .sdf, .samples, .radius,
.center_of_mass, .handle_loop, ...), poses are [4, 4] canonical object -> base.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shapegen_jax.geometry import transforms as T
from shapegen_jax.world import scene as W

REASONS = ("not_grasped", "dropped", "collision", "not_hung", "unstable", "missed_mug")

PENETRATION_TOL = 2.0e-3          # object vs props / static objects (m)
FINGER_PENETRATION_TOL = 2.0e-3   # open finger vs object before closing (m)
CONTACT_TOL = 1.0e-3              # pad compliance: pad lines this close to the first touch
MIN_PATCH = 3.0e-3                # smallest holding extent of a contact patch (m)
TORSION_COS = np.cos(np.deg2rad(45.0))   # weight torque this close to the pad normal: torsion
REST_GAP = 5.0e-3                 # a released kettle this far above the block top rests on it
MAX_TILT_DEG = 10.0               # serve_kettle: largest tilt of the kettle's z axis at rest
PAD_GRID = (9, 26)                # pad lines across (x, 2.5 mm) and along (z, 2 mm) the finger
LINE_STEP = 5.0e-4                # SDF samples across the gap (walls are >= 3 mm thick)
WIDTH_EPS = 1.0e-6                # width changes below this (m) are holds


@dataclasses.dataclass(frozen=True)
class Check:
    """One predicate's verdict: ok, the failure reason (None when ok), the frame the
    failure happens at (for time ordering), and numbers that explain it."""

    ok: bool
    reason: str | None = None
    frame: int | None = None
    details: dict = dataclasses.field(default_factory=dict)


def fail(reason: str, frame: int, **details) -> Check:
    """A failed Check (reason one of REASONS) at frame; details["message"] says why."""
    assert reason in REASONS, reason
    return Check(False, reason, int(frame), details)


def passed(**details) -> Check:
    """A passed Check."""
    return Check(True, None, None, details)


def tilt_deg(poses: np.ndarray) -> np.ndarray:
    """Angle (deg) between each pose's z axis and the base's z axis. poses [..., 4, 4]."""
    return np.degrees(np.arccos(np.clip(poses[..., 2, 2], -1.0, 1.0)))


# --------------------------------------------------------------------------- grasp


@dataclasses.dataclass(frozen=True)
class GraspContact:
    """Where force-controlled parallel fingers, open at `open_width`, stop on an object.

    Attributes:
      between: some object surface lies between the pads (they close on something).
      travel: (+y pad, -y pad) distance each pad moves before it touches (m).
      closed_width: the width at which both pads touch (m).
      shift: [3] base-frame displacement of the object when the fingers centre it
        (the linked fingers close symmetrically; the pad that touches first pushes the
        object until the other touches).
      patch: (+y pad, -y pad) contact patch extents (along the finger z, across it x), m.
      start_depth: how deep (m, >= 0) the open pads already are inside the object.
    """

    between: bool
    travel: tuple[float, float]
    closed_width: float
    shift: np.ndarray
    patch: tuple[tuple[float, float], tuple[float, float]]
    start_depth: float

    @property
    def min_patch(self) -> float:
        return float(min(min(p) for p in self.patch))


def _pad_grid() -> tuple[np.ndarray, np.ndarray, float, float]:
    nx, nz = PAD_GRID
    xs = np.linspace(-0.5, 0.5, nx) * W.FINGER_DEPTH
    zs = np.linspace(W.FINGER_TIP_REACH - W.FINGER_LENGTH, W.FINGER_TIP_REACH, nz)
    return xs, zs, xs[1] - xs[0], zs[1] - zs[0]


def _patch_extent(in_patch: np.ndarray, xs: np.ndarray, zs: np.ndarray, dx: float,
                  dz: float) -> tuple[float, float]:
    """(extent along z, extent across x) of the True cells of in_patch [nx, nz] (m)."""
    if not in_patch.any():
        return 0.0, 0.0
    rows = np.nonzero(in_patch.any(0))[0]
    cols = np.nonzero(in_patch.any(1))[0]
    # Each line stands for a cell of the grid spacing, clipped to the pad.
    return (float(min(zs[rows.max()] - zs[rows.min()] + dz, W.FINGER_LENGTH)),
            float(min(xs[cols.max()] - xs[cols.min()] + dx, W.FINGER_DEPTH)))


def grasp_contact(obj, obj_pose: np.ndarray, ee_pose: np.ndarray,
                  open_width: float) -> GraspContact:
    """Closes force-controlled fingers at ee_pose [4, 4], open at open_width, on obj at
    obj_pose [4, 4] (both base frame): the object's SDF is sampled every LINE_STEP on
    lines across the gap (PAD_GRID over the pad face); a pad stops at its first touch
    (the zero crossing, interpolated linearly).

    The commanded final width does not matter: a force-controlled gripper (a Robotiq
    2F-85 closing on a force limit) closes until the pads meet resistance. This is what
    lets generated data keep the source's widths while walls and handles change
    thickness with the shape."""
    xs, zs, dx, dz = _pad_grid()
    half = 0.5 * float(open_width)
    ys = np.linspace(-half, half, max(3, int(np.ceil(2.0 * half / LINE_STEP)) + 1))
    grid = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1)          # [nx, S, nz, 3]
    grid = np.moveaxis(grid, 1, 2).reshape(-1, len(ys), 3)                # [K, S, 3]
    ee_in_obj = T.invert(obj_pose) @ ee_pose
    values = obj.sdf(T.apply(ee_in_obj, grid.reshape(-1, 3))).reshape(grid.shape[:2])
    inside = values < 0.0
    start_depth = float(max(0.0, -min(values[:, 0].min(), values[:, -1].min())))
    hit = inside.any(1)
    if not hit.any():
        return GraspContact(False, (np.inf, np.inf), float(open_width), np.zeros(3),
                            ((0.0, 0.0), (0.0, 0.0)), start_depth)
    lines = np.nonzero(hit)[0]
    v = values[lines]
    # Zero crossings, linearly interpolated between the samples around the sign change.
    hi = len(ys) - 1 - np.argmax(inside[lines, ::-1], axis=1)   # +y pad: last inside sample
    lo = np.argmax(inside[lines], axis=1)                       # -y pad: first inside sample

    def crossing(j_in, j_out):
        ok = (j_out >= 0) & (j_out < len(ys))
        j_out = np.clip(j_out, 0, len(ys) - 1)
        a, b = v[np.arange(len(lines)), j_in], v[np.arange(len(lines)), j_out]
        frac = np.where(ok, a / np.minimum(a - b, -1e-12), 0.0)
        return ys[j_in] + frac * (ys[j_out] - ys[j_in])

    travel = np.full((2, len(values)), np.inf)
    travel[0, lines] = half - crossing(hi, hi + 1)
    travel[1, lines] = crossing(lo, lo - 1) + half
    t_plus, t_minus = float(travel[0].min()), float(travel[1].min())
    patch = tuple(_patch_extent((t <= t.min() + CONTACT_TOL).reshape(PAD_GRID), xs, zs, dx,
                                dz) for t in travel)
    shift = 0.5 * (t_plus - t_minus) * ee_pose[:3, 1]
    return GraspContact(True, (t_plus, t_minus), float(open_width) - t_plus - t_minus, shift,
                        patch, start_depth)


def holding_extent(patch: tuple[float, float], torque_ee: np.ndarray | None) -> float:
    """How much of a pad's contact patch (extent along the finger z, across it x; m)
    resists the object's weight, whose torque about the grasp is torque_ee [3] (EE
    frame; None: unknown).

    A patch resists rotation about an axis in the pad plane with its extent
    perpendicular to that axis: a mug pinched at its rim, closing radially, hangs with
    a torque about the pad's x axis, which the pads' vertical line contact (along z)
    holds, however narrow it is across x (a flat pad on a curved wall). A torque about
    the pad normal (y: a kettle held by its handle, the body in front) is torsion,
    which only the patch's friction holds: its smaller extent counts. Unknown or
    negligible torque: the smaller extent counts too."""
    along_z, across_x = patch
    if torque_ee is None or np.linalg.norm(torque_ee) < 1e-9:
        return min(along_z, across_x)
    axis = np.asarray(torque_ee, float) / np.linalg.norm(torque_ee)
    if abs(axis[1]) > TORSION_COS:
        return min(along_z, across_x)
    in_plane = np.array([axis[0], axis[2]]) / np.hypot(axis[0], axis[2])
    # Extent of the patch's bounding box along the in-plane perpendicular (-a_z, a_x).
    return float(abs(in_plane[1]) * across_x + abs(in_plane[0]) * along_z)


def weight_torque(obj, obj_pose: np.ndarray, ee_pose: np.ndarray) -> np.ndarray:
    """Direction-carrying torque of the object's weight about the TCP, in the EE frame
    [3] (per unit mass and g; m): (centre of mass - TCP) x down."""
    com = T.apply(obj_pose, np.asarray(obj.center_of_mass, float)[None])[0]
    torque_b = np.cross(com - ee_pose[:3, 3], np.array([0.0, 0.0, -1.0]))
    return ee_pose[:3, :3].T @ torque_b


def check_grasp(contact: GraspContact | None, frame: int,
                torque_ee: np.ndarray | None = None) -> Check:
    """not_grasped when the fingers close on nothing (contact None: they never closed);
    dropped when a pad's holding extent (`holding_extent`, for the weight's torque
    torque_ee [3], EE frame) is under MIN_PATCH."""
    if contact is None:
        return fail("not_grasped", frame, message="the fingers never close with object "
                    "surface between the pads")
    holding = [holding_extent(p, torque_ee) for p in contact.patch] if contact.between \
        else [0.0, 0.0]
    info = {"closed_width_mm": 1e3 * contact.closed_width,
            "patch_mm": [[1e3 * v for v in p] for p in contact.patch],
            "holding_mm": 1e3 * float(min(holding)),
            "centring_shift_mm": 1e3 * float(np.linalg.norm(contact.shift))}
    if not contact.between:
        return fail("not_grasped", frame, message="the fingers close on nothing", **info)
    if min(holding) < MIN_PATCH:
        return fail("dropped", frame, message=f"marginal grasp: the contact patch holds "
                    f"the weight over {1e3 * min(holding):.1f} mm < {1e3 * MIN_PATCH:.0f} mm",
                    **info)
    return passed(**info)


_FINGER_GRID = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 9), np.linspace(-0.5, 0.5, 5),
                                    np.linspace(-0.5, 0.5, 21), indexing="ij"),
                        -1).reshape(-1, 3)


def finger_points(ee_poses: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Points filling both finger boxes (9 x 5 x 21 grid each) at EE poses [F, 4, 4] and
    widths [F] -> [F, 2 * 945, 3] base frame."""
    z_centre = W.FINGER_TIP_REACH - 0.5 * W.FINGER_LENGTH
    size = np.array([W.FINGER_DEPTH, W.FINGER_THICKNESS, W.FINGER_LENGTH])
    local = _FINGER_GRID * size
    out = []
    for side in (1.0, -1.0):
        centre = np.zeros((len(widths), 1, 3))
        centre[:, 0, 1] = side * (0.5 * np.asarray(widths) + 0.5 * W.FINGER_THICKNESS)
        centre[:, 0, 2] = z_centre
        out.append(T.apply_frames(ee_poses, local[None] + centre))
    return np.concatenate(out, 1)


def finger_penetration(obj, obj_pose: np.ndarray, ee_poses: np.ndarray,
                       widths: np.ndarray) -> np.ndarray:
    """Depth (m, >= 0) the fingers sink into the object at obj_pose [4, 4], per frame of
    ee_poses [F, 4, 4] / widths [F] -> [F]. Frames whose fingers are outside the
    object's bounding sphere cost nothing."""
    if not len(ee_poses):
        return np.zeros(0)
    points = finger_points(ee_poses, widths)                         # [F, P, 3]
    local = T.apply_frames(np.broadcast_to(T.invert(obj_pose), (1, 4, 4)),
                             points.reshape(-1, 3)).reshape(points.shape)
    return np.maximum(-_sdf_frames(obj, local), 0.0)


def _sdf_frames(obj, local: np.ndarray) -> np.ndarray:
    """min over points of obj.sdf per frame; local [F, P, 3] object frame -> [F]. Points
    outside the bounding sphere are skipped (their distance to it is a lower bound)."""
    flat = local.reshape(-1, 3)
    values = np.linalg.norm(flat - obj.centre, axis=1) - obj.radius
    near = values < 0.01
    if near.any():
        values[near] = obj.sdf(flat[near])
    return values.reshape(local.shape[:2]).min(1)


# --------------------------------------------------------------------------- collision


def _box_edges(box: W.Box, spacing: float = 2.0e-3) -> np.ndarray:
    """Points along the 12 edges of a box [K, 3], base frame."""
    corners = np.array([[i, j, k] for i in (-0.5, 0.5) for j in (-0.5, 0.5)
                        for k in (-0.5, 0.5)]) * box.size
    points = []
    for a in range(8):
        for b in range(a + 1, 8):
            if np.sum(corners[a] != corners[b]) == 1:
                n = max(2, int(np.ceil(np.linalg.norm(corners[b] - corners[a]) / spacing)) + 1)
                points.append(corners[a] + np.linspace(0, 1, n)[:, None]
                              * (corners[b] - corners[a]))
    return T.apply(box.pose, np.concatenate(points))


def _cylinder_axis(cyl: W.Cylinder, spacing: float = 2.0e-3) -> np.ndarray:
    """Axis points of a capped cylinder, a radius short of each cap (so the swept
    sphere stays inside the cylinder). [K, 3]."""
    axis = np.asarray(cyl.p1, float) - cyl.p0
    length = np.linalg.norm(axis)
    lo, hi = min(cyl.radius, 0.5 * length), max(length - cyl.radius, 0.5 * length)
    s = np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / spacing)) + 1))
    return cyl.p0 + s[:, None] * axis / length


def prop_features(layout: W.Layout) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The props' thin or sharp features that object surface samples could step over:
    name -> (points [K, 3] base, radius [K]); clearance = object sdf - radius. Cylinder
    axes (peg, post) and box edges (block, rack plate). The table's edges are far from
    any task."""
    out: dict[str, list] = {}
    if layout.rack is not None:
        plate, post, peg = layout.rack.primitives()
        pts = [_box_edges(plate), _cylinder_axis(post), _cylinder_axis(peg)]
        rad = [np.zeros(len(pts[0])), np.full(len(pts[1]), post.radius),
               np.full(len(pts[2]), peg.radius)]
        out["rack"] = [np.concatenate(pts), np.concatenate(rad)]
    if layout.block is not None:
        edges = _box_edges(layout.block.primitives()[0])
        out["block"] = [edges, np.zeros(len(edges))]
    return {k: (v[0], v[1]) for k, v in out.items()}


def _changed_frames(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(frames whose pose differs from the previous one (frame 0 included), index [L]
    of the evaluated frame each frame copies)."""
    moved = np.ones(len(poses), bool)
    moved[1:] = np.abs(poses[1:] - poses[:-1]).max((1, 2)) > 1e-12
    frames = np.nonzero(moved)[0]
    return frames, np.cumsum(moved) - 1


def clearances(obj, poses: np.ndarray, layout: W.Layout,
               static: dict | None = None) -> dict[str, np.ndarray]:
    """Signed clearance (m, negative = interpenetration depth) of the object at poses
    [L, 4, 4] to each prop and static object, per frame -> {name: [L]}. Exact to the
    sampling where under 1 cm; farther, a lower bound (bounding-sphere culling).

    static: name -> (object, pose [4, 4]); static objects do not move. Frames with the
    same pose as the previous one are evaluated once."""
    frames, copy = _changed_frames(poses)
    moving = poses[frames]                                            # [F, 4, 4]
    samples = obj.samples
    world_pts = T.apply_frames(moving, samples)                     # [F, N, 3]
    centres = moving[:, :3, :3] @ obj.centre + moving[:, :3, 3]            # [F, 3]
    out = {}
    for name, prims in layout.props().items():
        best = np.full(len(frames), np.inf)
        for prim in prims:
            # The primitives' SDFs are exact, so sdf(sphere centre) - radius bounds every
            # object point's distance from below: far frames cost one evaluation.
            bound = prim.sdf(centres) - obj.radius
            near = bound < 0.01
            values = bound.copy()
            if near.any():
                values[near] = prim.sdf(world_pts[near].reshape(-1, 3)).reshape(
                    int(near.sum()), -1).min(1)
            best = np.minimum(best, values)
        out[name] = best
    to_local = T.invert(moving)
    # Thin prop features against the object's exact SDF.
    for name, (points, radius) in prop_features(layout).items():
        local = T.apply_frames(to_local, points)                    # [F, K, 3]
        flat = local.reshape(-1, 3)
        values = np.linalg.norm(flat - obj.centre, axis=1) - obj.radius
        near = values < radius.max() + 0.01
        if near.any():
            values[near] = obj.sdf(flat[near])
        values = values.reshape(local.shape[:2]) - radius
        out[name] = np.minimum(out[name], values.min(1))
    for name, (other, pose) in (static or {}).items():
        # Bounding spheres apart by 1 cm or more: their gap bounds the clearance.
        other_centre = T.apply(pose, other.centre[None])[0]
        values = np.linalg.norm(centres - other_centre, axis=1) - obj.radius - other.radius
        near = np.nonzero(values < 0.01)[0]
        if len(near):
            # Object samples in the static object's frame, and its samples in ours.
            mine = T.apply(T.invert(pose), world_pts[near].reshape(-1, 3))
            theirs = T.apply_frames(to_local[near], T.apply(pose, other.samples))
            values[near] = np.minimum(_sdf_frames(other, mine.reshape(len(near), -1, 3)),
                                      _sdf_frames(obj, theirs))
        out[name] = values
    return {name: values[copy] for name, values in out.items()}


def check_collision(clear: dict[str, np.ndarray], tol: float = PENETRATION_TOL) -> Check:
    """collision at the first frame where any clearance is below -tol."""
    if not clear:
        return passed(max_penetration_mm=0.0)
    names = list(clear)
    table = np.stack([clear[n] for n in names])                       # [P, L]
    worst = float(-table.min())
    info = {"max_penetration_mm": 1e3 * max(worst, 0.0),
            "penetration_with": names[int(table.min(1).argmin())],
            "min_clearance_mm": {n: 1e3 * float(clear[n].min()) for n in names}}
    bad = table < -tol
    if not bad.any():
        return passed(**info)
    frame = int(np.nonzero(bad.any(0))[0][0])
    hit = names[int(np.argmax(bad[:, frame]))]
    return fail("collision", frame, message=f"{1e3 * -clear[hit][frame]:.1f} mm into {hit} "
                f"at frame {frame}", collision_frame=frame, collision_with=hit, **info)


# --------------------------------------------------------------------------- hang


def linking_number(loop: np.ndarray, point: np.ndarray, direction: np.ndarray) -> int:
    """Linking number of the closed polygon loop [M, 3] (the last point joins the first)
    with the infinite line through point [3] along direction [3] (a line closed far
    away): the winding number of the loop's projection onto the plane normal to the
    line, around the line. Its sign follows the loop's orientation."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    rel = np.asarray(loop, float) - point
    angle = np.arctan2(rel @ e2, rel @ e1)
    step = np.diff(np.concatenate([angle, angle[:1]]))
    step = (step + np.pi) % (2.0 * np.pi) - np.pi
    return int(np.round(step.sum() / (2.0 * np.pi)))


def thread_parameter(loop: np.ndarray, point: np.ndarray, direction: np.ndarray) -> float:
    """Where (m along direction from point) the line crosses the loop's best-fit plane;
    for a line parallel to that plane, the foot of the loop centroid."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    centroid = loop.mean(0)
    normal = np.linalg.svd(loop - centroid)[2][-1]
    denom = float(normal @ d)
    if abs(denom) < 1e-6:
        return float((centroid - point) @ d)
    return float(normal @ (centroid - point) / denom)


def check_hung(obj, pose: np.ndarray | None, rack: W.Rack, frame: int) -> Check:
    """not_hung unless, at the released pose [4, 4], the peg axis links the handle loop
    and crosses it within [0, peg_length] of the root. pose None: never released."""
    if pose is None:
        return fail("not_hung", frame, message="the mug is never released")
    loop = T.apply(pose, obj.handle_loop)
    link = linking_number(loop, rack.peg_root, rack.peg_direction)
    s = thread_parameter(loop, rack.peg_root, rack.peg_direction)
    info = {"linking_number": link, "thread_along_peg_mm": 1e3 * s,
            "peg_length_mm": 1e3 * rack.peg_length}
    if link == 0:
        return fail("not_hung", frame, message="the peg does not pass through the handle",
                    **info)
    if not 0.0 <= s <= rack.peg_length:
        return fail("not_hung", frame, message=f"the handle is threaded {1e3 * s:.0f} mm "
                    f"along the peg axis, off the peg (0-{1e3 * rack.peg_length:.0f} mm)",
                    **info)
    return passed(**info)


# --------------------------------------------------------------------------- serve


def check_stable(obj, pose: np.ndarray | None, block: W.Block, frame: int) -> Check:
    """unstable unless, at the released pose [4, 4], the kettle's lowest point is within
    REST_GAP above the block top (deeper than PENETRATION_TOL is a collision, reported
    first), its centre of mass projects inside the top face, and it tilts at most
    MAX_TILT_DEG. pose None: never released."""
    if pose is None:
        return fail("unstable", frame, message="the kettle is never released")
    points = T.apply(pose, obj.samples)
    gap = float(points[:, 2].min() - block.top_height)
    com = T.apply(pose, obj.center_of_mass[None])[0]
    inside = bool(block.top_contains(com[None, :2])[0])
    tilt = float(tilt_deg(pose))
    info = {"base_gap_mm": 1e3 * gap, "com_inside_top": inside, "tilt_deg": tilt,
            "com_xy": com[:2].tolist()}
    if abs(gap) > REST_GAP:
        where = "above" if gap > 0 else "below"
        return fail("unstable", frame, message=f"the lowest point is {1e3 * abs(gap):.1f} mm "
                    f"{where} the block top: not resting on it", **info)
    if not inside:
        return fail("unstable", frame, message="the centre of mass is off the block", **info)
    if tilt > MAX_TILT_DEG:
        return fail("unstable", frame, message=f"tilted {tilt:.1f}° > {MAX_TILT_DEG:.0f}°",
                    **info)
    return passed(**info)


def check_resting_on_table(obj, pose: np.ndarray, frame: int) -> Check:
    """pour_water never lets go; a release is a drop unless the kettle stands on the
    table (lowest point within REST_GAP of z = 0, tilt <= MAX_TILT_DEG)."""
    gap = float(T.apply(pose, obj.samples)[:, 2].min())
    tilt = float(tilt_deg(pose))
    info = {"released_gap_mm": 1e3 * gap, "released_tilt_deg": tilt}
    if abs(gap) > REST_GAP or tilt > MAX_TILT_DEG:
        return fail("dropped", frame, message="let go while not standing on the table", **info)
    return passed(**info)


# --------------------------------------------------------------------------- pour


def check_pour(obj, poses: np.ndarray, first: int, mug, mug_pose: np.ndarray,
               last: int | None = None, frame: int | None = None) -> Check:
    """missed_mug unless, at the frame of deepest tilt among poses[first:last] (the
    frames the kettle is held), the vertical projection of the spout orifice centre lies
    within the mug's rim inner circle. The outcome is known when the pour is over, so a
    failure is dated `frame` (default last - 1): a drop or collision before then comes
    first.

    Details also say whether water would leave the orifice (its normal below
    horizontal) and how high the orifice is above the rim; they do not decide."""
    last = len(poses) if last is None else last
    frame = last - 1 if frame is None else frame
    tilts = tilt_deg(poses[first:last])
    deepest = first + int(np.argmax(tilts))
    orifice = T.apply(poses[deepest], obj.spout_orifice_center[None])[0]
    rim = T.apply(mug_pose, mug.rim_center[None])[0]
    offset = float(np.linalg.norm(orifice[:2] - rim[:2]))
    water = poses[deepest][:3, :3] @ obj.spout_orifice_normal
    info = {"deepest_frame": deepest, "deepest_tilt_deg": float(tilts.max()),
            "spout_offset_mm": 1e3 * offset, "rim_inner_radius_mm": 1e3 * mug.rim_inner_radius,
            "orifice_above_rim_mm": 1e3 * float(orifice[2] - rim[2]),
            "water_leaves": bool(water[2] < 0.0)}
    if offset > mug.rim_inner_radius:
        return fail("missed_mug", frame, message=f"the spout is {1e3 * offset:.1f} mm from the "
                    f"rim centre, outside the {1e3 * mug.rim_inner_radius:.1f} mm inner radius",
                    **info)
    return passed(**info)
