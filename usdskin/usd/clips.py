"""The skin layer's time samples as USD value clips: one ``.usdc`` clip layer per block of
frames, stitched into the output layer with ``UsdClipsAPI``.

Why clips: the single-layer output holds every frame's points in memory until it is
written, so memory grows with the shot; a clip is written and dropped once its block of
frames is done, and farm tasks each write their own clip without touching a shared file.
The output layer keeps everything that does not vary in time (topology, ``primvars:st``,
``SkinTrackingAPI``, xform ops) and, on each tracked prim, the ``clips`` metadata: the clip
asset paths, the frame at which each becomes active, identity ``times`` and a manifest
naming the clip attributes. ``usdview`` and ``Usd.Stage.Open`` read it as they read the
single-layer output; ``usdcat --flatten`` turns it back into one layer.

A clip layer holds one prim, at the output prim's path, with time samples of
:data:`CLIP_ATTRS` only. Its ``customLayerData["usdskin"]`` records ``prim``, ``first`` and
``last`` (the frames it is active for), ``leadIn`` (samples before ``first`` that a farm
chunk tracked to converge, used for blending) and ``fingerprint`` (a digest of every
setting and input the samples depend on), so a retried task can reuse a finished clip and
the assemble step can refuse clips of another run.

Not ``UsdUtils.StitchClips``: it also writes a "topology" layer (everything non-varying in
the clips) that the result layer sublayers; here the output layer already holds the
topology, authored by :class:`~usdskin.usd.layer_writer.SkinLayerWriter` exactly as in the
single-layer output, so only the clip metadata and a manifest are needed.
"""

from __future__ import annotations

import contextlib
import os
import re
from dataclasses import dataclass

import numpy as np
from pxr import Sdf, Tf, Usd, Vt

from usdskin.errors import OutputError, UsageError
from usdskin.runs.run_files import make_own_folder, staging_folder, temp_path

#: The attributes that vary per frame, and so live in the clips (name, Sdf type name).
CLIP_ATTRS: tuple[tuple[str, str], ...] = (
    ("points", "point3f[]"),
    ("extent", "float3[]"),
    ("primvars:skinTracking:visible", "bool[]"),
    ("skinTracking:confidence", "float"),
)


@dataclass(frozen=True)
class FrameSample:
    """One frame of one prim as written: local float32 points ``(N, 3)``, visibility
    ``(N,)`` and the frame's confidence (None: not recorded)."""

    frame: int
    points: np.ndarray
    visible: np.ndarray
    confidence: float | None


def frame_values(sample: FrameSample) -> dict[str, object]:
    """The USD values of one frame, keyed by attribute name (the same in the single layer
    and in a clip, so both outputs read back identically)."""
    local = np.asarray(sample.points, np.float32)
    if not np.all(np.isfinite(local)):
        raise RuntimeError(f"non-finite points at frame {sample.frame}")  # never written
    cols = np.ascontiguousarray(local.T)  # numpy's axis-0 min of (N, 3) is ~20x slower
    lo, hi = cols.min(axis=1), cols.max(axis=1)
    values: dict[str, object] = {
        "points": Vt.Vec3fArray.FromNumpy(local),
        "extent": Vt.Vec3fArray.FromNumpy(np.stack([lo, hi]).astype(np.float32)),
        "primvars:skinTracking:visible": Vt.BoolArray.FromNumpy(np.asarray(sample.visible, bool)),
    }
    if sample.confidence is not None:
        values["skinTracking:confidence"] = float(np.float32(round(float(sample.confidence), 3)))
    return values


def clip_name(prim_path: str, first: int, last: int, kind: str = "frames") -> str:
    """``/World/Skin_tracked``, 1001, 1016 -> ``World_Skin_tracked.frames.1001-1016.usdc``."""
    return f"{prim_path.strip('/').replace('/', '_')}.{kind}.{first}-{last}.usdc"


