"""The annotation tool: click the paper's annotation.json on the scanned meshes, in the
browser (viser), and save it through the project's validator.

    tool = AnnotationTool(load_recording("demos/hang_mug_0"), start_server("127.0.0.1", 8080))

The page shows, in the robot base frame:
  - the demo's scene at the current frame: the depth image back-projected through the
    intrinsics, each object's scanned mesh posed by poses/ (with its keypoints), and
    the gripper (EE frame and fingers) from actions.npy and gripper.npy;
  - beside it, each object's mesh S_a in its canonical frame, the surface one clicks.
    A click is cast against the mesh (open3d), and the hit is stored in the mesh FILE's
    frame, metres, which is what annotation.json holds (demo/annotation.py).

The GUI: a frame slider and play button (the current frame is the tstamp a new entry
gets); the object; what a click places (the gripper keypoint, the selected entry's
points, or its anchor points); the entries (add at this frame, move to this frame,
mode, anchor object, delete, remove the last point); undo (every edit); save.

Save validates with demo.with_annotation, the validator load_demo uses, and writes
atomically (demo.write_annotation); an invalid annotation shows the validator's one-line
message and nothing is written. The tool warns when the gripper keypoint is far from the
fingers at grasp time, the mistake users make most.

With a Preview (--library), the clicked points are mapped through the plugged warp onto
a chosen library shape at a chosen scale, and the shape is drawn where function-aware
alignment puts it at the current frame: generation's own steps 1-2 (substitution.py,
planning.py), so the preview is what generate.py will make.
"""

from __future__ import annotations

import dataclasses
import html
import json
from pathlib import Path
import threading
from typing import Callable

import numpy as np
import open3d as o3d
import trimesh

from shapegen_jax.browser import scene as S
from shapegen_jax.browser.draft import DITTO, ENTRY_MODES, AnnotationDraft
from shapegen_jax.demo import with_annotation, write_annotation
from shapegen_jax.demo.annotation import read_json
from shapegen_jax.demo.schema import ANNOTATION_FILE, SourceDemo
from shapegen_jax.errors import ShapeGenError
from shapegen_jax.generation.planning import plan_episode
from shapegen_jax.generation.substitution import PointMapper, substitutions
from shapegen_jax.geometry import transforms as T
from shapegen_jax.geometry.raycast import raycasting_scene

# What a click on a mesh places.
TARGET_GRIPPER, TARGET_POINTS, TARGET_ANCHOR = "gripper keypoint", "entry points", "anchor points"
TARGETS = (TARGET_GRIPPER, TARGET_POINTS, TARGET_ANCHOR)
NO_ANCHOR = "(no anchor)"
NO_ENTRY = "(no entries)"
# A gripper keypoint farther than this from the finger pads' centre at grasp time is
# probably on the wrong part (the built-in demos: 0.2 mm for the mug's handle, 18 mm
# for the kettle's, grasped near its end).
GRIPPER_KEYPOINT_WARNING = 0.03
# Clickable meshes stand this far beside the scene (m), and this far apart.
MESH_ROW_GAP, MESH_SPACING = 0.15, 0.05
SCENE_MARGIN = 0.15   # m of scene drawn around the objects


def grasp_frame(widths: np.ndarray) -> int | None:
    """The first frame at which the gripper is closed (within 1 mm of its narrowest
    opening), or None when it never closes (range under 5 mm)."""
    widths = np.asarray(widths, np.float64)
    if widths.max() - widths.min() < 0.005:
        return None
    return int(np.argmax(widths <= widths.min() + 0.001))


@dataclasses.dataclass
class Preview:
    """A library to preview the alignment on: `plug()` returns S_a's PluggedShape (made
    on first use; the run plugs through the plug cache).

    Attributes:
      names: the library's shape names (index = library index).
      category: the library's category (the demo object it substitutes).
      plug: object name -> PointMapper, called once per object.
    """

    names: list
    category: str
    plug: Callable[[str], PointMapper]
    _plugged: dict = dataclasses.field(default_factory=dict)

    def plugged(self, object_name: str) -> PointMapper:
        if object_name not in self._plugged:
            self._plugged[object_name] = self.plug(object_name)
        return self._plugged[object_name]


