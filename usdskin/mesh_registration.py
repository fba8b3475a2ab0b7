"""Direct registration of the warped atlas to the plate, on the skin mesh itself.

Generic optical flow treats ``I*_t`` and the plate as two unrelated images and estimates
every pixel's motion from a small neighbourhood of both; on noisy plates (rendered or
shot at high ISO) that noise goes straight into the track. The atlas is noise-free and
the unknowns are only the skin vertices' 2D displacements, so the corrective step can
instead be solved as one least-squares problem over all covered pixels (inverse
compositional Lucas-Kanade with the mesh as the motion model):

    min_δ  Σ_x ( ∇I*(x) · Σ_k β_k(x) δ_k(x) - (I*(x) - I(x)) )²  +  α Σ_(i,j)∈edges |δ_i - δ_j|²

where pixel ``x`` lies in triangle ``(k0, k1, k2)`` with barycentrics ``β``. Both images
are locally normalised first (the atlas is albedo, the plate is lit). ``δ`` is the
corrective flow ``w_c`` at the vertices, in the same direction as the flow from ``I*_t``
to ``I_t`` (see :mod:`usdskin.drift_correction`).

Cost. The atlas is rasterised once per frame; later passes move the first pass's ``I*``
by the displacement found so far (one ``cv2.remap``) instead of rasterising again. Image
work is cropped to the skin's bounding box. Pixel terms are summed per triangle
(``bincount``) and scattered into a sparse pattern fixed by the mesh and built once; the
system is solved by Jacobi-preconditioned conjugate gradients, which needs a few tens
of sparse products where a direct factorisation of a 100k-unknown system takes seconds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp

from .drift_correction import Synthesized, masked_normalize

#: Random probes for the trace estimate of the significance test.
_PROBES = 8
#: Relative residual at which the conjugate-gradient solves stop.
_CG_TOL = 1e-3
_CG_MAXITER = 500


@dataclass(frozen=True)
class MeshRegistration:
    """Settings of the mesh registration.

    smoothness: α relative to the mean data weight per vertex (dimensionless, >= 0).
    passes: at most this many Gauss-Newton passes per frame (the first rasterises, the others
        remap); each pass is kept only if it passes the significance test, and the first that
        does not ends the frame, so noisy plates stop early and fast slides keep converging.
    normalize_sigma: σ in pixels of the local normalisation window.
    significance: a pass is applied only if its cost reduction exceeds what fitting pure
        noise would give by this many standard deviations (0: always apply, every pass).
    """

    smoothness: float = 20.0
    significance: float = 3.0
    passes: int = 10
    normalize_sigma: float = 8.0


def edge_laplacian(triangles: np.ndarray, n: int) -> sp.csr_matrix:
    """Unweighted graph Laplacian ``(n, n)`` of the triangle mesh's edges."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.ones(len(e))
    adj = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return (sp.diags(deg) - adj).tocsr()