class ClipWriter:
    """One clip layer being filled, frame by frame, then saved atomically."""

    def __init__(self, path: str, prim_path: str, first: int, last: int, *, lead_in: int = 0,
                 fingerprint: str = "") -> None:
        self.path = os.path.abspath(path)
        self.prim_path = Sdf.Path(prim_path)
        self.layer = Sdf.Layer.CreateAnonymous(".usdc")
        self.layer.customLayerData = {"usdskin": {
            "prim": prim_path, "first": int(first), "last": int(last), "leadIn": int(lead_in),
            "fingerprint": fingerprint,
        }}
        spec = Sdf.CreatePrimInLayer(self.layer, self.prim_path)
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = "Mesh"
        self._attrs: dict[str, Sdf.Path] = {}
        for name, type_name in CLIP_ATTRS:
            Sdf.AttributeSpec(spec, name, Sdf.ValueTypeNames.Find(type_name))
            self._attrs[name] = self.prim_path.AppendProperty(name)
        self.frames: list[int] = []

    def add(self, sample: FrameSample) -> None:
        """Author one frame's samples into the clip."""
        for name, value in frame_values(sample).items():
            self.layer.SetTimeSample(self._attrs[name], float(sample.frame), value)
        self.frames.append(int(sample.frame))

    def save(self) -> str:
        """Write the clip beside its final path and rename it into place."""
        lo, hi = min(self.frames), max(self.frames)
        self.layer.startTimeCode, self.layer.endTimeCode = float(lo), float(hi)
        export_atomic(self.layer, self.path)
        self.layer = None  # drop the samples: memory stays that of one block
        return self.path


def export_atomic(layer: Sdf.Layer, path: str) -> None:
    """Export ``layer`` to ``path`` through a temporary file in the same folder."""
    tmp = temp_path(path)
    try:
        export_layer(layer, tmp, path)
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)


#: The reason in USD's text of a failed write ("Error occurred writing file: No space left on device").
_WRITE_FAILED = re.compile(r"Error occurred writing file: ([^'\n]+)")


def export_layer(layer: Sdf.Layer, tmp: str, path: str) -> None:
    """Export ``layer`` to the temporary file ``tmp`` (renamed onto ``path`` by the caller).

    Whatever was at ``tmp`` is removed first (a link there is removed, not written
    through). A failed write (a full disk, a file-size limit) is an
    :class:`~usdskin.errors.OutputError` with the system's reason in one line, as
    ``cannot write output PATH: No space left on device``, instead of USD's multi-line
    ``ErrorException``.
    """
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    try:
        ok = layer.Export(tmp)
    except Tf.ErrorException as exc:
        found = _WRITE_FAILED.search(str(exc))
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        why = found.group(1).strip() if found else (lines[-1] if lines else "USD could not export the layer")
        raise OutputError(f"cannot write output {path}: {why}") from None
    if not ok:
        raise OutputError(f"cannot write output {path}")


@dataclass(frozen=True)
class ClipInfo:
    """What a saved clip says of itself (its ``customLayerData``)."""

    path: str
    prim: str
    first: int
    last: int
    lead_in: int
    fingerprint: str


def read_clip_info(path: str) -> ClipInfo | None:
    """The clip's record, or None when ``path`` is not a readable usdskin clip."""
    try:
        layer = Sdf.Layer.FindOrOpen(path)
    except Exception:  # a damaged file reads as "no clip": the task makes it again
        return None
    if layer is None:
        return None
    data = dict(layer.customLayerData).get("usdskin")
    if not isinstance(data, dict):
        return None
    try:
        return ClipInfo(os.path.abspath(path), str(data["prim"]), int(data["first"]), int(data["last"]),
                        int(data.get("leadIn", 0)), str(data.get("fingerprint", "")))
    except (KeyError, TypeError, ValueError):
        return None


def read_samples(path: str, prim_path: str, frames: list[int]) -> list[FrameSample]:
    """Samples of ``frames`` from a clip layer (for blending at farm chunk boundaries)."""
    layer = Sdf.Layer.FindOrOpen(path)
    prim = Sdf.Path(prim_path)
    out: list[FrameSample] = []
    for f in frames:
        pts = layer.QueryTimeSample(prim.AppendProperty("points"), float(f))
        vis = layer.QueryTimeSample(prim.AppendProperty("primvars:skinTracking:visible"), float(f))
        conf = layer.QueryTimeSample(prim.AppendProperty("skinTracking:confidence"), float(f))
        if pts is None or vis is None:
            raise UsageError(f"clip {path}: {prim_path} has no samples at frame {f}")
        out.append(FrameSample(f, np.array(pts, np.float32), np.array(vis, bool),
                               None if conf is None else float(conf)))
    return out


