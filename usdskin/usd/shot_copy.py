"""A farm job's crate copy of a shot: the shot's composed stage in one ``.usdc`` layer.

A text layer (``.usda``) is parsed whole by every process that opens it; a crate layer
loads its values on demand. A long shot's body cache in text costs every Track task and the
Assemble task its parse (1.2-1.7 s for a 75 MB layer), so ``usdskin farm`` writes each shot,
flattened, into the job folder once (:func:`write_shot_copy`) and the tasks open the copy.

The copy tracks exactly as the shot does, and the farm's outputs do not depend on which one
a task opened:

- its asset paths (plates, textures, the landmarks model, an STMap) point at the shot's own
  files, relative to the copy's folder (``Usd.Stage.Flatten`` anchors them, the copy makes
  them relative so that a farm's path mapping of the job folder and the shot's storage keeps
  them valid);
- its layer metadata ``customLayerData["usdskin:shotCopy"]`` names the shot it was made from
  and each layer file of that shot with its SHA-256, size and modification time
  (:class:`CopyRecord`). :class:`~usdskin.usd.shot_reader.ShotReader` reads the record: the run
  fingerprints (:func:`usdskin.runs.run_record.fingerprint`) name the shot and hash its layers as
  recorded, so a chunk tracked from the copy and one tracked from the shot belong to the
  same run, and the output layer sublayers the shot, not the copy. A shot layer whose size
  or time stamp no longer matches the record makes the copy stale: it is refused (exit 3).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from pxr import Sdf, Usd

from usdskin.errors import ShotError
from usdskin.runs.checkpoint import file_stat, sha256_file
from usdskin.usd.clips import export_atomic
from usdskin.usd.layer_writer import relative_asset

#: The copy's ``customLayerData`` key.
RECORD_KEY = "usdskin:shotCopy"


@dataclass(frozen=True)
class CopyRecord:
    """What a shot copy was made from: the shot and its layer files, absolute paths."""

    source: str
    #: layer file -> (SHA-256, size in bytes, modification time in ns) when the copy was made
    layers: dict[str, tuple[str, int, int]]

    def hashes(self) -> dict[str, str]:
        """Layer file -> SHA-256, as :func:`usdskin.runs.run_record.fingerprint` records them."""
        return {p: h for p, (h, _, _) in self.layers.items()}

    def check_fresh(self, copy: str) -> None:
        """Refuse the copy (exit 3) when a layer of its shot changed since it was made."""
        for path, (_, size, mtime) in self.layers.items():
            if file_stat(path) != [size, mtime]:
                raise ShotError(f"{copy}: shot copy is stale: {path} changed since it was made from "
                                f"{self.source}; run usdskin farm again")


def read_record(layer: Sdf.Layer) -> CopyRecord | None:
    """The copy record of ``layer`` (anchored to its folder), or None for a shot itself."""
    data = layer.customLayerData.get(RECORD_KEY)
    if not data:
        return None
    folder = os.path.dirname(layer.realPath)

    def anchored(path: str) -> str:
        return os.path.normpath(os.path.join(folder, path))

    layers = {anchored(p): (str(v["sha256"]), int(v["size"]), int(v["mtime_ns"]))
              for p, v in dict(data["layers"]).items()}
    return CopyRecord(anchored(str(data["source"])), layers)


def write_shot_copy(stage: Usd.Stage, source: str, layer_files: list[str], dest: str) -> str:
    """Write ``stage`` (the open shot ``source``, composed of ``layer_files``) flattened into
    the crate layer ``dest``, asset paths relative to ``dest``'s folder; returns ``dest``.

    Written through a temporary file and renamed, like every output (exit 5 on failure)."""
    folder = os.path.dirname(os.path.abspath(dest))
    flat = stage.Flatten()
    _relative_assets(flat, folder)
    record = {}
    for path in layer_files:
        size, mtime = file_stat(path) or (0, 0)
        record[relative_asset(path, folder)] = {"sha256": sha256_file(path), "size": str(size),
                                                "mtime_ns": str(mtime)}
    data = dict(flat.customLayerData)
    data[RECORD_KEY] = {"source": relative_asset(os.path.abspath(source), folder), "layers": record}
    flat.customLayerData = data
    export_atomic(flat, dest)
    return dest


def _relative_assets(layer: Sdf.Layer, folder: str) -> None:
    """Rewrite ``layer``'s absolute asset values (defaults and time samples) relative to
    ``folder``; a path with no relative form (another drive) stays absolute."""
    def rel(value: Sdf.AssetPath) -> Sdf.AssetPath:
        path = value.path
        if not path or not os.path.isabs(path):
            return value
        try:
            return Sdf.AssetPath(relative_asset(path, folder))
        except ValueError:
            return value

    def visit(path: Sdf.Path) -> None:
        if not path.IsPropertyPath():
            return
        spec = layer.GetAttributeAtPath(path)
        if spec is None or spec.typeName not in (Sdf.ValueTypeNames.Asset, Sdf.ValueTypeNames.AssetArray):
            return
        array = spec.typeName == Sdf.ValueTypeNames.AssetArray

        def convert(v: object) -> object:
            return Sdf.AssetPathArray([rel(a) for a in v]) if array else rel(v)

        if spec.HasDefaultValue():
            spec.default = convert(spec.default)
        for t in layer.ListTimeSamplesForPath(path):
            layer.SetTimeSample(path, t, convert(layer.QueryTimeSample(path, t)))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
