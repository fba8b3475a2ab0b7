"""A cache of plate-to-plate flow as EXR motion vectors, so the predictive flow ``w_p``
(which depends only on the plates) is computed once, in parallel farm tasks, and reused.

Only the flow predictor uses it (``--set prediction=flow``); the default predictor is the
body (each vertex follows its body-surface point) and computes no plate-to-plate flow.

Layout: ``DIR/<backend>.<frame>.exr`` (``dis.1001.exr``), one file per plate frame ``f``,
32-bit float, zip-compressed, on the plate's pixel grid, rows from the top. Channels,
like Nuke's motion vectors (``VectorGenerator``, SmartVectors), in plate pixels:

``forward.u``, ``forward.v``
    where the pixel of frame ``f`` is in frame ``f + 1`` (absent on the last frame);
``backward.u``, ``backward.v``
    where it is in frame ``f - 1`` (absent on the first frame).

``u`` grows to the right; ``v`` grows **up**, as in Nuke, so ``v = -dv`` of usdskin's flow
convention (:mod:`usdskin.flow.base`, ``v`` down). Metadata ``usdskin:flow`` holds the
backend and its parameters and ``usdskin:plates`` what the three plates used read as
(:meth:`usdskin.media.plates.PlateSequence.identity`: each file's size and mtime, the colour
space, the lens calibration or the STMap's file); an entry whose metadata does not match
the run is computed again, not trusted.

Plates shot through a distorting lens (:mod:`usdskin.geometry.lens`) are tracked undistorted; their
vectors are still written on the plate's grid in plate pixels, so that they line up with
the plates in a compositor, and are mapped back to the undistorted image when read.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import numpy as np

from usdskin.flow.base import FlowBackend
from usdskin.geometry.lens import PlateLens
from usdskin.media.image_io import read_channels, write_channels

FORWARD = ("forward.u", "forward.v")
BACKWARD = ("backward.u", "backward.v")


def vectors_path(folder: str, backend: str, frame: int) -> str:
    return os.path.join(folder, f"{backend}.{frame:04d}.exr")


def flow_key(backend: FlowBackend) -> str:
    return json.dumps({"name": backend.name, "params": backend.params()}, sort_keys=True, default=str)


def _to_channels(flow: np.ndarray, names: tuple[str, str]) -> dict[str, np.ndarray]:
    return {names[0]: flow[..., 0], names[1]: -flow[..., 1]}


def _from_channels(ch: dict[str, np.ndarray], names: tuple[str, str]) -> np.ndarray:
    return np.stack([ch[names[0]], -ch[names[1]]], axis=-1).astype(np.float32)


def _to_plate(lens: PlateLens | None, flow: np.ndarray, f: int, g: int) -> np.ndarray:
    return flow if lens is None else lens.at(f).flow_to_plate(flow, lens.at(g))


def compute_vectors(backend: FlowBackend, frames: list[int], read: Callable[[int], np.ndarray],
                    stat: Callable[[int], object], folder: str, wanted: list[int],
                    lens: PlateLens | None = None) -> tuple[int, int]:
    """Write the cache entries of ``wanted`` frames (of the shot's ``frames``); returns
    ``(computed, reused)``. ``read(f)`` gives the grey plate (undistorted through ``lens``
    when there is one: the flow is then mapped to plate pixels), ``stat(f)`` what it reads as
    (:meth:`usdskin.media.plates.PlateSequence.identity`)."""
    os.makedirs(folder, exist_ok=True)
    key = flow_key(backend)
    done = reused = 0
    cache: dict[int, np.ndarray] = {}

    def plate(f: int) -> np.ndarray:
        if f not in cache:
            cache[f] = read(f)
            for old in [k for k in cache if k < f - 1]:
                del cache[old]
        return cache[f]

    for f in wanted:
        i = frames.index(f)
        nxt = frames[i + 1] if i + 1 < len(frames) else None
        prv = frames[i - 1] if i > 0 else None
        plates = json.dumps([stat(g) if g is not None else None for g in (prv, f, nxt)])
        path = vectors_path(folder, backend.name, f)
        names = (FORWARD if nxt is not None else ()) + (BACKWARD if prv is not None else ())
        old = read_channels(path, names)
        if old is not None and old[1].get("usdskin:flow") == key and old[1].get("usdskin:plates") == plates:
            reused += 1
            continue
        channels: dict[str, np.ndarray] = {}
        if nxt is not None:
            flow = _to_plate(lens, backend.compute(plate(f), plate(nxt)), f, nxt)
            channels.update(_to_channels(flow, FORWARD))
        if prv is not None:
            flow = _to_plate(lens, backend.compute(plate(f), plate(prv)), f, prv)
            channels.update(_to_channels(flow, BACKWARD))
        write_channels(path, channels, {"usdskin:flow": key, "usdskin:plates": plates})
        done += 1
    return done, reused


class CachedFlow(FlowBackend):
    """A flow backend that answers plate-to-plate flow from the cache when it can.

    The pipeline :meth:`bind`\\ s each plate array to its frame; :meth:`compute` between the
    plates of two neighbouring frames reads the entry (checked against the backend and
    what the plates read as), anything else (a synthesized image, a missing entry) is computed
    by ``inner``. :attr:`hits` and :attr:`misses` count the answers. With a ``lens`` the
    entries (plate pixels) are mapped to the undistorted images the tracker works on.
    """

    def __init__(self, inner: FlowBackend, folder: str, frames: list[int],
                 stat: Callable[[int], object], lens: PlateLens | None = None) -> None:
        super().__init__()
        self.inner, self.folder, self.frames, self.stat = inner, folder, frames, stat
        self.lens = lens
        self.name, self.dense, self.uses_initial = inner.name, inner.dense, inner.uses_initial
        self._key = flow_key(inner)
        self._bound: list[tuple[int, np.ndarray]] = []
        self.hits = self.misses = 0

    def params(self) -> dict[str, object]:
        return self.inner.params()

    def bind(self, frame: int, plate: np.ndarray) -> None:
        """``plate`` is frame ``frame``'s (the last few are kept)."""
        self._bound = [*self._bound[-3:], (frame, plate)]

    def _frame_of(self, image: np.ndarray) -> int | None:
        return next((f for f, p in self._bound if p is image), None)

    def compute(self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None):
        fr, fm = self._frame_of(reference), self._frame_of(moving)
        if fr is not None and fm is not None and fr in self.frames and fm in self.frames:
            i, j = self.frames.index(fr), self.frames.index(fm)
            if abs(i - j) == 1:
                names = FORWARD if j == i + 1 else BACKWARD
                got = read_channels(vectors_path(self.folder, self.inner.name, fr), names)
                if got is not None and got[1].get("usdskin:flow") == self._key and got[1].get(
                        "usdskin:plates") == self._plates_key(i):
                    flow = _from_channels(got[0], names)
                    if flow.shape[:2] == reference.shape:
                        self.hits += 1
                        if self.lens is not None:
                            flow = self.lens.at(fr).flow_from_plate(flow, self.lens.at(fm))
                        return flow
        self.misses += 1
        return self.inner.compute(reference, moving, initial)

    def _plates_key(self, i: int) -> str:
        fs = self.frames
        return json.dumps([self.stat(fs[i - 1]) if i > 0 else None, self.stat(fs[i]),
                           self.stat(fs[i + 1]) if i + 1 < len(fs) else None])
