"""Eyelid-margin annotations: a JSON file of control points per frame, per eye.

The format (docs/landmarks.md)::

    {
      "format": "usdskin-landmarks",
      "version": 1,
      "image_size": [W, H],
      "eyes": [
        {"name": "eye", "crop": [x, y, w, h],
         "margins": [{"name": "upper", "points": 10}, {"name": "lower", "points": 10}],
         "vertex_indices": [...]}
      ],
      "frames": [{"frame": 1001, "points": {"eye": [[x, y], ...]}}, ...]
    }

Points are plate pixels, ``(x, y)`` from the top-left corner of the plate (pixel ``i``
spans ``[i, i + 1)``, so the centre of the top-left pixel is ``(0.5, 0.5)``). ``crop``
is the eye's box in the same pixels, integers: its top-left corner and size. Each eye's
points are its margins' control points in the order the margins list them.
``vertex_indices`` (optional) names the reference skin vertex of each control point.
Predictions (``usdskin landmarks predict``) are written in the same format.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

from usdskin.errors import OutputError, UsageError

FORMAT = "usdskin-landmarks"
VERSION = 1
COORDINATES = ("plate pixels, (x, y) from the top-left corner of the plate; pixel i spans "
               "[i, i + 1)")


@dataclass(frozen=True)
class Eye:
    """One eye: its name, crop box ``(x, y, w, h)`` (plate px, ints) and margins.

    ``margins`` is ``((name, point_count), ...)``; ``vertex_indices`` the skin vertex of
    each control point, or ``None``.
    """

    name: str
    crop: tuple[int, int, int, int]
    margins: tuple[tuple[str, int], ...]
    vertex_indices: tuple[int, ...] | None = None

    @property
    def n_points(self) -> int:
        return sum(n for _, n in self.margins)


@dataclass(frozen=True)
class Annotations:
    """Frames with control points: ``points[eye] (F, P, 2)`` plate px, rows in ``frames`` order."""

    image_size: tuple[int, int]
    eyes: tuple[Eye, ...]
    frames: tuple[int, ...]
    points: dict[str, np.ndarray]
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return dict(
            format=FORMAT, version=VERSION, coordinates=COORDINATES,
            image_size=list(self.image_size),
            eyes=[dict(name=e.name, crop=list(e.crop),
                       margins=[dict(name=m, points=n) for m, n in e.margins],
                       **({"vertex_indices": list(e.vertex_indices)} if e.vertex_indices else {}))
                  for e in self.eyes],
            **self.extra,
            frames=[dict(frame=int(f), points={e.name: np.round(self.points[e.name][i], 4).tolist()
                                               for e in self.eyes})
                    for i, f in enumerate(self.frames)],
        )

    def save(self, path: str) -> None:
        """Write the JSON file atomically; :class:`OutputError` when it cannot be written."""
        tmp = f"{path}.tmp{os.getpid()}"
        try:
            with open(tmp, "w") as fh:
                json.dump(self.to_json(), fh, indent=1)
                fh.write("\n")
            os.replace(tmp, path)
        except OSError as exc:
            raise OutputError(f"cannot write {path}: {exc.strerror}") from None


def load(path: str) -> Annotations:
    """Read and check an annotation file; a one-line :class:`UsageError` naming the file
    (and the frame) for anything malformed."""
    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise UsageError(f"annotations not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise UsageError(f"{path}: not JSON (line {exc.lineno}: {exc.msg})") from None
    try:
        return _parse(data, path)
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"{path}: not a landmarks file ({type(exc).__name__}: {exc})") from None


def _parse(data: dict, path: str) -> Annotations:
    if data.get("format") != FORMAT:
        raise UsageError(f"{path}: format is {data.get('format')!r}, not {FORMAT!r}")
    w, h = (int(v) for v in data["image_size"])
    eyes = []
    for e in data["eyes"]:
        crop = tuple(int(v) for v in e["crop"])
        if len(crop) != 4 or crop[2] < 8 or crop[3] < 8 or crop[0] < 0 or crop[1] < 0 \
                or crop[0] + crop[2] > w or crop[1] + crop[3] > h:
            raise UsageError(f"{path}: eye {e['name']!r}: crop {list(crop)} is not an x, y, w, h box "
                             f"of at least 8 x 8 px inside the {w} x {h} plate")
        margins = tuple((str(m["name"]), int(m["points"])) for m in e["margins"])
        vi = e.get("vertex_indices")
        eye = Eye(str(e["name"]), crop, margins, tuple(int(v) for v in vi) if vi else None)  # type: ignore[arg-type]
        if eye.n_points < 1 or (eye.vertex_indices and len(eye.vertex_indices) != eye.n_points):
            raise UsageError(f"{path}: eye {eye.name!r}: {eye.n_points} control points and "
                             f"{len(eye.vertex_indices or ())} vertex indices")
        eyes.append(eye)
    if not eyes or len({e.name for e in eyes}) != len(eyes):
        raise UsageError(f"{path}: eyes must be a non-empty list of distinct names")
    frames, points = [], {e.name: [] for e in eyes}
    for rec in data.get("frames", []):
        f = int(rec["frame"])
        for e in eyes:
            pts = np.asarray(rec["points"].get(e.name), dtype=np.float64)
            if pts.shape != (e.n_points, 2) or not np.all(np.isfinite(pts)):
                raise UsageError(f"{path}: frame {f}: eye {e.name!r} needs {e.n_points} finite (x, y) "
                                 f"points, got shape {pts.shape}")
            points[e.name].append(pts)
        frames.append(f)
    if len(set(frames)) != len(frames):
        raise UsageError(f"{path}: a frame is listed twice")
    extra = {k: v for k, v in data.items()
             if k not in ("format", "version", "coordinates", "image_size", "eyes", "frames")}
    return Annotations((w, h), tuple(eyes), tuple(frames),
                       {e.name: np.asarray(points[e.name]).reshape(len(frames), e.n_points, 2) for e in eyes},
                       extra)


def crop_around(points: np.ndarray, size: tuple[int, int], pad: float = 0.25,
                multiple: int = 8) -> tuple[int, int, int, int]:
    """An integer crop box ``(x, y, w, h)`` holding every point of ``points (..., 2)``.

    The points' bounding box grown by ``pad`` of its size on every side, rounded out to
    whole pixels (width and height to a multiple of ``multiple``) and kept inside the
    plate of ``size = (W, H)``.
    """
    p = np.asarray(points, np.float64).reshape(-1, 2)
    lo, hi = p.min(axis=0), p.max(axis=0)
    ext = np.maximum(hi - lo, 8.0)
    lo, hi = lo - pad * ext, hi + pad * ext
    w = int(min(size[0], multiple * np.ceil((hi[0] - lo[0]) / multiple)))
    h = int(min(size[1], multiple * np.ceil((hi[1] - lo[1]) / multiple)))
    cx, cy = 0.5 * (lo + hi)
    x = int(np.clip(round(cx - w / 2), 0, size[0] - w))
    y = int(np.clip(round(cy - h / 2), 0, size[1] - h))
    return x, y, w, h


def from_truth(truth_dir: str, count: int = 100, first: int | None = None,
               last: int | None = None) -> Annotations:
    """An annotation set from a synthetic eye scene's truth (``margins.json`` and friends).

    ``count`` frames evenly spaced over the truth's frames ``first..last`` (time codes,
    inclusive; default all), the true control points of each, and one crop box that
    holds the margins of *every* truth frame (so it fits unannotated frames too).
    """
    meta_path = os.path.join(truth_dir, "margins.json")
    try:
        with open(meta_path) as fh:
            meta = json.load(fh)
        with open(os.path.join(truth_dir, "frames.json")) as fh:
            frames_meta = json.load(fh)
        uv = np.load(os.path.join(truth_dir, "margins_uv_px.npy"))
    except FileNotFoundError as exc:
        raise UsageError(f"not a truth folder with eyelid margins: {exc.filename} is missing") from None
    except (OSError, ValueError) as exc:
        raise UsageError(f"{truth_dir}: cannot read the margin truth ({exc})") from None
    codes = [int(t) for t in meta["time_codes"]]
    size = (int(frames_meta["image_size"][0]), int(frames_meta["image_size"][1]))
    lo = codes[0] if first is None else first
    hi = codes[-1] if last is None else last
    pool = [i for i, t in enumerate(codes) if lo <= t <= hi]
    if count < 1 or count > len(pool):
        raise UsageError(f"cannot annotate {count} frames out of the {len(pool)} in {lo}..{hi}")
    pick = np.unique(np.round(np.linspace(0, len(pool) - 1, count)).astype(int))
    rows = [pool[i] for i in pick]
    eye = Eye(str(meta.get("eye", "eye")), crop_around(uv, size),
              tuple((m["name"], len(m["points"])) for m in meta["margins"]),
              tuple(int(v) for v in meta["vertex_indices"]))
    return Annotations(size, (eye,), tuple(codes[i] for i in rows), {eye.name: uv[rows]},
                       dict(source=f"truth of {os.path.abspath(truth_dir)}"))
