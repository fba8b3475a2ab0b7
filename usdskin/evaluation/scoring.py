"""Scoring a tracked result against ground truth (the bench's truth-folder format).

A truth folder holds ``frames.json`` (time codes, image size, ``metersPerUnit``, the
camera per frame, prim paths), ``skin_world.npy`` ``(T, N, 3)``, ``body_attached_world.npy``
``(T, N, 3)`` (the reference glued to the body: the baseline), ``uv_px.npy`` ``(T, N, 2)``
and ``visibility.npy`` ``(T, N)``. 3D errors are Euclidean distances in millimetres
(scene units through ``metersPerUnit``), 2D errors distances in pixels between the
contract projections (SHOT_FORMAT.md: ``(u, v)`` from the top-left corner) of the result
and of the truth by the truth's camera, each over the vertices the truth marks visible
and over all vertices. Frame *number* ``k`` is the ``k``-th truth frame (1-based, time
code ``startTimeCode + k - 1``), as in the paper's Table I.

Numpy only, except :func:`evaluate` / :func:`evaluate_layer`, which read the result
layer through :class:`usdskin.usd.shot_reader.ResultReader`.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass

import numpy as np

from usdskin.errors import UsageError
from usdskin.geometry.camera import PinholeCamera

#: The paper's Table I frames (1-based frame numbers); the last frame is added to them.
TABLE_FRAMES = (5, 15, 25)


@dataclass(frozen=True)
class Truth:
    """A truth folder's arrays: ``skin``, ``body_attached`` ``(T, N, 3)`` scene units,
    ``uv`` ``(T, N, 2)`` px, ``visible`` ``(T, N)``; ``frames`` time codes; ``mm_per_unit``."""

    frames: list[int]
    skin: np.ndarray
    body_attached: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    mm_per_unit: float
    cameras: list[PinholeCamera]
    meta: dict

    @classmethod
    def load(cls, folder: str) -> Truth:
        """Read ``folder``; a :class:`UsageError` naming the file when it is not a truth folder."""
        path = os.path.join(folder, "frames.json")
        if not os.path.isfile(path):
            raise UsageError(f"not a truth folder (no frames.json): {folder}")
        try:
            with open(path) as fh:
                meta = json.load(fh)
            w, h = meta["image_size"]
            cams = [
                PinholeCamera(np.array(c["cam_to_world"], float), c["focalLength"],
                              c["horizontalAperture"], c["verticalAperture"],
                              c["horizontalApertureOffset"], c["verticalApertureOffset"], w, h)
                for c in meta["cameras"]
            ]
            frames, mpu = [int(t) for t in meta["time_codes"]], float(meta["metersPerUnit"])
        except (ValueError, KeyError, TypeError) as exc:
            raise UsageError(f"{path}: not a truth record ({type(exc).__name__}: {exc})") from None

        def load(name: str) -> np.ndarray:
            file = os.path.join(folder, name + ".npy")
            try:
                return np.load(file)
            except (OSError, ValueError) as exc:
                raise UsageError(f"{file}: cannot read ({exc})") from None

        truth = cls(frames, load("skin_world"), load("body_attached_world"), load("uv_px"),
                    load("visibility").astype(bool), mpu * 1000.0, cams, meta)
        t, n = truth.skin.shape[:2]
        for name, arr in (("body_attached_world", truth.body_attached), ("uv_px", truth.uv),
                          ("visibility", truth.visible)):
            if arr.shape[:2] != (t, n):
                raise UsageError(f"{folder}: {name}.npy is {arr.shape}, skin_world.npy {truth.skin.shape}")
        if len(frames) != t or len(cams) != t:
            raise UsageError(f"{path}: {len(frames)} time codes and {len(cams)} cameras for {t} frames")
        return truth


@dataclass(frozen=True)
class Stats:
    """Error statistics over a set of vertices: count, RMSE, mean, std, max (∞-norm)."""

    n: int
    rmse: float
    mean: float
    std: float
    max: float

    @classmethod
    def of(cls, err: np.ndarray) -> Stats:
        err = err[np.isfinite(err)]
        if not err.size:
            return cls(0, float("nan"), float("nan"), float("nan"), float("nan"))
        return cls(int(err.size), float(np.sqrt(np.mean(err**2))), float(err.mean()),
                   float(err.std()), float(err.max()))


@dataclass(frozen=True)
class FrameError:
    """One frame's errors: 3D (mm) and 2D (px), visible and all vertices, result and baseline."""

    frame: int
    number: int
    mm: Stats
    px: Stats
    all_mm: Stats
    all_px: Stats
    baseline_mm: Stats
    baseline_px: Stats
    baseline_all_mm: Stats
    baseline_all_px: Stats

    @property
    def px_rmse(self) -> float:
        return self.px.rmse

    @property
    def mm_rmse(self) -> float:
        return self.mm.rmse

    @property
    def mm_max(self) -> float:
        return self.mm.max

    @property
    def baseline_px_rmse(self) -> float:
        return self.baseline_px.rmse

    @property
    def baseline_mm_rmse(self) -> float:
        return self.baseline_mm.rmse


