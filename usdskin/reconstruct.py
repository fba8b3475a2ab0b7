"""Eq. 5: put each skin vertex where it reprojects onto its track and stays near the body.

    x_t = argmin_x ||P(x) - u_t||^2 + λ ||x - M_t(u_t)||^2

The reprojection term is in pixels², the body term in scene units², so λ weighs one
against the other (the paper's λ = 0.1). The problem separates per vertex; it is solved
for all vertices at once by damped Gauss-Newton on batched 3×3 normal equations, which
converges in a few steps because ``M_t(u_t)`` starts next to the answer. With the exact
ray-cast body map, ``M_t(u_t)`` already reprojects onto ``u_t`` and is the minimiser.
The paper's per-vertex quasi-Newton (BFGS) is kept for comparison.
"""

from __future__ import annotations

import numpy as np

from .camera import PinholeCamera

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
    damping = max(lam, 1e-9)
    x = m.copy()
    eye = np.eye(3)
    for _ in range(iterations):
        proj, _ = camera.project(x)
        r = proj - uv
        jac = camera.jacobian(x)
        jt = np.transpose(jac, (0, 2, 1))
        lhs = jt @ jac + damping * eye
        rhs = -(np.einsum("nij,nj->ni", jt, r) + lam * (x - m))
        step = np.linalg.solve(lhs, rhs[..., None])[..., 0]
        x += step
        if float(np.max(np.abs(step), initial=0.0)) < tol * (1.0 + float(np.max(np.abs(x), initial=0.0))):
            break
    return x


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
