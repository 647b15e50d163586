"""The plug-and-play Shape Library (paper Sec. III-B-2).

A library of one category holds shapes S_0 (the template), S_1, ..., their neural SDFs
f_j and the warps W_0j from the template to each of them, all as STACKED arrays: the
SDF params of every shape share a leading axis, and so do the warps (slot 0, the
template's own, is the identity and never used). Adding a shape fits its f_j and W_0j
only, in O(1), and appends them; plugging a scanned shape S_a trains the one warp
W_a0 and composes W_aj = refine(W_0j(refine(W_a0(x), S_0)), S_j).

    lib = ShapeLibrary.build(meshes, template=0, config=LibraryConfig())
    lib.save("libraries/mug")
    lib = ShapeLibrary.load("libraries/mug")
    plugged = lib.plug("scan.obj")
    points_j = plugged.map_points(points_a, j=[1, 2, 3])      # metres -> metres

On disk a library is one directory:
    manifest.json     category, shapes (name, source, metric size, normalization, fit
                      metrics), template, the config
    meshes/<name>.ply each shape in metres, canonical frame
    params/           orbax checkpoint of {"sdf": stacked, "warp": stacked}

The fits that fill a library (and what determines them, `LibraryConfig`) are in
`fitting.py`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
import shutil
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh
import trimesh

from shapegen_jax.errors import CheckpointError, ConfigError
from shapegen_jax.library.composite import make_composite_warp, make_template_warp, to_metric
from shapegen_jax.library.fitting import (LibraryConfig, fit_plug_warps, fit_shape_sdfs,
                                          fit_template_warps, shape_key, stack_keys)
from shapegen_jax.shapes.mesh_io import Normalization
from shapegen_jax.shapes.sources import ShapeLike, ShapeRecord, as_record
from shapegen_jax.training.checkpoint import local_checkpointer
from shapegen_jax.training.fit_sdf import init_sdf_params
from shapegen_jax.training.fit_warp import init_warp_params
from shapegen_jax.utils.cache import ContentCache, content_key
from shapegen_jax.utils.config_flags import from_dict, to_dict

MANIFEST = "manifest.json"
FORMAT_VERSION = 2  # 2: warps carry a pre-alignment scale
PLUG_NAMESPACE = "plugs"  # plug cache entries: <cache root>/plugs/<key>/warp.npz
PLUG_FILE = "warp.npz"


def _concat(trees: Sequence) -> dict:
    return jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves, axis=0), *trees)


def _take(tree, index):
    return jax.tree_util.tree_map(lambda leaf: leaf[index], tree)


def _unique_names(records: Sequence[ShapeRecord], taken: Sequence[str] = ()) -> None:
    seen = set(taken)
    for record in records:
        base, name, n = record.name, record.name, 1
        while name in seen:
            n += 1
            name = f"{base}_{n}"
        record.name = name
        seen.add(name)


@dataclasses.dataclass
class ShapeLibrary:
    """Shapes of one category with their SDFs and template->shape warps (stacked).

    Attributes:
      category: e.g. "mug".
      config: the LibraryConfig the networks were trained with.
      records: shape records, template first (records[0] is S_0).
      sdf_params: stacked SDF params [num_shapes, ...].
      warp_params: stacked warp params [num_shapes, ...]; slot 0 is unused.
      fit_metrics: per-shape dicts (final losses, seconds).
      seed: the run seed; each shape's key folds in a hash of its name (`shape_key`).
      timings: seconds of the last build (seconds_sdf, GT samples included;
        seconds_samples; seconds_warps; num_warps).
    """

    category: str
    config: LibraryConfig
    records: list[ShapeRecord]
    sdf_params: dict
    warp_params: dict
    fit_metrics: list[dict]
    seed: int = 0
    timings: dict = dataclasses.field(default_factory=dict)

    # ------------------------------------------------------------------ construction

    @classmethod
    def build(cls, meshes: Sequence[ShapeLike], template: int | str = 0,
              config: LibraryConfig = LibraryConfig(), category: str = "", seed: int = 0,
              checkpoint_dir: Path | str | None = None, progress: bool = True,
              sample_cache: Path | str | None = None, mesh: Mesh | None = None,
              **load_options) -> "ShapeLibrary":
        """Fits the SDFs of all shapes and the warps W_0j from the template to the rest.

        meshes: trimesh meshes (metres, canonical frame), paths, ProceduralShapes or
          ShapeRecords. At least 2.
        template: index or name of the template shape.
        checkpoint_dir: orbax checkpoints of the SDF and warp fits (resumable).
        sample_cache: root of the GT SDF sample cache (None: utils.cache.default_root()).
        mesh: the "shapes" Mesh the fits are sharded over; None: this process's devices.
          A mesh over several processes (`loop.global_shapes_mesh()`) makes the build
          one run of all of them: each computes the GT samples of its share of the
          shapes into the shared sample cache, then the SDF and warp fits run as global
          computations, and every process ends with the same library (`_fit_samples`).
        load_options: up_axis, front_axis, metric_size for paths.
        """
        if len(meshes) < 2:
            raise ConfigError(f"a library needs at least 2 shapes (a template and one "
                              f"more), got {len(meshes)}")
        records = [as_record(m, name=f"shape_{i}", category=category or None, **load_options)
                   for i, m in enumerate(meshes)]
        _unique_names(records)
        names = [r.name for r in records]
        if isinstance(template, str):
            if template not in names:
                raise ConfigError(f"template '{template}' is not among the shapes: "
                                  + ", ".join(names))
            template = names.index(template)
        if not 0 <= template < len(records):
            raise ConfigError(f"template index {template} is out of range 0..{len(records) - 1}")
        records.insert(0, records.pop(template))
        if not category:
            procedural = records[0].procedural
            category = procedural.category if procedural is not None else "unknown"

        began = time.perf_counter()
        ckpt = Path(checkpoint_dir) if checkpoint_dir else None
        sdf_params, sdf_metrics = fit_shape_sdfs(records, config, seed,
                                                 ckpt and ckpt / "sdf", progress, sample_cache,
                                                 mesh)
        seconds_sdf = time.perf_counter() - began
        warp_params, warp_metrics = fit_template_warps(
            records[0], records[1:], _take(sdf_params, slice(1, None)), config, seed,
            ckpt and ckpt / "warp", progress, sample_cache, mesh)
        seconds_warps = time.perf_counter() - began - seconds_sdf
        identity = init_warp_params(config.warp.model, shape_key(seed, records[0].name)[None])
        metrics = [dict(sdf_metrics[0], template=True)]
        metrics += [dict(s, **w) for s, w in zip(sdf_metrics[1:], warp_metrics)]
        return cls(category=category, config=config, records=records,
                   sdf_params=sdf_params, warp_params=_concat([identity, warp_params]),
                   fit_metrics=metrics, seed=seed,
                   timings={"seconds_sdf": seconds_sdf, "seconds_warps": seconds_warps,
                            "seconds_samples": sum(m["samples_seconds"] for m in sdf_metrics),
                            "num_warps": len(records) - 1})

    def add_shape(self, mesh: ShapeLike, name: str | None = None, progress: bool = True,
                  sample_cache: Path | str | None = None, **load_options) -> int:
        """Adds one shape in O(1): fits its SDF and W_0j only; every other parameter
        stays bit-identical. Returns the new shape's index. sample_cache: as in build."""
        return self.add_shapes([mesh], [name] if name else None, progress,
                               sample_cache=sample_cache, **load_options)[0]

    def add_shapes(self, meshes: Sequence[ShapeLike], names: Sequence[str] | None = None,
                   progress: bool = True, checkpoint_dir: Path | str | None = None,
                   sample_cache: Path | str | None = None, mesh: Mesh | None = None,
                   **load_options) -> list[int]:
        """Adds K shapes at once: their K SDFs in one vmapped fit, then their K warps
        W_0j in another; every existing parameter stays bit-identical. Returns the new
        shapes' indices. sample_cache, mesh: as in build."""
        if names is not None and len(names) != len(meshes):
            raise ConfigError(f"add_shapes: {len(meshes)} meshes but {len(names)} names")
        first = len(self.records)
        records = []
        for k, shape in enumerate(meshes):
            name = names[k] if names else None
            record = as_record(shape, name=name or f"shape_{first + k}",
                               category=self.category, **load_options)
            if name:
                record.name = name
            records.append(record)
        _unique_names(records, taken=self.names)
        ckpt = Path(checkpoint_dir) if checkpoint_dir else None
        sdf_params, sdf_metrics = fit_shape_sdfs(records, self.config, self.seed,
                                                 ckpt and ckpt / "sdf", progress, sample_cache,
                                                 mesh)
        warp_params, warp_metrics = fit_template_warps(
            self.records[0], records, sdf_params, self.config, self.seed,
            ckpt and ckpt / "warp", progress, sample_cache, mesh)
        self.records.extend(records)
        self.sdf_params = _concat([self.sdf_params, sdf_params])
        self.warp_params = _concat([self.warp_params, warp_params])
        self.fit_metrics.extend(dict(s, **w) for s, w in zip(sdf_metrics, warp_metrics))
        return list(range(first, len(self.records)))

    def plug(self, mesh_a: ShapeLike, name: str = "plugged", progress: bool = True,
             checkpoint_dir: Path | str | None = None, cache_dir: Path | str | None = None,
             sample_cache: Path | str | None = None, **load_options) -> "PluggedShape":
        """Trains W_a0 (scan S_a -> template) and returns a PluggedShape that maps S_a's
        points onto every library shape.

        cache_dir: a cache root; keep W_a0 in <cache_dir>/plugs/<key>/, keyed by
        everything it depends on (the template's SDF and mesh, S_a's mesh, the warp
        config and seed, the name), and reuse it: generating from several demos of one
        scanned object plugs it once. None: no plug cache.
        sample_cache: root of the GT SDF sample cache (None: utils.cache.default_root())."""
        record = as_record(mesh_a, name=name, category=self.category, **load_options)
        began = time.perf_counter()
        if not cache_dir:
            return self._train_plug(record, began, checkpoint_dir, progress, sample_cache)
        trained: list[PluggedShape] = []

        def build(folder: Path) -> None:
            plugged = self._train_plug(record, began, checkpoint_dir, progress, sample_cache)
            leaves = jax.tree_util.tree_leaves(plugged.warp_params)
            np.savez(folder / PLUG_FILE, final_losses=np.asarray(plugged.final_losses),
                     **{f"leaf_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
            trained.append(plugged)

        folder, _ = ContentCache(cache_dir, PLUG_NAMESPACE).folder(self._plug_key(record),
                                                                    build)
        if trained:
            return trained[0]
        with np.load(folder / PLUG_FILE) as data:
            leaves = [jnp.asarray(data[f"leaf_{i}"]) for i in range(len(data.files) - 1)]
            losses = data["final_losses"].tolist()
        structure = jax.tree_util.tree_structure(_take(self.warp_params, slice(0, 1)))
        return PluggedShape(library=self, record=record,
                            warp_params=jax.tree_util.tree_unflatten(structure, leaves),
                            seconds=time.perf_counter() - began, final_losses=losses,
                            cached=True)

    def _train_plug(self, record: ShapeRecord, began: float,
                    checkpoint_dir: Path | str | None, progress: bool,
                    sample_cache: Path | str | None) -> "PluggedShape":
        """Fits W_a0 from S_a's samples near its surface to the template's SDF."""
        return self._train_plugs([record], began, checkpoint_dir, progress, sample_cache)[0]

    def _train_plugs(self, records: Sequence[ShapeRecord], began: float,
                     checkpoint_dir: Path | str | None, progress: bool,
                     sample_cache: Path | str | None,
                     mesh: Mesh | None = None) -> list["PluggedShape"]:
        """Fits W_a0 for every record in one vmapped run (each from its own samples near
        its surface, to the template's SDF), sharded over `mesh` (as in build)."""
        result = fit_plug_warps(records, self.records[0], self.sdf_params, self.config,
                                self.seed, checkpoint_dir, progress, sample_cache, mesh)
        seconds = time.perf_counter() - began
        return [PluggedShape(library=self, record=record,
                             warp_params=_take(result.params, slice(k, k + 1)),
                             seconds=seconds / len(records),
                             final_losses=result.losses[k, -1].tolist())
                for k, record in enumerate(records)]

    def plug_shapes(self, meshes: Sequence[ShapeLike], names: Sequence[str] | None = None,
                    progress: bool = True, checkpoint_dir: Path | str | None = None,
                    sample_cache: Path | str | None = None, mesh: Mesh | None = None,
                    **load_options) -> list["PluggedShape"]:
        """Plugs K scans at once: their K warps W_a0 in one vmapped fit, sharded over
        `mesh` (over several processes too, as in build: each computes its share of the
        scans' samples). Returns one PluggedShape per scan, in order. No plug cache."""
        if names is not None and len(names) != len(meshes):
            raise ConfigError(f"plug_shapes: {len(meshes)} meshes but {len(names)} names")
        records = [as_record(m, name=names[k] if names else f"plugged_{k}",
                             category=self.category, **load_options)
                   for k, m in enumerate(meshes)]
        _unique_names(records)
        return self._train_plugs(records, time.perf_counter(), checkpoint_dir, progress,
                                 sample_cache, mesh)

    def _plug_key(self, record: ShapeRecord) -> str:
        """What W_a0 depends on, hashed: the template's SDF params and mesh, S_a's mesh
        and name, the warp, sample and band settings, and the seed."""
        params = [np.asarray(leaf)
                  for leaf in jax.tree_util.tree_leaves(_take(self.sdf_params, slice(0, 1)))]
        meshes = [array for mesh in (self.records[0].mesh, record.mesh)
                  for array in (np.asarray(mesh.vertices, np.float64),
                                np.asarray(mesh.faces, np.int64))]
        return content_key(params, meshes,
                           [to_dict(self.config.warp), to_dict(self.config.samples),
                            self.config.warp_band, self.config.warp_surface_points,
                            self.seed, record.name])

    # ------------------------------------------------------------------ queries

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.records]

    @property
    def num_shapes(self) -> int:
        return len(self.records)

    def index(self, shape: int | str) -> int:
        """Index of a shape given by index or name."""
        if isinstance(shape, str):
            if shape not in self.names:
                raise ConfigError(f"library has no shape '{shape}'; it has "
                                  + ", ".join(self.names))
            return self.names.index(shape)
        shape = int(shape)
        if not 0 <= shape < self.num_shapes:
            raise ConfigError(f"shape index {shape} is out of range 0..{self.num_shapes - 1}")
        return shape

    def normalization_arrays(self, indices: Sequence[int]) -> tuple[jax.Array, jax.Array]:
        """Scales [J] and offsets [J, 3] of the shapes' unit-cube normalizations."""
        scales = jnp.asarray([self.records[j].normalization.scale for j in indices], jnp.float32)
        offsets = jnp.asarray(np.stack([self.records[j].normalization.offset for j in indices]),
                              jnp.float32)
        return scales, offsets

    def map_from_template(self, points_0: np.ndarray, j, refine: bool = True) -> np.ndarray:
        """Template points (metres, canonical) -> points on shape(s) j (metres).

        points_0: [N, 3]. j: index/name, or a list of them (vmapped). Returns [N, 3] or
        [J, N, 3].
        """
        single = not isinstance(j, (list, tuple, np.ndarray))
        indices = [self.index(i) for i in ([j] if single else j)]
        scales, offsets = self.normalization_arrays(indices)
        template = self.records[0].normalization
        x0 = jnp.asarray(template.to_unit(points_0), jnp.float32)
        refine_config = dataclasses.replace(self.config.refine,
                                            enabled=self.config.refine.enabled and refine)
        fn = _jitted_template_map(self.config.warp.model, self.config.sdf.model, refine_config)
        idx = jnp.asarray(indices)
        y, _ = fn(_take(self.warp_params, idx), _take(self.sdf_params, idx), idx == 0, x0)
        out = np.asarray(jax.vmap(to_metric)(y, scales, offsets), np.float64)
        return out[0] if single else out

    # ------------------------------------------------------------------ persistence

    def manifest(self) -> dict:
        return {
            "format_version": FORMAT_VERSION,
            "category": self.category,
            "template": self.names[0],
            "seed": self.seed,
            "shapes": [{
                "name": r.name, "source": r.source, "metric_size": r.metric_size,
                "normalization": r.normalization.to_dict(), "mesh": f"meshes/{r.name}.ply",
                "part_names": list(r.part_names) if r.part_names else None,
                "fit": m,
            } for r, m in zip(self.records, self.fit_metrics)],
            "config": to_dict(self.config),
        }

    def save(self, path: Path | str) -> Path:
        """Writes the library directory (replacing one that is there)."""
        path = Path(path).resolve()
        if path.exists() and not (path / MANIFEST).exists() and any(path.iterdir()):
            raise CheckpointError(f"{path}: exists and is not a library; refusing to overwrite")
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "meshes").mkdir(parents=True)
        for record in self.records:
            mesh = record.mesh.copy()
            if record.face_parts is not None:
                # Part labels travel with the mesh as a face attribute.
                mesh.face_attributes["part"] = np.asarray(record.face_parts, np.int32)
            mesh.export(tmp / "meshes" / f"{record.name}.ply")
        checkpointer = local_checkpointer()
        # As numpy: orbax refuses device arrays of one process in a multi-process run.
        params = jax.tree_util.tree_map(np.asarray, {"sdf": self.sdf_params,
                                                     "warp": self.warp_params})
        checkpointer.save(tmp / "params", params)
        checkpointer.wait_until_finished()
        (tmp / MANIFEST).write_text(json.dumps(self.manifest(), indent=2) + "\n")
        shutil.rmtree(path, ignore_errors=True)
        tmp.rename(path)
        return path

    @classmethod
    def load(cls, path: Path | str) -> "ShapeLibrary":
        """Reads a library directory written by `save`."""
        path = Path(path).resolve()
        manifest_path = path / MANIFEST
        if not manifest_path.is_file():
            raise CheckpointError(f"{path}: not a shape library (no {MANIFEST}); build one "
                                  "with experiments/train_library.py")
        try:
            manifest = json.loads(manifest_path.read_text())
            config = from_dict(LibraryConfig, manifest["config"])
            shapes = manifest["shapes"]
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise CheckpointError(f"{manifest_path}: unreadable manifest ({error})") from None
        version = manifest.get("format_version")
        if version != FORMAT_VERSION:
            raise CheckpointError(f"{manifest_path}: library format {version}, this code reads "
                                  f"{FORMAT_VERSION}; rebuild it with experiments/train_library.py")
        records = []
        for entry in shapes:
            mesh_file = path / entry["mesh"]
            try:
                mesh = trimesh.load(mesh_file, force="mesh", process=False)
            except Exception as error:  # trimesh raises many types
                raise CheckpointError(f"{mesh_file}: cannot read library mesh ({error})") from None
            normalization = Normalization.from_dict(entry["normalization"])
            unit = mesh.copy()
            unit.vertices = normalization.to_unit(mesh.vertices)
            parts = mesh.face_attributes.get("part") if hasattr(mesh, "face_attributes") else None
            records.append(ShapeRecord(
                name=entry["name"], source=entry["source"], mesh=mesh,
                normalization=normalization, mesh_unit=unit,
                face_parts=None if parts is None else np.asarray(parts, np.int32),
                part_names=tuple(entry["part_names"]) if entry.get("part_names") else None))
        num = len(records)
        keys = stack_keys(0, [r.name for r in records])  # only shapes matter here
        abstract = {"sdf": init_sdf_params(config.sdf, keys),
                    "warp": init_warp_params(config.warp.model, keys)}
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, abstract)
        try:
            params = local_checkpointer().restore(path / "params", abstract)
        except Exception as error:  # orbax raises many types; name the directory instead
            raise CheckpointError(f"{path / 'params'}: corrupt or incompatible library "
                                  f"checkpoint for {num} shapes ({type(error).__name__}: "
                                  f"{str(error)[:200]})") from None
        return cls(category=manifest["category"], config=config, records=records,
                   sdf_params=params["sdf"], warp_params=params["warp"],
                   fit_metrics=[entry.get("fit", {}) for entry in shapes],
                   seed=int(manifest.get("seed", 0)))


