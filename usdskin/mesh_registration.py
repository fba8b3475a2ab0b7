"""Direct registration of the warped atlas to the plate, on the skin mesh itself.

Generic optical flow treats ``I*_t`` and the plate as two unrelated images and estimates
every pixel's motion from a small neighbourhood of both; on noisy plates (rendered or
shot at high ISO) that noise goes straight into the track. The atlas is noise-free and
the unknowns are only the skin vertices' 2D displacements, so the corrective step can
instead be solved as one least-squares problem over all covered pixels (inverse
compositional Lucas-Kanade with the mesh as the motion model):

    min_δ  Σ_x ( ∇I*(x) · Σ_k β_k(x) δ_k(x) - (I*(x) - I(x)) )²  +  α Σ_(i,j)∈edges |δ_i - δ_j|²

where pixel ``x`` lies in triangle ``(k0, k1, k2)`` with barycentrics ``β``. Both images
are locally normalised first (the atlas is albedo, the plate is lit) and blurred on a
coarse-to-fine schedule so the linearisation holds for displacements of a few pixels.
``δ`` is the corrective flow ``w_c`` at the vertices, in the same direction as the
flow from ``I*_t`` to ``I_t`` (see :mod:`usdskin.drift_correction`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .drift_correction import Synthesized, masked_normalize

#: Random probes for the trace estimate of the significance test.
_PROBES = 8


@dataclass(frozen=True)
class MeshRegistration:
    """Settings of the mesh registration.

    smoothness: α relative to the mean data weight per vertex (dimensionless, >= 0).
    blur: Gaussian σ in pixels of each pass, coarse to fine (one pass per entry).
    normalize_sigma: σ in pixels of the local normalisation window.
    significance: a frame's first pass is applied only if its cost reduction exceeds what
        fitting pure noise would give by this many standard deviations (0: always apply).
    """

    smoothness: float = 0.5
    significance: float = 3.0
    blur: tuple[float, ...] = (0.0, 0.0, 0.0)
    normalize_sigma: float = 8.0


def edge_laplacian(triangles: np.ndarray, n: int) -> sp.csr_matrix:
    """Unweighted graph Laplacian ``(n, n)`` of the triangle mesh's edges."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.ones(len(e))
    adj = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return (sp.diags(deg) - adj).tocsr()


