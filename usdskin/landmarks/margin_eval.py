"""Scoring a tracked result near the eyelid margins (the landmarks issue's target).

Per truth frame, the *margin vertices* are the skin vertices the truth marks visible
whose true plate position lies within ``within`` px of a true margin (the polyline
through that margin's true control points). Their 2D error is the distance between the
contract projection of the result (by the truth's camera) and the truth's ``uv_px``;
the figure is the RMSE over every such vertex of every scored frame, beside the same
figure for the bound control-point vertices alone and for the body-attached baseline.
Pixels are ``(x, y)`` from the top-left corner. Numpy only, apart from reading the
result through :func:`usdskin.evaluation.scoring.evaluate`.
"""

from __future__ import annotations

import json
import os

import numpy as np

from usdskin.errors import UsageError
from usdskin.evaluation.scoring import Truth, evaluate


def polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance ``(N,)`` px from ``points (N, 2)`` to the polyline through ``line (P, 2)``."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.einsum("nsd,sd->ns", points[:, None, :] - a[None], ab) / np.maximum(np.sum(ab**2, axis=1), 1e-12)
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - closest, axis=2), axis=1)


def _rmse(err: list[np.ndarray]) -> float | None:
    e = np.concatenate(err) if err else np.zeros(0)
    return float(np.sqrt(np.mean(e**2))) if e.size else None


def evaluate_margins(result: str, truth_dir: str, within: float = 3.0) -> dict:
    """The figures of the module docstring as a JSON-ready dict."""
    if not within > 0:
        raise UsageError(f"--within must be > 0 px, got {within}")
    try:
        with open(os.path.join(truth_dir, "margins.json")) as fh:
            meta = json.load(fh)
        margin_uv = np.load(os.path.join(truth_dir, "margins_uv_px.npy"))
    except FileNotFoundError as exc:
        raise UsageError(f"not a truth folder with eyelid margins: {exc.filename} is missing") from None
    truth = Truth.load(truth_dir)
    ev = evaluate(result, truth_dir, truth=truth)
    bound = np.asarray(meta["vertex_indices"], np.int64)
    margins = [np.asarray(m["points"], np.int64) for m in meta["margins"]]
    near_err, near_base, bound_err, bound_base, counts = [], [], [], [], []
    for j, k in enumerate(ev.indices):
        cam = truth.cameras[k]
        uv_res, _ = cam.project(ev.points[j])
        uv_base, _ = cam.project(truth.body_attached[k])
        true_uv = truth.uv[k]
        dist = np.min([polyline_distance(true_uv, margin_uv[k, m]) for m in margins], axis=0)
        near = (dist <= within) & truth.visible[k]
        err = np.linalg.norm(uv_res - true_uv, axis=1)
        base = np.linalg.norm(uv_base - true_uv, axis=1)
        near_err.append(err[near])
        near_base.append(base[near])
        vis_b = bound[truth.visible[k, bound]]
        bound_err.append(err[vis_b])
        bound_base.append(base[vis_b])
        counts.append(int(near.sum()))
    return dict(
        result=os.path.abspath(result), truth=os.path.abspath(truth_dir), within_px=within,
        frames=len(ev.indices), margin_vertices_per_frame=float(np.mean(counts)),
        rmse_px=_rmse(near_err), baseline_rmse_px=_rmse(near_base),
        bound_rmse_px=_rmse(bound_err), bound_baseline_rmse_px=_rmse(bound_base),
        max_px=float(np.max(np.concatenate(near_err))) if any(e.size for e in near_err) else None,
        per_frame_rmse_px=[_rmse([e]) for e in near_err],
    )


def format_margins(report: dict) -> str:
    """The report as a few lines of text."""

    def f(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3f}"

    return "\n".join([
        f"eyelid margins: {report['frames']} frames, {report['margin_vertices_per_frame']:.1f} visible "
        f"vertices per frame within {report['within_px']:g} px of a true margin",
        f"  2D RMSE near the margins   {f(report['rmse_px'])} px   (body-attached baseline "
        f"{f(report['baseline_rmse_px'])} px, max {f(report['max_px'])} px)",
        f"  2D RMSE of bound vertices  {f(report['bound_rmse_px'])} px   (baseline "
        f"{f(report['bound_baseline_rmse_px'])} px)",
    ])