def stitch(prim: Usd.Prim, clips: list[tuple[str, int]], last: int, manifest: str) -> None:
    """Author ``prim``'s value-clip metadata with ``UsdClipsAPI``: ``clips`` are ``(absolute
    clip path, first active frame)`` in frame order, ``last`` the last frame, ``manifest``
    the manifest layer's path. The paths stay absolute until :func:`reanchor` (the layer
    being written is anonymous: a relative path would resolve against the working folder).

    Clip times are the identity (a clip's frame 1001 is the stage's frame 1001), so a clip
    needs no retiming.
    """
    api = Usd.ClipsAPI(prim)
    api.SetClipPrimPath(str(prim.GetPath()))
    api.SetClipManifestAssetPath(Sdf.AssetPath(manifest))  # first: USD then opens no clip to learn it
    api.SetClipAssetPaths(Sdf.AssetPathArray([p for p, _ in clips]))
    api.SetClipActive(Vt.Vec2dArray([(float(start), float(k)) for k, (_, start) in enumerate(clips)]))
    # USD counts every clip-times entry as a time sample, and takes none of the last clip's
    # samples past the last entry: one entry per clip start, and one at the last frame
    times = [(float(s), float(s)) for _, s in clips]
    if last > clips[-1][1]:
        times.append((float(last), float(last)))
    api.SetClipTimes(Vt.Vec2dArray(times))


def reanchor(layer: Sdf.Layer, prim_path: str, out_dir: str) -> None:
    """Rewrite the clip and manifest paths of ``prim_path`` relative to ``out_dir`` (the
    output's folder), on the layer itself, as the output's sublayer path is."""
    from usdskin.usd.layer_writer import relative_asset

    spec = layer.GetPrimAtPath(prim_path)
    clips = dict(spec.GetInfo("clips"))
    for name, info in clips.items():
        info = dict(info)
        info["assetPaths"] = Sdf.AssetPathArray([relative_asset(a.path, out_dir) for a in info["assetPaths"]])
        info["manifestAssetPath"] = Sdf.AssetPath(relative_asset(info["manifestAssetPath"].path, out_dir))
        clips[name] = info
    spec.SetInfo("clips", clips)


def write_manifest(path: str, prim_path: str) -> str:
    """The clip manifest: the prim with each clip attribute declared, no values (USD reads
    it instead of opening every clip to learn which attributes they hold)."""
    layer = Sdf.Layer.CreateAnonymous(".usda")
    spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(prim_path))
    spec.specifier = Sdf.SpecifierOver
    for name, type_name in CLIP_ATTRS:
        Sdf.AttributeSpec(spec, name, Sdf.ValueTypeNames.Find(type_name))
    export_atomic(layer, path)
    return path


#: ``usdskin track`` without ``--set clip_frames=N`` writes one layer up to this many frames and
#: clips of :data:`DEFAULT_CLIP_FRAMES` frames beyond (memory then stays that of one block).
AUTO_CLIP_ABOVE = 250
DEFAULT_CLIP_FRAMES = 100


def auto_clip_frames(frames: int) -> int:
    """The block size ``usdskin track`` uses when not told (0: one layer, no clips)."""
    return DEFAULT_CLIP_FRAMES if frames > AUTO_CLIP_ABOVE else 0


def clip_folder(out: str) -> str:
    """``shots/a.skin.usda`` -> ``shots/a.skin.clips`` (beside the output it belongs to)."""
    return os.path.splitext(os.path.abspath(out))[0] + ".clips"


def manifest_path(folder: str, prim_path: str) -> str:
    return os.path.join(folder, f"{prim_path.strip('/').replace('/', '_')}.manifest.usda")


class ClipStream:
    """The frames of one prim, written as clips of ``block`` frames each and dropped from
    memory as each block is done.

    Each clip also holds the first frame of the next block (not active there): USD
    interpolates a sub-frame time from the active clip's own samples, so without it a time
    between two blocks would hold the earlier frame instead of interpolating like the
    single-layer output.

    Blocks are saved into a staging folder (``folder/.staging-PID-HOST``); :attr:`staged`
    lists ``(staged, final)`` paths for the writer to move just before it renames the
    output layer into place, so a failed run leaves an earlier run's clips (and the output
    layer that points at them) as they were. ``made`` collects the folders created here
    (the clip folder, when it was not there), for a failed run to remove if left empty.
    The clip and staging folders must be this user's own, never links
    (:func:`~usdskin.runs.run_files.check_own_folder`).
    """

    def __init__(self, folder: str, prim_path: str, frames: list[int], block: int,
                 fingerprint: str = "", staged: list[tuple[str, str]] | None = None,
                 made: list[str] | None = None) -> None:
        if block < 1:
            raise UsageError(f"clip frames must be >= 1 (0: one layer), got {block}")
        made = made if made is not None else []
        if make_own_folder(folder, "clip folder"):
            made.append(folder)
        self.folder, self.prim_path, self.fingerprint = folder, prim_path, fingerprint
        self.staging = staging_folder(folder)
        if make_own_folder(self.staging, "staging folder"):
            made.append(self.staging)
        self.staged: list[tuple[str, str]] = staged if staged is not None else []
        self.blocks = [frames[i:i + block] for i in range(0, len(frames), block)]
        self._block_of = {f: i for i, b in enumerate(self.blocks) for f in b}
        self._current: ClipWriter | None = None
        self._index = -1
        self.clips: list[tuple[str, int]] = []

    def _open(self, index: int) -> None:
        b = self.blocks[index]
        name = clip_name(self.prim_path, b[0], b[-1])
        path = os.path.join(self.folder, name)
        self.staged.append((os.path.join(self.staging, name), path))
        self._current = ClipWriter(self.staged[-1][0], self.prim_path, b[0], b[-1],
                                   fingerprint=self.fingerprint)
        self._index = index
        self.clips.append((path, b[0]))

    def add(self, sample: FrameSample) -> None:
        index = self._block_of[sample.frame]
        if index != self._index:
            if self._current is not None:
                self._current.add(sample)  # the next block's first frame, for interpolation
                self._current.save()
            self._open(index)
        assert self._current is not None
        self._current.add(sample)

    def close(self) -> list[tuple[str, int]]:
        """Save the last block and write the manifest; returns ``(path, first frame)``s."""
        if self._current is not None:
            self._current.save()
            self._current = None
        manifest = manifest_path(self.folder, self.prim_path)
        write_manifest(manifest, self.prim_path)  # the same declarations whatever the run
        return self.clips


