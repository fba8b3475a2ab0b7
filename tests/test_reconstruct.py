"""Eq. 5 against closed forms and against the paper's per-vertex quasi-Newton."""

import numpy as np

from usdskin.geometry.camera import PinholeCamera
from usdskin.tracking.reconstruct import eq5_energy, solve_eq5


def camera():
    m = np.eye(4)
    m[:3, 3] = [0.0, 0.0, 20.0]
    return PinholeCamera(m, 50.0, 36.0, 24.0, 0.0, 0.0, 1200, 800)


def test_body_point_on_the_ray_is_the_exact_minimiser():
    cam = camera()
    rng = np.random.default_rng(0)
    m = rng.normal(scale=2.0, size=(100, 3))
    uv, _ = cam.project(m)
    x = solve_eq5(cam, uv, m, 0.1)
    np.testing.assert_allclose(x, m, atol=1e-9)


def test_matches_closed_form_of_the_linearised_problem():
    """Near the solution P is affine, and Eq. 5 is a linear least-squares problem:
    x = (JᵀJ + λI)⁻¹ (Jᵀ (u - P(x0) + J x0) + λ m)."""
    cam = camera()
    rng = np.random.default_rng(1)
    m = rng.normal(scale=2.0, size=(50, 3))
    uv = cam.project(m)[0] + rng.normal(scale=1e-4, size=(50, 2))
    lam = 0.1
    x = solve_eq5(cam, uv, m, lam)
    jac = cam.jacobian(m)
    p0 = cam.project(m)[0]
    for i in range(50):
        j = jac[i]
        closed = np.linalg.solve(j.T @ j + lam * np.eye(3), j.T @ (uv[i] - p0[i] + j @ m[i]) + lam * m[i])
        np.testing.assert_allclose(x[i], closed, atol=1e-7)


def test_limits_of_lambda():
    cam = camera()
    rng = np.random.default_rng(2)
    m = rng.normal(size=(20, 3))
    uv = cam.project(m)[0] + rng.normal(scale=3.0, size=(20, 2))
    stiff = solve_eq5(cam, uv, m, 1e9)
    np.testing.assert_allclose(stiff, m, atol=1e-5)
    free = solve_eq5(cam, uv, m, 1e-9)
    np.testing.assert_allclose(cam.project(free)[0], uv, atol=1e-6)


def test_gauss_newton_agrees_with_bfgs_and_is_no_worse():
    cam = camera()
    rng = np.random.default_rng(3)
    m = rng.normal(size=(15, 3))
    uv = cam.project(m)[0] + rng.normal(scale=5.0, size=(15, 2))
    gn = solve_eq5(cam, uv, m, 0.1)
    qn = solve_eq5(cam, uv, m, 0.1, solver="bfgs")
    np.testing.assert_allclose(gn, qn, atol=1e-5)
    assert np.all(eq5_energy(cam, gn, uv, m, 0.1) <= eq5_energy(cam, qn, uv, m, 0.1) + 1e-9)
