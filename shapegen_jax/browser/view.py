"""The viewer: plays the episodes of a generated zarr, of a source-demo folder, or of the
closed-loop rollouts eval_policy writes, in the browser (viser).

    viewer = Viewer([open_episodes("generated/hang_mug_0.zarr")], start_server("127.0.0.1", 8080))

Each frame shows the stored point cloud (base frame, coloured by height), the end
effector's pose as a frame with the fingers at the recorded width, and the width. An
episode selector shows each episode's metadata (source demo, shape, scale, plug losses
of W_a0; for a rollout its verdict and failure reason). A second selector puts another
episode beside the first, for example the source and one generated from it; both play
on the same frame slider (each clipped to its own length).
"""

from __future__ import annotations

import dataclasses
import html
from pathlib import Path
from typing import Sequence

import numpy as np
import zarr

from shapegen_jax.browser import scene as S
from shapegen_jax.demo import load_recording
from shapegen_jax.demo.schema import ANNOTATION_FILE, META_FILE
from shapegen_jax.errors import DatasetError
from shapegen_jax.generation import sampling
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import cropped_clouds
from shapegen_jax.generation.writer import pose_rows, rows_to_poses
from shapegen_jax.policy.dataset import read_zarr

NONE = "(none)"
# The second episode stands beside the first along +y, its cloud's width plus this (m).
SIDE_BY_SIDE_GAP = 0.1
# Metadata fields the panel shows first, in this order (the rest follow).
FIRST_FIELDS = ("source_demo", "shape", "scale", "plug_losses", "success", "reason", "layout",
                "steps", "policy", "object", "frames")


