"""The margin regressor of the paper (Sec. III-A): PCA of the eye crop, then a small network.

Per eye: crop features (:mod:`.features`) are projected onto the first ``pca_dims``
principal components (fitted on the training crops plus any unlabelled crops: PCA needs
no labels), and a feed-forward network with one hidden layer of ``hidden`` neurons
(OpenCV's ``cv2.ml.ANN_MLP``, symmetric sigmoid, RPROP; OpenCV is already a dependency,
so no new one is needed) maps the scores to the control points. The scores are scaled
by one factor (the first component's get unit standard deviation) and the network's own
per-input standardisation is off: standardised, the weak components (lash flicker,
sensor noise) weigh as much as the blink and 110 dimensions overfit 80 frames
(docs/landmarks.md has the figures). The network's targets
are the points relative to the crop box, ``((x - x0) / w, (y - y0) / h)``; predictions
come back in plate pixels, ``(x, y)`` from the top-left corner.

The model file is a NumPy ``.npz`` read with ``allow_pickle=False``: the PCA arrays,
each network as OpenCV's own XML text (stored as bytes) and a JSON header. No pickle.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import cv2
import numpy as np

from usdskin._version import __version__
from usdskin.errors import OutputError, UsageError
from usdskin.landmarks.annotations import Eye
from usdskin.landmarks.features import crop_features

MODEL_FORMAT = "usdskin-landmarks-model"


@dataclass(frozen=True)
class TrainSettings:
    """Training settings: ``pca_dims`` (paper 110), ``hidden`` neurons (paper 5), the
    crops' reduced width ``feature_width`` (px), ``iterations`` of RPROP per network,
    ``restarts`` (networks trained from different seeds, the lowest training error kept),
    ``folds`` of the cross-validation and the ``seed`` of every random choice."""

    pca_dims: int = 110
    hidden: int = 5
    feature_width: int = 48
    iterations: int = 2000
    restarts: int = 3
    folds: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        for name, low in (("pca_dims", 1), ("hidden", 1), ("feature_width", 8), ("iterations", 1),
                          ("restarts", 1), ("folds", 2)):
            if getattr(self, name) < low:
                raise UsageError(f"{name.replace('_', ' ')} must be >= {low}, got {getattr(self, name)}")


def fit_pca(x: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(D,)`` and the first ``dims`` principal axes ``(K, D)`` of rows ``x (S, D)``.

    ``K = min(dims, S - 1, D)``: more axes than samples carry nothing.
    """
    mean = x.mean(axis=0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    k = max(1, min(dims, x.shape[0] - 1, x.shape[1]))
    return mean.astype(np.float32), vt[:k].astype(np.float32)


def _train_network(z: np.ndarray, y: np.ndarray, settings: TrainSettings) -> cv2.ml.ANN_MLP:
    best, best_err = None, np.inf
    for r in range(settings.restarts):
        cv2.setRNGSeed(settings.seed * 1009 + r)
        ann = cv2.ml.ANN_MLP_create()
        ann.setLayerSizes(np.array([z.shape[1], settings.hidden, y.shape[1]], np.int32))
        ann.setActivationFunction(cv2.ml.ANN_MLP_SIGMOID_SYM, 1.0, 1.0)
        ann.setTrainMethod(cv2.ml.ANN_MLP_RPROP)
        ann.setTermCriteria((cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS, settings.iterations, 1e-9))
        data = cv2.ml.TrainData_create(z.astype(np.float32), cv2.ml.ROW_SAMPLE, y.astype(np.float32))
        ann.train(data, cv2.ml.ANN_MLP_NO_INPUT_SCALE)
        err = float(np.mean((ann.predict(z.astype(np.float32))[1] - y) ** 2))
        if err < best_err:
            best, best_err = ann, err
    assert best is not None
    return best


class EyeRegressor:
    """PCA and network of one eye; :meth:`predict` turns features into plate points."""

    def __init__(self, eye: Eye, feature_width: int, mean: np.ndarray, axes: np.ndarray,
                 ann: cv2.ml.ANN_MLP) -> None:
        self.eye, self.feature_width = eye, feature_width
        self.mean, self.axes, self.ann = mean, axes, ann

    @classmethod
    def fit(cls, eye: Eye, x: np.ndarray, points: np.ndarray, settings: TrainSettings,
            unlabelled: np.ndarray | None = None) -> EyeRegressor:
        """Train on features ``x (S, D)`` and control points ``points (S, P, 2)`` (plate px);
        ``unlabelled (U, D)`` crops join the PCA only."""
        pool = x if unlabelled is None or not len(unlabelled) else np.concatenate([x, unlabelled])
        mean, axes = fit_pca(pool, settings.pca_dims)
        # one scale for every axis (the first component's scores get unit std): the network
        # sees the scores unwhitened, so weak components (lash flicker, noise) weigh less
        axes = axes / max(float(((x - mean) @ axes[0]).std()), 1e-12)
        z = (x - mean) @ axes.T
        ann = _train_network(z, to_unit(points, eye.crop), settings)
        return cls(eye, settings.feature_width, mean, axes, ann)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Control points ``(S, P, 2)`` plate px of features ``x (S, D)``."""
        z = ((np.atleast_2d(x) - self.mean) @ self.axes.T).astype(np.float32)
        return from_unit(self.ann.predict(z)[1], self.eye.crop)

    def features(self, plate: np.ndarray, where: str) -> np.ndarray:
        return crop_features(plate, self.eye.crop, self.feature_width, where)


def to_unit(points: np.ndarray, crop: tuple[int, int, int, int]) -> np.ndarray:
    """Plate points ``(S, P, 2)`` to crop-relative targets ``(S, 2P)`` in about ``[0, 1]``."""
    x, y, w, h = crop
    return ((points - [x, y]) / [w, h]).reshape(len(points), -1)


def from_unit(y: np.ndarray, crop: tuple[int, int, int, int]) -> np.ndarray:
    """Crop-relative ``(S, 2P)`` back to plate points ``(S, P, 2)``."""
    x0, y0, w, h = crop
    return np.asarray(y, np.float64).reshape(len(y), -1, 2) * [w, h] + [x0, y0]


def cross_validate(eye: Eye, x: np.ndarray, points: np.ndarray, settings: TrainSettings,
                   unlabelled: np.ndarray | None = None) -> np.ndarray:
    """k-fold cross-validated RMSE per control point ``(P,)``, plate px.

    Frames are shuffled (seeded) into ``folds`` folds; each fold is predicted by a model
    trained on the others (PCA included, fitted on the other folds and the unlabelled
    crops), and each point's RMSE is over every frame's Euclidean error.
    """
    n = len(x)
    if n < settings.folds:
        raise UsageError(f"{n} annotated frames cannot be split into {settings.folds} folds")
    order = np.random.default_rng(settings.seed).permutation(n)
    sq = np.zeros((n, points.shape[1]))
    for fold in np.array_split(order, settings.folds):
        train = np.setdiff1d(order, fold)
        reg = EyeRegressor.fit(eye, x[train], points[train], settings, unlabelled)
        sq[fold] = np.sum((reg.predict(x[fold]) - points[fold]) ** 2, axis=2)
    return np.sqrt(sq.mean(axis=0))


class LandmarkModel:
    """One :class:`EyeRegressor` per eye, for plates of ``image_size = (W, H)``."""

    def __init__(self, regressors: list[EyeRegressor], image_size: tuple[int, int], info: dict) -> None:
        self.regressors, self.image_size, self.info = regressors, image_size, info

    @property
    def eyes(self) -> tuple[Eye, ...]:
        return tuple(r.eye for r in self.regressors)

    def predict(self, plate: np.ndarray, where: str = "plate") -> dict[str, np.ndarray]:
        """Each eye's control points ``(P, 2)`` (plate px) on ``plate (H, W)``."""
        h, w = plate.shape[:2]
        if (w, h) != tuple(self.image_size):
            raise UsageError(f"{where} is {w} x {h}; the landmarks model was trained on "
                             f"{self.image_size[0]} x {self.image_size[1]} plates")
        return {r.eye.name: r.predict(r.features(plate, where)[None])[0] for r in self.regressors}

    # ------------------------------------------------------------------ file
    def save(self, path: str) -> None:
        """Write the ``.npz`` model file atomically (:class:`OutputError` when it cannot)."""
        arrays: dict[str, np.ndarray] = {}
        eyes = []
        for i, r in enumerate(self.regressors):
            fs = cv2.FileStorage(".xml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
            r.ann.write(fs)
            arrays[f"eye{i}_mean"], arrays[f"eye{i}_axes"] = r.mean, r.axes
            arrays[f"eye{i}_network_xml"] = np.frombuffer(fs.releaseAndGetString().encode(), np.uint8)
            e = r.eye
            eyes.append(dict(name=e.name, crop=list(e.crop), margins=[list(m) for m in e.margins],
                             vertex_indices=list(e.vertex_indices) if e.vertex_indices else None,
                             feature_width=r.feature_width))
        header = dict(format=MODEL_FORMAT, version=1, usdskin=__version__,
                      image_size=list(self.image_size), eyes=eyes, info=self.info)
        arrays["header_json"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
        tmp = f"{path}.tmp{os.getpid()}.npz"
        try:
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, path)
        except OSError as exc:
            raise OutputError(f"cannot write {path}: {exc.strerror}") from None

    @classmethod
    def load(cls, path: str) -> LandmarkModel:
        """Read a model file; a one-line :class:`UsageError` naming it when it is not one."""
        if not os.path.isfile(path):
            raise UsageError(f"landmarks model not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(bytes(z["header_json"]).decode())
                if header.get("format") != MODEL_FORMAT:
                    raise ValueError(f"format {header.get('format')!r}")
                regs = []
                for i, e in enumerate(header["eyes"]):
                    fs = cv2.FileStorage(bytes(z[f"eye{i}_network_xml"]).decode(),
                                         cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
                    ann = cv2.ml.ANN_MLP_create()
                    ann.read(fs.root())
                    vi = e.get("vertex_indices")
                    eye = Eye(e["name"], tuple(e["crop"]), tuple((m, int(n)) for m, n in e["margins"]),
                              tuple(vi) if vi else None)
                    mean, axes = z[f"eye{i}_mean"], z[f"eye{i}_axes"]
                    n_in = int(np.asarray(ann.getLayerSizes()).ravel()[0])
                    if axes.shape[1] != mean.shape[0] or n_in != axes.shape[0]:
                        raise ValueError("PCA and network sizes disagree")
                    regs.append(EyeRegressor(eye, int(e["feature_width"]), mean, axes, ann))
        except (OSError, ValueError, KeyError, TypeError, EOFError, cv2.error) as exc:
            msg = " ".join(str(exc).split())[:200]
            raise UsageError(f"{path}: not a usdskin landmarks model ({type(exc).__name__}: {msg})") from None
        return cls(regs, tuple(header["image_size"]), header.get("info", {}))
