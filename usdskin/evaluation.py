"""Scoring a tracked result against ground truth (the bench's truth-folder format).

A truth folder holds ``frames.json`` (time codes, image size, ``metersPerUnit``, the
camera per frame, prim paths), ``skin_world.npy`` ``(T, N, 3)``, ``body_attached_world.npy``
``(T, N, 3)`` (the reference glued to the body: the baseline), ``uv_px.npy`` ``(T, N, 2)``
and ``visibility.npy`` ``(T, N)``. Errors are in millimetres (through ``metersPerUnit``)
and pixels, over the vertices visible in the truth.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from .camera import PinholeCamera
from .errors import UsageError
from .shot_reader import ResultReader


@dataclass(frozen=True)
class Truth:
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
        path = os.path.join(folder, "frames.json")
        if not os.path.isfile(path):
            raise UsageError(f"not a truth folder (no frames.json): {folder}")
        with open(path) as fh:
            meta = json.load(fh)
        w, h = meta["image_size"]
        cams = [
            PinholeCamera(
                np.array(c["cam_to_world"], float),
                c["focalLength"],
                c["horizontalAperture"],
                c["verticalAperture"],
                c["horizontalApertureOffset"],
                c["verticalApertureOffset"],
                w,
                h,
            )
            for c in meta["cameras"]
        ]

        def load(name: str) -> np.ndarray:
            return np.load(os.path.join(folder, name + ".npy"))

        return cls(
            [int(t) for t in meta["time_codes"]],
            load("skin_world"),
            load("body_attached_world"),
            load("uv_px"),
            load("visibility").astype(bool),
            float(meta["metersPerUnit"]) * 1000.0,
            cams,
            meta,
        )


@dataclass(frozen=True)
class FrameError:
    frame: int
    px_rmse: float
    mm_rmse: float
    mm_max: float
    baseline_px_rmse: float
    baseline_mm_rmse: float


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def frame_errors(truth: Truth, points: np.ndarray) -> list[FrameError]:
    """Errors of world points ``(T, N, 3)`` (one per truth frame) over truth-visible vertices."""
    rows = []
    for k, f in enumerate(truth.frames):
        vis = truth.visible[k]
        cam = truth.cameras[k]
        e3 = np.linalg.norm(points[k] - truth.skin[k], axis=1)[vis] * truth.mm_per_unit
        b3 = np.linalg.norm(truth.body_attached[k] - truth.skin[k], axis=1)[vis] * truth.mm_per_unit
        e2 = np.linalg.norm(cam.project(points[k])[0] - truth.uv[k], axis=1)[vis]
        b2 = np.linalg.norm(cam.project(truth.body_attached[k])[0] - truth.uv[k], axis=1)[vis]
        rows.append(FrameError(f, _rms(e2), _rms(e3), float(e3.max(initial=0.0)), _rms(b2), _rms(b3)))
    return rows


def evaluate_layer(result: str, truth_dir: str, prim: str | None = None) -> list[FrameError]:
    """Score the tracked prim in ``result`` against ``truth_dir``."""
    truth = Truth.load(truth_dir)
    reader = ResultReader(result)
    tracked = reader.tracked()
    if prim is not None:
        tracked = [t for t in tracked if t.prim_path == prim]
        if not tracked:
            raise UsageError(f"{result}: no tracked prim {prim}")
    tr = tracked[0]
    pts = np.stack([reader.points_world(tr.prim_path, f)[0] for f in truth.frames])
    if pts.shape != truth.skin.shape:
        raise UsageError(
            f"{result}: {tr.prim_path} has {pts.shape[1]} points, the truth {truth.skin.shape[1]}"
        )
    return frame_errors(truth, pts)
