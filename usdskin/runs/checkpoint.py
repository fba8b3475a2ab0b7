"""Checkpoints of a ``usdskin track`` run, so that ``--resume`` continues after a crash.

Every ``--set checkpoint_every=N`` frames (default 25; 0 turns it off) the run saves what it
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
of :mod:`usdskin.tracking.frame_quality`).

Each ``.npz`` (written by ``numpy.savez``: stored, never compressed) is read only after
its SHA-256 is checked and, from the zip directory and each ``.npy`` header, that it holds
the arrays named below with their dtype kind and the shapes the shot gives (frames of the
chunk, the reference's vertex count): no array is decompressed or read that is larger than
the shot says, and nothing is ever unpickled. A chunk holds ``frames (K,)`` int64,
``points (K, N, 3)`` float32 (the prim's own space, exactly as authored),
``visible (K, N)`` bool, ``confidence (K,)`` float32 and ``stats (K, 3)`` float64 (mean and max
correction in pixels, fraction of vertices tracked) and ``flags (K,)`` int8 (0 a good
frame, 1 flagged, 2 flagged and fell back to the body). A state holds the arrays of
:meth:`usdskin.tracking.tracker.SkinTracker.export_state` (``uv``, ``visible``, ``anchor_tri``,
``anchor_bary``), one row per vertex the tracker works on (the reference's first, then those of
:mod:`usdskin.geometry.refine`), and ``last_agreement`` (0-d float64, NaN while unknown: the plate-motion
start's gate; a state without it resumes with the gate open); the previous plate is read again
from disk.

The fingerprint is the shot's path and the SHA-256 of every layer file the stage uses,
the output path and ``--no-sublayer``, and for every request its prim, resolved
settings, flow parameters, frames and texture file (size and modification time). A
checkpoint is resumed only when it matches, and the plates of the frames already
tracked are unchanged; later plates may have been replaced (fix a corrupt plate, then
resume). Anything else is a :class:`CheckpointError` (exit 2) naming what differs; a
checkpoint whose values do not fit the shot (a wrong type, count, shape or range, a body
triangle that does not exist, NaN points) is "damaged". Either way the one thing to do is
to run without ``--resume``.

The folder must be the user's own, never a symbolic link (:mod:`usdskin.runs.run_files`): a run
neither writes through nor empties a folder that a link points at. A save that cannot be
written (a full disk) is a warning and the run goes on without checkpoints.

Nothing here imports ``pxr``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import stat
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np

from usdskin._version import __version__
from usdskin.config import RunOptions
from usdskin.errors import UsageError
from usdskin.runs.run_files import check_own_folder, make_own_folder

log = logging.getLogger("usdskin")

FORMAT = "usdskin-checkpoint"
VERSION = 1
MANIFEST = "manifest.json"
#: Default of ``--set checkpoint_every=N``.
DEFAULT_EVERY: int = RunOptions.checkpoint_every  # the table of settings says it
_STATE_KEYS = ("uv", "visible", "anchor_tri", "anchor_bary")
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
    its :mod:`usdskin.tracking.frame_quality` flag."""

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
    #: the reference's vertex count (the rows of the saved points) and the body's triangle
    #: count (the range of a saved state's ``anchor_tri``), which a checkpoint is checked against
    vertices: int = 0
    body_faces: int = 0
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


class CheckpointError(UsageError):
    """A checkpoint that cannot be resumed (damaged, of another run, another format): its
    message gives the one thing to do, and no checkpoint of this run is kept to resume."""


