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
to ``I_t`` (see :mod:`usdskin.tracking.drift_correction`).

Cost. The atlas is rasterised once per call; image work is cropped to the skin's
bounding box. On a dense skin (the usual case) the unknowns live on an atlas lattice
(:mod:`usdskin.registration.control_grid`): the normal equations are summed per cell in one compiled
loop and factorised directly once per call, and every later pass is inverse
compositional: one compiled read of the plate where the slide so far puts each pixel of
``I*`` and one back-substitution. The last pass also gives the :class:`Fit` the frame
guard scores the frame by. On a coarse mesh (one unknown per vertex) the pixel terms are
summed per triangle (``bincount``) into a sparse pattern fixed by the mesh, later passes
move the first pass's ``I*`` by the displacement so far (one ``cv2.remap``), and the
system is solved by Jacobi-preconditioned conjugate gradients.

Outliers. Something in front of the skin that the shot does not name (a prop, hair, the
other hand) is no skin texture, and as plain least squares it drags the slide around it.
Once the plain passes have converged, :func:`outlier_weight` finds the pixels where
``I*`` and the plate do not agree as the rest of the skin does; when there are any, the
frame is solved again with those pixels left out (docs/occlusion.md). A frame without
them is solved exactly as plain least squares.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import cv2
import numba
import numpy as np
import scipy.sparse as sp

from usdskin.geometry.raster import mix_corners, mix_vertices
from usdskin.registration.control_grid import BlockPattern, ControlGrid
from usdskin.tracking.drift_correction import Synthesized, correlation, mask_weight, masked_normalize

#: The atlas lattice has at least this many cells across the skin's extent on the plate.
MIN_CELLS_ACROSS = 20
#: Random probes for the trace estimate of the significance test.
_PROBES = 8
#: Relative residual at which the conjugate-gradient solves stop.
_CG_TOL = 1e-3
_CG_MAXITER = 500
#: Per-vertex unknowns use the pixels 2 px or more inside the skin's mask.
_ERODE = np.ones((5, 5), np.uint8)
#: Robust reweighting (:func:`outlier_weight`): σ in pixels of the window the agreement of
#: ``I*`` and the plate is pooled over; Tukey's constant on its robust z-score; the share
#: of the frame's median agreement below which a pixel can be an outlier; the share of
#: the registered pixels that must be outliers for the frame to be reweighted; how many
#: reweighted solves follow the plain one at most.
POOL_SIGMA = 3.0
TUKEY_C = 4.685
AGREEMENT_FLOOR = 0.3
OUTLIER_SHARE = 0.01
REWEIGHTS = 2


@dataclass(frozen=True)
class MeshRegistration:
    """Settings of the mesh registration.

    smoothness: α relative to the mean data weight per vertex (dimensionless, >= 0).
    passes: at most this many Gauss-Newton passes per frame (the first rasterises, the others
        remap); each pass is kept only if it passes the significance test, and the first that
        does not ends the frame, so noisy plates stop early and fast slides keep converging.
    normalize_sigma: σ in pixels of the local normalisation window. The plate is lit and the
        atlas is not: the smaller the window, the more of the shading's gradient across the
        skin it removes, but the narrower the registration's reach, as it flattens the texture's
        coarser features too. 5 px: 4 px is a little better on the
        1K and smaller shots, but at 2K with a few pixels of slide a frame its reach falls short
        (docs/accuracy.md, "The local normalisation window").
    significance: a pass is applied only if its cost reduction exceeds what fitting pure
        noise would give by this many standard deviations (0: always apply, every pass).
    grid_px: node spacing in plate pixels of the atlas lattice (:mod:`usdskin.registration.control_grid`)
        that carries the unknowns when the mesh is denser than that; 0: one per vertex.
    border: on the lattice, the pixels along the skin's outline take part too (per-vertex
        unknowns never use them). The tracker turns it off at a reduced flow resolution, where
        an outline pixel mixes several plate pixels of skin and background.
    """

    smoothness: float = 15.0
    significance: float = 1.0
    passes: int = 10
    normalize_sigma: float = 5.0
    grid_px: float = 0.0
    border: bool = True