@dataclasses.dataclass
class Episodes:
    """Episodes of one PATH (a zarr or a demo folder).

    Attributes:
      path: where they were read from.
      ends: [E] cumulative frame counts.
      metadata: per episode, a dict (the zarr's .zattrs "episodes", or the demo's).
      states: [T, 10] pose rows (writer.POSE_LAYOUT) of every frame.
      clouds: lazily indexed [T, N, 3] clouds (zarr array), or a callable t -> [N, 3].
    """

    path: Path
    ends: np.ndarray
    metadata: list
    states: np.ndarray
    clouds: object

    @property
    def num_episodes(self) -> int:
        return len(self.ends)

    def length(self, episode: int) -> int:
        return int(self.ends[episode] - (self.ends[episode - 1] if episode else 0))

    def frame(self, episode: int, t: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(cloud [N, 3] base frame, EE pose [4, 4], width m) of frame t of an episode."""
        index = int((self.ends[episode - 1] if episode else 0) + t)
        cloud = self.clouds(index) if callable(self.clouds) else np.asarray(self.clouds[index])
        row = self.states[index]
        return cloud, rows_to_poses(row[None])[0], float(row[-1])

    def label(self, episode: int) -> str:
        """'hang_mug_0.zarr #3: mug_07 x1.2' or, for a rollout, with its verdict."""
        meta = self.metadata[episode] if episode < len(self.metadata) else {}
        text = f"{self.path.name} #{episode}"
        if meta.get("rollout"):
            verdict = "success" if meta.get("success") else f"fail ({meta.get('reason')})"
            return f"{text}: shape {meta.get('shape')} at {meta.get('layout')}, {verdict}"
        if meta.get("source"):
            return f"{text}: source {Path(str(meta.get('source_demo', ''))).name}"
        if "shape" in meta:
            return f"{text}: {meta['shape']} x{meta.get('scale', 1.0):g}"
        return text


def open_zarr(path: str | Path) -> Episodes:
    """A generated (or source, or rollouts) zarr; DatasetError names what is wrong."""
    path = Path(path)
    points, state, _, ends = read_zarr(path, absolute_actions=False)
    episodes = zarr.open_group(str(path), mode="r").attrs.get("episodes", [])
    return Episodes(path, ends, list(episodes), state, points)


def open_demo(path: str | Path) -> Episodes:
    """A source-demo folder as one episode: each frame's depth back-projected, cropped
    and sampled as the source zarr stores it (generation/source.py), the recorded EE
    poses and widths.
    The annotation is not needed (the viewer also opens demos not yet annotated)."""
    recording = load_recording(path)
    config = GenerationConfig()
    states = pose_rows(np.asarray(recording.actions), recording.gripper)

    def cloud(t: int) -> np.ndarray:   # as generation/source.py stores a source frame
        points = cropped_clouds(recording.depth(t)[None], recording, config)[0]
        return sampling.downsample(points, config.num_points, config.sampling,
                                   config.oversample, seed=config.seed + t)

    meta = {"source_demo": str(recording.root), "task": recording.task,
            "objects": {n: o.category for n, o in recording.objects.items()},
            "frames": recording.num_frames, "source": True,
            "annotated": (recording.root / ANNOTATION_FILE).is_file()}
    return Episodes(Path(path), np.array([recording.num_frames]), [meta], states, cloud)


def open_episodes(path: str | Path) -> Episodes:
    """A zarr (a folder with .zgroup) or a demo folder (with meta.json)."""
    path = Path(path)
    if (path / ".zgroup").is_file():
        return open_zarr(path)
    if (path / META_FILE).is_file():
        return open_demo(path)
    raise DatasetError(f"{path}: neither a zarr (no .zgroup) nor a demo folder (no {META_FILE})")


def metadata_html(meta: dict) -> str:
    """An episode's metadata as an HTML table, the FIRST_FIELDS first; long arrays
    (alignment matrices) are summarised by their shape."""
    keys = [k for k in FIRST_FIELDS if k in meta] + [k for k in meta if k not in FIRST_FIELDS]
    rows = []
    for key in keys:
        value = meta[key]
        if isinstance(value, dict):
            value = ", ".join(f"{k} {_short(v)}" for k, v in value.items())
        elif isinstance(value, list) and value and isinstance(value[0], list):
            value = f"[{len(value)} x {np.asarray(value).shape[1:]}]"
        else:
            value = _short(value)
        rows.append(f"<tr><td><b>{html.escape(str(key))}</b></td>"
                    f"<td>{html.escape(str(value))}</td></tr>")
    return ('<table style="font-size:0.8em;border-collapse:collapse">' + "".join(rows)
            + "</table>")


def _short(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


class Viewer:
    """The viewer page of one or more PATHs' episodes (module docstring)."""

    def __init__(self, sources: Sequence[Episodes], server):
        self.sources = list(sources)
        self.server = server
        self.choices: dict[str, tuple[Episodes, int]] = {}
        for src in self.sources:
            for e in range(src.num_episodes):
                label = src.label(e)
                if label in self.choices:   # two PATHs of one name, in different folders
                    label = f"{label} ({src.path.parent})"
                self.choices[label] = (src, e)
        labels = list(self.choices)
        gui = server.gui
        gui.configure_theme(control_width="large")
        gui.add_markdown("**Viewing** " + ", ".join(f"`{s.path}`" for s in self.sources))
        self.frame_text = gui.add_markdown("")
        self.player = S.FramePlayer(server, 1, self._draw)
        self.first = gui.add_dropdown("Episode", labels)
        self.first_meta = gui.add_html("")
        self.second = gui.add_dropdown("Beside it", [NONE] + labels)
        self.second_meta = gui.add_html("")
        self._selecting = False   # select() sets both selectors, then draws once
        self.first.on_update(lambda _: self._selecting or self._episodes_changed())
        self.second.on_update(lambda _: self._selecting or self._episodes_changed())
        src, e = self.chosen()[0]
        cloud = src.frame(e, 0)[0]
        lo, hi = np.percentile(cloud, 2, axis=0), np.percentile(cloud, 98, axis=0)
        offset = float(hi[1] - lo[1]) + SIDE_BY_SIDE_GAP
        self.panes = {"a": server.scene.add_frame("/a", show_axes=False),
                      "b": server.scene.add_frame("/b", show_axes=False,
                                                  position=(0.0, offset, 0.0))}
        # Room for the arm above the table, and for a second episode when there can be one.
        S.frame_view(server, lo, hi + [0.0, offset if len(labels) > 1 else 0.0, 0.2],
                     distance=1.1)
        self._episodes_changed()

    def close(self) -> None:
        """Stops the playback thread (the server is the caller's)."""
        self.player.close()

    def chosen(self) -> list[tuple[Episodes, int]]:
        """The episodes on show: the first, and the second when one is chosen."""
        out = [self.choices[self.first.value]]
        if self.second.value != NONE:
            out.append(self.choices[self.second.value])
        return out

    def select(self, first: str, second: str = NONE) -> None:
        """Chooses the episodes by label (what the selectors do), drawing once."""
        self._selecting = True
        try:
            self.first.value = first
            self.second.value = second
        finally:
            self._selecting = False
        self._episodes_changed()

    def _episodes_changed(self) -> None:
        chosen = self.chosen()
        self.player.set_num_frames(max(src.length(e) for src, e in chosen))
        src, e = chosen[0]
        self.first_meta.content = metadata_html(src.metadata[e] if e < len(src.metadata)
                                                    else {})
        if len(chosen) > 1:
            src, e = chosen[1]
            self.second_meta.content = metadata_html(
                src.metadata[e] if e < len(src.metadata) else {})
        else:
            self.second_meta.content = ""
        self.panes["b"].visible = len(chosen) > 1
        for pane, (src, e) in zip(("a", "b"), chosen):
            self.server.scene.add_label(f"/{pane}/label", src.label(e),
                                        position=self._label_position(src, e))
        self.player.show(min(self.player.frame, self.player.num_frames - 1))

    @staticmethod
    def _label_position(src: Episodes, episode: int) -> np.ndarray:
        """Above the far edge of the episode's first cloud."""
        cloud = src.frame(episode, 0)[0]
        return np.array([np.percentile(cloud[:, 0], 98), np.median(cloud[:, 1]),
                         np.percentile(cloud[:, 2], 98) + 0.1])

    def _draw(self, t: int) -> None:
        scene = self.server.scene
        widths = []
        for pane, (src, e) in zip(("a", "b"), self.chosen()):
            frame = min(t, src.length(e) - 1)
            cloud, pose, width = src.frame(e, frame)
            scene.add_point_cloud(f"/{pane}/cloud", cloud.astype(np.float32),
                                  S.height_colors(cloud), point_size=0.004)
            S.add_gripper(scene, f"/{pane}/gripper", pose, width)
            widths.append(f"{src.label(e)}: frame {frame}, width {1000 * width:.1f} mm")
        self.frame_text.value = "  \n".join(widths)


__all__ = ["Episodes", "Viewer", "metadata_html", "open_demo", "open_episodes", "open_zarr"]
