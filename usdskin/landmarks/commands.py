"""What ``usdskin landmarks train / predict / annotate`` do; the CLI only parses arguments.

Plates are read as ``usdskin track`` sees them (:func:`usdskin.usd.shot_reader.plates_as_tracked`:
OpenImageIO, the plates' colour space through OCIO, the tracker's grey conversion, and
with a shot layer its lens), so the features of training, prediction and tracking are
the same. ``--plates`` is the shot layer, or a plate pattern with a frame token
(``####``, ``%04d``, ``$F4``).
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from usdskin.errors import UsageError
from usdskin.landmarks.annotations import Annotations, Eye, from_truth, load
from usdskin.landmarks.features import crop_features
from usdskin.landmarks.model import EyeRegressor, LandmarkModel, TrainSettings, cross_validate
from usdskin.media.plates import PlateSequence
from usdskin.usd.shot_reader import plates_as_tracked

Print = Callable[[str], None]


def parse_range(text: str) -> tuple[int, int]:
    """``A-B`` or ``A:B`` (inclusive frame numbers) to ``(A, B)``; a :class:`UsageError` otherwise."""
    for sep in (":", "-"):
        head, _, tail = text.partition(sep)
        if tail and head.strip().lstrip("-").isdigit() and tail.strip().lstrip("-").isdigit():
            a, b = int(head), int(tail)
            if b < a:
                raise UsageError(f"frame range {text!r} ends before it starts")
            return a, b
    raise UsageError(f"frames must be A-B or A:B (e.g. 1001-1100), got {text!r}")


def _features(seq: PlateSequence, frames: list[int], eyes: tuple[Eye, ...],
              feature_width: int) -> list[np.ndarray]:
    """Per eye, the crop features ``(F, D)`` of ``frames``."""
    out: list[list[np.ndarray]] = [[] for _ in eyes]
    for f in frames:
        plate = seq.read(f)
        for i, e in enumerate(eyes):
            out[i].append(crop_features(plate, e.crop, feature_width, f"plate of frame {f} ({seq.path(f)})"))
    return [np.stack(v) for v in out]


def _check_size(seq: PlateSequence, frame: int, size: tuple[int, int], what: str) -> None:
    w, h = seq.read(frame).shape[::-1]
    if (w, h) != tuple(size):
        raise UsageError(f"plate of frame {frame} ({seq.path(frame)}) is {w} x {h}; {what} is for "
                         f"{size[0]} x {size[1]} plates")


def train(annotations: str, plates: str, output: str, settings: TrainSettings,
          unlabelled: tuple[int, int] | None = None, unlabelled_every: int = 1,
          echo: Print = print) -> LandmarkModel:
    """Cross-validate, print RMSE per marker, train on every annotated frame and save."""
    ann = load(annotations)
    if len(ann.frames) < settings.folds:
        raise UsageError(f"{annotations}: {len(ann.frames)} annotated frames, fewer than "
                         f"{settings.folds} folds")
    if unlabelled_every < 1:
        raise UsageError(f"--unlabelled-every must be >= 1, got {unlabelled_every}")
    seq = plates_as_tracked(plates, list(ann.frames))
    _check_size(seq, ann.frames[0], ann.image_size, annotations)
    x = _features(seq, list(ann.frames), ann.eyes, settings.feature_width)
    extra: list[np.ndarray | None] = [None] * len(ann.eyes)
    if unlabelled is not None:
        more = [f for f in range(unlabelled[0], unlabelled[1] + 1, unlabelled_every) if f not in ann.frames]
        if more:
            seq_u = plates_as_tracked(plates, more)
            extra = list(_features(seq_u, more, ann.eyes, settings.feature_width))
    regs = []
    summary = {}
    for i, eye in enumerate(ann.eyes):
        pts = ann.points[eye.name]
        rmse = cross_validate(eye, x[i], pts, settings, extra[i])
        n_unl = 0 if extra[i] is None else len(extra[i])
        fold_dims = min(settings.pca_dims, len(pts) - int(np.ceil(len(pts) / settings.folds)) + n_unl - 1,
                        x[i].shape[1])
        echo(f"{eye.name}: {settings.folds}-fold cross-validated RMSE per marker (px), "
             f"{len(ann.frames)} annotated frames ({n_unl} more for the PCA), PCA {fold_dims} dims "
             f"of {settings.pca_dims} asked (at most the PCA's crops less one), "
             f"{settings.hidden} hidden neurons")
        names = [f"{m}{j}" for m, n in eye.margins for j in range(n)]
        for name, v in zip(names, rmse, strict=True):
            echo(f"  {name:>10} {v:6.3f}")
        echo(f"  {'mean':>10} {float(rmse.mean()):6.3f}   max {float(rmse.max()):.3f}")
        summary[eye.name] = dict(rmse_px=[round(float(v), 4) for v in rmse],
                                 mean_px=round(float(rmse.mean()), 4))
        regs.append(EyeRegressor.fit(eye, x[i], pts, settings, extra[i]))
        echo(f"  model trained on all {len(pts)} frames: PCA {regs[-1].axes.shape[0]} dims")
    info = dict(annotations=os.path.abspath(annotations), frames=len(ann.frames), pca_dims=settings.pca_dims,
                hidden=settings.hidden, feature_width=settings.feature_width, folds=settings.folds,
                seed=settings.seed, unlabelled=list(unlabelled) if unlabelled else None,
                cross_validation=summary)
    model = LandmarkModel(regs, ann.image_size, info)
    model.save(output)
    echo(f"wrote {output}")
    return model


def predict(model_path: str, plates: str, frames: tuple[int, int], output: str,
            echo: Print = print) -> Annotations:
    """Predict the control points of every frame in ``frames`` and write them as JSON."""
    model = LandmarkModel.load(model_path)
    todo = list(range(frames[0], frames[1] + 1))
    seq = plates_as_tracked(plates, todo)
    seq.check()  # every plate exists before any is predicted
    points: dict[str, list[np.ndarray]] = {e.name: [] for e in model.eyes}
    for f in todo:
        pred = model.predict(seq.read(f), f"plate of frame {f} ({seq.path(f)})")
        for name, p in pred.items():
            points[name].append(p)
    out = Annotations(tuple(model.image_size), model.eyes, tuple(todo),  # type: ignore[arg-type]
                      {k: np.stack(v) for k, v in points.items()},
                      dict(source=f"predicted by {os.path.abspath(model_path)}"))
    out.save(output)
    echo(f"wrote {output}: {len(todo)} frames")
    return out


def annotate(truth: str, output: str, count: int, frames: tuple[int, int] | None,
             echo: Print = print) -> Annotations:
    """Write an annotation set of ``count`` frames from a synthetic eye scene's truth."""
    ann = from_truth(truth, count, *(frames or (None, None)))
    ann.save(output)
    echo(f"wrote {output}: {len(ann.frames)} annotated frames "
         f"({ann.frames[0]}..{ann.frames[-1]}), crop {list(ann.eyes[0].crop)}")
    return ann
