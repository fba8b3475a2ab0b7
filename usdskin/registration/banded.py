"""Banded Cholesky factorisation for symmetric positive definite systems of one fixed pattern.

The registration's lattice system (:mod:`usdskin.registration.control_grid`) is a few thousand
unknowns coupled only to lattice neighbours, its sparsity pattern fixed for the shot and
its values new every call. Numbered row by row along the lattice's short side, such a
system is a band a few dozen entries wide, and LAPACK's banded Cholesky (``pbtrf``,
through :func:`scipy.linalg.cholesky_banded`) factorises it about four times faster than
SuperLU's general sparse LU, which searches for pivots and fill-reducing orders the band
does not need (measured on the benchmark shot's 3,348 unknowns: ~4 ms against ~17 ms).

The band order is chosen once per pattern, from candidate orders the caller knows
(e.g. the lattice's rows and columns) and reverse Cuthill-McKee; a pattern whose band is
too wide for a dense band to pay is left to the caller's sparse solver.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

#: A banded factorisation costs ~``n·band²``; SuperLU's on these lattices grows ~``n^1.47``. Measured
#: on lattice systems of 3,348-90,000 unknowns (docs/speed.md, "The banded factorisation"), the
#: banded one was the faster wherever ``band² <= 806·n^0.47`` (1.2× there, on a square 200 × 200-node
#: lattice; 1.8-2.6× at the 3K and 4K plates' bands of 161 and 211, 2.6-4.6× at 1K's 57): past this it
#: is not known to pay.
MAX_BAND_COST = 800.0
#: ...and at most this many stored values (256 MiB of float64), so that a huge lattice cannot
#: multiply the peak memory.
MAX_BAND_VALUES = 32 * 2**20


def band_pays(n: int, band: int) -> bool:
    """Whether a banded Cholesky of ``n`` unknowns and half-bandwidth ``band`` should be used
    rather than a sparse LU: cheaper where measured, and within the memory cap."""
    return band * band <= MAX_BAND_COST * n**0.47 and (band + 1) * n <= MAX_BAND_VALUES


class BandedPlan:
    """Where each stored entry of ``pattern`` goes in LAPACK's lower banded layout.

    ``pattern`` is a symmetric CSR matrix with sorted indices: the ``data`` arrays later
    given to :meth:`factor` are in its order. ``orders`` are candidate numberings (each a
    permutation: new position → old unknown); the one with the narrowest band is kept.
    """

    def __init__(self, pattern: sp.csr_matrix, orders: Sequence[np.ndarray] = ()) -> None:
        coo = pattern.tocoo()
        rows, cols = coo.row.astype(np.int64), coo.col.astype(np.int64)
        n = pattern.shape[0]
        candidates = [np.arange(n), *orders,
                      reverse_cuthill_mckee(pattern.tocsr(), symmetric_mode=True).astype(np.int64)]
        best = None
        for perm in candidates:
            inv = np.empty(n, np.int64)
            inv[perm] = np.arange(n)
            band = int(np.abs(inv[rows] - inv[cols]).max()) if rows.size else 0
            if best is None or band < best[0]:
                best = (band, perm, inv)
        self.band, self.perm, inv = best
        self.n = n
        lower = inv[rows] >= inv[cols]
        self._slots = np.flatnonzero(lower)
        self._flat = (inv[rows] - inv[cols])[lower] * n + inv[cols][lower]

    @property
    def worthwhile(self) -> bool:
        """Whether the band is narrow enough for :meth:`factor` to beat a sparse LU (:func:`band_pays`)."""
        return band_pays(self.n, self.band)

    def factor(self, data: np.ndarray) -> BandedFactor | None:
        """The Cholesky factor of the matrix with ``data``; ``None`` if it is not positive definite."""
        ab = np.zeros((self.band + 1) * self.n)
        ab[self._flat] = np.asarray(data, np.float64)[self._slots]
        try:
            c = la.cholesky_banded(ab.reshape(self.band + 1, self.n), lower=True, check_finite=False)
        except la.LinAlgError:
            return None
        return BandedFactor(c, self.perm)


class BandedFactor:
    """``A⁻¹ b`` from a banded Cholesky factor of ``A`` in a permuted numbering."""

    def __init__(self, c: np.ndarray, perm: np.ndarray) -> None:
        self._c = c
        self._perm = perm

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A⁻¹ b`` for ``b (n,)`` or ``(n, k)``."""
        b = np.asarray(b, np.float64)
        x = np.empty_like(b)
        x[self._perm] = la.cho_solve_banded((self._c, True), b[self._perm], check_finite=False)
        return x
