"""Eq. 5: put each skin vertex where it reprojects onto its track and stays near the body.

    x_t = argmin_x ||P(x) - u_t||^2 + λ ||x - M_t(u_t)||^2

The reprojection term is in pixels², the body term in scene units², so λ weighs one
against the other (the paper's λ = 0.1). The problem separates per vertex; each vertex is
solved by damped Gauss-Newton on its 3×3 normal equations (one compiled loop), which
converges in a few steps because ``M_t(u_t)`` starts next to the answer. With the exact
ray-cast body map, ``M_t(u_t)`` already reprojects onto ``u_t`` and is the minimiser.
The paper's per-vertex quasi-Newton (BFGS) is kept for comparison.
"""

from __future__ import annotations

import numba
import numpy as np

from usdskin.geometry.camera import PinholeCamera, world_jacobian

SOLVERS = ("gauss-newton", "bfgs")


def eq5_energy(camera: PinholeCamera, x: np.ndarray, uv: np.ndarray, body: np.ndarray, lam: float):
    """Per-vertex value of Eq. 5's objective, shape ``(N,)``."""
    proj, _ = camera.project(x)
    return np.sum((proj - uv) ** 2, axis=1) + lam * np.sum((x - body) ** 2, axis=1)


def solve_eq5(
    camera: PinholeCamera, uv: np.ndarray, body_points: np.ndarray, lam: float, *,
    solver: str = "gauss-newton", iterations: int = 8, tol: float = 1e-10,
) -> np.ndarray:
    """Solve Eq. 5 for every vertex.

    Parameters
    ----------
    camera : PinholeCamera
        The camera ``P`` at this frame.
    uv : (N, 2) float
        Tracked pixel positions ``u_t``.
    body_points : (N, 3) float
        ``M_t(u_t)``, world space.
    lam : float
        λ >= 0. With ``λ = 0`` the body term only picks the solution along the ray
        (the Gauss-Newton step keeps a tiny damping for that).

    Returns
    -------
    (N, 3) float64 world-space skin points.
    """
    uv = np.asarray(uv, np.float64)
    m = np.asarray(body_points, np.float64)
    if solver == "bfgs":
        return _solve_bfgs(camera, uv, m, lam)
    if solver != "gauss-newton":
        raise ValueError(f"unknown Eq. 5 solver {solver!r}; use one of {SOLVERS}")
    x = m.copy()
    if len(x) == 0:
        return x
    su, sv, cu, cv = camera.pixel_scale()
    # each vertex stops on its own once its step is below tol times the scene's size
    size = 1.0 + float(np.max(np.abs(m[np.isfinite(m)]), initial=0.0))
    _gauss_newton(np.ascontiguousarray(camera.world_to_camera, np.float64), su, sv, cu, cv,
                  np.ascontiguousarray(uv), np.ascontiguousarray(m), float(lam), max(lam, 1e-9),
                  iterations, tol * size, x)
    return x


@numba.njit(cache=True, nogil=True)
def _gauss_newton(w2c, su, sv, cu, cv, uv, m, lam, damping, iterations, step_tol,
                  x):  # pragma: no cover - compiled
    """Damped Gauss-Newton on each vertex's 3×3 normal equations, in place on ``x``.

    Compiled: the batched numpy version spent its time in temporaries of (N, 2, 3) and a
    batched LAPACK solve, for a problem that converges in one or two steps per vertex.
    """
    j = np.empty((2, 3))
    h = np.empty((3, 3))
    g = np.empty(3)
    for i in range(x.shape[0]):
        for _ in range(iterations):
            px, py, z = world_jacobian(w2c, su, sv, x[i, 0], x[i, 1], x[i, 2], j)
            ru = su * px / z + cu - uv[i, 0]
            rv = sv * py / z + cv - uv[i, 1]
            for r in range(3):
                g[r] = -(j[0, r] * ru + j[1, r] * rv + lam * (x[i, r] - m[i, r]))
                for c in range(3):
                    h[r, c] = j[0, r] * j[0, c] + j[1, r] * j[1, c] + (damping if r == c else 0.0)
            det = (h[0, 0] * (h[1, 1] * h[2, 2] - h[1, 2] * h[2, 1])
                   - h[0, 1] * (h[1, 0] * h[2, 2] - h[1, 2] * h[2, 0])
                   + h[0, 2] * (h[1, 0] * h[2, 1] - h[1, 1] * h[2, 0]))
            if not (np.isfinite(det) and det != 0.0):
                for c in range(3):
                    x[i, c] = np.nan
                break
            # Cramer's rule on the symmetric 3×3 system
            s0 = (g[0] * (h[1, 1] * h[2, 2] - h[1, 2] * h[2, 1]) - h[0, 1] * (g[1] * h[2, 2] - h[1, 2] * g[2])
                  + h[0, 2] * (g[1] * h[2, 1] - h[1, 1] * g[2])) / det
            s1 = (h[0, 0] * (g[1] * h[2, 2] - h[1, 2] * g[2]) - g[0] * (h[1, 0] * h[2, 2] - h[1, 2] * h[2, 0])
                  + h[0, 2] * (h[1, 0] * g[2] - g[1] * h[2, 0])) / det
            s2 = (h[0, 0] * (h[1, 1] * g[2] - g[1] * h[2, 1]) - h[0, 1] * (h[1, 0] * g[2] - g[1] * h[2, 0])
                  + g[0] * (h[1, 0] * h[2, 1] - h[1, 1] * h[2, 0])) / det
            x[i, 0] += s0
            x[i, 1] += s1
            x[i, 2] += s2
            if max(abs(s0), abs(s1), abs(s2)) < step_tol:
                break


def _solve_bfgs(camera: PinholeCamera, uv: np.ndarray, m: np.ndarray, lam: float) -> np.ndarray:
    """The paper's solver: a quasi-Newton minimisation per vertex (slow; for comparison)."""
    from scipy.optimize import minimize

    out = np.empty_like(m)
    for i in range(len(m)):
        def f(x, i=i):
            p, _ = camera.project(x[None])
            r = p[0] - uv[i]
            d = x - m[i]
            j = camera.jacobian(x[None])[0]
            return float(r @ r + lam * d @ d), 2.0 * (j.T @ r + lam * d)

        res = minimize(f, m[i], jac=True, method="BFGS", options={"gtol": 1e-10})
        out[i] = res.x
    return out
