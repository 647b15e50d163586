"""One content-hash cache for everything a run may reuse: GT SDF samples, plugged warps
W_a0, evaluation libraries, replay verdicts, procedural meshes.

An entry lives at <root>/<namespace>/<key>, where key is a hash of everything the
entry depends on (`content_key`), so a changed input is a different entry and a stale
one is never read. Entries are written to a temporary sibling and renamed into place, so
an interrupted run leaves no half-written entry behind. Where code decides a cached
result (the replay verdicts), `code_digest` puts the text of that code, and of every
module it imports, into the key.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import importlib.util
import json
import os
from pathlib import Path
import shutil
import tempfile
from typing import Any, Callable

import numpy as np

CACHE_ENV_VAR = "SHAPEGEN_CACHE"  # overrides the default cache root
KEY_LENGTH = 16


def default_root() -> Path:
    """$SHAPEGEN_CACHE if set, else cache/ in the current folder (git-ignored)."""
    root = os.environ.get(CACHE_ENV_VAR)
    return Path(root) if root else Path("cache")


def _update(digest, part: Any) -> None:
    """Feeds one part into the hash, typed, so that e.g. b"1" and "1" differ."""
    if isinstance(part, bytes):
        digest.update(b"b" + len(part).to_bytes(8, "little") + part)
    elif isinstance(part, np.ndarray):
        array = np.ascontiguousarray(part)
        digest.update(f"a{array.dtype.str}{array.shape}".encode())
        digest.update(array.tobytes())
    elif dataclasses.is_dataclass(part) and not isinstance(part, type):
        _update(digest, dataclasses.asdict(part))
    elif isinstance(part, (list, tuple)):
        digest.update(f"l{len(part)}".encode())
        for item in part:
            _update(digest, item)
    elif isinstance(part, str):
        data = part.encode()
        digest.update(b"s" + len(data).to_bytes(8, "little") + data)
    else:
        data = json.dumps(part, sort_keys=True, default=str).encode()
        digest.update(b"j" + len(data).to_bytes(8, "little") + data)


def content_key(*parts: Any, length: int = KEY_LENGTH) -> str:
    """A hex hash of parts: bytes, str, numpy arrays (dtype, shape and bytes), dataclasses
    (their fields), lists/tuples of these, or anything JSON can write."""
    digest = hashlib.sha1()
    for part in parts:
        _update(digest, part)
    return digest.hexdigest()[:length]


def _module_file(name: str) -> Path | None:
    """The source file of module `name`, or None when `name` is not a module (e.g. a
    function imported with `from package.module import name`)."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    return Path(spec.origin) if spec and spec.origin and spec.origin.endswith(".py") else None


def import_closure(*names: str) -> list[Path]:
    """The source files of modules `names` and of every module of their package that
    they import, directly or through others (imports inside functions and the packages'
    __init__ files included), sorted."""
    package = names[0].split(".")[0]
    files: dict[str, Path] = {}
    todo = list(names)
    while todo:
        name = todo.pop()
        if name in files:
            continue
        path = _module_file(name)
        if path is None:
            continue
        files[name] = path
        if "." in name:  # importing a module runs its package's __init__ first
            todo.append(name.rsplit(".", 1)[0])
        stat = path.stat()
        todo += [n for n in _imported_names(path, stat.st_mtime_ns, stat.st_size)
                 if n.split(".")[0] == package]
    return sorted(files.values())


@functools.lru_cache(maxsize=None)
def _imported_names(path: Path, mtime_ns: int, size: int) -> tuple[str, ...]:
    """Every absolute import of the file at `path`: "a.b" for `import a.b`, and "a.b"
    plus "a.b.name" for `from a.b import name`. Memoised on the file's mtime and size:
    parsing is most of a code_digest (about 0.5 s for the closed loop's closure), which
    every cached table cell asks for; an edited file is parsed again."""
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names += [node.module] + [f"{node.module}.{a.name}" for a in node.names]
    return tuple(names)


def code_digest(*names: str) -> str:
    """A hash of the source text of modules `names` and of everything they import from
    their package (import_closure): the key part of results that code decides."""
    files = import_closure(*names)
    return content_key(*["/".join(f.parts[-2:]) for f in files],
                       *[f.read_bytes() for f in files])


class ContentCache:
    """<root>/<namespace>/<key> entries: files, folders or JSON documents."""

    def __init__(self, root: str | os.PathLike | None, namespace: str):
        self.root = Path(root) if root is not None else default_root()
        self.directory = self.root / namespace

    def path(self, key: str, suffix: str = "") -> Path:
        return self.directory / f"{key}{suffix}"

    def _publish(self, build: Callable[[Path], None], target: Path, is_dir: bool) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=self.directory))
        try:
            built = scratch / target.name
            if is_dir:
                built.mkdir()
            build(built)
            if target.exists():  # another process got there first: theirs is as good
                return target
            os.replace(built, target)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        return target

    def folder(self, key: str, build: Callable[[Path], None]) -> tuple[Path, bool]:
        """(<entry folder>, hit): build(folder) fills a new folder when the entry is
        missing. hit is True when it was already there."""
        target = self.path(key)
        if target.is_dir():
            return target, True
        return self._publish(build, target, is_dir=True), False

    def file(self, key: str, suffix: str, build: Callable[[Path], None]) -> tuple[Path, bool]:
        """(<entry file>, hit): build(path) writes the file when the entry is missing."""
        target = self.path(key, suffix)
        if target.is_file():
            return target, True
        return self._publish(build, target, is_dir=False), False

    def json(self, key: str, compute: Callable[[], Any]) -> Any:
        """The JSON document of an entry, computed (and stored) when missing."""
        target = self.path(key, ".json")
        if target.is_file():
            return json.loads(target.read_text())
        value = compute()
        self._publish(lambda path: path.write_text(json.dumps(value, indent=1)), target,
                      is_dir=False)
        return value
