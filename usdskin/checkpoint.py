"""Checkpoints of a ``usdskin track`` run, so that ``--resume`` continues after a crash.

Every ``--checkpoint-every N`` frames (default 25; 0 turns it off) the run saves what it
has tracked so far into a folder beside the output, ``OUT`` → ``.OUT.checkpoint/``
(``shot.skin.usda`` → ``.shot.skin.usda.checkpoint/``). ``usdskin track ... --resume``
re-authors the saved frames, restores the tracker and goes on from the next frame, and
writes the same bytes an uninterrupted run writes. A run that succeeds removes the
folder; one that fails or is interrupted keeps it (the error says so).

The format (version 1) is plain data, never pickle::

    manifest.json             the entry point; written last, by write-then-rename
    r0-frames-1001-1025.npz   the frames of request 0 saved by one checkpoint
    r0-state-1025.npz         the tracker's state after frame 1025 of request 0

``manifest.json`` holds ``format`` (``"usdskin-checkpoint"``), ``version`` (1),
``usdskin`` (the version that wrote it), ``fingerprint`` (what the run depends on, see
below) and ``requests``: one entry per request prim, in tracking order, with ``prim``,
``done`` (frames tracked), ``chunks`` (``file``, ``sha256``, ``first``, ``last`` frame),
``plates`` (``[size, mtime_ns]`` of the plate of every tracked frame) and, while the
request is unfinished, ``state`` (``file``, ``sha256``, ``prev_plate_frame``, the frame
whose plate is the next flow's ``I_{t-1}``, and ``reference``, the best agreement so far
of :mod:`usdskin.frame_quality`).

Each ``.npz`` is read with ``numpy.load(allow_pickle=False)`` after its SHA-256 is
checked. A chunk holds ``frames (K,)`` int64, ``points (K, N, 3)`` float32 (the prim's
own space, exactly as authored), ``visible (K, N)`` bool, ``confidence (K,)`` float32 and
``stats (K, 3)`` float64 (mean and max correction in pixels, fraction of vertices
tracked) and ``flags (K,)`` int8 (0 a good frame, 1 flagged, 2 flagged and fell back to
the body). A state holds the arrays of :meth:`usdskin.tracker.SkinTracker.export_state`
(``uv``, ``visible``, ``anchor_tri``, ``anchor_bary``, the skin's rest place on the body
``rest_tri`` and ``rest_bary``, and with ``skinTracking:slideMomentum``
on the prior's ``momentum_points``, ``momentum_slide``, ``momentum_motion`` and
``momentum_known``), one row per vertex the tracker works on (the reference's first, then
those of :mod:`usdskin.refine`); the previous plate is read again from disk.

The fingerprint is the shot's path and the SHA-256 of every layer file the stage uses,
the output path and ``--no-sublayer``, and for every request its prim, resolved
settings, flow parameters, frames and texture file (size and modification time). A
checkpoint is resumed only when it matches, and the plates of the frames already
tracked are unchanged; later plates may have been replaced (fix a corrupt plate, then
resume). Anything else is a :class:`~usdskin.errors.UsageError` naming what differs.

Nothing here imports ``pxr``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from ._version import __version__
from .errors import UsageError
from .slide_momentum import STATE_KEYS as MOMENTUM_KEYS

log = logging.getLogger("usdskin")

FORMAT = "usdskin-checkpoint"
VERSION = 1
MANIFEST = "manifest.json"
#: Default of ``--checkpoint-every``.
DEFAULT_EVERY = 25
_STATE_KEYS = ("uv", "visible", "anchor_tri", "anchor_bary")
#: Saved when the run has them (``slideMomentum`` on, the fingerprint holds the setting; the
#: rest place once the first frame has found it).
_OPTIONAL_STATE_KEYS = MOMENTUM_KEYS + ("rest_tri", "rest_bary")
_CHUNK_KEYS = ("frames", "points", "visible", "confidence", "stats", "flags")
_SMALL_KEYS = ("frames", "confidence", "stats", "flags")


def checkpoint_folder(out: str) -> str:
    """The checkpoint folder of the output ``out``: ``.<name>.checkpoint`` beside it."""
    out = os.path.abspath(out)
    return os.path.join(os.path.dirname(out), f".{os.path.basename(out)}.checkpoint")


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_stat(path: str) -> list[int] | None:
    """``[size, mtime_ns]`` of a file, or None when it is missing."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [int(st.st_size), int(st.st_mtime_ns)]