def register(
    synthesize: Callable[[np.ndarray], Synthesized],
    plate: np.ndarray,
    uv: np.ndarray,
    triangles: np.ndarray,
    active: np.ndarray,
    settings: MeshRegistration,
    laplacian: sp.csr_matrix | None = None,
    tangent_jacobian: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine vertex positions ``uv (N, 2)`` so the warped atlas matches ``plate``.

    ``synthesize(uv)`` warps the atlas to positions ``uv``; ``active (N,)`` marks the
    vertices allowed to move. ``tangent_jacobian (N, 2, 2)``, when given, maps each
    vertex's slide in its body tangent plane (scene units) to pixels; the unknowns and
    the smoothness then live on the body surface, so a vertex seen at a grazing angle,
    whose image motion says little about its slide, is held by its neighbours instead
    of being flung along the surface. Returns ``(uv (N, 2), constrained (N,) bool)``,
    the second marking vertices that had image data under them.
    """
    n = len(uv)
    uv = np.asarray(uv, np.float64).copy()
    lap = laplacian if laplacian is not None else edge_laplacian(triangles, n)
    has_data = np.zeros(n, bool)
    for k, sigma in enumerate(settings.blur):
        synth = synthesize(uv)
        mask = synth.raster.covered
        ref = masked_normalize(synth.image, mask, settings.normalize_sigma)
        mov = masked_normalize(plate, mask, settings.normalize_sigma)
        if sigma > 0:
            ref = cv2.GaussianBlur(ref, (0, 0), sigma)
            mov = cv2.GaussianBlur(mov, (0, 0), sigma)
        margin = int(np.ceil(2 * sigma)) + 2
        inner = cv2.erode(mask.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)).astype(bool)
        gx = cv2.Sobel(ref, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
        gy = cv2.Sobel(ref, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
        tri_img = synth.raster.triangle
        pix = np.flatnonzero(inner.ravel())
        tri = tri_img.ravel()[pix]
        verts = triangles[tri]  # (M, 3)
        keep = np.all(active[verts], axis=1)
        pix, verts = pix[keep], verts[keep]
        if pix.size == 0:
            break
        beta = synth.raster.barycentric.reshape(-1, 3)[pix].astype(np.float64)
        g = np.stack([gx.ravel()[pix], gy.ravel()[pix]], axis=1).astype(np.float64)
        r = (ref.ravel()[pix] - mov.ravel()[pix]).astype(np.float64)
        jac = tangent_jacobian if tangent_jacobian is not None else np.broadcast_to(np.eye(2), (n, 2, 2))
        slide, data_w, gain, noise_gain = _solve(
            verts,
            beta,
            g,
            r,
            lap,
            n,
            settings.smoothness,
            jac,
            significance=k == 0 and settings.significance > 0,
        )
        if k == 0 and settings.significance > 0:
            mean, std = noise_gain
            if gain <= mean + settings.significance * std:
                return uv, has_data | (data_w > 0)  # no slide measurable above the noise
        delta = np.einsum("nij,nj->ni", jac, slide)
        has_data |= data_w > 0
        move = active & np.all(np.isfinite(delta), axis=1)
        uv[move] += delta[move]
    return uv, has_data


def _solve(verts, beta, g, r, lap, n, smoothness, jac, significance=False):
    """Normal equations of the linearised problem, as a sparse ``2n × 2n`` system.

    Each pixel's image gradient is pulled back through its three vertices' Jacobians,
    so the unknowns are whatever ``jac`` maps to pixels (identity: pixels).

    Returns ``(slide (n, 2), data weight per vertex (n,), gain, (noise mean, noise std))``:
    ``gain = bᵀ(H + R)⁻¹b`` is the drop in the linearised cost; fitting residuals that are
    pure noise of variance σ² gains ``σ² tr((H + R)⁻¹H)`` on average, with a standard
    deviation of ``σ² sqrt(2 tr(((H + R)⁻¹H)²))`` — the trace is estimated with a few
    Rademacher probes (Hutchinson) through the one factorisation.
    """
    rows, cols, vals = [], [], []
    rhs = np.zeros(2 * n)
    gv = [np.einsum("mpq,mp->mq", jac[verts[:, a]], g) for a in range(3)]
    for a in range(3):
        for p in range(2):
            np.add.at(rhs, 2 * verts[:, a] + p, beta[:, a] * gv[a][:, p] * r)
            for b in range(3):
                for q in range(2):
                    rows.append(2 * verts[:, a] + p)
                    cols.append(2 * verts[:, b] + q)
                    vals.append(beta[:, a] * beta[:, b] * gv[a][:, p] * gv[b][:, q])
    h = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * n, 2 * n)
    ).tocsr()
    diag = h.diagonal()
    data_w = diag[0::2] + diag[1::2]
    scale = float(np.mean(data_w[data_w > 0])) if np.any(data_w > 0) else 1.0
    reg = sp.kron(lap, sp.eye(2), format="csr") * (smoothness * scale)
    damp = sp.eye(2 * n, format="csr") * (1e-3 * scale)
    lu = splu((h + reg + damp).tocsc())
    delta = lu.solve(rhs)
    gain = float(rhs @ delta)
    noise = (0.0, 0.0)
    if significance:
        sigma2 = float(np.mean(r**2))
        probes = np.random.default_rng(0).choice([-1.0, 1.0], size=(2 * n, _PROBES))
        hz = lu.solve(h @ probes)  # (H + R)⁻¹ H z
        tr1 = float(np.mean(np.sum(probes * hz, axis=0)))
        tr2 = float(np.mean(np.sum(hz * hz, axis=0)))  # ≈ tr(((H + R)⁻¹H)ᵀ (H + R)⁻¹H)
        noise = (sigma2 * tr1, sigma2 * np.sqrt(2.0 * max(tr2, 0.0)))
    return delta.reshape(n, 2), data_w, gain, noise