def move_staged(staged: list[tuple[str, str]]) -> None:
    """Rename staged clips to their final paths and remove the emptied staging folders."""
    for src, dst in staged:
        os.replace(src, dst)
    for folder in {os.path.dirname(src) for src, _ in staged}:
        with contextlib.suppress(OSError):
            os.rmdir(folder)


def discard_staged(staged: list[tuple[str, str]]) -> None:
    """A failed run: remove its staged clips."""
    for src, _ in staged:
        with contextlib.suppress(FileNotFoundError):
            os.remove(src)
    for folder in {os.path.dirname(src) for src, _ in staged}:
        with contextlib.suppress(OSError):
            os.rmdir(folder)


def blend_chunks(chunks: list[ClipInfo], clip_dir: str, prim_path: str,
                 fingerprint: str) -> list[tuple[str, int]]:
    """The clips to stitch for farm ``chunks`` (in order, tiling ``frames``): each chunk's
    clip, and before each later chunk a blend clip over its lead-in frames.

    Over the ``K`` lead-in frames ``s .. a-1`` before chunk ``k``'s first frame ``a``, the
    points are ``(1 - w) x_{k-1} + w x_k`` with ``w = max(0, j - H) / (K - H + 1)`` at the
    ``j``-th of them, ``H = K // 2``: chunk ``k`` restarted from the body at ``s`` and its
    registration is still finding the slide again in its first lead-in frames (on the
    240-frame oscillation shot, restarted at the peak slide, 3.3 px off at the first, 0.8 px
    at the second: docs/farm.md), so those keep chunk ``k-1``'s points and only the later
    half is blended. Visibility is the chunk's with the larger weight, confidence blends
    like the points. The blend clip also holds the pure samples at ``s - 1`` and ``a``, so
    sub-frame times interpolate inside it. ``K`` is cut to leave the previous chunk one
    frame of its own.
    """
    clips = [(chunks[0].path, chunks[0].first)]
    for prev, cur in zip(chunks, chunks[1:], strict=False):
        k = min(cur.lead_in, prev.last - prev.first)
        if k <= 0:
            clips.append((cur.path, cur.first))
            continue
        s = cur.first - k
        span = list(range(s, cur.first))
        before = read_samples(prev.path, prim_path, [s - 1, *span])
        after = read_samples(cur.path, prim_path, [*span, cur.first])
        path = os.path.join(clip_dir, clip_name(prim_path, s, cur.first - 1, "blend"))
        writer = ClipWriter(path, prim_path, s, cur.first - 1, fingerprint=fingerprint)
        writer.add(before[0])
        held = k // 2
        for j, f in enumerate(span, start=1):
            p, c = before[j], after[j - 1]
            w = max(0, j - held) / (k - held + 1)
            pts = ((1.0 - w) * p.points.astype(np.float64) + w * c.points).astype(np.float32)
            conf = None if p.confidence is None or c.confidence is None else (
                (1.0 - w) * p.confidence + w * c.confidence)
            writer.add(FrameSample(f, pts, p.visible if w < 0.5 else c.visible, conf))
        writer.add(after[-1])
        writer.save()
        clips += [(path, s), (cur.path, cur.first)]
    return clips
