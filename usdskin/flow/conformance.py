"""A conformance test any flow backend can run, a studio's plug-in included.

``check_backend(backend)`` shows a backend seeded synthetic pairs with known flow and
asserts that it keeps the contract of :mod:`usdskin.flow.base`:

(a) zero motion gives displacements within ``zero_tolerance_px`` of 0;
(b) a sub-pixel translation ``(1.3, -0.7)`` px is found within ``tolerance_px`` RMSE, with
    the sign convention ``reference(x) ≈ moving(x + w(x))`` (a reversed sign or swapped
    axes is named in the failure);
(c) a smooth non-uniform field (1° rotation and 1 % scale about the image centre, up to
    ~3.7 px at 256²) within ``tolerance_px`` RMSE;
(d) shapes, dtypes and finiteness of what :meth:`compute` and :meth:`flow_at` return,
    points off the image reported invalid, and plain-value :meth:`params`;
(e) for a backend with ``uses_initial``, a warm start at the true flow still passes (b).

The images are rendered, not warped: the texture is a seeded sum of plane waves
(1/96 to 1/5 cycles per pixel) and isotropic Gaussian blobs, evaluated exactly at each
pixel centre of the moving image mapped back through the known motion, so no
interpolation error enters the ground truth. Run it from a shell with
``python -m usdskin.flow.conformance NAME [--param key=value ...]``.
"""

from __future__ import annotations

import argparse
import ast
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from usdskin.errors import UsageError
from usdskin.flow.base import FlowBackend
from usdskin.flow.sampling import sample_bilinear

TRANSLATION_PX = (1.3, -0.7)
ROTATION_DEG = 1.0
SCALE = 1.01


def _similarity(
    shape: tuple[int, int], translation: tuple[float, float], rotation_deg: float, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``phi(x) = c + s R (x - c) + t`` about the image centre ``c``, as ``(M, c, t)``."""
    h, w = shape
    a = np.deg2rad(rotation_deg)
    m = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return m, np.array([w / 2.0, h / 2.0]), np.asarray(translation, dtype=np.float64)


def synthetic_pair(
    shape: tuple[int, int] = (256, 256),
    *,
    translation: tuple[float, float] = (0.0, 0.0),
    rotation_deg: float = 0.0,
    scale: float = 1.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured image pair related by a known similarity motion, and its true flow.

    The motion is ``phi(x) = c + scale * R(rotation_deg) (x - c) + translation`` about the
    image centre ``c``; ``moving(phi(x)) = reference(x)`` exactly, before the shared
    clipping to ``[0, 1]``.

    Parameters
    ----------
    shape : tuple of int
        ``(H, W)`` in pixels.
    translation : tuple of float
        ``(du, dv)`` in pixels.
    rotation_deg : float
        Rotation in degrees, positive from +u towards +v (clockwise on screen).
    scale : float
        Uniform scale about the image centre.
    seed : int
        Seed of the texture.

    Returns
    -------
    reference, moving : np.ndarray
        float32 ``(H, W)`` in ``[0, 1]``.
    flow : np.ndarray
        float64 ``(H, W, 2)``, the true ``w = phi(x) - x`` at each reference pixel centre.
    """
    h, w = shape
    rng = np.random.default_rng(seed)
    freq = np.exp(rng.uniform(np.log(1 / 96), np.log(1 / 5), 160))  # cycles per pixel
    angle = rng.uniform(0.0, 2 * np.pi, freq.size)
    wavevec = 2 * np.pi * np.stack([freq * np.cos(angle), freq * np.sin(angle)], axis=1)
    amp = freq**-0.5
    amp *= np.sqrt(2.0 / np.sum(amp**2))  # unit variance
    phase = rng.uniform(0.0, 2 * np.pi, freq.size)
    n_blobs = max(8, h * w // 1000)
    centres = rng.uniform([0.0, 0.0], [w, h], (n_blobs, 2))
    sigmas = rng.uniform(1.5, 5.0, n_blobs)
    weights = rng.choice([-1.5, 1.5], n_blobs)

    m, c, t = _similarity(shape, translation, rotation_deg, scale)
    cols = np.arange(w) + 0.5
    rows = np.arange(h) + 0.5

    def render(a: np.ndarray, b: np.ndarray, blob_centres: np.ndarray, blob_sigmas: np.ndarray):
        # waves at x = a y + b: each phase is affine in (col, row), so the sum is separable
        ka = wavevec @ a
        coef = amp * np.exp(1j * (wavevec @ b + phase))
        waves = (
            (np.exp(1j * np.outer(rows, ka[:, 1])) * coef) @ np.exp(1j * np.outer(cols, ka[:, 0])).T
        ).real
        gx = np.exp(-0.5 * ((cols[:, None] - blob_centres[:, 0]) / blob_sigmas) ** 2)
        gy = np.exp(-0.5 * ((rows[:, None] - blob_centres[:, 1]) / blob_sigmas) ** 2)
        blobs = (gy * weights) @ gx.T
        return np.clip(0.5 + 0.15 * (waves + blobs), 0.0, 1.0).astype(np.float32)

    reference = render(np.eye(2), np.zeros(2), centres, sigmas)
    inverse = np.linalg.inv(m)  # phi^-1(y) = inverse y + c - inverse (c + t)
    moving = render(inverse, c - inverse @ (c + t), (centres - c) @ m.T + c + t, sigmas * scale)
    grid = np.stack(np.meshgrid(cols, rows), axis=-1)
    flow = (grid - c) @ m.T + c + t - grid
    return reference, moving, flow


@dataclass
class ConformanceReport:
    """What :func:`check_backend` measured; every error is in pixels at interior points."""

    backend: str
    params: dict[str, Any]
    size: tuple[int, int]
    zero_max_px: float = float("nan")
    translation_rmse_px: float = float("nan")
    similarity_rmse_px: float = float("nan")
    warm_start_rmse_px: float | None = None
    valid_fraction: float = 1.0
    seconds: float = float("nan")
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def __str__(self) -> str:
        warm = "n/a" if self.warm_start_rmse_px is None else f"{self.warm_start_rmse_px:.4f} px"
        lines = [
            f"flow backend {self.backend!r} {self.params} on {self.size[1]}x{self.size[0]}:",
            f"  zero motion max     {self.zero_max_px:.2e} px",
            f"  translation RMSE    {self.translation_rmse_px:.4f} px",
            f"  similarity RMSE     {self.similarity_rmse_px:.4f} px",
            f"  warm start RMSE     {warm}",
            f"  valid points        {self.valid_fraction:.1%}",
            f"  time per pair       {self.seconds:.3f} s",
            "  PASSED" if self.passed else "  FAILED:\n    " + "\n    ".join(self.failures),
        ]
        return "\n".join(lines)


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1)))) if len(a) else float("inf")


