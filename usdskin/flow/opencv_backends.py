"""The built-in flow backends, thin fronts over OpenCV's solvers.

Each class converts the float ``[0, 1]`` grey images to what its OpenCV solver expects
(uint8 rounded and clipped, or float scaled to the range the solver's weights are tuned
for), passes ``prev=reference, next=moving``, and returns OpenCV's field unchanged:
OpenCV's pixel centres sit at integer coordinates, ours at ``+0.5``, and a displacement is
the same in both. Solvers are built per call, so a backend holds only plain parameters
(picklable, safe to share between threads).

Accuracy and speed measured on this project's synthetic test (band-limited texture, a
(1.3, -0.7) px translation, RMSE at interior pixels; 1024x1024 on 2 CPU cores) are in each
class's docstring; the figures are for the defaults.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from usdskin.errors import UsageError
from usdskin.flow.base import FlowBackend, PointFlow, check_pair, to_uint8
from usdskin.flow.sampling import check_points, inside, sample_bilinear

_TERM = cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS


def _checked(name: str, value: Any, kind: type, low: float | None = None) -> Any:
    """``value`` as a plain ``kind`` (bool, int or float) of at least ``low``, else UsageError."""
    if kind is bool:
        ok = isinstance(value, (bool, np.bool_))
    elif isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        ok = False
    else:
        ok = bool(np.isfinite(value)) and (kind is float or float(value).is_integer())
        ok = ok and (low is None or value >= low)
    if not ok:
        bound = f" >= {low}" if low is not None else ""
        raise UsageError(f"flow parameter {name} must be a {kind.__name__}{bound}, got {value!r}")
    return kind(value)


def _choice(name: str, value: Any, choices: dict[str, int]) -> str:
    if value not in choices:
        raise UsageError(
            f"flow parameter {name} must be one of {', '.join(choices)}, got {value!r}"
        )
    return value


class DISBackend(FlowBackend):
    """Dense Inverse Search (Kroeger et al. 2016), ``cv2.DISOpticalFlow``, on uint8 images.

    ``preset`` is ``"ultrafast"``, ``"fast"`` or ``"medium"`` (default); any other keyword
    left as ``None`` keeps the preset's value, and :meth:`params` records the values used.
    Keywords map to the ``DISOpticalFlow`` setters of the same name: ``finest_scale``
    (pyramid level of the output, 0 = full resolution; medium uses 1), ``patch_size``,
    ``patch_stride`` (px), ``gradient_descent_iterations``,
    ``variational_refinement_iterations`` and its ``_alpha`` (smoothness), ``_delta``
    (colour constancy), ``_gamma`` (gradient constancy) weights, ``use_mean_normalization``,
    ``use_spatial_propagation``. Warm start: ``initial`` is the solver's input flow.

    Measured (1024², 2 cores): medium 0.030 px RMSE in ~80 ms; fast 0.065 px in ~20 ms;
    ``finest_scale=0, patch_stride=8, gradient_descent_iterations=8,
    variational_refinement_iterations=2`` 0.014 px in ~130-200 ms.
    """

    name = "dis"
    uses_initial = True
    _PRESETS = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }
    #: keyword -> (OpenCV setter suffix, type, lower bound)
    _SETTINGS = {
        "finest_scale": ("FinestScale", int, 0),
        "patch_size": ("PatchSize", int, 2),
        "patch_stride": ("PatchStride", int, 1),
        "gradient_descent_iterations": ("GradientDescentIterations", int, 0),
        "variational_refinement_iterations": ("VariationalRefinementIterations", int, 0),
        "variational_refinement_alpha": ("VariationalRefinementAlpha", float, 0.0),
        "variational_refinement_delta": ("VariationalRefinementDelta", float, 0.0),
        "variational_refinement_gamma": ("VariationalRefinementGamma", float, 0.0),
        "use_mean_normalization": ("UseMeanNormalization", bool, None),
        "use_spatial_propagation": ("UseSpatialPropagation", bool, None),
    }

    def __init__(self, preset: str = "medium", **settings: Any) -> None:
        super().__init__()
        _choice("preset", preset, self._PRESETS)
        unknown = sorted(set(settings) - set(self._SETTINGS))
        if unknown:
            raise UsageError(f"flow backend dis has no parameter {', '.join(unknown)}")
        solver = cv2.DISOpticalFlow_create(self._PRESETS[preset])
        self._params = {"preset": preset}
        for key, (suffix, kind, low) in self._SETTINGS.items():
            value = settings.get(key)
            if value is None:
                value = kind(getattr(solver, "get" + suffix)())
            self._params[key] = _checked(key, value, kind, low)
        if self._params["patch_stride"] > self._params["patch_size"]:
            raise UsageError("flow parameter patch_stride must not exceed patch_size")

    def _solver(self) -> cv2.DISOpticalFlow:
        solver = cv2.DISOpticalFlow_create(self._PRESETS[self._params["preset"]])
        for key, (suffix, _, _) in self._SETTINGS.items():
            getattr(solver, "set" + suffix)(self._params[key])
        return solver

    def compute(
        self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
    ) -> np.ndarray:
        ref, mov, init = check_pair(reference, moving, initial)
        return self._solver().calc(to_uint8(ref), to_uint8(mov), init)


class DeepFlowBackend(FlowBackend):
    """DeepFlow's variational solver (Weinzaepfel et al. 2013), ``cv2.optflow`` DeepFlow.

    OpenCV exposes no parameters to Python, so there are none. Images are passed as float
    ``0..255``, which gives what 8-bit input gives without its quantisation; ``[0, 1]``
    floats change the balance of its data and smoothness terms (measured: a smoother,
    different field). No warm start.

    Measured (1024², 2 cores): 0.010 px RMSE in ~3 s.
    """

    name = "deepflow"

    def compute(
        self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
    ) -> np.ndarray:
        ref, mov, _ = check_pair(reference, moving, initial)
        return cv2.optflow.createOptFlow_DeepFlow().calc(ref * 255.0, mov * 255.0, None)


class TVL1Backend(FlowBackend):
    """Dual TV-L1 (Zach et al. 2007), ``cv2.optflow.DualTVL1OpticalFlow``, on float images.

    Keywords are the factory's, snake-cased, with OpenCV's defaults: ``tau`` (time step),
    ``lambda_`` (data weight), ``theta`` (coupling), ``nscales``, ``warps``, ``epsilon``
    (stopping criterion), ``inner_iterations``, ``outer_iterations``, ``scale_step``,
    ``gamma`` (illumination term), ``median_filtering`` (kernel size, 1 = off). Images are
    passed as ``[0, 1]`` float, which gives what 8-bit input gives without its quantisation
    (OpenCV rescales float input by 255). Warm start: ``initial`` is the input flow
    (``useInitialFlow``).

    Measured (1024², 2 cores): 0.054 px RMSE in ~5 s.
    """

    name = "tvl1"
    uses_initial = True
    #: keyword -> (OpenCV factory argument, type, lower bound, default)
    _SETTINGS = {
        "tau": ("tau", float, 0.0, 0.25),
        "lambda_": ("lambda_", float, 0.0, 0.15),
        "theta": ("theta", float, 0.0, 0.3),
        "nscales": ("nscales", int, 1, 5),
        "warps": ("warps", int, 1, 5),
        "epsilon": ("epsilon", float, 0.0, 0.01),
        "inner_iterations": ("innnerIterations", int, 1, 30),
        "outer_iterations": ("outerIterations", int, 1, 10),
        "scale_step": ("scaleStep", float, 0.0, 0.8),
        "gamma": ("gamma", float, 0.0, 0.0),
        "median_filtering": ("medianFiltering", int, 1, 5),
    }

    def __init__(self, **settings: Any) -> None:
        super().__init__()
        unknown = sorted(set(settings) - set(self._SETTINGS))
        if unknown:
            raise UsageError(f"flow backend tvl1 has no parameter {', '.join(unknown)}")
        for key, (_, kind, low, default) in self._SETTINGS.items():
            self._params[key] = _checked(key, settings.get(key, default), kind, low)
        if not 0.0 < self._params["scale_step"] < 1.0:
            raise UsageError(
                f"flow parameter scale_step must be in (0, 1), got {self._params['scale_step']}"
            )

    def compute(
        self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
    ) -> np.ndarray:
        ref, mov, init = check_pair(reference, moving, initial)
        kwargs = {arg: self._params[key] for key, (arg, *_) in self._SETTINGS.items()}
        solver = cv2.optflow.DualTVL1OpticalFlow_create(**kwargs, useInitialFlow=init is not None)
        return solver.calc(ref, mov, init)


class FarnebackBackend(FlowBackend):
    """Farnebäck's polynomial expansion (2003), ``cv2.calcOpticalFlowFarneback``.

    Keywords are the function's: ``pyr_scale``, ``levels``, ``winsize`` (px), ``iterations``,
    ``poly_n`` (5 or 7), ``poly_sigma``, and ``gaussian`` (Gaussian instead of box window).
    Images are passed as float ``0..255`` (no quantisation). Warm start: ``initial`` with
    ``OPTFLOW_USE_INITIAL_FLOW``. Defaults were chosen on the synthetic test (a box window
    of 15 px measured 0.012 px at 256², the Gaussian one 0.026 px).

    Measured (1024², 2 cores): 0.011 px RMSE in ~0.4 s.
    """

    name = "farneback"
    uses_initial = True
    _SETTINGS = {
        "pyr_scale": (float, 0.0, 0.5),
        "levels": (int, 1, 5),
        "winsize": (int, 3, 15),
        "iterations": (int, 1, 5),
        "poly_n": (int, 5, 7),
        "poly_sigma": (float, 0.0, 1.5),
        "gaussian": (bool, None, False),
    }

    def __init__(self, **settings: Any) -> None:
        super().__init__()
        unknown = sorted(set(settings) - set(self._SETTINGS))
        if unknown:
            raise UsageError(f"flow backend farneback has no parameter {', '.join(unknown)}")
        for key, (kind, low, default) in self._SETTINGS.items():
            self._params[key] = _checked(key, settings.get(key, default), kind, low)
        if not 0.0 < self._params["pyr_scale"] < 1.0:
            raise UsageError(
                f"flow parameter pyr_scale must be in (0, 1), got {self._params['pyr_scale']}"
            )
        if self._params["poly_n"] not in (5, 7):
            raise UsageError(f"flow parameter poly_n must be 5 or 7, got {self._params['poly_n']}")

    def compute(
        self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
    ) -> np.ndarray:
        ref, mov, init = check_pair(reference, moving, initial)
        p = self._params
        flags = cv2.OPTFLOW_FARNEBACK_GAUSSIAN if p["gaussian"] else 0
        if init is not None:
            flags |= cv2.OPTFLOW_USE_INITIAL_FLOW
        return cv2.calcOpticalFlowFarneback(
            ref * 255.0,
            mov * 255.0,
            init,
            p["pyr_scale"],
            p["levels"],
            p["winsize"],
            p["iterations"],
            p["poly_n"],
            p["poly_sigma"],
            flags,
        )


class RLOFBackend(FlowBackend):
    """Dense robust local optical flow (Senst et al.; Geistert et al. 2016), ``cv2.optflow``.

    RLOF tracks a grid of points (``grid_step`` px apart, dropping those whose
    forward-backward error exceeds ``forward_backward_threshold`` px; 0 disables the check)
    and interpolates them: ``interpolation`` is ``"geo"`` (default), ``"epic"`` or
    ``"ric"``; ``use_variational_refinement`` and ``use_post_proc`` (fast global smoother)
    then refine the field. Per-point solver keywords: ``max_level``, ``small_win_size``,
    ``large_win_size`` (px), ``max_iteration``, ``support_region`` (``"cross"``, on the
    8-bit 3-channel image built internally, or ``"fixed"``). No warm start: OpenCV 5.1's
    dense RLOF fails an assertion when given an input flow.
    OpenCV's default EPIC interpolation is limited to 32767 grid points and measured
    1.5 px RMSE at 1024²; GEO with variational refinement 0.011 px.

    Measured (1024², 2 cores): 0.010 px RMSE in ~1.5-2.4 s.
    """

    name = "rlof"
    _INTERPOLATIONS = {
        "geo": cv2.optflow.INTERP_GEO,
        "epic": cv2.optflow.INTERP_EPIC,
        "ric": cv2.optflow.INTERP_RIC,
    }
    _SUPPORT_REGIONS = {"cross": cv2.optflow.SR_CROSS, "fixed": cv2.optflow.SR_FIXED}
    _SETTINGS = {
        "grid_step": (int, 1, 6),
        "forward_backward_threshold": (float, 0.0, 1.0),
        "use_variational_refinement": (bool, None, True),
        "use_post_proc": (bool, None, True),
        "max_level": (int, 0, 4),
        "small_win_size": (int, 3, 9),
        "large_win_size": (int, 3, 21),
        "max_iteration": (int, 1, 30),
    }

    def __init__(
        self, interpolation: str = "geo", support_region: str = "cross", **settings: Any
    ) -> None:
        super().__init__()
        unknown = sorted(set(settings) - set(self._SETTINGS))
        if unknown:
            raise UsageError(f"flow backend rlof has no parameter {', '.join(unknown)}")
        self._params = {
            "interpolation": _choice("interpolation", interpolation, self._INTERPOLATIONS),
            "support_region": _choice("support_region", support_region, self._SUPPORT_REGIONS),
        }
        for key, (kind, low, default) in self._SETTINGS.items():
            self._params[key] = _checked(key, settings.get(key, default), kind, low)

    def compute(
        self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
    ) -> np.ndarray:
        ref, mov, _ = check_pair(reference, moving, initial)
        p = self._params
        rlof = cv2.optflow.RLOFOpticalFlowParameter_create()
        rlof.setSupportRegionType(self._SUPPORT_REGIONS[p["support_region"]])
        rlof.setMaxLevel(p["max_level"])
        rlof.setSmallWinSize(p["small_win_size"])
        rlof.setLargeWinSize(p["large_win_size"])
        rlof.setMaxIteration(p["max_iteration"])
        solver = cv2.optflow.DenseRLOFOpticalFlow_create(
            rlofParam=rlof,
            forwardBackwardThreshold=p["forward_backward_threshold"],
            gridStep=(p["grid_step"], p["grid_step"]),
            interp_type=self._INTERPOLATIONS[p["interpolation"]],
            use_post_proc=p["use_post_proc"],
            use_variational_refinement=p["use_variational_refinement"],
        )
        return solver.calc(_bgr8(ref), _bgr8(mov), None)


def _bgr8(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(to_uint8(image), cv2.COLOR_GRAY2BGR)


class KLTBackend(FlowBackend):
    """Pyramidal Lucas-Kanade point tracker (Bouguet 2000), ``cv2.calcOpticalFlowPyrLK``.

    Sparse: :meth:`compute` raises; :meth:`flow_at` tracks the given sub-pixel points on
    uint8 images. A point is valid when OpenCV found it, it starts and ends on the image,
    its window's mean absolute difference after tracking is at most ``max_residual``
    grey levels (of 255), and tracking its end point back to the reference lands within
    ``forward_backward_threshold`` px of where it started; 0 disables either check. The
    residual check catches what forward-backward cannot: a point that stays put both ways
    (measured: residual < 1.1 for correct tracks, 16-28 for such stuck ones). Other
    keywords: ``win_size`` (px, square), ``max_level``, ``max_iterations`` and ``epsilon``
    (stopping criteria), ``min_eig_threshold``. Warm start: each point's first guess is
    ``initial`` sampled at it.

    Measured (1024², 2 cores, 10 000 points): 0.013 px RMSE in ~0.13 s.
    """

    name = "klt"
    dense = False
    uses_initial = True
    _SETTINGS = {
        "win_size": (int, 3, 21),
        "max_level": (int, 0, 3),
        "max_iterations": (int, 1, 30),
        "epsilon": (float, 0.0, 0.01),
        "min_eig_threshold": (float, 0.0, 1e-4),
        "forward_backward_threshold": (float, 0.0, 1.0),
        "max_residual": (float, 0.0, 8.0),
    }

    def __init__(self, **settings: Any) -> None:
        super().__init__()
        unknown = sorted(set(settings) - set(self._SETTINGS))
        if unknown:
            raise UsageError(f"flow backend klt has no parameter {', '.join(unknown)}")
        for key, (kind, low, default) in self._SETTINGS.items():
            self._params[key] = _checked(key, settings.get(key, default), kind, low)

    def compute(
        self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
    ) -> np.ndarray:
        raise UsageError("flow backend klt is sparse: ask it for points with flow_at()")

    def _track(
        self, prev: np.ndarray, nxt: np.ndarray, start: np.ndarray, guess: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """OpenCV-convention points ``(N, 2)`` -> end points, found flags, residuals."""
        p = self._params
        end, status, residual = cv2.calcOpticalFlowPyrLK(
            prev,
            nxt,
            start.astype(np.float32).reshape(-1, 1, 2),
            guess.astype(np.float32).reshape(-1, 1, 2),
            winSize=(p["win_size"], p["win_size"]),
            maxLevel=p["max_level"],
            criteria=(_TERM, p["max_iterations"], p["epsilon"]),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            minEigThreshold=p["min_eig_threshold"],
        )
        return end.reshape(-1, 2).astype(np.float64), status.ravel() == 1, residual.ravel()

    def flow_at(
        self,
        reference: np.ndarray,
        moving: np.ndarray,
        points: np.ndarray,
        initial: np.ndarray | None = None,
    ) -> PointFlow:
        ref, mov, init = check_pair(reference, moving, initial)
        pts = check_points(points)
        valid = inside(pts, ref.shape)
        disp = np.zeros((len(pts), 2))
        if not valid.any():
            return PointFlow(disp, valid)
        # OpenCV's pixel centres are at integers, ours at +0.5; OpenCV takes float32 points
        start = (pts[valid] - 0.5).astype(np.float32).astype(np.float64)
        guess = start if init is None else start + sample_bilinear(init, pts[valid])
        ref8, mov8 = to_uint8(ref), to_uint8(mov)
        end, found, residual = self._track(ref8, mov8, start, guess)
        p = self._params
        if p["max_residual"] > 0.0:
            found &= residual <= p["max_residual"]
        if p["forward_backward_threshold"] > 0.0:
            back, found_back, _ = self._track(mov8, ref8, end, start)
            error = np.linalg.norm(back - start, axis=1)
            found &= found_back & (error <= p["forward_backward_threshold"])
        step = end - start
        found &= np.isfinite(step).all(axis=1) & inside(end + 0.5, ref.shape)
        step[~found] = 0.0
        disp[valid] = step
        valid[valid] = found
        return PointFlow(disp, valid)
