"""Function-aware generation, the run behind `experiments/generate.py`.

    python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug \
        --out generated/hang_mug.zarr

For the source object S_a of the demo (the annotated object of the library's category)
and every library shape j at the appendix's scales (bounding-box diagonal 0.8, 1.0 and
1.2 x that of S_a), one episode is generated:

  1. correspondence: lib.plug(S_a), then W_aj of every annotated keypoint and of x_g;
  2. function-aware alignment: T~ per functional, interpolated; T_j(t) = T^_t T_t T~_t;
  3. gripper action correction: T^g_t and a_t' (translation by R_c2b t);
  4. novel observations: z-buffer composite, base frame, crop, N points;
  5. the episode is appended to the DP3/ManiFlow zarr (writer.py).

Ablations: nofwa (T~ = T^ = I: S_j only scaled, placed at T_t) and nogac (T^g = I).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Iterator, Sequence

import jax.numpy as jnp
import numpy as np
import trimesh

from shapegen_jax.errors import GenerationError, ShapeGenError
from shapegen_jax.generation import alignment, gripper, sampling
from shapegen_jax.generation.observation import ObjectRenderer, composite_frames
from shapegen_jax.generation.writer import EpisodeWriter
from shapegen_jax.utils.config_flags import save_json, to_dict


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug"""

    demo: str = ""  # source-demo folder; "": the built-in synthetic demo of `task` (made if missing).
    task: str = "hang_mug"  # built-in demo's task when demo is "".
    library: str = ""  # Shape Library folder; "": libraries/<category of the demo's object>.
    anchor_library: str = ""  # library that substitutes anchor objects (pour_water's static mug); "": libraries/<their category>; "none": keep them as recorded.
    out: str = ""  # output zarr; "": generated/<demo folder name>.zarr.
    out_dir: str = ""  # metrics, config, figures; "": results/generate_<demo folder name>.
    plug_cache: str = "cache/plugs"  # reuse W_a0 of an already plugged S_a from here; "": always train.
    append: bool = False  # add episodes to an existing zarr instead of replacing it.
    object: str = ""  # demo object to substitute; "": the annotated one of the library's category.
    shapes: tuple[str, ...] = ("all",)  # library shape names or indices; "all": every non-template shape.
    scales: tuple[float, ...] = (0.8, 1.0, 1.2)  # bbox diagonals relative to S_a's (appendix).
    include_template: bool = False  # also substitute the library's template shape.
    num_points: int = 8192  # points per observation (DP3/ManiFlow N).
    sampling: str = "voxel_fps"  # downsampling: fps (exact), voxel_fps or random.
    oversample: float = 1.25  # voxel_fps: voxel candidates per output point before FPS.
    workspace: tuple[float, ...] = (0.1, 0.9, -0.4, 0.4, -0.01, 0.8)  # base-frame crop x0,x1,y0,y1,z0,z1 (m).
    foreground_threshold: float = 0.01  # depth change (m) vs the empty workspace that is foreground.
    render_max_faces: int = 0  # decimate S_j above this many faces before ray casting; 0: never.
    chunk_frames: int = 16  # frames composited per jitted call.
    workers: int = 0  # processes that downsample (FPS) while the main one composites; 0: none.
    max_frames: int = 0  # generate only the first max_frames frames; 0: all.
    nofwa: bool = False  # ablation "w/o f.w.a.": no function-aware alignment, only scaling.
    nogac: bool = False  # ablation "w/o g.a.c.": no gripper action correction.
    action_is_next: bool = True  # zarr action[t] = pose at t+1 (DP3), else the pose at t.
    figure: bool = True  # write a PNG/GIF of generated point clouds beside the source's.
    seed: int = 0  # seeds sampling and plugging.

    def demo_name(self) -> str:
        return Path(self.demo).name if self.demo else f"{self.task}_0"

    def zarr_path(self) -> Path:
        return Path(self.out or f"generated/{self.demo_name()}.zarr")

    def results_dir(self) -> Path:
        return Path(self.out_dir or f"results/generate_{self.demo_name()}")


# --quick: tiny settings for tests and smoke checks (explicit flags still win).
QUICK = {
    "num_points": 1024,
    "scales": (0.8, 1.2),
    "max_frames": 40,
}