class Checkpoint:
    """The checkpoint folder of one output: :meth:`load` it, :meth:`save` progress into
    it, :meth:`remove` it once the output is in place. ``every = 0`` saves nothing.

    Everything read back is checked against the shot before it is used: the manifest's
    types, counts and frames, and each array's name, dtype and shape from its ``.npy``
    header (before a byte of its data is read; arrays are stored, never compressed, so
    nothing grows on reading), then its values (finite points, body triangles that exist,
    flags and confidences in range). Anything else is a :class:`CheckpointError`, exit 2.
    A save that fails for want of space (or any other write error) is a warning: the run
    goes on without checkpoints.
    """

    def __init__(self, out: str, fingerprint: dict, every: int = DEFAULT_EVERY) -> None:
        if every < 0:
            raise UsageError(f"checkpoint every must be >= 0 (0: no checkpoints), got {every}")
        self.folder = checkpoint_folder(out)
        self.fingerprint = plain(fingerprint)
        self.every = int(every)
        self._entries: list[dict] = []  # manifest entries of the requests, as on disk
        self._owned = False  # the folder's manifest was written (or resumed) by this run
        self.saved_at: tuple[str, int] | None = None  # (prim, frame) of the newest save

    # ------------------------------------------------------------------ reading
    def check(self) -> None:
        """Refuse a checkpoint path that is a link, not a folder or another user's (exit 5)."""
        check_own_folder(self.folder, "checkpoint folder")

    def exists(self) -> bool:
        return check_own_folder(self.folder, "checkpoint folder") and os.path.isfile(
            os.path.join(self.folder, MANIFEST))

    def load(self, progress: list[RequestProgress]) -> list[Iterator[FrameRecord]] | None:
        """Fill ``progress`` from the checkpoint; returns each request's saved records
        (to author again, read one saved chunk at a time), or None when there is no checkpoint.

        Raises :class:`CheckpointError` when it was written for another run or is damaged.
        """
        if not self.exists():
            return None
        manifest = self._read_manifest()
        self._check_fingerprint(manifest)
        entries = manifest.get("requests")
        if (not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries)
                or [e.get("prim") for e in entries] != [p.prim for p in progress]):
            self.damaged("its requests do not match the shot's")
        records: list[Iterator[FrameRecord]] = []
        for entry, p in zip(entries, progress, strict=True):
            chunks = self._load_request(entry, p)
            records.append(self._records(chunks, p))
        self._entries = entries
        self._owned = True
        last = next((p for p in reversed(progress) if p.done), None)
        if last is not None:
            self.saved_at = (last.prim, last.frames[last.done - 1])
        return records

    def _read_manifest(self) -> dict:
        path = os.path.join(self.folder, MANIFEST)
        try:
            if not stat.S_ISREG(os.lstat(path).st_mode):
                self.damaged(f"{MANIFEST} is not a plain file")
            if os.path.getsize(path) > MAX_MANIFEST_BYTES:
                self.damaged(f"{MANIFEST} is larger than {MAX_MANIFEST_BYTES >> 20} MiB")
            with open(path, encoding="utf-8") as fh:
                manifest = json.load(fh)
        except (OSError, ValueError, RecursionError) as exc:
            self.damaged(f"{MANIFEST} unreadable: {_one_line(exc)}")
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            self.damaged(f"{MANIFEST} is not a usdskin checkpoint")
        if manifest.get("version") != VERSION:
            version = manifest.get("version")
            raise CheckpointError(
                f"checkpoint {self.folder} has format version {_short(version)}, this usdskin "
                f"reads {VERSION}; run without --resume to start over"
            )
        return manifest

    def _check_fingerprint(self, manifest: dict) -> None:
        old, new = manifest.get("fingerprint"), self.fingerprint
        what = _difference(old if isinstance(old, dict) else {}, new)
        if what:
            raise CheckpointError(
                f"checkpoint {self.folder} was written for another run ({what} differs); "
                "run without --resume to start over"
            )

    def _records(self, chunks: list[tuple[dict, int]], p: RequestProgress) -> Iterator[FrameRecord]:
        """The saved frames with their points, one chunk in memory at a time."""
        for chunk, count in chunks:
            arrays = self._npz(chunk, _chunk_spec(count, p.vertices), _CHUNK_KEYS)
            if not (np.all(np.isfinite(arrays["points"]))):
                self.damaged(f"{chunk['file']} holds NaN or infinite points")
            for k, f in enumerate(arrays["frames"]):
                yield FrameRecord(int(f), arrays["points"][k], arrays["visible"][k],
                                  float(arrays["confidence"][k]),
                                  tuple(float(x) for x in arrays["stats"][k]), int(arrays["flags"][k]))

    def _load_request(self, entry: dict, p: RequestProgress) -> list[tuple[dict, int]]:
        """Check ``entry`` and fill ``p`` with its per-frame figures; returns the chunks (with
        their frame counts) whose points :meth:`_records` reads when they are authored."""
        done = entry.get("done")
        if not _is_int(done) or not 0 <= done <= len(p.frames):
            self.damaged(f"{p.prim}: {_short(done)} frames done of {len(p.frames)}")
        stats_plates, chunks = entry.get("plates"), entry.get("chunks")
        if not isinstance(stats_plates, list) or len(stats_plates) != done or not all(
                stat_ is None or (isinstance(stat_, list) and len(stat_) == 2 and all(map(_is_int, stat_)))
                for stat_ in stats_plates):
            self.damaged(f"{p.prim}: the plates recorded do not match its {done} frames")
        if not isinstance(chunks, list) or not all(isinstance(c, dict) for c in chunks):
            self.damaged(f"{p.prim}: its chunks are not a list of files")
        for k in range(done):
            if file_stat(p.plate_paths[k]) != stats_plates[k]:
                raise CheckpointError(
                    f"checkpoint {self.folder}: the plate of frame {p.frames[k]} changed since it was "
                    f"tracked ({p.plate_paths[k]}); run without --resume to start over"
                )
        # the per-frame figures now; the points chunk by chunk when authored (memory stays flat)
        count, listed = 0, []
        for chunk in chunks:
            first, last = chunk.get("first"), chunk.get("last")
            if (not _is_int(first) or not _is_int(last) or count >= done or first != p.frames[count]
                    or last not in p.frames[count:done]):
                self.damaged(f"chunk {_short(chunk.get('file'))} does not continue the frames before it")
            n = p.frames.index(last, count) - count + 1
            arrays = self._npz(chunk, _chunk_spec(n, p.vertices), _SMALL_KEYS)
            frames = [int(f) for f in arrays["frames"]]
            confidence, stats, flags = arrays["confidence"], arrays["stats"], arrays["flags"]
            if frames != p.frames[count:count + n]:
                self.damaged(f"chunk {chunk['file']} does not continue the frames before it")
            if (not np.all((confidence >= 0) & (confidence <= 1)) or not np.all(np.isfinite(stats))
                    or np.any(stats[:, :2] < 0) or not np.all((stats[:, 2] >= 0) & (stats[:, 2] <= 1))
                    or not np.all(np.isin(flags, (0, 1, 2)))):
                self.damaged(f"chunk {chunk['file']} holds confidences, statistics or flags out of range")
            for k, f in enumerate(frames):
                p.add(FrameRecord(f, np.empty((0, 3), np.float32), np.empty(0, bool),
                                  float(confidence[k]), tuple(float(x) for x in stats[k]), int(flags[k])),
                      pending=False)
            listed.append((chunk, n))
            count += n
        if count != done:
            self.damaged(f"{p.prim}: {count} frames saved, the manifest says {done}")
        if 0 < done < len(p.frames):
            self._load_state(entry.get("state"), p, done)
        return listed

    def _load_state(self, st: object, p: RequestProgress, done: int) -> None:
        if not isinstance(st, dict):
            self.damaged(f"{p.prim}: no tracker state to continue from")
        prev, reference = st.get("prev_plate_frame"), st.get("reference")
        if not _is_int(prev) or prev not in p.frames[:done]:
            self.damaged(f"{p.prim}: previous plate frame {_short(prev)} was not tracked")
        if isinstance(reference, bool) or not isinstance(reference, (int, float)) or not -1 <= reference <= 1:
            self.damaged(f"{p.prim}: reference agreement {_short(reference)} is not a number in [-1, 1]")
        state = self._npz(st, _STATE_SPEC, _STATE_KEYS, _OPTIONAL_STATE_KEYS)
        rows = len(state["uv"])
        if rows < p.vertices:
            self.damaged(f"{st['file']}: tracker state of {rows} vertices, the reference has {p.vertices}")
        floats = [state[k] for k in ("uv", "anchor_bary")]
        if not all(np.all(np.isfinite(a)) for a in floats):
            self.damaged(f"{st['file']} holds NaN or infinite values")
        tri = state["anchor_tri"]
        if rows and (int(tri.min()) < 0 or int(tri.max()) >= p.body_faces):
            self.damaged(f"{st['file']}: body triangles outside the body's {p.body_faces}")
        state["anchor_tri"] = tri.astype(np.int64)
        p.state, p.prev_plate_frame, p.reference = state, int(prev), float(reference)

    def _npz(self, ref: dict, spec: dict[str, tuple[tuple, str]], keys: tuple[str, ...],
             optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
        """The arrays ``keys`` (and those of ``optional`` it holds) of the file ``ref`` names,
        after its checksum and every array's header is checked against ``spec``."""
        name = ref.get("file")
        if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name):
            self.damaged(f"a file name {_short(name)} that usdskin does not write")
        path = os.path.join(self.folder, name)
        try:
            st = os.lstat(path)
        except OSError:
            self.damaged(f"{name} is missing")
        if not stat.S_ISREG(st.st_mode):
            self.damaged(f"{name} is not a plain file")
        if sha256_file(path) != ref.get("sha256"):
            self.damaged(f"{name} does not match its checksum")
        try:
            return _read_npz(path, spec, keys, optional)
        except _Damaged as exc:
            self.damaged(f"{name}: {exc}")
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            self.damaged(f"{name} unreadable: {_one_line(exc)}")

    def damaged(self, why: str) -> NoReturn:
        """Raise the :class:`CheckpointError` of a damaged checkpoint, ``why`` in words."""
        raise CheckpointError(f"checkpoint {self.folder} is damaged ({why}); "
                              "run without --resume to start over")

    # ------------------------------------------------------------------ writing
    def due(self, done: int, total: int) -> bool:
        """Whether to save after ``done`` frames of a request of ``total`` (never before the
        second frame, nor after the last: the output is written then)."""
        return self.every > 0 and done >= 2 and done % self.every == 0 and done < total

    def save(self, progress: list[RequestProgress]) -> None:
        """Write the records not saved yet, the states, then the manifest (atomically).

        A write that fails (no space left, a file-size limit, …) is a warning, not the end
        of the run: what this save wrote is removed, an earlier checkpoint of this run is
        kept, and the run goes on without saving again (``every`` becomes 0)."""
        written: list[str] = []
        try:
            if not self._owned:
                if check_own_folder(self.folder, "checkpoint folder"):
                    shutil.rmtree(self.folder)  # an earlier run's, not resumed
                make_own_folder(self.folder, "checkpoint folder")
                self._entries = []
            while len(self._entries) < len(progress):
                self._entries.append({"prim": progress[len(self._entries)].prim, "done": 0, "chunks": [],
                                      "plates": []})
            self._save(progress, written)
        except OSError as exc:
            self._remove(written)
            log.warning("warning: cannot save a checkpoint in %s: %s; going on without checkpoints",
                        self.folder, exc.strerror or exc)
            self.every = 0
            for p in progress:
                p.pending = []
            if not self._owned:
                self._remove_folder()
            return
        except BaseException:  # interrupted mid-save: the manifest on disk names none of these
            self._remove(written)
            if not self._owned:
                self._remove_folder()
            raise
        self._owned = True
        self._remove_unreferenced()

    def _remove(self, written: list[str]) -> None:
        for name in written:
            with contextlib.suppress(OSError):
                os.remove(os.path.join(self.folder, name))

    def _save(self, progress: list[RequestProgress], written: list[str]) -> None:
        index = len(progress) - 1
        entries = [dict(e, chunks=list(e["chunks"]), plates=list(e["plates"])) for e in self._entries]
        for i, p in enumerate(progress):
            entry = entries[i]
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
            entry.pop("state", None)
            if p.state is not None and 0 < p.done < len(p.frames):
                name = f"r{i}-state-{p.frames[p.done - 1]}.npz"
                written.append(name)
                digest = self._write_npz(name, {k: p.state[k] for k in _STATE_KEYS + _OPTIONAL_STATE_KEYS
                                                if k in p.state})
                entry["state"] = {"file": name, "sha256": digest, "prev_plate_frame": p.prev_plate_frame,
                                  "reference": float(p.reference)}
            if p.done:
                index = i
        manifest = {"format": FORMAT, "version": VERSION, "usdskin": __version__,
                    "fingerprint": self.fingerprint, "requests": entries}
        self._write_atomic(MANIFEST, json.dumps(manifest, indent=1).encode("utf-8"))
        written.clear()  # the manifest names them now
        self._entries = entries
        for p in progress:
            p.pending = []
        p = progress[index]
        self.saved_at = (p.prim, p.frames[p.done - 1]) if p.done else None

    def _write_npz(self, name: str, arrays: dict[str, np.ndarray]) -> str:
        tmp = os.path.join(self.folder, name + ".tmp")
        try:
            with _create(tmp) as fh:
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
            with _create(tmp) as fh:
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

    def _remove_folder(self) -> None:
        """Delete the folder when it is a real one (a link there is never followed)."""
        with contextlib.suppress(OSError):
            if stat.S_ISDIR(os.lstat(self.folder).st_mode):
                shutil.rmtree(self.folder)

    def remove(self) -> None:
        """Delete the folder (after the output is in place)."""
        if self._owned or os.path.isfile(os.path.join(self.folder, MANIFEST)):
            self._remove_folder()
        self.saved_at = None

    def hint(self) -> str:
        """What to tell the user about the checkpoint kept after a failure."""
        if self.saved_at is None:
            return ""
        prim, frame = self.saved_at
        return (f"a checkpoint after frame {frame} of {prim} is kept in {self.folder}: "
                "rerun with --resume to continue from it")


