"""Plate sequences: frame tokens, existence checks up front, and read-ahead decoding.

Frame tokens (SHOT_FORMAT.md): ``####`` is the frame zero-padded to the number of ``#``;
``%04d`` (printf) and ``$F4`` (Houdini) mean the same; ``$F`` is unpadded. Only the file
name carries tokens: folders such as ``take#2/``, ``grade_100%d/`` or ``$FX_elements/``
are taken as they are written. Plates are
decoded on a background thread a few frames ahead of the tracker, so disk and EXR
decompression overlap with the flow computation. A sequence shot through a distorting
lens (:mod:`usdskin.geometry.lens`) reads as the ideal pinhole image the shot's camera describes.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from usdskin.errors import MediaError
from usdskin.geometry.lens import PlateLens
from usdskin.media.image_io import image_size, read_grey
from usdskin.runs.checkpoint import file_stat
from usdskin.runs.timing import StageTimes

if TYPE_CHECKING:
    from usdskin.media.colour import ColourSpace

_TOKEN = re.compile(r"#+|%0?(\d*)d|\$F(\d*)")


def frame_tokens(pattern: str) -> Iterator[re.Match[str]]:
    """The frame tokens of ``pattern``'s file name (its folders carry none), matched
    against the file name alone."""
    return _TOKEN.finditer(os.path.basename(pattern))


def has_frame_token(pattern: str) -> bool:
    return next(frame_tokens(pattern), None) is not None


def frame_path(pattern: str, frame: int) -> str:
    """The file of ``frame`` in ``pattern`` (every token in its file name is replaced)."""

    def sub(m: re.Match[str]) -> str:
        tok = m.group(0)
        if tok.startswith("#"):
            width = len(tok)
        elif tok.startswith("%"):
            width = int(m.group(1) or 0)
        else:
            width = int(m.group(2) or 0)
        return f"{frame:0{width}d}" if frame >= 0 else f"-{-frame:0{width}d}"

    folder, name = os.path.split(pattern)
    return os.path.join(folder, _TOKEN.sub(sub, name))


class PlateSequence:
    """The plates of ``frames``: from ``pattern`` (an absolute path with a frame token), or
    from ``per_frame`` paths (a time-sampled ``backPlate:*:image``); ``space``: their colour
    space when the shot or the first plate names one (:mod:`usdskin.media.colour`). With a
    ``lens``, :meth:`read` undistorts each plate (:meth:`read_original` does not)."""

    def __init__(
        self, pattern: str | None, frames: list[int], per_frame: dict[int, str] | None = None,
        space: ColourSpace | None = None, lens: PlateLens | None = None,
    ) -> None:
        if per_frame is None:
            if pattern is None or not has_frame_token(pattern):
                raise MediaError(f"plate path has no frame token (####, %04d or $F4): {pattern}")
        else:
            missing = [f for f in frames if f not in per_frame]
            if missing:
                raise MediaError(f"no plate path for frame {missing[0]} in the time-sampled plate image")
        self.pattern = pattern
        self.per_frame = per_frame
        self.frames = list(frames)
        self.space = space
        self.lens = lens

    def subset(self, frames: list[int]) -> PlateSequence:
        """The same plates (colour space and lens) for ``frames`` only."""
        return PlateSequence(self.pattern, frames, per_frame=self.per_frame, space=self.space, lens=self.lens)

    def with_lens(self, lens: PlateLens | None) -> PlateSequence:
        return PlateSequence(self.pattern, self.frames, per_frame=self.per_frame, space=self.space, lens=lens)

    def path(self, frame: int) -> str:
        if self.per_frame is not None:
            return self.per_frame[frame]
        assert self.pattern is not None
        return frame_path(self.pattern, frame)

    def first_size(self) -> tuple[int, int]:
        """``(width, height)`` of the first frame's plate, from its header."""
        first = self.frames[0]
        return image_size(self.path(first), f"plate of frame {first}")

    def check(self) -> tuple[int, int]:
        """Every plate exists and has one size; returns ``(width, height)``.

        Reads headers only, so a missing frame 900 fails before frame 1 is tracked.
        """
        size: tuple[int, int] | None = None
        first = None
        for f in self.frames:
            s = image_size(self.path(f), f"plate of frame {f}")
            if size is None:
                size, first = s, f
            elif s != size:
                raise MediaError(
                    f"plate of frame {f} is {s[0]}x{s[1]} but frame {first} is "
                    f"{size[0]}x{size[1]}: {self.path(f)}"
                )
        assert size is not None
        return size

    def identity(self, frame: int) -> list[object]:
        """What the plate of ``frame`` reads as depends on, JSON-ready: the file's size and
        mtime, the colour space and the lens of the frame (the STMap file's size and mtime
        too). What is cached from the plates (motion vectors) is keyed on it, so a changed
        calibration, map or colour space is computed again, not trusted."""
        lens: object = None
        if self.lens is not None:
            key = self.lens.lenses[frame]
            lens = [key, file_stat(key)] if isinstance(key, str) else repr(key)
        return [file_stat(self.path(frame)), repr(self.space) if self.space is not None else None, lens]

    def read(self, frame: int) -> np.ndarray:
        """Display-encoded grey plate ``(H, W)`` float32, undistorted when there is a lens."""
        plate = self.read_original(frame)
        return plate if self.lens is None else self.lens.at(frame).undistort(plate)

    def read_original(self, frame: int) -> np.ndarray:
        """The plate file's own pixels, display-encoded grey ``(H, W)`` float32."""
        return read_grey(self.path(frame), f"plate of frame {frame}", self.space)

    def iter_read_ahead(
        self, read_ahead: int = 3, times: StageTimes | None = None
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame, plate)`` in order while decoding up to ``read_ahead`` frames ahead.

        ``times`` gets ``plate decode`` (seconds decoding, on the reader thread, overlapped
        with tracking) and ``plate wait`` (seconds the caller waited for a plate).
        """

        def read(frame: int) -> np.ndarray:
            start = time.perf_counter()
            plate = self.read(frame)
            if times is not None:
                times.add("plate decode", time.perf_counter() - start)
            return plate

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="usdskin-plates") as pool:
            pending: list[tuple[int, Future[np.ndarray]]] = []
            it = iter(self.frames)
            for f in it:
                pending.append((f, pool.submit(read, f)))
                if len(pending) > read_ahead:
                    break
            while pending:
                f, fut = pending.pop(0)
                nxt = next(it, None)
                if nxt is not None:
                    pending.append((nxt, pool.submit(read, nxt)))
                waited = time.perf_counter()
                try:
                    plate = fut.result()
                except BaseException:
                    for _, p in pending:
                        p.cancel()
                    raise
                if times is not None:
                    times.add("plate wait", time.perf_counter() - waited)
                yield f, plate