def _plain(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str))


def check_backend(
    backend: FlowBackend,
    *,
    size: tuple[int, int] = (256, 256),
    tolerance_px: float = 0.1,
    zero_tolerance_px: float = 0.01,
    min_valid_fraction: float = 0.95,
    n_points: int = 2000,
    margin_px: float = 16.0,
    seed: int = 0,
) -> ConformanceReport:
    """Run checks (a)-(e) of this module on ``backend``.

    Parameters
    ----------
    backend : FlowBackend
        The backend, configured as it will be used.
    size : tuple of int
        ``(H, W)`` of the test images in pixels.
    tolerance_px : float
        Largest RMSE, in pixels, allowed for the translation, similarity and warm-start checks.
    zero_tolerance_px : float
        Largest displacement, in pixels, allowed for zero motion.
    min_valid_fraction : float
        Smallest fraction of interior points the backend must report valid.
    n_points : int
        How many seeded random interior points are checked.
    margin_px : float
        Distance of those points from the image edges, in pixels.
    seed : int
        Seed of the texture and the points.

    Returns
    -------
    ConformanceReport
        When every check passed.

    Raises
    ------
    AssertionError
        Listing every failed check, with the report.
    """
    h, w = size
    report = ConformanceReport(str(getattr(backend, "name", "")), {}, (h, w))
    fail = report.failures.append
    if not isinstance(backend, FlowBackend):
        raise AssertionError(f"{backend!r} is not a FlowBackend")
    if not report.backend:
        fail("backend.name is empty")
    params = backend.params()
    if not isinstance(params, dict) or not all(
        isinstance(k, str) and _plain(v) for k, v in params.items()
    ):
        fail(f"params() must be a dict of plain str/int/float/bool values, got {params!r}")
    else:
        report.params = params

    rng = np.random.default_rng(seed)
    interior = rng.uniform([margin_px, margin_px], [w - margin_px, h - margin_px], (n_points, 2))
    outside = np.array([[-3.0, h / 2], [w + 3.0, h / 2], [w / 2, -3.0], [w / 2, h + 3.0]])
    points = np.concatenate([interior, outside])

    def measure(label: str, ref, mov, truth, initial=None) -> tuple[np.ndarray, np.ndarray]:
        """Displacements at the valid interior points, and the true ones there."""
        start = time.perf_counter()
        result = backend.flow_at(ref, mov, points, initial)
        seconds = time.perf_counter() - start
        empty = np.zeros((0, 2))
        if not (isinstance(result, tuple) and len(result) == 2):
            fail(f"{label}: flow_at must return (displacement, valid), got {type(result).__name__}")
            return empty, empty
        disp, valid = (np.asarray(x) for x in result)
        if disp.shape != (len(points), 2) or disp.dtype.kind != "f" or not np.isfinite(disp).all():
            fail(
                f"{label}: displacement must be finite float ({len(points)}, 2), "
                f"got {disp.dtype} {disp.shape}"
            )
            return empty, empty
        if valid.shape != (len(points),) or valid.dtype != np.bool_:
            fail(f"{label}: valid must be bool ({len(points)},), got {valid.dtype} {valid.shape}")
            return empty, empty
        if valid[n_points:].any():
            fail(f"{label}: points off the image are reported valid")
        ok = valid[:n_points]
        report.valid_fraction = min(report.valid_fraction, float(ok.mean()))
        if ok.mean() < min_valid_fraction:
            fail(
                f"{label}: only {ok.mean():.1%} of interior points valid "
                f"(< {min_valid_fraction:.0%})"
            )
        if label == "translation":
            report.seconds = seconds
        return disp[:n_points][ok], sample_bilinear(truth, interior[ok])

    # (d) the dense field itself
    ref, mov, truth = synthetic_pair((h, w), translation=TRANSLATION_PX, seed=seed)
    if backend.dense:
        flow = backend.compute(ref, mov)
        if not (
            isinstance(flow, np.ndarray) and flow.shape == (h, w, 2) and flow.dtype == np.float32
        ):
            got = f"{getattr(flow, 'dtype', type(flow).__name__)} {getattr(flow, 'shape', '')}"
            fail(f"compute must return float32 {(h, w, 2)}, got {got}")
        elif not np.isfinite(flow).all():
            fail("compute returned NaN or infinite values")

    # (a) zero motion
    got, _ = measure("zero motion", ref, ref, np.zeros_like(truth))
    report.zero_max_px = float(np.abs(got).max(initial=0.0))
    if report.zero_max_px > zero_tolerance_px:
        fail(
            f"zero motion: displacement up to {report.zero_max_px:.3g} px "
            f"(> {zero_tolerance_px} px)"
        )

    # (b) translation, with the sign convention
    got, expected = measure("translation", ref, mov, truth)
    report.translation_rmse_px = _rmse(got, expected)
    if not report.translation_rmse_px <= tolerance_px:
        sign = "the sign is reversed: the flow must satisfy reference(x) ≈ moving(x + w(x))"
        swap = "du and dv are swapped: the flow's last axis is (du, dv) = (x, y)"
        mistakes = {
            f"; {sign}": _rmse(got, -expected),
            f"; {swap}": _rmse(got, expected[:, ::-1]),
            f"; {sign}, and {swap}": _rmse(got, -expected[:, ::-1]),
        }
        hint = min(mistakes, key=mistakes.__getitem__)
        if not mistakes[hint] < report.translation_rmse_px / 4:
            hint = ""
        fail(
            f"translation {TRANSLATION_PX} px: RMSE {report.translation_rmse_px:.4f} px "
            f"(> {tolerance_px} px){hint}"
        )

    # (c) smooth non-uniform field
    ref_s, mov_s, truth_s = synthetic_pair(
        (h, w), rotation_deg=ROTATION_DEG, scale=SCALE, seed=seed
    )
    report.similarity_rmse_px = _rmse(*measure("similarity", ref_s, mov_s, truth_s))
    if not report.similarity_rmse_px <= tolerance_px:
        fail(
            f"rotation {ROTATION_DEG} deg + scale {SCALE}: RMSE {report.similarity_rmse_px:.4f} px "
            f"(> {tolerance_px} px)"
        )

    # (e) warm start at the truth
    if backend.uses_initial:
        report.warm_start_rmse_px = _rmse(
            *measure("warm start", ref, mov, truth, truth.astype(np.float32))
        )
        if not report.warm_start_rmse_px <= tolerance_px:
            fail(
                f"warm start at the true flow: RMSE {report.warm_start_rmse_px:.4f} px "
                f"(> {tolerance_px} px)"
            )

    if report.failures:
        raise AssertionError(str(report))
    return report


def _param(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not key=value")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m usdskin.flow.conformance NAME``: 0 if the backend passes, 1 if not."""
    from usdskin.flow import get_backend

    parser = argparse.ArgumentParser(
        prog="python -m usdskin.flow.conformance", description=__doc__.split("\n")[0]
    )
    parser.add_argument("name", help="registered flow backend name")
    parser.add_argument(
        "--param",
        type=_param,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend parameter (Python literal or string); repeatable",
    )
    parser.add_argument("--size", type=int, nargs=2, default=(256, 256), metavar=("H", "W"))
    parser.add_argument(
        "--tolerance", type=float, default=0.1, help="RMSE limit in px (default 0.1)"
    )
    parser.add_argument(
        "--zero-tolerance", type=float, default=0.01, help="zero-motion limit in px"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        backend = get_backend(args.name, **dict(args.param))
        report = check_backend(
            backend,
            size=tuple(args.size),
            tolerance_px=args.tolerance,
            zero_tolerance_px=args.zero_tolerance,
            seed=args.seed,
        )
    except UsageError as error:
        print(f"usdskin.flow.conformance: {error}", file=sys.stderr)
        return error.exit_code
    except AssertionError as error:
        print(error)
        return 1
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