def plain(value: object) -> object:
    """``value`` as it reads back from JSON (tuples become lists, numpy scalars numbers)."""
    return json.loads(json.dumps(value, default=lambda v: v.item() if isinstance(v, np.generic) else str(v)))


@dataclass
class FrameRecord:
    """One tracked frame as authored: local float32 points ``(N, 3)``, visibility ``(N,)``,
    confidence, ``stats`` (mean correction px, max correction px, fraction tracked) and
    its :mod:`usdskin.frame_quality` flag."""

    frame: int
    points: np.ndarray
    visible: np.ndarray
    confidence: float
    stats: tuple[float, float, float]
    flag: int = 0  # 0: a good frame, 1: flagged with a warning, 2: flagged and fell back to the body


@dataclass
class RequestProgress:
    """How far one request has come: per-frame stats of every tracked frame, the records
    not yet saved, and the state to continue from."""

    prim: str
    frames: list[int]
    plate_paths: list[str]
    stats: list[tuple[float, float, float]] = field(default_factory=list)
    confidence: list[float] = field(default_factory=list)
    flags: list[int] = field(default_factory=list)
    pending: list[FrameRecord] = field(default_factory=list)
    state: dict[str, np.ndarray] | None = None
    prev_plate_frame: int | None = None
    reference: float = 0.0

    @property
    def done(self) -> int:
        return len(self.stats)

    def add(self, record: FrameRecord, *, pending: bool = True) -> None:
        self.stats.append(record.stats)
        self.confidence.append(record.confidence)
        self.flags.append(record.flag)
        if pending:
            self.pending.append(record)

    @property
    def flagged(self) -> list[int]:
        return [f for f, flag in zip(self.frames, self.flags, strict=False) if flag]

    @property
    def fell_back(self) -> list[int]:
        return [f for f, flag in zip(self.frames, self.flags, strict=False) if flag == 2]