#: A manifest is a few bytes per frame; one larger than this was not written by usdskin.
MAX_MANIFEST_BYTES = 256 << 20
#: The names :meth:`Checkpoint.save` gives its files.
_SAFE_NAME = re.compile(r"r\d+-(frames-\d+-\d+|state-\d+)\.npz")
#: dtype kinds of the saved arrays: i integers, f floats, b bool ("N": the vertices the
#: tracker works on, the same in every array of a state; ints in a shape are exact).
_STATE_SPEC: dict[str, tuple[tuple, str]] = {
    "uv": (("N", 2), "f"), "visible": (("N",), "b"), "anchor_tri": (("N",), "iu"),
    "anchor_bary": (("N", 3), "f"), "last_agreement": ((), "f"),
}
#: State a checkpoint may hold (the tracker continues without it: its plate-motion check runs).
_OPTIONAL_STATE_KEYS = ("last_agreement",)


def _chunk_spec(frames: int, vertices: int) -> dict[str, tuple[tuple, str]]:
    return {"frames": ((frames,), "i"), "points": ((frames, vertices, 3), "f"),
            "visible": ((frames, vertices), "b"), "confidence": ((frames,), "f"),
            "stats": ((frames, 3), "f"), "flags": ((frames,), "i")}


class _Damaged(Exception):
    """What is wrong with one ``.npz`` (the caller names the file and the checkpoint)."""


