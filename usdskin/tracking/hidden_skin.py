"""Skin behind an occluder moves with the skin around it (the paper's elastic fill).

A vertex that an occluder's mesh (or the body itself) hides has nothing to register
against. Kept on its last body-surface coordinates, its slide would freeze while the
visible skin around it slides on, and it would come back into view where the skin no
longer is. The paper's closing section proposes instead to reconstruct hidden skin "by modeling
elasticity of skin and solving a deformation energy minimization problem with the
estimated tracked points of skin as constraints". Here that energy is a membrane on the
slide field: each frame, the slide the visible vertices made this frame (their tracked
points minus the body-surface points they were predicted from, in the body's tangent
planes) is fixed, and the hidden vertices' slides minimise

    E(s) = Σ_(i,j)∈edges |s_i - s_j|²

over the skin mesh (uniform graph Laplacian; ``L_HH s_H = -L_HV s_V``), so each hidden
vertex takes the harmonic mean of the slides around it. Filling the frame's slide (not
the slide so far) keeps a vertex continuous where it disappears: its position changes by
what its neighbours move by, never jumps to a blend of theirs. Where a hidden vertex comes
back into view, the registration starts from where the fill carried it.

The tracker fills only skin hidden by an occluder or the body: there the seen skin
surrounds the hole. Skin leaving the view at a silhouette or the plate's edge is seen on
one side only, and the membrane carries that side's slide undiminished into skin that
slides less (docs/occlusion.md measures it); that skin keeps its body-surface coordinates.

A hidden region that touches no visible vertex gets no slide (the small diagonal shift
``EPSILON`` makes its block definite and its solution 0): it follows the body.

Cost: one sparse LU of ``L_HH`` per visibility pattern, reused while the pattern holds
(a moving occluder changes it every frame; a few thousand hidden vertices factorise in
milliseconds). Nothing here imports ``pxr``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

#: Diagonal shift relative to the Laplacian's (degree) scale: definite where no constraint reaches.
EPSILON = 1e-6


class SlideFill:
    """The membrane fill of one skin mesh's slide field (built once per skin).

    Parameters
    ----------
    triangles : (F, 3) int
        The skin's triangles.
    n : int
        Number of skin vertices.
    """

    def __init__(self, triangles: np.ndarray, n: int) -> None:
        t = np.asarray(triangles, np.int64)
        rows, cols = t[:, [0, 1, 1, 2, 2, 0]].ravel(), t[:, [1, 0, 2, 1, 0, 2]].ravel()
        keep = rows != cols
        adj = sp.csr_matrix((np.ones(int(keep.sum())), (rows[keep], cols[keep])), shape=(n, n))
        adj.sum_duplicates()
        adj.data[:] = 1.0  # an edge shared by two triangles is one edge
        self.n = n
        self.laplacian = (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()
        self._key: bytes | None = None
        self._factor: sla.SuperLU | None = None
        self._coupling: sp.csr_matrix | None = None

    def fill(self, known: np.ndarray, values: np.ndarray) -> np.ndarray:
        """``values (n, d)`` with the rows not ``known (n,)`` replaced by the membrane's minimiser.

        Rows of ``values`` that are not known are ignored. When nothing or everything is
        known, ``values`` is returned with its unknown rows zero."""
        known = np.asarray(known, bool)
        out = np.array(values, np.float64)
        hidden = ~known
        out[hidden] = 0.0
        if not hidden.any() or not known.any():
            return out
        key = np.packbits(known).tobytes()
        if key != self._key:
            h, k = np.flatnonzero(hidden), np.flatnonzero(known)
            lap = self.laplacian
            block = lap[h][:, h]
            block = block + sp.identity(len(h)) * EPSILON
            self._factor = sla.splu(block.tocsc(), permc_spec="MMD_AT_PLUS_A")
            self._coupling = lap[h][:, k].tocsr()
            self._key = key
        rhs = -(self._coupling @ out[known])
        out[hidden] = self._factor.solve(np.ascontiguousarray(rhs))
        return out