@dataclasses.dataclass(frozen=True)
class Substitution:
    """What replaces the source object in one episode.

    Attributes:
      object_name: the demo object that is replaced.
      shape_name: S_j's name (library name, or anything for tests).
      mesh: S_j at its scale, metres, S_j's canonical frame.
      functional_points: per functional, W_aj[P_f] [P_f, 3] in S_j's (scaled) frame.
      gripper_keypoint: W_aj(x_g) [3], or None when the object is not gripped.
      scale: relative bbox-diagonal scale (0.8, 1.0, 1.2).
      scale_factor: the uniform factor applied to the library mesh.
      anchor: the substitution of the anchor object (pour_water's static mug), or None
        when the anchor object stays as recorded.
      anchor_points: per functional, W_am of its anchor points [Q_f, 3] in the anchor
        substitute's (scaled) frame, or None (no anchor, or the anchor is not substituted).
    """

    object_name: str
    shape_name: str
    mesh: trimesh.Trimesh
    functional_points: tuple[np.ndarray, ...]
    gripper_keypoint: np.ndarray | None
    scale: float = 1.0
    scale_factor: float = 1.0
    anchor: "Substitution | None" = None
    anchor_points: tuple = ()


@dataclasses.dataclass(frozen=True)
class EpisodePlan:
    """The per-frame transforms of one episode (all [L, ...] float32 numpy).

    Attributes:
      keyframes: [F, 4, 4] T~_{t_i}; anchors_keyframes: [F, 4, 4] T^_{t_i}.
      alignments: [L, 4, 4] T~_t; anchors: [L, 4, 4] T^_t.
      poses: [L, 4, 4] T_j(t), S_j -> camera.
      offsets: [L, 3] camera-frame t of T^g_t.
      actions: [L, 4, 4] corrected a_t' in the base frame.
      anchor_poses: [L, 4, 4] the substituted anchor object -> camera, or None.
    """

    keyframes: np.ndarray
    anchor_keyframes: np.ndarray
    alignments: np.ndarray
    anchors: np.ndarray
    poses: np.ndarray
    offsets: np.ndarray
    actions: np.ndarray
    anchor_poses: np.ndarray | None = None

    def objects(self, substitution: "Substitution") -> list[tuple[trimesh.Trimesh, np.ndarray]]:
        """(mesh, [L, 4, 4] poses -> camera) of every substituted object to draw."""
        out = [(substitution.mesh, self.poses)]
        if substitution.anchor is not None and self.anchor_poses is not None:
            out.append((substitution.anchor.mesh, self.anchor_poses))
        return out


