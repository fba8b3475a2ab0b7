"""The banded Cholesky that factorises the registration's lattice system."""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from usdskin.registration.banded import MAX_BAND_VALUES, BandedFactor, BandedPlan, band_pays
from usdskin.registration.control_grid import ControlGrid


def _lattice(nx: int, ny: int) -> ControlGrid:
    """A ControlGrid over an ``nx`` × ``ny`` cell atlas rectangle (two triangles per cell)."""
    xs, ys = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1))
    texel = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64) * 10.0 + 5.0
    v = lambda i, j: j * (nx + 1) + i  # noqa: E731
    tris = np.array([t for j in range(ny) for i in range(nx)
                     for t in ([v(i, j), v(i + 1, j), v(i, j + 1)],
                               [v(i + 1, j), v(i + 1, j + 1), v(i, j + 1)])])
    return ControlGrid(texel[tris], tris, len(texel), 10.0)


def _spd_data(grid: ControlGrid, seed: int) -> np.ndarray:
    """Random positive-definite values on the lattice's pattern: a weighted Laplacian plus a diagonal."""
    p = grid.system
    rng = np.random.default_rng(seed)
    data = p.laplacian * rng.uniform(0.5, 2.0)
    data[p.diag_slot] += rng.uniform(0.1, 1.0, len(p.diag_slot))
    return data


def test_banded_solve_matches_sparse_lu_on_a_lattice_system():
    grid = _lattice(12, 7)
    data = _spd_data(grid, 0)
    a = grid.system.matrix(data)
    plan = BandedPlan(grid.system.pattern)
    factor = plan.factor(data)
    assert isinstance(factor, BandedFactor)
    b = np.random.default_rng(1).normal(size=(a.shape[0], 3))
    want = sla.splu(a.tocsc()).solve(b)
    np.testing.assert_allclose(factor.solve(b), want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(factor.solve(b[:, 0]), want[:, 0], rtol=1e-9, atol=1e-12)


def test_band_follows_the_lattice_short_side():
    wide, tall = _lattice(40, 5), _lattice(5, 40)
    # numbered along its rows a tall lattice is a narrow band; a wide one needs its columns
    assert wide._band.band == tall._band.band
    assert tall._band.band <= 2 * (5 + 3) + 1 < 2 * 40
    assert wide._band.worthwhile


def test_not_positive_definite_gives_no_factor_and_the_grid_falls_back_to_lu():
    grid = _lattice(6, 6)
    data = -_spd_data(grid, 2)
    assert grid._band.factor(data) is None
    system = grid.factorize(np.zeros_like(data), smoothness=-5.0)  # H = 0, R negative: indefinite
    assert isinstance(system.factor, sla.SuperLU)
    b = np.ones((2 * grid.nodes, 1))
    a = grid.system.matrix(grid.system.laplacian * -5.0)
    a = a + sp.identity(a.shape[0]) * 1e-3
    np.testing.assert_allclose(a @ system.solve(b), b, atol=1e-6)


def test_a_band_too_wide_is_left_to_sparse_lu():
    n = 300
    dense = sp.csr_matrix(np.ones((n, n)))  # every numbering is a full band
    dense.sort_indices()
    plan = BandedPlan(dense)
    assert plan.band == n - 1
    assert not plan.worthwhile


def test_the_bands_of_2k_3k_and_4k_plates_pay_and_a_huge_one_does_not():
    # the registration lattices of the speed benchmarks (docs/speed.md): n unknowns, half-bandwidth
    for n, band in [(3348, 57), (13038, 109), (28914, 161), (50752, 211), (80000, 400)]:
        assert band_pays(n, band), (n, band)
    assert not band_pays(80000, 600)  # past the measured cost
    assert not band_pays(MAX_BAND_VALUES // 50, 60)  # within the cost model, over the memory cap
    assert band_pays(MAX_BAND_VALUES // 50 - 1, 48)
