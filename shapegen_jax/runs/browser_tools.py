"""The runs behind `experiments/annotate.py` and `experiments/view.py`: a viser server on
host:port with the annotation tool or the viewer (shapegen_jax/browser/).

    python experiments/annotate.py --demo demos/hang_mug_0 [--library libraries/mug]
    python experiments/view.py generated/hang_mug_0.zarr [--compare demos/hang_mug_0]

Both serve until Ctrl-C (or for --seconds). With --screenshot PATH they open the page
in headless Chromium, write a PNG and exit: how the README's pictures are made, and a
check that the page draws on a machine without a display.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

from shapegen_jax.browser.annotate import AnnotationTool, Preview
from shapegen_jax.browser.headless import HeadlessBrowser
from shapegen_jax.browser.scene import start_server, url
from shapegen_jax.browser.view import NONE, Viewer, open_episodes
from shapegen_jax.demo import load_recording
from shapegen_jax.errors import ConfigError
from shapegen_jax.library import ShapeLibrary
from shapegen_jax.runs import inputs
from shapegen_jax.runs.workspace import Workspace

# Seconds the page is given to draw after connecting, before a screenshot.
SCREENSHOT_SETTLE = 2.0


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """Where the page is served, and how long (both tools' configs extend it)."""

    host: str = "127.0.0.1"  # address to serve on; 0.0.0.0 serves other machines too.
    port: int = 8080  # TCP port; 0 picks a free one (viser moves on if it is taken).
    seconds: float = 0.0  # serve this long, then exit; 0: until Ctrl-C.
    screenshot: str = ""  # open the page in headless Chromium, write this PNG and exit.
    width: int = 1280  # screenshot width (CSS pixels).
    height: int = 800  # screenshot height.


@dataclasses.dataclass(frozen=True)
class AnnotateConfig(ServeConfig):
    """python experiments/annotate.py --demo demos/hang_mug_0"""

    demo: str = ""  # demo folder to annotate; "": the built-in demo of `task` (made if missing).
    task: str = "hang_mug"  # built-in demo's task when demo is "".
    annotation: str = ""  # file to open (if it exists) and save; "": <demo>/annotation.json.
    library: str = ""  # Shape Library folder for the alignment preview; "": no preview.
    frame: int = 0  # the frame shown at the start.
    preview_shape: str = ""  # a library shape previewed from the start (needs --library); "": none.
    preview_scale: float = 1.0  # its scale (bounding-box diagonal relative to the demo object's).


@dataclasses.dataclass(frozen=True)
class ViewConfig(ServeConfig):
    """python experiments/view.py generated/hang_mug_0.zarr"""

    path: str = ""  # a generated zarr, a rollouts zarr or a demo folder (also the first argument).
    compare: tuple[str, ...] = ()  # more zarrs or demo folders whose episodes can be shown beside.
    rollouts: str = ""  # eval_policy's rollouts_<policy>.zarr (or its out_dir): closed-loop rollouts with verdicts.
    episode: int = 0  # the episode shown first (index in the selector, all PATHs' episodes in order).
    beside: int = -1  # the episode shown beside it at the start; -1: none.
    frame: int = 0  # the frame shown at the start.


def _serve(server, config: ServeConfig, what: str) -> Path | None:
    """Serves until Ctrl-C / config.seconds, or writes the screenshot. Returns it."""
    try:
        if config.screenshot:
            with HeadlessBrowser(config.width, config.height) as browser:
                browser.open(server)
                time.sleep(SCREENSHOT_SETTLE)
                return browser.screenshot(config.screenshot)
        print(f"{what}: open {url(server)} in a browser (Ctrl-C stops)")
        began = time.monotonic()
        while not config.seconds or time.monotonic() - began < config.seconds:
            time.sleep(0.2)
        return None
    except KeyboardInterrupt:
        return None
    finally:
        server.stop()


def _on_server(config: ServeConfig, build):
    """build(server) on a started server; the server is stopped if build fails."""
    server = start_server(config.host, config.port)
    try:
        return build(server)
    except BaseException:
        server.stop()
        raise


def annotate_tool(config: AnnotateConfig, workspace: Workspace = Workspace(),
                  progress: bool = True) -> AnnotationTool:
    """The annotation tool of config.demo (the built-in demo made first when missing), on
    a started server."""
    demo_dir = inputs.demo_folder(workspace, config.task, config.demo, progress=progress)
    recording = load_recording(demo_dir)
    preview = None
    if config.library:
        library = ShapeLibrary.load(inputs.library_folder(workspace, "", config.library))

        def plug(name: str):
            return library.plug(recording.objects[name].mesh, name=f"{name}_scan",
                                progress=progress, cache_dir=workspace.cache(),
                                sample_cache=workspace.cache())

        preview = Preview(names=[r.name for r in library.records], category=library.category,
                          plug=plug)
    if config.preview_shape and (preview is None or config.preview_shape not in preview.names):
        known = ", ".join(preview.names) if preview else "none without --library"
        raise ConfigError(f"preview_shape: '{config.preview_shape}' is not a library shape "
                          f"({known})")
    annotation = Path(config.annotation) if config.annotation else None

    def build(server) -> AnnotationTool:
        tool = AnnotationTool(recording, server, annotation, preview)
        tool.player.show(config.frame)
        if config.preview_shape:
            tool.show_preview(config.preview_shape, config.preview_scale)
        return tool

    return _on_server(config, build)


def annotate(config: AnnotateConfig, workspace: Workspace = Workspace(),
             progress: bool = True) -> Path | None:
    """Serves the annotation tool (module docstring). Returns the screenshot, if any."""
    tool = annotate_tool(config, workspace, progress)
    return _serve(tool.server, config, f"annotating {tool.recording.root}")


def viewer(config: ViewConfig) -> Viewer:
    """The viewer of config.path (or config.rollouts) and config.compare."""
    paths = [p for p in (config.path, config.rollouts) if p] + list(config.compare)
    if not paths:
        raise ConfigError("path: give a zarr or a demo folder to view (or --rollouts)")
    rollouts = Path(config.rollouts) if config.rollouts else None
    if rollouts is not None and not (rollouts / ".zgroup").is_file():
        found = sorted(rollouts.glob("rollouts_*.zarr")) if rollouts.is_dir() else []
        if not found:
            raise ConfigError(f"rollouts: {rollouts}: no rollouts zarr (eval_policy writes "
                              "<out_dir>/rollouts_<policy>.zarr)")
        paths = [p for p in paths if p != config.rollouts] + [str(p) for p in found]
    sources = [open_episodes(p) for p in paths]

    def build(server) -> Viewer:
        tool = Viewer(sources, server)
        labels = list(tool.choices)
        for field in ("episode", "beside"):
            value = getattr(config, field)
            if not (-1 if field == "beside" else 0) <= value < len(labels):
                raise ConfigError(f"{field}: {value} is not an episode index (0-{len(labels) - 1})")
        tool.select(labels[config.episode],
                    labels[config.beside] if config.beside >= 0 else NONE)
        tool.player.show(config.frame)
        return tool

    return _on_server(config, build)


def view(config: ViewConfig) -> Path | None:
    """Serves the viewer (module docstring). Returns the screenshot, if any."""
    tool = viewer(config)
    return _serve(tool.server, config, "viewing " + ", ".join(
        str(s.path) for s in tool.sources))
