"""A coarse lattice of slide unknowns in the atlas, for skin meshes denser than the slide.

The mesh registration (:mod:`usdskin.registration.mesh_registration`) solves for a slide per skin
vertex. A production skin mesh has tens of thousands of vertices a few pixels apart,
while the slide that the plate can resolve varies over many pixels (the smoothness term
says so); solving for every vertex costs a 100k-unknown system per Gauss-Newton pass and
makes the regularisation depend on how finely the mesh was modelled.

Here the slide is a bilinear field on a regular lattice over the atlas (texture pixels,
``(x, y)`` from the top-left), with nodes every ``spacing`` texels: the material of the
skin is what slides, and the atlas is its parametrisation. A pixel of the plate samples
the field at its own atlas position; a vertex at its corner's atlas position. Only
lattice cells the skin's atlas uses get nodes, so separate UV islands far apart in the
atlas stay uncoupled. The unknowns are the slide in the body's tangent plane (as for the
per-vertex solve), interpolated between neighbouring vertices' tangent frames, which
turn smoothly over the skin (:func:`usdskin.tracking.tracker.tangent_axis` says how and why).

The normal equations are summed per lattice cell, scattered into a sparse pattern fixed
once, and factorised directly (a few thousand unknowns, in a band:
:mod:`usdskin.registration.banded`): no iterative solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from usdskin.registration.banded import BandedFactor, BandedPlan

#: Corner offsets ``(dx, dy)`` of a cell, in the order of the bilinear weights below.
_CORNERS = np.array([[0, 0], [1, 0], [0, 1], [1, 1]])


def bilinear(frac: np.ndarray) -> np.ndarray:
    """``(M, 4)`` weights of a cell's corners (order of ``_CORNERS``) at ``frac (M, 2)`` in [0, 1]."""
    fx, fy = frac[:, 0], frac[:, 1]
    return np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)


class BlockPattern:
    """The fixed CSR pattern of a system with two unknowns per node, coupled within elements.

    ``elements (E, m)`` lists the nodes each element couples (a triangle's 3 vertices, a
    lattice cell's 4 corners). ``slot`` maps each element's ``(a, b, p, q)`` entry to its
    place in the CSR data array, so assembling a frame's matrix is one ``bincount``.
    ``laplacian`` is the pattern's data for the unweighted graph Laplacian of ``edges``.
    """

    def __init__(self, elements: np.ndarray, n: int, edges: np.ndarray) -> None:
        self.elements = np.asarray(elements, np.int64)
        self.n = n
        m = self.elements.shape[1]
        a_idx, b_idx = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        vi = self.elements[:, a_idx.ravel()]
        vj = self.elements[:, b_idx.ravel()]
        p, q = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
        rows = (2 * vi[:, :, None] + p.ravel()[None, None, :]).ravel()
        cols = (2 * vj[:, :, None] + q.ravel()[None, None, :]).ravel()
        e = np.unique(np.sort(np.asarray(edges, np.int64).reshape(-1, 2), axis=1), axis=0)
        e = e[e[:, 0] != e[:, 1]]
        er = np.concatenate([2 * e[:, 0], 2 * e[:, 0] + 1, 2 * e[:, 1], 2 * e[:, 1] + 1])
        ec = np.concatenate([2 * e[:, 1], 2 * e[:, 1] + 1, 2 * e[:, 0], 2 * e[:, 0] + 1])
        diag = np.arange(2 * n)
        key = np.concatenate([rows, er, diag]) * (2 * n) + np.concatenate([cols, ec, diag])
        ukey, inverse = np.unique(key, return_inverse=True)
        self.slot = inverse[: rows.size]
        edge_slot = inverse[rows.size: rows.size + er.size]
        self.diag_slot = inverse[rows.size + er.size:]
        r, c = np.divmod(ukey, 2 * n)
        self.pattern = sp.csr_matrix((np.zeros(len(ukey)), (r, c)), shape=(2 * n, 2 * n))
        self.pattern.sort_indices()  # CSR order equals sorted-key order: slots index .data
        self.laplacian = np.zeros(len(ukey))
        np.add.at(self.laplacian, edge_slot, -1.0)
        degree = np.bincount(e.ravel(), minlength=n).astype(np.float64)
        self.laplacian[self.diag_slot] += np.repeat(degree, 2)

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        out = self.pattern.copy()
        out.data = data
        return out