class Checkpoint:
    """The checkpoint folder of one output: :meth:`load` it, :meth:`save` progress into
    it, :meth:`remove` it once the output is in place. ``every = 0`` saves nothing."""

    def __init__(self, out: str, fingerprint: dict, every: int = DEFAULT_EVERY) -> None:
        if every < 0:
            raise UsageError(f"--checkpoint-every must be >= 0 (0: no checkpoints), got {every}")
        self.folder = checkpoint_folder(out)
        self.fingerprint = plain(fingerprint)
        self.every = int(every)
        self._entries: list[dict] = []  # manifest entries of the requests, as on disk
        self._owned = False  # the folder's manifest was written (or resumed) by this run
        self.saved_at: tuple[str, int] | None = None  # (prim, frame) of the newest save

    # ------------------------------------------------------------------ reading
    def exists(self) -> bool:
        return os.path.isfile(os.path.join(self.folder, MANIFEST))

    def load(self, progress: list[RequestProgress]) -> list[Iterator[FrameRecord]] | None:
        """Fill ``progress`` from the checkpoint; returns each request's saved records
        (to author again, read one saved chunk at a time), or None when there is no checkpoint.

        Raises :class:`UsageError` when it was written for another run or is damaged.
        """
        if not self.exists():
            return None
        manifest = self._read_manifest()
        self._check_fingerprint(manifest)
        entries = manifest.get("requests")
        if not isinstance(entries, list) or [e.get("prim") for e in entries] != [p.prim for p in progress]:
            self._damaged("its requests do not match the shot's")
        records: list[Iterator[FrameRecord]] = []
        for entry, p in zip(entries, progress, strict=True):
            self._load_request(entry, p)
            records.append(self._records(entry.get("chunks", []), p))
        self._entries = entries
        self._owned = True
        last = next((p for p in reversed(progress) if p.done), None)
        if last is not None:
            self.saved_at = (last.prim, last.frames[last.done - 1])
        return records

    def _read_manifest(self) -> dict:
        path = os.path.join(self.folder, MANIFEST)
        try:
            with open(path, encoding="utf-8") as fh:
                manifest = json.load(fh)
        except (OSError, ValueError) as exc:
            self._damaged(f"{MANIFEST} unreadable: {exc}")
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            self._damaged(f"{MANIFEST} is not a usdskin checkpoint")
        if manifest.get("version") != VERSION:
            raise UsageError(
                f"checkpoint {self.folder} has format version {manifest.get('version')}, this usdskin "
                f"reads {VERSION}; run without --resume to start over"
            )
        return manifest

    def _check_fingerprint(self, manifest: dict) -> None:
        old, new = manifest.get("fingerprint") or {}, self.fingerprint
        what = _difference(old, new)
        if what:
            raise UsageError(
                f"checkpoint {self.folder} was written for another run ({what} differs); "
                "run without --resume to start over"
            )

    def _records(self, chunks: list[dict], p: RequestProgress) -> Iterator[FrameRecord]:
        """The saved frames with their points, one chunk in memory at a time."""
        n_points = None
        for chunk in chunks:
            arrays = self._npz(chunk, _CHUNK_KEYS)
            n = len(arrays["frames"])
            if arrays["points"].shape[0] != n or arrays["visible"].shape[0] != n or (
                    n_points is not None and arrays["points"].shape[1] != n_points):
                self._damaged(f"chunk {chunk.get('file')} does not continue the frames before it")
            n_points = arrays["points"].shape[1]
            for k, f in enumerate(arrays["frames"]):
                yield FrameRecord(int(f), arrays["points"][k], arrays["visible"][k],
                                  float(arrays["confidence"][k]),
                                  tuple(float(x) for x in arrays["stats"][k]), int(arrays["flags"][k]))

    def _load_request(self, entry: dict, p: RequestProgress) -> None:
        done = int(entry.get("done", 0))
        if not 0 <= done <= len(p.frames):
            self._damaged(f"{p.prim}: {done} frames done of {len(p.frames)}")
        stats_plates = entry.get("plates", [])
        if len(stats_plates) != done:
            self._damaged(f"{p.prim}: plates recorded for {len(stats_plates)} of {done} frames")
        for k in range(done):
            if file_stat(p.plate_paths[k]) != stats_plates[k]:
                raise UsageError(
                    f"checkpoint {self.folder}: the plate of frame {p.frames[k]} changed since it was "
                    f"tracked ({p.plate_paths[k]}); run without --resume to start over"
                )
        # the per-frame figures now; the points chunk by chunk when authored (memory stays flat)
        count, chunks = 0, entry.get("chunks", [])
        for chunk in chunks:
            arrays = self._npz(chunk, _SMALL_KEYS)
            frames = [int(f) for f in arrays["frames"]]
            n = len(frames)
            if (frames != p.frames[count:count + n] or arrays["stats"].shape != (n, 3)
                    or arrays["confidence"].shape != (n,) or arrays["flags"].shape != (n,)):
                self._damaged(f"chunk {chunk.get('file')} does not continue the frames before it")
            for k, f in enumerate(frames):
                p.add(FrameRecord(f, np.empty((0, 3), np.float32), np.empty(0, bool),
                                  float(arrays["confidence"][k]),
                                  tuple(float(x) for x in arrays["stats"][k]), int(arrays["flags"][k])),
                      pending=False)
            count += n
        if count != done:
            self._damaged(f"{p.prim}: {count} frames saved, the manifest says {done}")
        if 0 < done < len(p.frames):
            st = entry.get("state")
            if not isinstance(st, dict):
                self._damaged(f"{p.prim}: no tracker state to continue from")
            p.state = self._npz(st, _STATE_KEYS, _OPTIONAL_STATE_KEYS)
            p.prev_plate_frame = int(st["prev_plate_frame"])
            p.reference = float(st["reference"])
            if p.prev_plate_frame not in p.frames[:done]:
                self._damaged(f"{p.prim}: previous plate frame {p.prev_plate_frame} was not tracked")

    def _npz(self, ref: dict, keys: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
        name = str(ref.get("file", ""))
        path = os.path.join(self.folder, os.path.basename(name))
        if not os.path.isfile(path):
            self._damaged(f"{name} is missing")
        if sha256_file(path) != ref.get("sha256"):
            self._damaged(f"{name} does not match its checksum")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: np.array(data[k]) for k in keys}
                arrays.update({k: np.array(data[k]) for k in optional if k in data.files})
        except (OSError, ValueError, KeyError) as exc:
            self._damaged(f"{name} unreadable: {exc}")
        return arrays

    def _damaged(self, why: str):
        raise UsageError(
            f"checkpoint {self.folder} is damaged ({why}); delete it or run without --resume"
        )

    # ------------------------------------------------------------------ writing
    def due(self, done: int, total: int) -> bool:
        """Whether to save after ``done`` frames of a request of ``total`` (never before the
        second frame, nor after the last: the output is written then)."""
        return self.every > 0 and done >= 2 and done % self.every == 0 and done < total

    def save(self, progress: list[RequestProgress]) -> None:
        """Write the records not saved yet, the states, then the manifest (atomically)."""
        if not self._owned:
            shutil.rmtree(self.folder, ignore_errors=True)  # an earlier run's, not resumed
            os.makedirs(self.folder, exist_ok=True)
            self._entries = []
        while len(self._entries) < len(progress):
            self._entries.append({"prim": progress[len(self._entries)].prim, "done": 0, "chunks": [],
                                  "plates": []})
        written: list[str] = []
        try:
            self._save(progress, written)
        except BaseException:  # interrupted mid-save: the manifest on disk names none of these
            for name in written:
                with contextlib.suppress(OSError):
                    os.remove(os.path.join(self.folder, name))
            raise
        self._owned = True
        self._remove_unreferenced()

    def _save(self, progress: list[RequestProgress], written: list[str]) -> None:
        index = len(progress) - 1
        for i, p in enumerate(progress):
            entry = self._entries[i]
            if p.pending:
                first, last = p.pending[0].frame, p.pending[-1].frame
                name = f"r{i}-frames-{first}-{last}.npz"
                written.append(name)
                digest = self._write_npz(name, {
                    "frames": np.array([r.frame for r in p.pending], np.int64),
                    "points": np.stack([np.asarray(r.points, np.float32) for r in p.pending]),
                    "visible": np.stack([np.asarray(r.visible, bool) for r in p.pending]),
                    "confidence": np.array([r.confidence for r in p.pending], np.float32),
                    "stats": np.array([r.stats for r in p.pending], np.float64),
                    "flags": np.array([r.flag for r in p.pending], np.int8),
                })
                entry["chunks"].append({"file": name, "sha256": digest, "first": first, "last": last})
                entry["plates"].extend(file_stat(p.plate_paths[k]) for k in range(entry["done"], p.done))
                entry["done"] = p.done
                p.pending = []
            entry.pop("state", None)
            if p.state is not None and 0 < p.done < len(p.frames):
                name = f"r{i}-state-{p.frames[p.done - 1]}.npz"
                written.append(name)
                saved = _STATE_KEYS + tuple(k for k in _OPTIONAL_STATE_KEYS if k in p.state)
                digest = self._write_npz(name, {k: p.state[k] for k in saved})
                entry["state"] = {"file": name, "sha256": digest, "prev_plate_frame": p.prev_plate_frame,
                                  "reference": float(p.reference)}
            if p.done:
                index = i
        manifest = {"format": FORMAT, "version": VERSION, "usdskin": __version__,
                    "fingerprint": self.fingerprint, "requests": self._entries}
        self._write_atomic(MANIFEST, json.dumps(manifest, indent=1).encode("utf-8"))
        written.clear()  # the manifest names them now
        p = progress[index]
        self.saved_at = (p.prim, p.frames[p.done - 1]) if p.done else None

    def _write_npz(self, name: str, arrays: dict[str, np.ndarray]) -> str:
        tmp = os.path.join(self.folder, name + ".tmp")
        try:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
                fh.flush()
                os.fsync(fh.fileno())
            digest = sha256_file(tmp)
            os.replace(tmp, os.path.join(self.folder, name))
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.remove(tmp)
        return digest

    def _write_atomic(self, name: str, data: bytes) -> None:
        tmp = os.path.join(self.folder, name + ".tmp")
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, os.path.join(self.folder, name))
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.remove(tmp)

    def _remove_unreferenced(self) -> None:
        keep = {MANIFEST}
        for e in self._entries:
            keep.update(c["file"] for c in e["chunks"])
            if "state" in e:
                keep.add(e["state"]["file"])
        for name in os.listdir(self.folder):
            if name not in keep:
                with contextlib.suppress(OSError):
                    os.remove(os.path.join(self.folder, name))

    def remove(self) -> None:
        """Delete the folder (after the output is in place)."""
        if self._owned or self.exists():
            shutil.rmtree(self.folder, ignore_errors=True)
        self.saved_at = None

    def hint(self) -> str:
        """What to tell the user about the checkpoint kept after a failure."""
        if self.saved_at is None:
            return ""
        prim, frame = self.saved_at
        return (f"a checkpoint after frame {frame} of {prim} is kept in {self.folder}: "
                "rerun with --resume to continue from it")


def _difference(old: object, new: object, keys: tuple[str, ...] = ()) -> str:
    """Where two fingerprints first differ, in words ('' when they are equal)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new)):
            d = _difference(old.get(key), new.get(key), (*keys, str(key)))
            if d:
                return d
        return ""
    if old == new:
        return ""
    if len(keys) >= 3 and keys[0] == "requests":  # ("requests", prim, "settings", "lambda_")
        return f"{' '.join(keys[2:])} of {keys[1]}"
    return " ".join(keys) or "the fingerprint"