def _padded(point_sets: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """[P_f, 3] sets -> padded [F, P, 3] and 0/1 weights [F, P]."""
    width = max(len(p) for p in point_sets)
    out = np.zeros((len(point_sets), width, 3), np.float32)
    weights = np.zeros((len(point_sets), width), np.float32)
    for i, points in enumerate(point_sets):
        out[i, :len(points)] = points
        weights[i, :len(points)] = 1.0
    return out, weights


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def _keyframes(functionals, point_sets, mapped_sets, nofwa: bool):
    """(tstamps, T~_{t_i} [F, 4, 4]) of one object's functionals; identities when the
    object has no functionals or under nofwa."""
    if not functionals or nofwa:
        count = max(len(functionals), 1)
        return ([f.tstamp for f in functionals] or [0],
                np.tile(np.eye(4, dtype=np.float32), (count, 1, 1)))
    points, weights = _padded(point_sets)
    mapped, _ = _padded(mapped_sets)
    rigid = jnp.asarray([f.mode == "rigid" for f in functionals])
    return [f.tstamp for f in functionals], np.asarray(alignment.keyframe_alignments(
        jnp.asarray(points), jnp.asarray(mapped), jnp.asarray(weights), rigid))


def plan_episode(demo, substitution: Substitution, nofwa: bool = False,
                 nogac: bool = False) -> EpisodePlan:
    """Steps 2 and 3: alignments, T_j(t), gripper offsets and corrected actions (jnp,
    all frames at once). A substituted anchor object is aligned by its own functionals
    first, so that T^ can aim at where its anchor points now are."""
    name = substitution.object_name
    source = demo.objects[name]
    annotation = demo.annotation.objects[name]
    functionals = annotation.functionals
    length = demo.num_frames
    poses_a = jnp.asarray(source.poses, jnp.float32)
    tstamps, keyframes = _keyframes(functionals, [f.points for f in functionals],
                                    substitution.functional_points, nofwa)
    anchor_poses = None
    anchor = substitution.anchor
    if anchor is not None:
        own = demo.annotation.objects[anchor.object_name].functionals
        anchor_tstamps, anchor_alignments = _keyframes(
            own, [f.points for f in own], anchor.functional_points, nofwa)
        anchor_poses = np.asarray(alignment.object_poses(
            jnp.asarray(demo.objects[anchor.object_name].poses, jnp.float32),
            alignment.interpolate_alignments(anchor_tstamps, anchor_alignments, length)))
    if not functionals or nofwa:
        anchor_keyframes = keyframes
    else:
        anchor_keyframes = _anchor_keyframes(demo, substitution, keyframes, anchor_poses)
    alignments = alignment.interpolate_alignments(tstamps, keyframes, length)
    anchors = alignment.interpolate_alignments(tstamps, anchor_keyframes, length)
    poses_j = alignment.object_poses(poses_a, alignments, anchors)
    if substitution.gripper_keypoint is None or annotation.gripper_keypoint is None or nogac:
        offsets = jnp.zeros((length, 3), jnp.float32)
    else:
        offsets = gripper.gripper_offsets(
            poses_a, poses_j, jnp.asarray(annotation.gripper_keypoint, jnp.float32),
            jnp.asarray(substitution.gripper_keypoint, jnp.float32))
    actions = gripper.correct_actions(jnp.asarray(demo.actions, jnp.float32), offsets,
                                      jnp.asarray(demo.camera.T_c2b, jnp.float32))
    return EpisodePlan(keyframes=np.asarray(keyframes), anchor_keyframes=np.asarray(
        anchor_keyframes), alignments=np.asarray(alignments), anchors=np.asarray(anchors),
        poses=np.asarray(poses_j), offsets=np.asarray(offsets), actions=np.asarray(actions),
        anchor_poses=anchor_poses)


def _anchor_keyframes(demo, substitution: Substitution, keyframes: np.ndarray,
                      anchor_poses: np.ndarray | None) -> np.ndarray:
    """T^_{t_i} [F, 4, 4] for functionals with an anchor (identity for the rest).

    The anchor points sit in camera space where the source had them, or, when the
    anchor object is substituted (anchor_poses [L, 4, 4]), at T_m(t_i) W_am[Q]."""
    name = substitution.object_name
    functionals = demo.annotation.objects[name].functionals
    if not any(f.anchor_object for f in functionals):
        return np.tile(np.eye(4, dtype=np.float32), (len(functionals), 1, 1))
    points, weights = _padded([f.points for f in functionals])
    mapped, _ = _padded(substitution.functional_points)
    substituted = substitution.anchor is not None and anchor_poses is not None
    placeholder = np.zeros((1, 3))
    anchor_local, anchor_weights = _padded(
        [f.anchor_points if f.anchor_object else placeholder for f in functionals])
    anchor_mapped, _ = _padded(
        [substitution.anchor_points[i] if substituted and f.anchor_object else placeholder
         for i, f in enumerate(functionals)])
    poses = demo.objects[name].poses
    source_cam, new_cam, anchor_source, anchor_new = [], [], [], []
    for i, f in enumerate(functionals):
        pose = poses[f.tstamp]
        source_cam.append(_apply(pose, points[i]))
        new_cam.append(_apply(pose @ keyframes[i], mapped[i]))
        if not f.anchor_object:
            anchor_source.append(anchor_local[i])
            anchor_new.append(anchor_local[i])
            continue
        anchor_source.append(_apply(demo.objects[f.anchor_object].poses[f.tstamp],
                                    anchor_local[i]))
        anchor_new.append(_apply(anchor_poses[f.tstamp], anchor_mapped[i]) if substituted
                          else anchor_source[-1])
    as32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return np.asarray(alignment.anchor_offsets(
        as32(source_cam), as32(new_cam), as32(anchor_source), as32(anchor_new), weights,
        anchor_weights, jnp.asarray([bool(f.anchor_object) for f in functionals])))


class SourceFrames:
    """The source episode decoded once and shared by every substitution: depth as
    uint16 sensor units (exact, half the memory of float32) and the masks to remove
    (the substituted objects) and to keep still (every other object). Memory: one
    episode, [L, H, W] x (2 + 1 + 1) bytes."""

    def __init__(self, demo, object_names: str | Sequence[str], max_frames: int = 0):
        """object_names: the substituted object(s), whose pixels are removed."""
        names = {object_names} if isinstance(object_names, str) else set(object_names)
        self.demo = demo
        self.object_names = names
        self.length = min(demo.num_frames, max_frames) if max_frames else demo.num_frames
        scale = demo.camera.depth_scale
        self.depth_units = np.stack([np.round(demo.depth(t) / scale).astype(np.uint16)
                                     for t in range(self.length)])
        shape = self.depth_units.shape
        self.remove = np.zeros(shape, bool)
        self.keep = np.zeros(shape, bool)
        for name in demo.objects:
            target = self.remove if name in names else self.keep
            for t in range(self.length):
                target[t] |= demo.mask(name, t)

    def depth(self, frames: np.ndarray) -> np.ndarray:
        """[C] frame indices -> [C, H, W] float32 metres."""
        return self.depth_units[frames].astype(np.float32) * np.float32(
            self.demo.camera.depth_scale)


def workspace_box(box: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The crop box x0,x1,y0,y1,z0,z1 (base frame, m) -> (min [3], max [3]); empty: no crop."""
    if not box:
        return np.full(3, -np.inf, np.float32), np.full(3, np.inf, np.float32)
    if len(box) != 6 or any(box[2 * i] >= box[2 * i + 1] for i in range(3)):
        raise GenerationError(f"workspace: expected x0,x1,y0,y1,z0,z1 with each min < max, "
                              f"got {list(box)}")
    box = np.asarray(box, np.float32)
    return box[0::2], box[1::2]


def composite_chunks(frames: SourceFrames,
                     objects: Sequence[tuple[ObjectRenderer, np.ndarray]],
                     offsets: np.ndarray, config: GenerateConfig,
                     timings: dict | None = None,
                     frame_indices: Sequence[int] | None = None) -> Iterator[tuple]:
    """Step 4 up to the crop, chunk by chunk. objects: (renderer, [L, 4, 4] poses ->
    camera) of every substituted object; none: the source scene minus the removed
    objects. frame_indices: only these frames (default all). Yields (frame indices
    [C], composite depth [C, H, W], base points [C, H*W, 3], keep [C, H*W]) as numpy
    arrays."""
    camera = frames.demo.camera
    box_min, box_max = workspace_box(config.workspace)
    empty = jnp.asarray(frames.demo.empty_depth, jnp.float32)
    intrinsics = jnp.asarray(camera.intrinsics, jnp.float32)
    c2b = jnp.asarray(camera.T_c2b, jnp.float32)
    timings = timings if timings is not None else {}
    size = config.chunk_frames
    order = (np.arange(frames.length) if frame_indices is None
             else np.asarray(frame_indices, np.int64))
    for start in range(0, len(order), size):
        began = time.perf_counter()
        real = order[start:start + size]
        # Pad the last chunk to the jitted chunk size, so there is one compilation.
        index = np.concatenate([real, np.full(size - len(real), real[-1])])
        drawn = np.full((size, camera.height, camera.width), np.inf, np.float32)
        for renderer, poses in objects:
            for i, t in enumerate(real):
                drawn[i] = np.minimum(drawn[i], renderer.render(poses[t]))
        rendered = time.perf_counter()
        composite, points, keep = composite_frames(
            jnp.asarray(frames.depth(index)), empty, jnp.asarray(frames.remove[index]),
            jnp.asarray(frames.keep[index]), jnp.asarray(drawn),
            jnp.asarray(offsets[index], jnp.float32), intrinsics, c2b, box_min, box_max,
            config.foreground_threshold)
        out = (real, np.asarray(composite)[:len(real)], np.asarray(points)[:len(real)],
               np.asarray(keep)[:len(real)])
        done = time.perf_counter()
        timings["render"] = timings.get("render", 0.0) + rendered - began
        timings["composite"] = timings.get("composite", 0.0) + done - rendered
        yield out


def observe_episode(frames: SourceFrames, objects: Sequence[tuple[ObjectRenderer, np.ndarray]],
                    offsets, config: GenerateConfig, timings: dict | None = None,
                    seed: int = 0, pool: sampling.SamplerPool | None = None) -> np.ndarray:
    """All observations of an episode: [L, N, 3] float32 base-frame points; objects as
    in composite_chunks. With a pool,
    chunk k+1 is composited while the workers downsample chunk k; at most two chunks are
    in flight, so memory stays bounded."""
    timings = timings if timings is not None else {}
    own_pool = pool is None
    pool = pool or sampling.SamplerPool(0)
    out = np.empty((frames.length, config.num_points, 3), np.float32)
    pending: list[tuple[int, object]] = []

    def collect(keep_last: int) -> None:
        began = time.perf_counter()
        while len(pending) > keep_last:
            t, future = pending.pop(0)
            out[t] = future.result()
        timings["sample_wait"] = timings.get("sample_wait", 0.0) + time.perf_counter() - began

    try:
        for real, _, points, keep in composite_chunks(frames, objects, offsets, config,
                                                      timings):
            began = time.perf_counter()
            for i, t in enumerate(real):
                pending.append((int(t), pool.submit(points[i][keep[i]], config.num_points,
                                                    config.sampling, config.oversample,
                                                    seed + int(t))))
            timings["sample"] = timings.get("sample", 0.0) + time.perf_counter() - began
            collect(keep_last=config.chunk_frames)
        collect(keep_last=0)
    finally:
        if own_pool:
            pool.close()
    return out


def mapped_point_sets(demo, object_name: str, anchored_by: str | None = None
                      ) -> list[np.ndarray]:
    """The point sets of an object that its warp W maps, in order: every functional's
    keypoints, then x_g when gripped; for an anchor object (anchored_by: the object
    whose functionals anchor to it), its own functionals, then the anchor points of
    each of anchored_by's functionals that anchor to it. Each is [P, 3]."""
    annotation = demo.annotation.objects[object_name]
    sets = [np.asarray(f.points, np.float64) for f in annotation.functionals]
    if anchored_by is not None:
        sets += [np.asarray(f.anchor_points, np.float64)
                 for f in demo.annotation.objects[anchored_by].functionals
                 if f.anchor_object == object_name]
    elif annotation.gripper_keypoint is not None:
        sets.append(np.asarray(annotation.gripper_keypoint, np.float64)[None])
    return sets


def relative_scale_factor(mesh_j: trimesh.Trimesh, mesh_a: trimesh.Trimesh,
                          scale: float) -> float:
    """The uniform factor that makes mesh_j's bbox diagonal `scale` x mesh_a's."""
    return scale * float(np.linalg.norm(mesh_a.extents)) / float(
        np.linalg.norm(mesh_j.extents))


def scaled_substitution(plugged, j: int, scale: float, demo, object_name: str,
                        mapped: np.ndarray, anchored_by: str | None = None) -> Substitution:
    """Library shape j scaled so its bbox diagonal is `scale` x that of S_a, uniformly
    about its canonical origin (which keeps its base on z = 0 and its body axis); the
    mapped keypoints scale with it. mapped: [M, 3] W_aj of the stacked
    `mapped_point_sets(demo, object_name, anchored_by)`. For an anchor object the anchor
    points go to `anchor_points` of the returned substitution (`attach_anchor` joins it
    to the main one)."""
    library = plugged.library
    record = library.records[j]
    factor = relative_scale_factor(record.mesh, plugged.record.mesh, scale)
    mesh = record.mesh.copy()
    mesh.apply_scale(factor)
    sizes = [len(p) for p in mapped_point_sets(demo, object_name, anchored_by)]
    sets = np.split(np.asarray(mapped) * factor, np.cumsum(sizes)[:-1])
    functionals = demo.annotation.objects[object_name].functionals
    own, rest = tuple(sets[:len(functionals)]), sets[len(functionals):]
    grip = rest[0][0] if rest and anchored_by is None else None
    return Substitution(object_name=object_name, shape_name=record.name, mesh=mesh,
                        functional_points=own, gripper_keypoint=grip, scale=scale,
                        scale_factor=factor,
                        anchor_points=tuple(rest) if anchored_by is not None else ())


def attach_anchor(demo, main: Substitution, anchor: Substitution) -> Substitution:
    """main with its anchor object substituted: anchor_points per main functional (None
    where a functional anchors to nothing, or to another object)."""
    functionals = demo.annotation.objects[main.object_name].functionals
    mapped = iter(anchor.anchor_points)
    per_functional = tuple(next(mapped) if f.anchor_object == anchor.object_name else None
                           for f in functionals)
    return dataclasses.replace(main, anchor=anchor, anchor_points=per_functional)


def choose_object(demo, category: str, requested: str = "") -> str:
    """The annotated demo object to substitute."""
    annotated = demo.annotation.objects
    if requested:
        if requested not in annotated:
            raise GenerationError(f"{demo.root}: object '{requested}' is not annotated; "
                                  "annotated: " + ", ".join(annotated))
        return requested
    matches = [n for n, o in annotated.items() if o.category == category and o.functionals]
    if not matches:
        raise GenerationError(f"{demo.root}: no annotated object of category '{category}' "
                              "(the library's) with functionals; annotated: "
                              + ", ".join(f"{n} ({o.category})" for n, o in annotated.items()))
    gripped = [n for n in matches if annotated[n].gripped]
    return (gripped or matches)[0]


def resolve_shapes(library, names: Sequence[str], include_template: bool) -> list[int]:
    if list(names) in ([], ["all"]):
        return list(range(0 if include_template else 1, library.num_shapes))
    out = []
    for name in names:
        try:
            out.append(library.index(int(name) if str(name).isdigit() else name))
        except ShapeGenError as error:
            raise GenerationError(f"shapes: {error}") from None
    return out


@dataclasses.dataclass(frozen=True)
class AnchorSource:
    """An anchor object (pour_water's static mug) substituted from its own library.

    Episode k of a run gets anchor shape indices[k % n] at scales[(k // n) % len(scales)]
    (n = len(indices)), so every (anchor shape, scale) pair is used before any repeats.

    Attributes:
      plugged: the recorded anchor object plugged into its library.
      object_name: the anchor object's name in the demo.
      anchored_by: the object whose functionals anchor to it.
      indices: anchor-library shape indices; scales: relative bbox diagonals.
      library_dir: where the anchor library was loaded from (for metrics).
    """

    plugged: object
    object_name: str
    anchored_by: str
    indices: tuple[int, ...]
    scales: tuple[float, ...] = (1.0,)
    library_dir: str = ""

    def pick(self, episode: int) -> tuple[int, int, float]:
        """(row in indices, shape index, scale) of the k-th episode."""
        row = episode % len(self.indices)
        scale = self.scales[(episode // len(self.indices)) % len(self.scales)]
        return row, self.indices[row], scale


def anchor_objects(demo, object_name: str) -> list[str]:
    """Objects that object_name's functionals anchor to, in order of first use."""
    functionals = demo.annotation.objects[object_name].functionals
    return list(dict.fromkeys(f.anchor_object for f in functionals if f.anchor_object))


def substitutions(demo, plugged, object_name: str, indices: Sequence[int],
                  scales: Sequence[float], anchor: AnchorSource | None = None,
                  timings: dict | None = None) -> Iterator[Substitution]:
    """Step 1 for every (shape, scale), shapes outer: W_aj of all keypoints of all
    shapes in one vmapped call (and of the anchor's through its own library)."""
    timings = timings if timings is not None else {}
    for scale in scales:
        if scale <= 0:
            raise GenerationError(f"scales: must be > 0, got {scale}")
    began = time.perf_counter()
    stacked = np.concatenate(mapped_point_sets(demo, object_name), 0)
    mapped_all = np.asarray(plugged.map_points(stacked, list(indices)))  # [J, M, 3]
    if anchor is not None:
        anchor_stacked = np.concatenate(mapped_point_sets(demo, anchor.object_name,
                                                          anchored_by=object_name), 0)
        anchor_mapped = np.asarray(anchor.plugged.map_points(anchor_stacked,
                                                             list(anchor.indices)))
    timings["correspondence"] = timings.get("correspondence", 0.0) + (
        time.perf_counter() - began)
    episode = 0
    for row, j in enumerate(indices):
        for scale in scales:
            sub = scaled_substitution(plugged, j, scale, demo, object_name, mapped_all[row])
            if anchor is not None:
                anchor_row, m, anchor_scale = anchor.pick(episode)
                sub = attach_anchor(demo, sub, scaled_substitution(
                    anchor.plugged, m, anchor_scale, demo, anchor.object_name,
                    anchor_mapped[anchor_row], anchored_by=object_name))
            episode += 1
            yield sub


def episode_metadata(demo, substitution: Substitution, plan: EpisodePlan,
                     config: GenerateConfig, length: int) -> dict:
    functionals = demo.annotation.objects[substitution.object_name].functionals
    anchor = substitution.anchor
    return {
        "source_demo": str(demo.root), "object": substitution.object_name,
        "shape": substitution.shape_name, "scale": substitution.scale,
        "scale_factor": substitution.scale_factor, "frames": length,
        "nofwa": config.nofwa, "nogac": config.nogac,
        "tstamps": [f.tstamp for f in functionals],
        "modes": [f.mode for f in functionals],
        "alignments": plan.keyframes.tolist(), "anchor_alignments": plan.anchor_keyframes.tolist(),
        "gripper_keypoint": (None if substitution.gripper_keypoint is None
                             else np.asarray(substitution.gripper_keypoint).tolist()),
        "max_gripper_offset_m": float(np.linalg.norm(plan.offsets, axis=1).max()),
        "anchor_object": None if anchor is None else anchor.object_name,
        "anchor_shape": None if anchor is None else anchor.shape_name,
        "anchor_scale": None if anchor is None else anchor.scale,
        "anchor_scale_factor": None if anchor is None else anchor.scale_factor,
        "anchor_pose_t0": None if plan.anchor_poses is None else plan.anchor_poses[0].tolist(),
    }


def generate_episodes(demo, plugged, object_name: str, indices: Sequence[int],
                      scales: Sequence[float], writer: EpisodeWriter, config: GenerateConfig,
                      frames: SourceFrames | None = None, progress: bool = True,
                      anchor: AnchorSource | None = None) -> dict:
    """Steps 1-5 for every (shape, scale). Returns timings and per-episode summaries."""
    pool = sampling.SamplerPool(config.workers)
    try:
        return _generate_episodes(demo, plugged, object_name, indices, scales, writer, config,
                                  frames, progress, pool, anchor)
    finally:
        pool.close()


def _generate_episodes(demo, plugged, object_name, indices, scales, writer, config, frames,
                       progress, pool, anchor) -> dict:
    timings: dict = {}
    subs = substitutions(demo, plugged, object_name, indices, scales, anchor, timings)
    began = time.perf_counter()
    removed = [object_name] + ([anchor.object_name] if anchor is not None else [])
    frames = frames or SourceFrames(demo, removed, config.max_frames)
    if not set(removed) <= frames.object_names:
        raise GenerationError(f"the shared source frames remove {sorted(frames.object_names)}"
                              f", but this run substitutes {removed}")
    timings["decode"] = time.perf_counter() - began
    renderers: dict = {}  # the anchor's meshes repeat across episodes

    def renderer_of(mesh):
        if id(mesh) not in renderers:
            renderers[id(mesh)] = (mesh, ObjectRenderer(
                mesh, demo.camera.intrinsics, demo.camera.width, demo.camera.height,
                config.render_max_faces))
        return renderers[id(mesh)][1]

    episodes = []
    start = time.perf_counter()
    for sub in subs:
        plan = plan_episode(demo, sub, config.nofwa, config.nogac)
        t_plan = time.perf_counter()
        objects = [(renderer_of(mesh), poses) for mesh, poses in plan.objects(sub)]
        timings["plan"] = timings.get("plan", 0.0) + t_plan - start
        timings["scene"] = timings.get("scene", 0.0) + time.perf_counter() - t_plan
        points = observe_episode(frames, objects, plan.offsets, config, timings,
                                 seed=config.seed, pool=pool)
        t_write = time.perf_counter()
        length = frames.length
        writer.add_episode(points, plan.actions[:length], demo.gripper[:length],
                           episode_metadata(demo, sub, plan, config, length))
        timings["write"] = timings.get("write", 0.0) + time.perf_counter() - t_write
        renderers.pop(id(sub.mesh), None)
        episodes.append({"shape": sub.shape_name, "scale": sub.scale,
                         "anchor_shape": sub.anchor.shape_name if sub.anchor else None,
                         "seconds": time.perf_counter() - start, "frames": length,
                         "max_gripper_offset_m": float(np.linalg.norm(plan.offsets,
                                                                       axis=1).max())})
        if progress:
            extra = (f" (anchor {sub.anchor.shape_name} x{sub.anchor.scale:g})"
                     if sub.anchor else "")
            print(f"  [{len(episodes)}/{len(indices) * len(scales)}] {sub.shape_name} "
                  f"x{sub.scale:g}{extra}: {length} frames in {episodes[-1]['seconds']:.1f} s")
        start = time.perf_counter()
    return {"timings": timings, "episodes": episodes}


def run_generate(config: GenerateConfig, progress: bool = True, quick: bool = False) -> dict:
    """Loads (or makes) the demo and the library, generates every episode, writes the
    zarr, metrics.json, config.json and a figure. Returns the metrics."""
    from shapegen_jax.demo import load_demo
    from shapegen_jax.generation import builtin
    from shapegen_jax.library import ShapeLibrary

    out_dir = config.results_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    save_json(to_dict(config), out_dir / "config.json")
    began = time.perf_counter()
    demo_dir = builtin.demo_dir(config, quick=quick, progress=progress)
    demo = load_demo(demo_dir)
    # The gripped object's category first: its library is the default one. Anchor
    # objects (pour_water's static mug) come from their own library (anchor_library).
    annotated = [o for o in demo.annotation.objects.values() if o.functionals]
    categories = list(dict.fromkeys(o.category for o in sorted(
        annotated, key=lambda o: (not o.gripped, o.name))))
    library_dir = builtin.library_dir(config, categories, quick=quick, progress=progress)
    library = ShapeLibrary.load(library_dir)
    object_name = choose_object(demo, library.category, config.object)
    indices = resolve_shapes(library, config.shapes, config.include_template)
    t_loaded = time.perf_counter()
    plugged = library.plug(demo.objects[object_name].mesh, name=f"{object_name}_scan",
                           progress=progress, cache_dir=config.plug_cache or None)
    anchor = _anchor_source(demo, object_name, config, quick, progress)
    t_plugged = time.perf_counter()
    writer = EpisodeWriter(config.zarr_path(), config.num_points, append=config.append,
                           action_is_next=config.action_is_next)
    result = generate_episodes(demo, plugged, object_name, indices, config.scales, writer,
                               config, progress=progress, anchor=anchor)
    seconds_generate = time.perf_counter() - t_plugged
    frames = sum(e["frames"] for e in result["episodes"])
    figure = None
    if config.figure:
        from shapegen_jax.generation.figures import episode_figure
        figure = episode_figure(demo, config.zarr_path(), writer.num_episodes - len(
            result["episodes"]), out_dir, config)
    metrics = {
        "demo": str(demo.root), "library": str(library_dir), "object": object_name,
        "anchor_object": anchor.object_name if anchor else None,
        "anchor_library": anchor.library_dir if anchor else None,
        "zarr": str(config.zarr_path()), "episodes": len(result["episodes"]),
        "frames": frames, "num_points": config.num_points, "sampling": config.sampling,
        "nofwa": config.nofwa, "nogac": config.nogac,
        "seconds_load": t_loaded - began, "seconds_plug": t_plugged - t_loaded,
        "plug_cached": plugged.cached,
        "seconds_generate": seconds_generate,
        "fps": frames / max(seconds_generate, 1e-9),
        "timings": result["timings"], "per_episode": result["episodes"],
        "figure": figure,
    }
    save_json(metrics, out_dir / "metrics.json")
    return metrics


def _anchor_source(demo, object_name: str, config: GenerateConfig, quick: bool,
                   progress: bool) -> AnchorSource | None:
    """The anchor object of object_name's functionals, plugged into its own library
    (built if missing, like the main one), or None (no anchor, or anchor_library
    "none"). Only one anchor object is supported: the paper's pour_water has one."""
    from shapegen_jax.generation import builtin
    from shapegen_jax.library import ShapeLibrary

    names = anchor_objects(demo, object_name)
    if not names or config.anchor_library == "none":
        return None
    if len(names) > 1:
        raise GenerationError(f"{demo.root}: {object_name}'s functionals anchor to "
                              f"{names}; only one anchor object is supported")
    name = names[0]
    category = demo.annotation.objects[name].category
    where = dataclasses.replace(config, library=config.anchor_library)
    library_dir = builtin.library_dir(where, [category], quick=quick, progress=progress)
    library = ShapeLibrary.load(library_dir)
    if library.category != category:
        raise GenerationError(f"anchor_library: {library_dir} holds {library.category} "
                              f"shapes, but anchor object '{name}' is a {category}")
    plugged = library.plug(demo.objects[name].mesh, name=f"{name}_scan", progress=progress,
                           cache_dir=config.plug_cache or None)
    return AnchorSource(plugged=plugged, object_name=name, anchored_by=object_name,
                        indices=tuple(resolve_shapes(library, ("all",), False)),
                        scales=tuple(config.scales), library_dir=str(library_dir))