def _errors(truth: Truth, k: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex 3D (mm) and 2D (px) errors of world ``pts (N, 3)`` at truth frame ``k``."""
    e3 = np.linalg.norm(pts - truth.skin[k], axis=1) * truth.mm_per_unit
    uv, depth = truth.cameras[k].project(pts)
    e2 = np.linalg.norm(uv - truth.uv[k], axis=1)
    return e3, np.where(depth > 0, e2, np.nan)


def vertex_errors_mm(truth: Truth, points: np.ndarray, indices: list[int] | None = None) -> np.ndarray:
    """Per-vertex 3D errors ``(len(indices), N)`` in mm of ``points`` at truth frames ``indices``."""
    idx = list(range(len(truth.frames))) if indices is None else list(indices)
    return np.linalg.norm(points - truth.skin[idx], axis=2) * truth.mm_per_unit


def frame_errors(truth: Truth, points: np.ndarray, indices: list[int] | None = None) -> list[FrameError]:
    """Errors of world points ``(T', N, 3)`` at truth frames ``indices`` (default: every frame)."""
    idx = list(range(len(truth.frames))) if indices is None else list(indices)
    rows = []
    for j, k in enumerate(idx):
        vis = truth.visible[k]
        e3, e2 = _errors(truth, k, points[j])
        b3, b2 = _errors(truth, k, truth.body_attached[k])
        rows.append(FrameError(truth.frames[k], k + 1, Stats.of(e3[vis]), Stats.of(e2[vis]),
                               Stats.of(e3), Stats.of(e2), Stats.of(b3[vis]), Stats.of(b2[vis]),
                               Stats.of(b3), Stats.of(b2)))
    return rows


def mm_per_px(world: np.ndarray, uv: np.ndarray, visible: np.ndarray, edges: np.ndarray,
              mm_per_unit: float) -> np.ndarray:
    """Scale on the skin per frame, ``(T,)`` mm per px: the median over mesh ``edges (E, 2)``
    with both ends visible of the edge's 3D length over its projected length (NaN if none)."""
    out = np.full(len(world), np.nan)
    for k in range(len(world)):
        ok = visible[k, edges[:, 0]] & visible[k, edges[:, 1]]
        if not ok.any():
            continue
        e = edges[ok]
        d3 = np.linalg.norm(world[k, e[:, 0]] - world[k, e[:, 1]], axis=1) * mm_per_unit
        d2 = np.linalg.norm(uv[k, e[:, 0]] - uv[k, e[:, 1]], axis=1)
        good = d2 > 1e-9
        if good.any():
            out[k] = float(np.median(d3[good] / d2[good]))
    return out


def table_rows(rows: list[FrameError], numbers: tuple[int, ...] = TABLE_FRAMES) -> list[FrameError]:
    """The rows of the paper's Table I: frames ``numbers`` that exist, then the last frame."""
    by_number = {r.number: r for r in rows}
    picked = [by_number[n] for n in numbers if n in by_number]
    if rows and rows[-1] not in picked:
        picked.append(rows[-1])
    return picked


def summary(rows: list[FrameError]) -> dict[str, float | None]:
    """Means over frames (the first included) and the worst frame, result and baseline.

    ``last_over_frame25_px`` is the long-sequence drift figure: 2D RMSE at the last frame
    over that at frame 25 (None when the shot has no frame 25 or it has no error).
    """
    def mean(values: list[float]) -> float:
        v = np.array(values, float)
        return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")

    px, mm = [r.px.rmse for r in rows], [r.mm.rmse for r in rows]
    base_mm = mean([r.baseline_mm.rmse for r in rows])
    by_number = {r.number: r for r in rows}
    growth = None
    if 25 in by_number and rows[-1].number > 25 and by_number[25].px.rmse > 0:
        growth = rows[-1].px.rmse / by_number[25].px.rmse
    return dict(
        frames=len(rows), px_rmse_mean=mean(px), px_rmse_max=float(np.nanmax(px)) if rows else None,
        mm_rmse_mean=mean(mm), mm_rmse_max=float(np.nanmax(mm)) if rows else None,
        mm_max=float(np.nanmax([r.mm.max for r in rows])) if rows else None,
        all_px_rmse_mean=mean([r.all_px.rmse for r in rows]),
        all_mm_rmse_mean=mean([r.all_mm.rmse for r in rows]),
        baseline_px_rmse_mean=mean([r.baseline_px.rmse for r in rows]),
        baseline_mm_rmse_mean=base_mm,
        mm_over_baseline=mean(mm) / base_mm if base_mm > 0 else None,
        last_over_frame25_px=growth,
    )


# ------------------------------------------------------------------- a whole result layer
@dataclass(frozen=True)
class Evaluation:
    """A result layer scored against a truth folder (what ``usdskin eval`` reports).

    ``points`` ``(T', N, 3)`` are the result's world points (in the truth's units) at the
    truth frame ``indices``; ``triangles`` ``(F, 3)`` the result's triangulated topology.
    """

    result: str
    truth_dir: str
    prim: str
    indices: list[int]
    points: np.ndarray
    triangles: np.ndarray
    rows: list[FrameError]
    mm_per_px: float

    def to_json(self) -> dict:
        """A JSON-ready dict: per-frame rows, Table I rows, summary (NaN becomes None)."""
        return _clean(dict(
            result=self.result, truth=self.truth_dir, prim=self.prim, mm_per_px=self.mm_per_px,
            units=dict(mm="millimetres, through metersPerUnit", px="pixels of the plate"),
            frames=[asdict(r) for r in self.rows],
            table=[r.number for r in table_rows(self.rows)],
            summary=summary(self.rows),
        ))


def _clean(obj: object) -> object:
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def evaluate(result: str, truth_dir: str, prim: str | None = None, truth: Truth | None = None) -> Evaluation:
    """Score the tracked prim of layer ``result`` against ``truth_dir``.

    The prim is ``prim``, else the one whose point count matches the truth (the first).
    Frames scored are the truth frames the result has samples at. Raises
    :class:`~usdskin.errors.UsageError` (bad truth folder, prim, no common frame) and
    :class:`~usdskin.errors.ShotError` (the result is not a readable tracked layer).
    """
    from usdskin.usd.shot_reader import ResultReader

    truth = truth or Truth.load(truth_dir)
    reader = ResultReader(result)
    tracked = reader.tracked()
    n = truth.skin.shape[1]
    if prim is not None:
        tracked = [t for t in tracked if t.prim_path == prim]
        if not tracked:
            raise UsageError(f"{result}: no tracked prim {prim}")
    tr = next((t for t in tracked if len(reader.points_world(t.prim_path, t.frames[0])[0]) == n),
              tracked[0])
    have = set(tr.frames)
    indices = [k for k, f in enumerate(truth.frames) if f in have]
    if not indices:
        raise UsageError(f"{result}: {tr.prim_path} has no sample at any truth frame "
                         f"({truth.frames[0]}-{truth.frames[-1]})")
    pts = np.stack([reader.points_world(tr.prim_path, truth.frames[k])[0] for k in indices])
    if pts.shape[1] != n:
        raise UsageError(f"{result}: {tr.prim_path} has {pts.shape[1]} points, the truth {n}")
    mpu = reader.stage.GetMetadata("metersPerUnit")
    if mpu and abs(float(mpu) * 1000.0 - truth.mm_per_unit) > 1e-12:
        pts = pts * (float(mpu) * 1000.0 / truth.mm_per_unit)
    scale = mm_per_px(truth.skin, truth.uv, truth.visible, tr.edges, truth.mm_per_unit)
    fine = scale[np.isfinite(scale)]
    median = float(np.median(fine)) if fine.size else float("nan")
    return Evaluation(result, truth_dir, tr.prim_path, indices, pts, tr.triangles,
                      frame_errors(truth, pts, indices), median)


def evaluate_layer(result: str, truth_dir: str, prim: str | None = None) -> list[FrameError]:
    """Score the tracked prim in ``result`` against ``truth_dir``: one row per scored frame."""
    return evaluate(result, truth_dir, prim).rows


def write_json(path: str, data: dict) -> None:
    """Write ``data`` as JSON; an :class:`~usdskin.errors.OutputError` naming ``path`` on failure."""
    from usdskin.errors import OutputError

    try:
        with open(path, "w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
            fh.write("\n")
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror}") from None


__all__ = ["TABLE_FRAMES", "Evaluation", "FrameError", "Stats", "Truth", "evaluate",
           "evaluate_layer", "frame_errors", "mm_per_px", "summary", "table_rows",
           "vertex_errors_mm", "write_json"]