class AnnotationTool:
    """The annotation page of one demo (module docstring) on a viser server."""

    def __init__(self, recording: SourceDemo, server, annotation_path: Path | None = None,
                 preview: Preview | None = None):
        self.recording = recording
        self.server = server
        self.path = Path(annotation_path or recording.root / ANNOTATION_FILE)
        self.preview = preview
        if self.path.exists():
            self.draft = AnnotationDraft.from_json(read_json(self.path))
        else:
            self.draft = AnnotationDraft.empty({n: o.category
                                                for n, o in recording.objects.items()})
        self.names = list(recording.objects)
        self.grasp = grasp_frame(recording.gripper)
        self._casters = {name: raycasting_scene(obj.mesh.vertices, obj.mesh.faces)
                         for name, obj in recording.objects.items()}
        self._mesh_frames = self._lay_out_meshes()
        lo, hi = self._view_box()
        S.frame_view(server, lo, hi)
        # The cloud is cut to the objects' surroundings: the whole table would hide them.
        self._cloud_box = (lo - [SCENE_MARGIN, SCENE_MARGIN, 0.05], hi + SCENE_MARGIN)
        self._syncing = False   # GUI values being set by the tool, not by the user
        self._lock = threading.RLock()
        self.messages: list[str] = []
        self._warning: str | None = None   # the gripper keypoint warning last shown
        self._build_gui()
        self._draw_meshes()
        self.player.show(0)
        self._sync_gui()

    def close(self) -> None:
        """Stops the playback thread (the server is the caller's)."""
        self.player.close()

    # -------------------------------------------------------------------- the scene

    def _lay_out_meshes(self) -> dict[str, np.ndarray]:
        """name -> [4, 4] canonical mesh frame -> base: a row beside the scene, at the
        height of the table top (the lowest object base in the first frame)."""
        rec = self.recording
        base_poses = {n: rec.camera.T_c2b @ o.poses[0] for n, o in rec.objects.items()}
        corners = np.concatenate([T.apply(base_poses[n], _corners(o.mesh))
                                  for n, o in rec.objects.items()])
        y = corners[:, 1].max() + MESH_ROW_GAP
        x = float(np.mean(corners[:, 0]))
        z = float(corners[:, 2].min())
        frames = {}
        for name, obj in rec.objects.items():
            lo, hi = obj.mesh.bounds
            y -= lo[1]
            frames[name] = T.pose(np.eye(3), [x, y, z - lo[2]])
            y += hi[1] + MESH_SPACING
        return frames

    def _view_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) [3] base frame of the objects in the scene, the clickable row and
        the gripper's path."""
        rec = self.recording
        corners = np.concatenate(
            [T.apply(rec.camera.T_c2b @ o.poses[0], _corners(o.mesh)) for o in rec.objects.values()]
            + [T.apply(self._mesh_frames[n], _corners(o.mesh)) for n, o in rec.objects.items()]
            + [rec.actions[:, :3, 3]])
        return corners.min(0), corners.max(0)

    def _draw_meshes(self) -> None:
        scene = self.server.scene
        self.mesh_handles, self.scene_frames = {}, {}
        for name, obj in self.recording.objects.items():
            shown = S.display_mesh(obj.mesh)
            handle = S.add_mesh(scene, f"/annotate/{name}", shown,
                                **S.pose_kwargs(self._mesh_frames[name]))
            handle.on_click(lambda event, name=name: self._on_click(name, event))
            self.mesh_handles[name] = handle
            top = self._mesh_frames[name] @ T.pose(np.eye(3), [0, 0, obj.mesh.bounds[1, 2] + 0.02])
            scene.add_label(f"/annotate/{name}_label", f"{name} (click here)",
                            **S.pose_kwargs(top))
            # The posed copy in the scene: its node is moved each frame, its children
            # (mesh, keypoints) stay in the canonical frame.
            self.scene_frames[name] = scene.add_frame(f"/scene/{name}", show_axes=False)
            S.add_mesh(scene, f"/scene/{name}/mesh", shown, opacity=0.45)
        self.preview_frame = scene.add_frame("/preview", show_axes=False, visible=False)

    def _canonical(self, name: str, file_points) -> np.ndarray:
        """File-frame points [N, 3] (lists) -> canonical frame."""
        points = np.asarray(file_points, np.float64).reshape(-1, 3)
        return T.apply(self.recording.objects[name].file_to_canonical, points)

    def _keypoint_sets(self, name: str) -> dict[str, tuple[np.ndarray, tuple, float]]:
        """What to mark on object `name` (canonical points [N, 3], N may be 0): kind ->
        (points, colour, size). Every kind is always returned, so a cleared keypoint's
        marker is redrawn empty. The selected entry's points are large, the others small."""
        obj = self.draft.objects.get(name)
        selected_name, selected = self.object_name, self.entry_index
        entry = (self.draft.objects[selected_name].functionals[selected]
                 if selected is not None else None)
        gripper, others, mine, anchor = [], [], [], []
        if obj is not None:
            gripper = [] if obj.gripper_keypoint is None else [obj.gripper_keypoint]
            others = [p for i, e in enumerate(obj.functionals) if e.mode != DITTO
                      for p in e.points if not (name == selected_name and i == selected)]
        if entry is not None and name == selected_name:
            mine = entry.points
        if entry is not None and entry.anchor_object == name:
            anchor = entry.anchor_points
        return {"gripper": (self._canonical(name, gripper), S.GRIPPER_KEYPOINT_COLOR, 0.008),
                "entries": (self._canonical(name, others), (240, 150, 150), 0.005),
                "selected": (self._canonical(name, mine), S.KEYPOINT_COLOR, 0.009),
                "anchor": (self._canonical(name, anchor), S.ANCHOR_COLOR, 0.009)}

    def _draw_keypoints(self) -> None:
        scene = self.server.scene
        for name in self.names:
            for kind, (points, color, size) in self._keypoint_sets(name).items():
                S.add_points(scene, f"/annotate/{name}/{kind}", points, color, size)
                S.add_points(scene, f"/scene/{name}/{kind}", points, color, size)

    def _draw_frame(self, t: int) -> None:
        """Everything that moves with the frame: the cloud, the posed objects, the
        gripper, the preview."""
        rec = self.recording
        scene = self.server.scene
        points, colors = S.depth_cloud(rec.depth(t), rec.camera.intrinsics, rec.camera.T_c2b,
                                       rec.rgb(t), box=self._cloud_box)
        scene.add_point_cloud("/scene/cloud", points, colors, point_size=0.002)
        for name, obj in rec.objects.items():
            S.set_pose(self.scene_frames[name], rec.camera.T_c2b @ obj.poses[t])
        S.add_gripper(scene, "/scene/gripper", rec.actions[t], float(rec.gripper[t]))
        self.frame_text.value = (f"Frame **{t}** of {rec.num_frames - 1}"
                                 + (f" · grasp at frame {self.grasp}" if self.grasp is not None
                                    else ""))
        self._draw_keypoints()
        self._draw_preview(t)

    # -------------------------------------------------------------------------- GUI

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        gui.add_markdown(f"**Annotating** `{self.recording.root}`  \nsaving to "
                         f"`{self.path.name}`")
        self.frame_text = gui.add_markdown("")
        self.player = S.FramePlayer(self.server, self.recording.num_frames, self._draw_frame,
                                    fps=self.recording.camera.fps)
        with gui.add_folder("Object"):
            self.object_dropdown = gui.add_dropdown("Object", self.names)
            self.gripped_box = gui.add_checkbox("Gripped", initial_value=False)
            self.target_dropdown = gui.add_dropdown("Click places", TARGETS)
            clear = gui.add_button("Clear gripper keypoint")
        with gui.add_folder("Functionals"):
            self.entry_dropdown = gui.add_dropdown("Entry", [NO_ENTRY])
            self.mode_dropdown = gui.add_dropdown("Mode", ENTRY_MODES)
            self.anchor_dropdown = gui.add_dropdown("Anchor object", [NO_ANCHOR])
            add = gui.add_button("Add entry at this frame")
            move = gui.add_button("Move entry to this frame")
            go = gui.add_button("Go to entry's frame")
            remove_point = gui.add_button("Remove last point")
            delete = gui.add_button("Delete entry")
        undo = gui.add_button("Undo")
        save = gui.add_button("Save", color="green")
        self.status = gui.add_html("")

        self.object_dropdown.on_update(lambda _: self._user(self._sync_gui))
        self.entry_dropdown.on_update(lambda _: self._user(self._sync_gui))
        self.gripped_box.on_update(lambda _: self._user(self._set_gripped))
        self.mode_dropdown.on_update(lambda _: self._user(self._set_mode))
        self.anchor_dropdown.on_update(lambda _: self._user(self._set_anchor))
        clear.on_click(lambda _: self._user(lambda: self.draft.set_gripper_keypoint(
            self.object_name, None)))
        add.on_click(lambda _: self._user(self.add_entry))
        move.on_click(lambda _: self._user(self._move_entry))
        go.on_click(lambda _: self._user(self._go_to_entry))
        remove_point.on_click(lambda _: self._user(self._remove_last_point))
        delete.on_click(lambda _: self._user(self._delete_entry))
        undo.on_click(lambda _: self._user(self.undo))
        save.on_click(lambda _: self.save())
        if self.preview is not None:
            with gui.add_folder("Preview"):
                self.preview_box = gui.add_checkbox("Show aligned library shape",
                                                    initial_value=False)
                self.shape_dropdown = gui.add_dropdown("Shape", self.preview.names)
                self.scale_slider = gui.add_slider("Scale", min=0.6, max=1.4, step=0.05,
                                                   initial_value=1.0)
            for handle in (self.preview_box, self.shape_dropdown, self.scale_slider):
                handle.on_update(lambda _: self._user(self._preview_changed))
        self._preview_poses = None   # [L, 4, 4] the previewed shape -> camera

    @property
    def object_name(self) -> str:
        return str(self.object_dropdown.value)

    @property
    def entry_index(self) -> int | None:
        """The selected entry of the selected object. Read from the label's "#<i> "
        prefix: the rest of a label (point counts) changes with every click."""
        obj = self.draft.objects.get(self.object_name)
        value = str(self.entry_dropdown.value)
        if obj is None or not value.startswith("#"):
            return None
        index = int(value[1:].split(" ", 1)[0])
        return index if index < len(obj.functionals) else None

    def _user(self, action) -> None:
        """Runs a GUI action (not while the tool itself is setting GUI values), then
        refreshes the GUI and the keypoints; errors go to the status line."""
        if self._syncing:
            return
        with self._lock:
            try:
                action()
            except ShapeGenError as error:
                self.say(str(error), error=True)
            self._sync_gui()

    def _sync_gui(self, entry: int | None = None) -> None:
        """Sets every control from the draft (entry: the entry to select)."""
        self._syncing = True
        try:
            name = self.object_name
            obj = self.draft.objects.get(name)
            labels = self.draft.labels(name) if obj is not None else []
            if entry is None:
                entry = self.entry_index
                if entry is None and labels:
                    entry = len(labels) - 1
            if entry is not None and labels:
                entry = min(entry, len(labels) - 1)
            self.entry_dropdown.options = labels or [NO_ENTRY]
            self.entry_dropdown.value = labels[entry] if labels and entry is not None else (
                labels[0] if labels else NO_ENTRY)
            self.gripped_box.value = bool(obj.gripped) if obj is not None else False
            selected = self.entry_index
            anchors = [NO_ANCHOR] + [n for n in self.names if n != name]
            self.anchor_dropdown.options = anchors
            if selected is not None:
                current = obj.functionals[selected]
                self.mode_dropdown.value = current.mode
                self.anchor_dropdown.value = current.anchor_object or NO_ANCHOR
            else:
                self.anchor_dropdown.value = NO_ANCHOR
        finally:
            self._syncing = False
        self._draw_keypoints()
        self._check_gripper_keypoint()

    # ---------------------------------------------------------------------- editing

    def say(self, message: str, error: bool = False) -> None:
        """Shows a message on the page (and keeps it in `messages`)."""
        self.messages.append(message)
        color = "#c92a2a" if error else "#2b8a3e"
        self.status.content = (f'<div style="color:{color};font-size:0.85em;'
                               f'white-space:pre-wrap;word-break:break-word">'
                               f"{html.escape(message)}</div>")

    def _ensure_object(self, name: str) -> None:
        """An object of the demo that the file did not annotate joins the annotation
        on its first edit (an undoable step of its own)."""
        if name not in self.draft.objects:
            self.draft.add_object(name, self.recording.objects[name].category)

    def _set_gripped(self) -> None:
        self._ensure_object(self.object_name)
        self.draft.set_gripped(self.object_name, self.gripped_box.value)

    def add_entry(self) -> int:
        """A new entry of the selected object at the current frame, in the chosen mode."""
        name = self.object_name
        self._ensure_object(name)
        index = self.draft.add_functional(name, self.player.frame, str(self.mode_dropdown.value))
        self._sync_gui(entry=index)
        self.target_dropdown.value = TARGET_POINTS
        self.say(f"entry #{index} added at frame {self.player.frame}; click its points")
        return index

    def _selected(self) -> int:
        index = self.entry_index
        if index is None:
            raise ShapeGenError("no entry selected: add one first")
        return index

    def _move_entry(self) -> None:
        index = self.draft.move_functional(self.object_name, self._selected(), self.player.frame)
        self._sync_gui(entry=index)

    def _go_to_entry(self) -> None:
        entry = self.draft.objects[self.object_name].functionals[self._selected()]
        self.player.show(entry.tstamp)

    def _remove_last_point(self) -> None:
        anchor = self.target_dropdown.value == TARGET_ANCHOR
        if not self.draft.remove_last_point(self.object_name, self._selected(), anchor=anchor):
            self.say("the entry has no points to remove")

    def _delete_entry(self) -> None:
        self.draft.delete_functional(self.object_name, self._selected())

    def _set_mode(self) -> None:
        index = self.entry_index
        if index is not None:
            self.draft.set_mode(self.object_name, index, str(self.mode_dropdown.value))

    def _set_anchor(self) -> None:
        index = self.entry_index
        if index is not None:
            value = str(self.anchor_dropdown.value)
            self.draft.set_anchor(self.object_name, index, None if value == NO_ANCHOR else value)

    def undo(self) -> None:
        self.say("undone" if self.draft.undo() else "nothing to undo")

    def pick(self, name: str, origin, direction) -> np.ndarray | None:
        """Where a ray (base frame) first hits object `name`'s clickable mesh: the
        canonical point [3], or None for a miss."""
        to_mesh = T.invert(self._mesh_frames[name])
        o = T.apply(to_mesh, np.asarray(origin, np.float64)[None])[0]
        d = to_mesh[:3, :3] @ np.asarray(direction, np.float64)
        d /= np.linalg.norm(d)
        rays = o3d.core.Tensor(np.concatenate([o, d])[None].astype(np.float32))
        hit = float(self._casters[name].cast_rays(rays)["t_hit"].numpy()[0])
        return None if not np.isfinite(hit) else o + hit * d

    def click(self, name: str, origin, direction) -> np.ndarray | None:
        """A click on object `name`'s mesh: the hit is placed as the chosen target.
        Returns the placed point (mesh-file frame, metres) or None."""
        canonical = self.pick(name, origin, direction)
        if canonical is None:
            return None
        obj = self.recording.objects[name]
        point = T.apply(T.invert(obj.file_to_canonical), canonical[None])[0]
        target = self.target_dropdown.value
        if target == TARGET_GRIPPER:
            self._syncing = True
            self.object_dropdown.value = name
            self._syncing = False
            self._ensure_object(name)
            self.draft.set_gripper_keypoint(name, point)
            self.say(f"gripper keypoint of {name}: {np.round(point, 4).tolist()}")
        else:
            index = self._selected()
            entry = self.draft.objects[self.object_name].functionals[index]
            wanted = self.object_name if target == TARGET_POINTS else entry.anchor_object
            if wanted is None:
                raise ShapeGenError("the entry has no anchor object; choose one first")
            if name != wanted:
                raise ShapeGenError(f"these are {wanted}'s points: click {wanted}, not {name}")
            if entry.mode == DITTO:
                raise ShapeGenError("a ditto entry copies the previous entry's points; "
                                    "choose simple or rigid to click new ones")
            self.draft.add_point(self.object_name, index, point,
                                 anchor=target == TARGET_ANCHOR)
            self.say(f"point {np.round(point, 4).tolist()} added to entry #{index}")
        return point

    def _on_click(self, name: str, event) -> None:
        self._user(lambda: self.click(name, event.ray_origin, event.ray_direction))

    def _check_gripper_keypoint(self) -> str | None:
        """The warning when a gripper keypoint is far from the finger pads at grasp
        time (shown on the page), or None."""
        rec = self.recording
        if self.grasp is None:
            return None
        for name, obj in self.draft.objects.items():
            if obj.gripper_keypoint is None or name not in rec.objects:
                continue
            t = self.grasp
            keypoint = T.apply(rec.camera.T_c2b @ rec.objects[name].poses[t],
                               self._canonical(name, obj.gripper_keypoint))[0]
            pads = S.fingertips(rec.actions[t], float(rec.gripper[t])).mean(0)
            distance = float(np.linalg.norm(keypoint - pads))
            if distance > GRIPPER_KEYPOINT_WARNING:
                warning = (f"warning: {name}'s gripper keypoint is {100 * distance:.1f} cm "
                           f"from the fingers at grasp time (frame {t}); it should be "
                           "where the fingers hold the object")
                if warning != self._warning:   # once per new warning, not on every edit
                    self.say(warning, error=True)
                self._warning = warning
                return warning
        self._warning = None
        return None

    # ------------------------------------------------------------------------ saving

    def validated(self) -> SourceDemo:
        """The demo with the draft as its annotation, through the project's validator
        (raises DemoFormatError)."""
        data = json.loads(json.dumps(self.draft.to_json()))
        return with_annotation(self.recording, data, self.path)

    def save(self) -> bool:
        """Validates and writes annotation.json atomically; an invalid draft shows the
        validator's message and writes nothing. Returns whether it was written."""
        with self._lock:
            try:
                self.validated()
            except ShapeGenError as error:
                self.say(f"not saved: {error}", error=True)
                return False
            write_annotation(self.path, self.draft.to_json())
            self.say(f"saved {self.path}")
            return True

    # ----------------------------------------------------------------------- preview

    def show_preview(self, shape: str, scale: float = 1.0) -> None:
        """Turns the preview on for a library shape (name) at a scale."""
        self._syncing = True
        try:
            self.shape_dropdown.value = shape
            self.scale_slider.value = float(scale)
            self.preview_box.value = True
        finally:
            self._syncing = False
        self._user(self._preview_changed)

    def _preview_changed(self) -> None:
        self._preview_poses = None
        self._draw_preview(self.player.frame)

    def _draw_preview(self, t: int) -> None:
        if self.preview is None:
            return
        self.preview_frame.visible = bool(self.preview_box.value)
        if not self.preview_box.value:
            return
        if self._preview_poses is None:
            try:
                substitution, poses = self._aligned()
            except ShapeGenError as error:
                self.say(f"no preview: {error}", error=True)
                self.preview_box.value = False
                return
            self._preview_poses = poses
            scene = self.server.scene
            S.add_mesh(scene, "/preview/mesh", S.display_mesh(substitution.mesh),
                       color=(250, 140, 60),
                       opacity=0.8)
            mapped = [p for p in substitution.functional_points if p is not None]
            S.add_points(scene, "/preview/keypoints", np.concatenate(mapped) if mapped
                         else np.zeros((0, 3)), S.KEYPOINT_COLOR)
        S.set_pose(self.preview_frame, self.recording.camera.T_c2b @ self._preview_poses[t])

    def _aligned(self):
        """(substitution, [L, 4, 4] poses -> camera) of the chosen shape and scale,
        from the draft as it is now (validated first)."""
        demo = self.validated()
        candidates = [n for n, o in demo.annotation.objects.items()
                      if o.category == self.preview.category and o.functionals]
        if not candidates:
            raise ShapeGenError(f"no annotated {self.preview.category} with functionals")
        name = candidates[0]
        self.say(f"plugging {name} into the library (first preview only)...")
        plugged = self.preview.plugged(name)
        j = self.preview.names.index(str(self.shape_dropdown.value))
        substitution = next(substitutions(demo, plugged, name, [j],
                                          [float(self.scale_slider.value)]))
        plan = plan_episode(demo, substitution)
        self.say(f"preview: {substitution.shape_name} at scale {substitution.scale:.2f}")
        return substitution, plan.poses


def _corners(mesh: trimesh.Trimesh) -> np.ndarray:
    """[8, 3] the corners of the mesh's axis-aligned bounding box."""
    return trimesh.bounds.corners(mesh.bounds)


__all__ = ["AnnotationTool", "GRIPPER_KEYPOINT_WARNING", "Preview", "TARGETS", "grasp_frame"]