def _read_npz(path: str, spec: dict[str, tuple[tuple, str]], keys: tuple[str, ...],
              optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read the arrays ``keys`` (and ``optional`` ones when present) of an ``.npz`` after
    checking, from the zip directory and each ``.npy`` header, that it holds only arrays of
    ``spec`` with their dtype kind and shape, stored uncompressed: no array is read that
    is larger than the shot says, nor one that would grow in memory beyond the file."""
    sizes: dict[str, int] = {}
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf:
        members = {info.filename: info for info in zf.infolist()}
        names = {n[:-4] for n in members if n.endswith(".npy")}
        if len(names) != len(members) or not names <= set(spec) or not set(keys) <= names:
            raise _Damaged(f"holds {sorted(members)[:8]}, not the arrays of a checkpoint")
        for key in sorted(names, key=lambda k: (k not in ("uv", "frames"), k)):
            info = members[key + ".npy"]
            if info.compress_type != zipfile.ZIP_STORED or info.compress_size != info.file_size:
                raise _Damaged(f"array {key} is compressed (usdskin stores its arrays)")
            want_shape, kinds = spec[key]
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
                elif version == (2, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
                else:
                    raise _Damaged(f"array {key} has .npy format version {version}")
                if fortran or dtype.hasobject or not dtype.isnative or dtype.kind not in kinds or (
                        len(shape) != len(want_shape)):
                    raise _Damaged(f"array {key} is {dtype.str} {shape}, not the kind usdskin saves")
                for got, want in zip(shape, want_shape, strict=True):
                    if isinstance(want, str):
                        want = sizes.setdefault(want, got)
                    if got != want:
                        raise _Damaged(f"array {key} has shape {shape}, the shot needs {tuple(want_shape)}")
                nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                if info.file_size != fh.tell() + nbytes:
                    raise _Damaged(f"array {key} is {info.file_size} bytes, its header says "
                                   f"{fh.tell() + nbytes}")
                if key not in keys and key not in optional:
                    continue
                data = fh.read(nbytes)
            if len(data) != nbytes:
                raise _Damaged(f"array {key} is truncated")
            if dtype.kind == "b" and data.strip(b"\x00\x01"):
                raise _Damaged(f"array {key} holds values that are neither true nor false")
            out[key] = np.frombuffer(data, dtype).reshape(shape).copy()
    return out


@contextlib.contextmanager
def _create(path: str) -> Iterator:
    """Open a new file at ``path`` for writing; whatever was there (a link too) is removed
    first, and the file is created, never opened through a link."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    with os.fdopen(fd, "wb") as fh:
        yield fh


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _short(value: object) -> str:
    """A value read from a manifest, as a message shows it (short, one line)."""
    text = " ".join(repr(value).split())
    return text if len(text) <= 40 else text[:37] + "..."


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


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