class MeshRegistrar:
    """The registration's sparse pattern for one skin mesh, built once and reused every frame.

    Unknowns are two per vertex (``2n``); every pair of vertices sharing a triangle gets a
    2×2 block. ``slot`` maps each triangle's ``(a, b, p, q)`` entry to its place in the
    CSR data array, so a frame's matrix is one ``bincount``.
    """

    def __init__(self, triangles: np.ndarray, n: int) -> None:
        self.triangles = np.asarray(triangles, np.int64)
        self.n = n
        t = self.triangles
        a_idx, b_idx = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        vi = t[:, a_idx.ravel()]  # (F, 9)
        vj = t[:, b_idx.ravel()]
        p, q = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
        rows = (2 * vi[:, :, None] + p.ravel()[None, None, :]).ravel()  # (F*9*4,)
        cols = (2 * vj[:, :, None] + q.ravel()[None, None, :]).ravel()
        diag = np.arange(2 * n)
        key = np.concatenate([rows, diag]) * (2 * n) + np.concatenate([cols, diag])
        ukey, inverse = np.unique(key, return_inverse=True)
        self.slot = inverse[: rows.size]
        self.diag_slot = inverse[rows.size:]
        r, c = np.divmod(ukey, 2 * n)
        self.pattern = sp.csr_matrix((np.zeros(len(ukey)), (r, c)), shape=(2 * n, 2 * n))
        self.pattern.sort_indices()
        # CSR order equals sorted-key order, so slots index .data directly
        lap = sp.kron(edge_laplacian(t, n), sp.eye(2), format="coo")
        lkey = lap.row.astype(np.int64) * (2 * n) + lap.col
        self.lap_data = np.zeros(len(ukey))
        np.add.at(self.lap_data, np.searchsorted(ukey, lkey), lap.data)

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        m = self.pattern.copy()
        m.data = data
        return m

    # ------------------------------------------------------------------ frame
    def register(
        self, synthesize: Callable[[np.ndarray], Synthesized], plate: np.ndarray, uv: np.ndarray,
        active: np.ndarray, settings: MeshRegistration, tangent_jacobian: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Refine vertex positions ``uv (N, 2)`` so the warped atlas matches ``plate``.

        ``synthesize(uv)`` warps the atlas to positions ``uv`` (called once); ``active (N,)``
        marks the vertices allowed to move. ``tangent_jacobian (N, 2, 2)``, when given,
        maps each vertex's slide in its body tangent plane (scene units) to pixels; the
        unknowns and the smoothness then live on the body surface, so a vertex seen at a
        grazing angle, whose image motion says little about its slide, is held by its
        neighbours instead of being flung along the surface. Returns ``(uv (N, 2),
        has_data (N,) bool)``, the second marking vertices with image data under them.
        """
        n = self.n
        uv0 = np.asarray(uv, np.float64)
        uv = uv0.copy()
        has_data = np.zeros(n, bool)
        synth = synthesize(uv0)
        mask_full = synth.raster.covered
        if not mask_full.any():
            return uv, has_data
        pad = int(3 * settings.normalize_sigma) + 4
        rows, cols = np.nonzero(mask_full)
        r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, mask_full.shape[0])
        c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, mask_full.shape[1])
        mask = mask_full[r0:r1, c0:c1]
        tri_img = synth.raster.triangle[r0:r1, c0:c1]
        bary_img = synth.raster.barycentric[r0:r1, c0:c1]
        image0 = synth.image[r0:r1, c0:c1]
        mov = masked_normalize(plate[r0:r1, c0:c1], mask, settings.normalize_sigma)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        pix = np.flatnonzero(inner.ravel())
        tri = tri_img.ravel()[pix]
        verts = self.triangles[tri]
        keep = np.all(active[verts], axis=1)
        pix, tri, verts = pix[keep], tri[keep], verts[keep]
        if pix.size == 0:
            return uv, has_data
        beta = bary_img.reshape(-1, 3)[pix].astype(np.float64)
        h, w = mask.shape
        jac = tangent_jacobian if tangent_jacobian is not None else np.broadcast_to(np.eye(2), (n, 2, 2))
        grid_x, grid_y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        traces = None  # tr((H+R)⁻¹H) and tr(((H+R)⁻¹H)²), estimated on the first pass
        for k in range(settings.passes):
            if k == 0:
                image = image0
            else:  # I* at the new positions: the first pass's I*, moved by the displacement so far
                d = uv - uv0
                disp = np.zeros((h * w, 2), np.float32)
                flat_tri = tri_img.ravel()
                cov = np.flatnonzero(flat_tri >= 0)
                disp[cov] = np.einsum("mk,mkc->mc", bary_img.reshape(-1, 3)[cov],
                                      d[self.triangles[flat_tri[cov]]]).astype(np.float32)
                disp = disp.reshape(h, w, 2)
                image = cv2.remap(image0, grid_x - disp[..., 0], grid_y - disp[..., 1], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)
            ref = masked_normalize(image, mask, settings.normalize_sigma)
            gx = cv2.Sobel(ref, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
            gy = cv2.Sobel(ref, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
            r = (ref.ravel()[pix] - mov.ravel()[pix]).astype(np.float64)
            test = settings.significance > 0  # every pass: stop once what is left is noise
            slide, data_w, gain, traces = self._solve(tri, verts, beta, gx, gy, r, jac, settings,
                                                      test and traces is None, traces)
            has_data |= data_w > 0
            if test:
                sigma2 = float(np.mean(r**2))
                noise_mean, noise_std = sigma2 * traces[0], sigma2 * np.sqrt(2.0 * max(traces[1], 0.0))
                if gain <= noise_mean + settings.significance * noise_std:
                    return uv, has_data  # what is left to fit is noise
            delta = np.einsum("nij,nj->ni", jac, slide)
            move = active & np.all(np.isfinite(delta), axis=1)
            uv[move] += delta[move]
        return uv, has_data

    def _solve(self, tri, verts, beta, gx, gy, r, jac, settings, estimate_traces, traces):
        """Normal equations, summed per triangle and scattered into the fixed pattern.

        Returns ``(slide (n, 2), data weight per vertex (n,), gain, traces)``: ``gain =
        bᵀ(H + R)⁻¹b`` is the drop in the linearised cost; fitting residuals that are pure
        noise of variance σ² gains ``σ² tr((H + R)⁻¹H)`` on average, with a standard
        deviation ``σ² sqrt(2 tr(((H + R)⁻¹H)²))``. With ``estimate_traces`` the two traces
        are estimated (Hutchinson probes, solved in the same block as the correction);
        otherwise ``traces`` from the frame's first pass are returned unchanged: later passes
        see nearly the same pixels and gradients, so ``H + R`` barely changes.
        """
        n, f = self.n, len(self.triangles)
        gg = (gx * gx, gx * gy, gy * gy)
        s = np.zeros((f, 3, 3, 2, 2))
        for a in range(3):
            for b in range(a, 3):
                w_ab = beta[:, a] * beta[:, b]
                xx, xy, yy = (np.bincount(tri, weights=w_ab * g, minlength=f) for g in gg)
                blk = np.stack([np.stack([xx, xy], -1), np.stack([xy, yy], -1)], -2)
                s[:, a, b] = blk
                if b != a:
                    s[:, b, a] = blk
        rg = np.zeros((f, 3, 2))
        for a in range(3):
            rg[:, a, 0] = np.bincount(tri, weights=beta[:, a] * gx * r, minlength=f)
            rg[:, a, 1] = np.bincount(tri, weights=beta[:, a] * gy * r, minlength=f)
        jt = jac[self.triangles]  # (F, 3, 2, 2): pixels per unknown
        jt_t = np.swapaxes(jt, -1, -2)
        blocks = jt_t[:, :, None] @ s @ jt[:, None, :]  # Jᵀ S J, (F, 3, 3, 2, 2)
        data = np.bincount(self.slot, weights=blocks.reshape(-1), minlength=len(self.lap_data))
        rhs_t = (jt_t @ rg[..., None])[..., 0]
        rhs = np.zeros(2 * n)
        np.add.at(rhs, (2 * self.triangles[:, :, None] + np.arange(2)).reshape(-1), rhs_t.reshape(-1))
        diag = data[self.diag_slot]
        data_w = diag[0::2] + diag[1::2]
        scale = float(np.mean(data_w[data_w > 0])) if np.any(data_w > 0) else 1.0
        full = data + self.lap_data * (settings.smoothness * scale)
        full[self.diag_slot] += 1e-3 * scale
        h = self.matrix(data)
        a_mat = self.matrix(full)
        inv_diag = 1.0 / a_mat.diagonal()
        columns = [rhs]
        if estimate_traces:  # the noise statistic's probes ride along in the same solve
            z = np.random.default_rng(0).choice([-1.0, 1.0], size=(2 * n, _PROBES))
            columns.append(h @ z)
        sol = block_pcg(a_mat, np.column_stack(columns), inv_diag, _CG_TOL, _CG_MAXITER)
        delta = sol[:, 0]
        gain = float(rhs @ delta)
        if estimate_traces:
            hz = sol[:, 1:]
            traces = (float(np.mean(np.sum(z * hz, axis=0))), float(np.mean(np.sum(hz * hz, axis=0))))
        return delta.reshape(n, 2), data_w, gain, traces


def block_pcg(
    a: sp.csr_matrix, b: np.ndarray, inv_diag: np.ndarray, tol: float, maxiter: int
) -> np.ndarray:
    """Jacobi-preconditioned conjugate gradients on every column of ``b (m, k)`` at once.

    The columns are independent systems with one matrix; iterating them together turns
    ``k`` sparse matrix-vector products per step into one sparse matrix-matrix product,
    which is nearly as cheap as one. Each column stops when its residual falls below
    ``tol`` times its right-hand side's norm.
    """
    x = np.zeros_like(b)
    r = b.copy()
    z = r * inv_diag[:, None]
    p = z.copy()
    rz = np.sum(r * z, axis=0)
    stop = tol * np.linalg.norm(b, axis=0)
    for _ in range(maxiter):
        live = np.linalg.norm(r, axis=0) > stop
        if not live.any():
            break
        ap = a @ p
        pap = np.sum(p * ap, axis=0)
        alpha = np.where(live & (pap > 0), rz / np.where(pap > 0, pap, 1.0), 0.0)
        x += alpha * p
        r -= alpha * ap
        z = r * inv_diag[:, None]
        rz_new = np.sum(r * z, axis=0)
        beta = np.where(live, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
        p = z + beta * p
        rz = rz_new
    return x