@dataclass(frozen=True)
class PixelSamples:
    """The lattice cell and corner weights of every registered pixel, fixed for a frame."""

    cell: np.ndarray  # (M,) index into the used cells
    weights: np.ndarray  # (M, 4) bilinear corner weights


class ControlGrid:
    """The lattice for one skin mesh and atlas, built once.

    Parameters
    ----------
    corner_texel : (F, 3, 2) float
        Each triangle corner's atlas position in texture pixels.
    triangles : (F, 3) int
        Vertex indices of the skin's triangles.
    n : int
        Number of skin vertices.
    spacing : float
        Node spacing in texture pixels (> 0).
    """

    def __init__(self, corner_texel: np.ndarray, triangles: np.ndarray, n: int, spacing: float) -> None:
        if not spacing > 0:
            raise ValueError(f"control grid spacing must be > 0 texels, got {spacing}")
        ct = np.asarray(corner_texel, np.float64)
        tris = np.asarray(triangles, np.int64)
        self.spacing = float(spacing)
        self.origin = ct.reshape(-1, 2).min(axis=0) - 1e-6
        span = ct.reshape(-1, 2).max(axis=0) - self.origin
        self.shape = (np.floor(span / self.spacing).astype(np.int64) + 1)  # cells along x, y
        # each vertex's atlas position: the first corner that names it
        self.vertex_texel = np.zeros((n, 2))
        flat = tris.ravel()
        first = np.unique(flat[::-1], return_index=True)
        self.vertex_texel[first[0]] = ct.reshape(-1, 2)[::-1][first[1]]
        # cells the atlas uses: those under any corner, edge midpoint or centroid
        probes = np.concatenate([ct.reshape(-1, 2), 0.5 * (ct + np.roll(ct, 1, axis=1)).reshape(-1, 2),
                                 ct.mean(axis=1)])
        lattice_cell = self._lattice_cell(probes)[0]
        used = np.unique(lattice_cell)
        self._cell_index = np.full(int(np.prod(self.shape)), -1, np.int64)
        self._cell_index[used] = np.arange(len(used))
        cx, cy = used % self.shape[0], used // self.shape[0]
        row = self.shape[0] + 1
        node_key = (cy[:, None] + _CORNERS[None, :, 1]) * row + cx[:, None] + _CORNERS[None, :, 0]
        nodes, corner_nodes = np.unique(node_key, return_inverse=True)
        self.cell_nodes = corner_nodes.reshape(-1, 4)  # (C, 4) node indices
        self.nodes = len(nodes)
        edges = np.concatenate([self.cell_nodes[:, [0, 1]], self.cell_nodes[:, [2, 3]],
                                self.cell_nodes[:, [0, 2]], self.cell_nodes[:, [1, 3]]])
        self.system = BlockPattern(self.cell_nodes, self.nodes, edges)
        # the nodes are numbered along the atlas' rows; numbering along its columns is the
        # narrower band when the skin's atlas is wider than tall
        nx, ny = nodes % row, nodes // row
        by_column = np.lexsort((ny, nx))
        self._band = BandedPlan(self.system.pattern, [(2 * by_column[:, None] + np.arange(2)).ravel()])
        vcell, vfrac = self.locate(self.vertex_texel)
        w = bilinear(vfrac)
        rows = np.repeat(np.arange(n), 4)
        self.to_vertices = sp.csr_matrix((w.ravel(), (rows, self.cell_nodes[vcell].ravel())),
                                         shape=(n, self.nodes))

    def _lattice_cell(self, texel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = (np.asarray(texel, np.float64) - self.origin) / self.spacing
        ij = np.clip(np.floor(g).astype(np.int64), 0, self.shape - 1)
        return ij[:, 1] * self.shape[0] + ij[:, 0], np.clip(g - ij, 0.0, 1.0)

    def locate(self, texel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Used-cell index (``-1``: none) and position in the cell ``(M, 2)`` of atlas points."""
        lattice_cell, frac = self._lattice_cell(texel)
        return self._cell_index[lattice_cell], frac

    def samples(self, texel: np.ndarray) -> tuple[PixelSamples, np.ndarray]:
        """Cells and weights of pixels at atlas positions ``texel (M, 2)``; also which fell in a cell.

        The same as :meth:`locate` and :func:`bilinear`, in one compiled pass (it runs on
        every registered pixel, twice a frame).
        """
        t = np.ascontiguousarray(texel, np.float64)
        cell = np.empty(len(t), np.int64)
        weights = np.empty((len(t), 4))
        _locate(t, self.origin, self.spacing, self.shape, self._cell_index, cell, weights)
        inside = cell >= 0
        return PixelSamples(cell[inside], weights[inside]), inside

    def normal_equations(
        self, samples: PixelSamples, grad: np.ndarray, residual: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``H`` (the pattern's data) and ``b (2K,)`` of ``Σ (grad·s(x) - r)²`` over the pixels.

        ``grad (M, 2)`` is each pixel's image gradient mapped to slide units (``Jᵀ∇I``);
        ``residual (M,)`` the normalised ``I* - I``; ``s(x)`` the bilinear lattice slide.
        """
        c = len(self.cell_nodes)
        blocks = np.zeros((c, 8, 8))
        rg = np.zeros((c, 8))
        _accumulate(samples.cell, samples.weights, np.ascontiguousarray(grad, np.float64),
                    np.ascontiguousarray(residual, np.float64), blocks, rg)
        # (C, 8, 8) with index 2a + p  ->  the pattern's (C, a, b, p, q) order
        s = blocks.reshape(c, 4, 2, 4, 2).transpose(0, 1, 3, 2, 4)
        data = np.bincount(self.system.slot, weights=s.ravel(), minlength=len(self.system.laplacian))
        rhs = np.bincount((2 * self.cell_nodes[:, :, None] + np.arange(2)).ravel(), weights=rg.ravel(),
                          minlength=2 * self.nodes)
        return data, rhs

    def chord_residual(
        self, samples: PixelSamples, node_slide: np.ndarray, pixel_jac: np.ndarray, centres: np.ndarray,
        image: np.ndarray, template: np.ndarray, grad: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A later pass's residual ``r = template - image(x + d(x))`` and its ``b`` (the
        right-hand side of :meth:`normal_equations`; the later passes need no new ``H``).

        ``d(x)`` is the lattice's slide ``node_slide (K, 2)`` at each pixel's atlas position,
        mapped to the plate by that pixel's ``pixel_jac (M, 2, 2)``; ``image (H, W)`` is read
        bilinearly in float64 at ``centres (M, 2)`` (pixel coordinates, centres at ``+0.5``)
        moved by it, clamped at the border. One compiled loop instead of the motion, a
        remap (whose weights are quantised to 1/32 px) and the gradient sum. Returns
        ``(r (M,), b (2K,))``.
        """
        r = np.empty(len(samples.cell))
        rg = np.zeros((len(self.cell_nodes), 8))
        _chord(samples.cell, samples.weights, self.cell_nodes, np.ascontiguousarray(node_slide, np.float64),
               np.ascontiguousarray(pixel_jac, np.float64), np.ascontiguousarray(centres, np.float64),
               np.ascontiguousarray(image, np.float32), np.ascontiguousarray(template, np.float64),
               np.ascontiguousarray(grad, np.float64), r, rg)
        return r, self._scatter(rg)

    def _scatter(self, rg: np.ndarray) -> np.ndarray:
        """Per-cell right-hand sides ``(C, 8)`` summed into ``b (2K,)``."""
        return np.bincount((2 * self.cell_nodes[:, :, None] + np.arange(2)).ravel(), weights=rg.ravel(),
                           minlength=2 * self.nodes)

    def factorize(self, data: np.ndarray, smoothness: float) -> LatticeSystem:
        """``H + α s L + ε s I`` factorised once (``s``: the mean data weight per node).

        ``smoothness`` ``α`` is thus dimensionless, as for the per-vertex solve.
        """
        p = self.system
        diag = data[p.diag_slot]
        node_w = diag[0::2] + diag[1::2]
        scale = float(np.mean(node_w[node_w > 0])) if np.any(node_w > 0) else 1.0
        full = data + p.laplacian * (smoothness * scale)
        full[p.diag_slot] += 1e-3 * scale
        factor = self._band.factor(full) if self._band.worthwhile else None
        if factor is None:  # a wide band, or not positive definite: sparse LU
            factor = sla.splu(p.matrix(full).tocsc(), permc_spec="MMD_AT_PLUS_A")
        return LatticeSystem(factor, node_w, p.matrix(data))


@dataclass(frozen=True)
class LatticeSystem:
    """One frame's factorised lattice system."""

    factor: BandedFactor | sla.SuperLU  # of H + R (banded Cholesky where the band is narrow)
    node_weight: np.ndarray  # (K,) data weight per node (0: no pixel informs it)
    data_matrix: sp.csr_matrix  # H alone, for the noise statistic's probes

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``(H + R)⁻¹ b`` for ``b (2K, C)``."""
        return self.factor.solve(np.asarray(b, np.float64))


@numba.njit(cache=True, nogil=True)
def _accumulate(cell, weights, grad, residual, blocks, rg):  # pragma: no cover - compiled
    """Per cell: ``Σ q qᵀ`` and ``Σ q r`` with ``q = (w_a · grad)`` over the cell's pixels.

    Compiled: a 1024² plate has ~10⁵-10⁶ skin pixels each touching 8 unknowns, a few
    milliseconds in one loop and far more as 38 numpy temporaries per pass.
    """
    q = np.empty(8)
    for m in range(cell.shape[0]):
        k = cell[m]
        for a in range(4):
            q[2 * a] = weights[m, a] * grad[m, 0]
            q[2 * a + 1] = weights[m, a] * grad[m, 1]
        r = residual[m]
        for i in range(8):
            qi = q[i]
            rg[k, i] += qi * r
            for j in range(8):
                blocks[k, i, j] += qi * q[j]


@numba.njit(cache=True, nogil=True)
def _locate(texel, origin, spacing, shape, cell_index, cell, weights):  # pragma: no cover - compiled
    """:meth:`ControlGrid.locate` and :func:`bilinear` per point; ``cell`` -1 outside the used cells."""
    nx, ny = shape[0], shape[1]
    for m in range(texel.shape[0]):
        gx = (texel[m, 0] - origin[0]) / spacing
        gy = (texel[m, 1] - origin[1]) / spacing
        if not (np.isfinite(gx) and np.isfinite(gy)):
            cell[m] = -1
            continue
        ix = min(max(int(np.floor(gx)), 0), nx - 1)
        iy = min(max(int(np.floor(gy)), 0), ny - 1)
        fx = min(max(gx - ix, 0.0), 1.0)
        fy = min(max(gy - iy, 0.0), 1.0)
        cell[m] = cell_index[iy * nx + ix]
        weights[m, 0] = (1 - fx) * (1 - fy)
        weights[m, 1] = fx * (1 - fy)
        weights[m, 2] = (1 - fx) * fy
        weights[m, 3] = fx * fy


@numba.njit(cache=True, nogil=True)
def _chord(cell, weights, cell_nodes, node_slide, pixel_jac, centres, image, template, grad, r_out,
           rg):  # pragma: no cover - compiled
    """:meth:`ControlGrid.chord_residual`: motion, float64 bilinear read, residual, ``Σ q r``."""
    h, w = image.shape
    for m in range(cell.shape[0]):
        k = cell[m]
        sx = 0.0
        sy = 0.0
        for a in range(4):
            node = cell_nodes[k, a]
            sx += weights[m, a] * node_slide[node, 0]
            sy += weights[m, a] * node_slide[node, 1]
        x = centres[m, 0] + pixel_jac[m, 0, 0] * sx + pixel_jac[m, 0, 1] * sy - 0.5
        y = centres[m, 1] + pixel_jac[m, 1, 0] * sx + pixel_jac[m, 1, 1] * sy - 0.5
        if not (np.isfinite(x) and np.isfinite(y)):
            x, y = centres[m, 0] - 0.5, centres[m, 1] - 0.5
        x = min(max(x, 0.0), w - 1.0)
        y = min(max(y, 0.0), h - 1.0)
        x0, y0 = int(x), int(y)
        x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
        fx, fy = x - x0, y - y0
        top = (1.0 - fx) * image[y0, x0] + fx * image[y0, x1]
        bottom = (1.0 - fx) * image[y1, x0] + fx * image[y1, x1]
        r = template[m] - ((1.0 - fy) * top + fy * bottom)
        r_out[m] = r
        gx = grad[m, 0] * r
        gy = grad[m, 1] * r
        for a in range(4):
            rg[k, 2 * a] += weights[m, a] * gx
            rg[k, 2 * a + 1] += weights[m, a] * gy