@dataclasses.dataclass
class PluggedShape:
    """A scanned shape S_a plugged into a library through its warp W_a0.

    Attributes:
      library: the ShapeLibrary.
      record: S_a (metres, canonical frame, normalization).
      warp_params: W_a0, stacked with a leading axis of 1.
      seconds: wall time of plugging (samples + warp fit, or the cache read).
      final_losses: the last loss terms (LOSS_TERMS) of W_a0.
      cached: True when W_a0 was read from the plug cache instead of trained.
    """

    library: ShapeLibrary
    record: ShapeRecord
    warp_params: dict
    seconds: float = 0.0
    final_losses: list = dataclasses.field(default_factory=list)
    cached: bool = False

    def map_points(self, points_a: np.ndarray, j, refine: bool = True,
                   return_converged: bool = False):
        """Points of S_a (metres, S_a's canonical frame) -> corresponding points of S_j
        (metres, S_j's canonical frame), through the composite warp W_aj.

        points_a: [N, 3]. j: index/name, or a list of them (vmapped over j).
        Returns [N, 3] (or [J, N, 3]); with return_converged also converged [N] / [J, N]
        (False where a refinement found no surface crossing and kept its best point).
        """
        lib = self.library
        single = not isinstance(j, (list, tuple, np.ndarray))
        indices = [lib.index(i) for i in ([j] if single else j)]
        scales, offsets = lib.normalization_arrays(indices)
        x = jnp.asarray(self.record.normalization.to_unit(np.asarray(points_a, np.float64)),
                        jnp.float32)
        refine_config = dataclasses.replace(lib.config.refine,
                                            enabled=lib.config.refine.enabled and refine)
        fn = _jitted_composite(lib.config.warp.model, lib.config.sdf.model, refine_config)
        idx = jnp.asarray(indices)
        y, converged = fn(_take(self.warp_params, 0), _take(lib.sdf_params, 0),
                          _take(lib.warp_params, idx), _take(lib.sdf_params, idx), idx == 0, x)
        out = np.asarray(jax.vmap(to_metric)(y, scales, offsets), np.float64)
        converged = np.asarray(converged)
        if single:
            out, converged = out[0], converged[0]
        return (out, converged) if return_converged else out


_JIT_CACHE: dict = {}


def _jitted_composite(warp_model, sdf_model, refine_config):
    key = ("composite", warp_model, sdf_model, refine_config)
    if key not in _JIT_CACHE:
        composite = make_composite_warp(warp_model, sdf_model, refine_config)
        _JIT_CACHE[key] = jax.jit(jax.vmap(composite, in_axes=(None, None, 0, 0, 0, None)))
    return _JIT_CACHE[key]


def _jitted_template_map(warp_model, sdf_model, refine_config):
    key = ("template", warp_model, sdf_model, refine_config)
    if key not in _JIT_CACHE:
        from_template = make_template_warp(warp_model, sdf_model, refine_config)
        _JIT_CACHE[key] = jax.jit(jax.vmap(from_template, in_axes=(0, 0, 0, None)))
    return _JIT_CACHE[key]