@dataclass(frozen=True)
class Fit:
    """How well the atlas matches the plate where the registration left it, measured on
    the registration's own images (no warp of its own).

    agreement: correlation in ``[-1, 1]`` of the locally normalised ``I*`` and plate over the
        registered pixels (:func:`usdskin.tracking.drift_correction.correlation`), the plate taken
        where the final displacement puts each pixel of ``I*``.
    texture_mean, plate_mean: mean display-encoded level of ``I*`` and of the plate there.
    pixels: how many pixels took part.
    """

    agreement: float
    texture_mean: float
    plate_mean: float
    pixels: int


class MeshRegistrar:
    """The registration's unknowns and sparse pattern for one skin mesh, built once.

    Per vertex (``2n`` unknowns, every pair of vertices sharing a triangle coupled) or,
    when the mesh is denser than ``grid_px`` plate pixels per vertex and the atlas
    positions ``corner_texel (F, 3, 2)`` are given, on a :class:`ControlGrid` over the
    atlas (the choice is made on the first frame and kept for the shot, so every frame
    is solved alike).
    """

    def __init__(self, triangles: np.ndarray, n: int, corner_texel: np.ndarray | None = None) -> None:
        self.triangles = np.asarray(triangles, np.int64)
        self.n = n
        self.corner_texel = corner_texel
        self.grid: ControlGrid | None = None
        self._grid_decided = False
        #: the :class:`Fit` of the last :meth:`register` call (``None``: nothing was registered)
        self.last_fit: Fit | None = None

    @cached_property
    def vertex_system(self) -> BlockPattern:
        """The per-vertex unknowns' sparse pattern, built on first use: a dense skin is solved
        on its lattice and never needs it (on a 29k-vertex skin it took 0.4 s of every
        task's start-up)."""
        t = self.triangles
        return BlockPattern(t, self.n, np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]))

    def control_grid(self, uv: np.ndarray, grid_px: float) -> ControlGrid | None:
        """The lattice to solve on, or ``None`` for per-vertex unknowns (decided once)."""
        if self._grid_decided:
            return self.grid
        self._grid_decided = True
        if grid_px <= 0 or self.corner_texel is None:
            return None
        px = np.asarray(uv, np.float64)
        finite = np.all(np.isfinite(px), axis=1)
        if not finite.any():
            return None
        # never coarser than MIN_CELLS_ACROSS cells over the skin's longer side on the plate
        grid_px = min(grid_px, float(np.ptp(px[finite], axis=0).max()) / MIN_CELLS_ACROSS)
        corners = px[self.triangles]
        edge_px = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)
        ok = np.all(np.isfinite(edge_px), axis=1)
        edge = float(np.median(edge_px[ok])) if ok.any() else 0.0
        if edge <= 0 or edge >= grid_px:
            return None  # the mesh is no finer than the lattice would be
        texel = np.asarray(self.corner_texel, np.float64)
        edge_tx = np.linalg.norm(texel - np.roll(texel, 1, axis=1), axis=2)
        good = ok[:, None] & (edge_px > 1e-6)
        texels_per_px = float(np.median(edge_tx[good] / edge_px[good]))
        self.grid = ControlGrid(texel, self.triangles, self.n, grid_px * texels_per_px)
        return self.grid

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
        self.last_fit = None
        synth = synthesize(uv0)
        covered = synth.raster.window_triangle >= 0
        if not covered.any():
            return uv, has_data
        # the covered pixels' bounding box, widened by the normalisation's reach
        pad = int(3 * settings.normalize_sigma) + 4
        (wr, wc), (height, width) = synth.raster.origin, synth.raster.shape
        rows, cols = np.flatnonzero(covered.any(axis=1)), np.flatnonzero(covered.any(axis=0))
        r0, r1 = max(wr + rows[0] - pad, 0), min(wr + rows[-1] + pad + 1, height)
        c0, c1 = max(wc + cols[0] - pad, 0), min(wc + cols[-1] + pad + 1, width)
        image0, tri_img, bary_img = synth.crop(r0, r1, c0, c1)
        mask = tri_img >= 0
        plate_crop = plate[r0:r1, c0:c1]
        weight_img = mask_weight(mask, settings.normalize_sigma)  # both images are normalised over the mask
        mov = masked_normalize(plate_crop, mask, settings.normalize_sigma, weight_img)
        grid = self.control_grid(uv0, settings.grid_px)
        # On the lattice every covered pixel takes part, the skin's border too: the border band
        # is all the plate shows of skin turning away from the camera, and the lattice's cells
        # pool it with the pixels inside (docs/accuracy.md, "The skin's border"). Per-vertex
        # unknowns keep the mask eroded by 2 px: a border vertex can have nothing but border
        # pixels, whose gradients straddle the mask's edge, and without the erosion such
        # vertices run away (public_forearm 0.34 -> 3.6 px). So does a reduced resolution
        # (settings.border off), where the border costs more than it gives (2K at half size
        # 0.78 -> 0.86 px).
        use_border = grid is not None and settings.border
        inner = mask if use_border else cv2.erode(mask.astype(np.uint8), _ERODE).astype(bool)
        pix = np.flatnonzero(inner.ravel())
        tri = tri_img.ravel()[pix]
        t = self.triangles
        keep = (active[t[:, 0]] & active[t[:, 1]] & active[t[:, 2]])[tri]
        pix, tri = pix[keep], tri[keep]
        if pix.size == 0:
            return uv, has_data
        beta = bary_img.reshape(-1, 3)[pix].astype(np.float64)
        levels = (float(np.mean(image0.ravel()[pix])), float(np.mean(plate_crop.ravel()[pix])))
        jac = tangent_jacobian if tangent_jacobian is not None else np.broadcast_to(np.eye(2), (n, 2, 2))
        if grid is not None:
            ref0 = masked_normalize(image0, mask, settings.normalize_sigma, weight_img)
            return self._register_on_lattice(grid, ref0, mask, mov, pix, tri, beta, jac, uv0, active,
                                             settings, levels)
        weight = None
        for _ in range(1 + REWEIGHTS):  # plain least squares, then reweighted while outliers remain
            uv, has_data, template, r, fit = self._vertex_passes(
                image0, tri_img, bary_img, mask, weight_img, mov, pix, tri, beta, jac, uv0, active, settings,
                levels, weight)
            weight = outlier_weight(template, r, pix, mask.shape)
            if weight is None:
                break
        self.last_fit = fit
        return uv, has_data

    def _vertex_passes(self, image0, tri_img, bary_img, mask, norm_weight, mov, pix, tri, beta, jac, uv0,
                       active, settings, levels, weight):
        """:meth:`register`'s Gauss-Newton passes with per-vertex unknowns from ``uv0``, each
        pixel's squared residual weighted by ``weight (M,)`` (``None``: all 1). Returns
        ``(uv, has_data, I* (M,) and residual (M,) at the last pass's start, its Fit)``."""
        n = self.n
        uv = uv0.copy()
        has_data = np.zeros(n, bool)
        h, w = mask.shape
        root = None if weight is None else np.sqrt(weight)
        verts = self.triangles[tri]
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
            ref = masked_normalize(image, mask, settings.normalize_sigma, norm_weight)
            gx = cv2.Sobel(ref, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
            gy = cv2.Sobel(ref, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
            r = (ref.ravel()[pix] - mov.ravel()[pix]).astype(np.float64)
            test = settings.significance > 0  # every pass: stop once what is left is noise
            if root is None:
                slide, data_w, gain, traces = self._solve(tri, verts, beta, gx, gy, r, jac, settings,
                                                          test and traces is None, traces)
            else:  # Σ w (g·s - r)²: the rows scaled by √w
                slide, data_w, gain, traces = self._solve(tri, verts, beta, gx * root, gy * root, r * root,
                                                          jac, settings, test and traces is None, traces)
            has_data |= data_w > 0
            if test:
                sigma2 = float(np.mean(r**2) if weight is None else np.sum(weight * r**2) / np.sum(weight))
                noise_mean, noise_std = sigma2 * traces[0], sigma2 * np.sqrt(2.0 * max(traces[1], 0.0))
                if gain <= noise_mean + settings.significance * noise_std:
                    template = ref.ravel()[pix]  # what is left to fit is noise
                    return uv, has_data, template, r, _fit(template, r, levels)
            add_slide(uv, jac, slide, active)
        template = ref.ravel()[pix]
        return uv, has_data, template, r, _fit(template, r, levels)  # as of the last pass's start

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
        system = self.vertex_system
        data = np.bincount(system.slot, weights=blocks.reshape(-1), minlength=len(system.laplacian))
        rhs_t = (jt_t @ rg[..., None])[..., 0]
        rhs = np.zeros(2 * n)
        np.add.at(rhs, (2 * self.triangles[:, :, None] + np.arange(2)).reshape(-1), rhs_t.reshape(-1))
        diag = data[system.diag_slot]
        data_w = diag[0::2] + diag[1::2]
        scale = float(np.mean(data_w[data_w > 0])) if np.any(data_w > 0) else 1.0
        full = data + system.laplacian * (settings.smoothness * scale)
        full[system.diag_slot] += 1e-3 * scale
        h = system.matrix(data)
        a_mat = system.matrix(full)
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

    def _register_on_lattice(
        self, grid: ControlGrid, ref0: np.ndarray, mask: np.ndarray, mov: np.ndarray, pix: np.ndarray,
        tri: np.ndarray, beta: np.ndarray, jac: np.ndarray, uv0: np.ndarray, active: np.ndarray,
        settings: MeshRegistration, levels: tuple[float, float],
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`register`'s passes with the slide on the atlas lattice, inverse compositional.

        The residual of a pass is ``I*(x) - I(x + d(x))``: the plate is sampled where the
        slide so far ``d`` says each pixel of ``I*`` now is, so the linearisation is always
        about ``I*``'s own, fixed gradients (Baker & Matthews' inverse compositional
        Lucas-Kanade). ``H + R`` is therefore built and factorised once per frame, and a
        later pass costs one sample of the plate and one back-substitution.
        """
        n = self.n
        texel = mix_corners(tri, beta, self.corner_texel)
        samples, inside = grid.samples(texel)
        pix, tri, beta = pix[inside], tri[inside], beta[inside]
        has_data = np.zeros(n, bool)
        if pix.size == 0:
            return uv0.copy(), has_data
        pixel_jac = mix_vertices(tri, beta, self.triangles, jac)  # (M, 2, 2): pixels per unit of slide
        gx = cv2.Sobel(ref0, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
        gy = cv2.Sobel(ref0, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
        grad = np.stack([pixel_jac[:, 0, 0] * gx + pixel_jac[:, 1, 0] * gy,
                         pixel_jac[:, 0, 1] * gx + pixel_jac[:, 1, 1] * gy], axis=1)
        template = ref0.ravel()[pix].astype(np.float64)
        r0 = template - mov.ravel()[pix].astype(np.float64)
        rows, cols = np.divmod(pix, mask.shape[1])
        centres = np.stack([cols + 0.5, rows + 0.5], axis=1)
        weight = None
        for _ in range(1 + REWEIGHTS):  # plain least squares, then reweighted while outliers remain
            total, r, node_weight = self._lattice_passes(grid, samples, pixel_jac, centres, mov, template,
                                                         grad, r0, settings, weight)
            weight = outlier_weight(template, r, pix, mask.shape)
            if weight is None:
                break
        has_data = grid.to_vertices @ node_weight > 0
        self.last_fit = _fit(template, r, levels)
        uv = uv0.copy()
        add_slide(uv, jac, grid.to_vertices @ total, active)
        return uv, has_data

    @staticmethod
    def _lattice_passes(
        grid: ControlGrid, samples, pixel_jac: np.ndarray, centres: np.ndarray, mov: np.ndarray,
        template: np.ndarray, grad: np.ndarray, r0: np.ndarray, settings: MeshRegistration,
        weight: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The inverse compositional passes from no slide, each pixel's squared residual
        weighted by ``weight (M,)`` (``None``: all 1). Returns ``(node slide (K, 2), residual
        at it (M,), data weight per node (K,))``."""
        root = None if weight is None else np.sqrt(weight)
        if root is None:
            data, rhs = grid.normal_equations(samples, grad, r0)
        else:  # Σ w (g·s - r)²: the rows scaled by √w
            data, rhs = grid.normal_equations(samples, grad * root[:, None], r0 * root)
        wgrad = grad if weight is None else grad * weight[:, None]  # b = Σ w g r in the later passes
        system = grid.factorize(data, settings.smoothness)
        test = settings.significance > 0
        if test:  # the noise statistic's traces, from random probes through the one factorisation
            z = np.random.default_rng(0).choice([-1.0, 1.0], size=(2 * grid.nodes, _PROBES))
            hz = system.solve(system.data_matrix @ z)
            traces = (float(np.mean(np.sum(z * hz, axis=0))), float(np.mean(np.sum(hz * hz, axis=0))))
        total = np.zeros((grid.nodes, 2))
        r = r0
        for k in range(settings.passes):
            if k > 0:  # the plate where the slide so far has moved each pixel of I*
                r, rhs = grid.chord_residual(samples, total, pixel_jac, centres, mov, template, wgrad)
            step = system.solve(rhs[:, None])[:, 0].reshape(-1, 2)
            gain = float(rhs @ step.ravel())
            if test:
                sigma2 = float(np.mean(r**2) if weight is None else np.sum(weight * r**2) / np.sum(weight))
                noise_mean, noise_std = sigma2 * traces[0], sigma2 * np.sqrt(2.0 * max(traces[1], 0.0))
                if gain <= noise_mean + settings.significance * noise_std:
                    break  # what is left to fit is noise
            total += step
        else:  # every pass was kept: the residual at the final slide, for the fit
            r, _ = grid.chord_residual(samples, total, pixel_jac, centres, mov, template, wgrad)
        return total, r, system.node_weight


def local_agreement(template: np.ndarray, residual: np.ndarray, pix: np.ndarray,
                    shape: tuple[int, int]) -> np.ndarray:
    """The correlation of ``I*`` and the plate around each registered pixel, ``(M,)`` in [-1, 1].

    ``template (M,)`` is the locally normalised ``I*`` and ``residual (M,)`` its difference
    from the plate at the registered pixels ``pix`` (flat indices into an image of
    ``shape``). Both are pooled over a Gaussian window of :data:`POOL_SIGMA`:
    ``2 Σ t p / (Σ t² + Σ p²)`` of their contrasts ``t``, ``p`` (values minus mid-grey), 1
    where the plate shows the texture ``I*`` shows, 0 where it shows something else.
    """
    t = template - 0.5
    p = t - residual
    out = []
    for values in (t * p, t * t, p * p):
        img = np.zeros(shape[0] * shape[1], np.float32)
        img[pix] = values
        out.append(cv2.GaussianBlur(img.reshape(shape), (0, 0), POOL_SIGMA).ravel()[pix].astype(np.float64))
    tp, tt, pp = out
    return 2.0 * tp / np.maximum(tt + pp, 1e-12)


def outlier_weight(template: np.ndarray, residual: np.ndarray, pix: np.ndarray,
                   shape: tuple[int, int]) -> np.ndarray | None:
    """Per-pixel weights that leave out what is not the skin, or ``None`` when nothing is.

    A thing in front of the skin that the shot does not name (a prop, hair, the other hand)
    shows on the plate where ``I*`` has skin texture, and no slide makes the two agree: as
    plain least squares its pixels drag the slide of the visible skin under and around
    them. The residual of a single pixel does not tell them apart (a textured pixel a
    fraction of a pixel off has as large a one), nor does the residual's size over a
    neighbourhood (it follows the texture's contrast and the plate's noise over the skin),
    but the agreement of the two images there does (:func:`local_agreement`, after the
    plain solve has converged): where the skin is seen it is that of the frame's skin as a
    whole, where something else is it is near 0. A pixel's shortfall from the frame's
    median agreement ``a_m`` is measured against ``d = max(c s, (1 - f) a_m)``, ``s`` the
    agreement's robust spread (1.4826 × its median absolute deviation), ``c`` =
    :data:`TUKEY_C`, ``f`` = :data:`AGREEMENT_FLOOR`: an outlier agrees far less than
    the skin around it both for the spread of the frame (noisy plates agree loosely
    everywhere) and in itself (a heavy-tailed but well-matched skin has a small spread).
    ``u = (a_m - a) / d`` takes Tukey's biweight ``(1 - u²)²`` (0 from ``u = 1``: the pixel
    is left out; 1 where the pixel agrees at least as well as the median).

    Where under :data:`OUTLIER_SHARE` of the pixels have ``u >= 1``, returns ``None``: the
    frame is solved as plain least squares, unchanged, so skin without occluders registers
    exactly as without this step.
    """
    agreement = local_agreement(template, residual, pix, shape)
    median = float(np.median(agreement))
    if not median > 0:
        return None
    spread = 1.4826 * float(np.median(np.abs(agreement - median)))
    reach = max(TUKEY_C * spread, (1.0 - AGREEMENT_FLOOR) * median)
    u2 = np.square(np.maximum(median - agreement, 0.0) / reach)
    if np.mean(u2 >= 1.0) < OUTLIER_SHARE:
        return None
    return np.square(np.maximum(1.0 - u2, 0.0))


def add_slide(uv: np.ndarray, jac: np.ndarray, slide: np.ndarray, active: np.ndarray) -> None:
    """``uv += jac · slide`` in place, at the ``active`` vertices whose step is finite.

    ``uv (N, 2)`` pixels, ``jac (N, 2, 2)`` pixels per unit of slide, ``slide (N, 2)``.
    One compiled pass: the ``einsum``, the finiteness test and the masked add took ~3 ms a
    call on a 48k-vertex skin."""
    _add_slide(uv, np.ascontiguousarray(jac, np.float64), np.ascontiguousarray(slide, np.float64),
               np.ascontiguousarray(active, bool))


@numba.njit(cache=True, nogil=True)
def _add_slide(uv, jac, slide, active):  # pragma: no cover - compiled
    for i in range(uv.shape[0]):
        if not active[i]:
            continue
        du = jac[i, 0, 0] * slide[i, 0] + jac[i, 0, 1] * slide[i, 1]
        dv = jac[i, 1, 0] * slide[i, 0] + jac[i, 1, 1] * slide[i, 1]
        if np.isfinite(du) and np.isfinite(dv):
            uv[i, 0] += du
            uv[i, 1] += dv


def _fit(template: np.ndarray, residual: np.ndarray, levels: tuple[float, float]) -> Fit:
    """:class:`Fit` of normalised ``I*`` values ``template (M,)`` against the plate's
    ``template - residual``; ``levels``: the raw means of ``I*`` and the plate."""
    return Fit(correlation(template, template - residual), levels[0], levels[1], int(template.size))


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
