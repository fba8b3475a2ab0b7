"""The eye-region scene: eyelid skin sliding over a fixed globe in a skull-like socket.

The body is one fixed height field ``z = h(x, y)`` over the chart ``(a, s) = (x, y)``
(cm, parent space: ``x`` to the right, ``y`` up, ``z`` towards the viewer): a gently
curved skull front with a brow ridge, a cheek, the side of the nose and an orbit socket,
and a spherical globe in the socket, joined by a smooth maximum (a 0.8 mm blend). The
body mesh is the regular grid of that chart, rounded to float32 like the tube's.

During a blink the upper-lid skin slides down over the globe (about 2 mm at the lid's
centre, less towards the corners, drifting a little towards the nose) and the lower-lid
skin slides up (under 1 mm). A fast blink (``lid_slide_mm``) slides the upper lid further,
over a window that spans the globe from cheek to brow (5.7 cm), so that all of the skin
moves down and the lower lid's own slide comes on top of it: 9.6 mm at the centre
compresses the skin at most 3-fold at the cheek and stretches it 1.7-fold at the brow.
The slide is two :class:`~.slide.SkinSlide` windows along ``y`` with a non-periodic first
coordinate, so it inverts in closed form like the tubes'. Numpy only; conventions are
:mod:`.scene_base`'s.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from usdskin.synthetic import eyelid_margins
from usdskin.synthetic.params import SceneParams
from usdskin.synthetic.scene_base import SceneBase, grid_skin, skin_grid_size
from usdskin.synthetic.slide import SkinSlide

_PRESET = dict(
    half_extent=(5.0, 3.4), n_cells=(200, 136), globe_radius=1.2, globe_depth=1.1,
    socket_depth=0.75, socket_size=(1.55, 1.05), brow=0.45, blend=0.08,
    skin_x=(-1.9, 1.9), skin_y=(-1.5, 1.8), cell=0.12,
    upper=dict(window=(-0.7, 2.1), stretch=-0.22, drift=0.03),
    upper_wide=(-2.4, 3.3),
    lower=dict(window=(-1.9, -0.75), stretch=0.25),
    blink=(0.1, 0.9), view_box=(3.0, 1.8),
    parent_translate=(2.0, 15.0, 1.0), parent_rotate_y_deg=-12.0,
    camera_azimuth_deg=10.0, camera_elevation_deg=6.0, fit=1.12,
    camera_orbit=(8.0, 3.0, 0.05), texels_per_cm=190.0,
)


class HeightfieldShape:
    """A height field over the rectangle ``|x| <= x_half``, ``|y| <= y_half`` (cm).

    Vertex ``i * (n_x + 1) + j`` sits at ``x_j = -x_half + 2 x_half j / n_x`` and
    ``y_i = -y_half + 2 y_half i / n_y``; ``height(x, y)`` gives ``z`` (cm). The mesh's
    vertices are ``(x, y, height(x, y))``. Cell ``(i, j)`` gives faces ``2 c`` (corners
    ``v00, v01, v11``, where the in-cell fractions satisfy ``fx >= fy``) and ``2 c + 1``
    (``v00, v11, v10``), ``c = i n_x + j``, counter-clockwise seen from +z.
    """

    def __init__(self, x_half: float, y_half: float, n_x: int, n_y: int,
                 height: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> None:
        self.x_half, self.y_half, self.n_x, self.n_y = x_half, y_half, n_x, n_y
        self.height = height

    def vertex_params(self) -> np.ndarray:
        """``(x, y)`` of every mesh vertex, ``(V, 2)``."""
        xs = -self.x_half + 2 * self.x_half * np.arange(self.n_x + 1) / self.n_x
        ys = -self.y_half + 2 * self.y_half * np.arange(self.n_y + 1) / self.n_y
        xx, yy = np.meshgrid(xs, ys)
        return np.stack([xx.ravel(), yy.ravel()], axis=1)

    def _cells(self) -> tuple[np.ndarray, ...]:
        n = self.n_x + 1
        i, j = np.meshgrid(np.arange(self.n_y), np.arange(self.n_x), indexing="ij")
        v00 = (i * n + j).ravel()
        return v00, v00 + 1, v00 + n, v00 + n + 1

    def faces(self) -> np.ndarray:
        """Triangles ``(F, 3)`` of vertex indices (see the class docstring)."""
        v00, v01, v10, v11 = self._cells()
        lower = np.stack([v00, v01, v11], axis=-1)
        upper = np.stack([v00, v11, v10], axis=-1)
        return np.stack([lower, upper], axis=1).reshape(-1, 3).astype(np.int32)

    def face_corner_params(self) -> np.ndarray:
        """``(x, y)`` at each face corner, ``(F, 3, 2)``."""
        return self.vertex_params()[self.faces()]

    def locate(self, a: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Face ``(N,)``, corner vertex indices ``(N, 3)`` and weights ``(N, 3)`` of ``(x, y)``.

        Points outside the rectangle are clamped onto its border.
        """
        fx = (np.clip(np.asarray(a, np.float64), -self.x_half, self.x_half) + self.x_half) / (
            2 * self.x_half) * self.n_x
        fy = (np.clip(np.asarray(s, np.float64), -self.y_half, self.y_half) + self.y_half) / (
            2 * self.y_half) * self.n_y
        j = np.minimum(np.floor(fx).astype(np.int64), self.n_x - 1)
        i = np.minimum(np.floor(fy).astype(np.int64), self.n_y - 1)
        u, v = fx - j, fy - i
        n = self.n_x + 1
        v00 = i * n + j
        v01, v10, v11 = v00 + 1, v00 + n, v00 + n + 1
        lower = u >= v
        corners = np.where(lower[:, None], np.stack([v00, v01, v11], -1),
                           np.stack([v00, v11, v10], -1))
        weights = np.where(lower[:, None], np.stack([1.0 - u, u - v, v], -1),
                           np.stack([1.0 - v, u, v - u], -1))
        return 2 * (i * self.n_x + j) + np.where(lower, 0, 1), corners, weights


class EyelidSlide:
    """The blink: the upper-lid window, then the lower-lid one (disjoint windows along ``y``)."""

    def __init__(self, upper: SkinSlide, lower: SkinSlide) -> None:
        self.upper, self.lower = upper, lower

    def forward(self, alpha: np.ndarray, sigma: np.ndarray,
                weight: float) -> tuple[np.ndarray, np.ndarray]:
        """Material ``(x, y)`` to chart ``(x, y)`` at ``weight``; shapes kept."""
        a, s = self.upper.forward(alpha, sigma, weight)
        return self.lower.forward(a, s, weight)

    def inverse(self, a: np.ndarray, s: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray]:
        """Chart ``(x, y)`` to material ``(x, y)`` at ``weight``; exact."""
        a1, s1 = self.lower.inverse(a, s, weight)
        return self.upper.inverse(a1, s1, weight)


def _window(lo_hi: tuple[float, float], stretch: float, drift: float = 0.0) -> SkinSlide:
    return SkinSlide(length=1.0, tip_twist=0.0, lag=0.0, swirl=drift, swirl_centre=0.6,
                     swirl_width=1.0, s_lo=lo_hi[0], s_hi=lo_hi[1], stretch=stretch, skew=1.0,
                     periodic=False)


def reverse_faces(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Face vertex ``indices`` with every face's order reversed (``counts`` per face)."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(indices.size) - np.repeat(starts, counts)
    ends = np.repeat(starts + counts - 1, counts)
    return indices[ends - pos].astype(indices.dtype)


class EyeScene(SceneBase):
    """The eye-region scene of :class:`SceneParams` (``scene="eye-region"``)."""

    chart_description = ("skin_chart.npy: chart coordinates (x [cm] to the right, y [cm] up, in "
                         "the parent's frame; the body is the height field z(x, y)) under each "
                         "skin vertex per frame")

    def __init__(self, params: SceneParams) -> None:
        self.params = params
        pre = self._pre = _PRESET
        rng = np.random.default_rng([params.seed, 13])

        def jit(x: float, rel: float = 0.08) -> float:
            return float(x) * (1.0 + rel * rng.uniform(-1.0, 1.0))

        self.globe_radius = jit(pre["globe_radius"], 0.04)
        self.globe_depth = jit(pre["globe_depth"], 0.03)
        self.socket_depth = jit(pre["socket_depth"])
        self.brow = jit(pre["brow"])
        n_x, n_y = params.body_resolution or pre["n_cells"]
        self.shape = HeightfieldShape(*pre["half_extent"], int(n_x), int(n_y), self.height)
        sc = params.slide_scale
        up, lo = pre["upper"], pre["lower"]
        window, stretch, drift = up["window"], jit(up["stretch"]) * sc, jit(up["drift"]) * sc
        if params.lid_slide_mm is not None:
            # the largest slide of a window is |stretch| span / 4 (at its centre, x = 0)
            window = pre["upper_wide"]
            stretch = -0.4 * params.lid_slide_mm / (window[1] - window[0]) * sc
        self.slide = EyelidSlide(_window(window, stretch, drift),
                                 _window(lo["window"], jit(lo["stretch"]) * sc))
        self.parent_translate = tuple(float(v) for v in pre["parent_translate"])
        self.parent_rotate_y_deg = float(pre["parent_rotate_y_deg"])
        ext = (pre["skin_x"][1] - pre["skin_x"][0], pre["skin_y"][1] - pre["skin_y"][0])
        na, ns, _ = skin_grid_size(ext[0] * ext[1], ext, pre["cell"], params.skin_vertices)
        self.skin_material, counts, indices = grid_skin(rng, na, ns, pre["skin_x"], pre["skin_y"])
        # grid_skin winds (alpha, sigma) = (x, y) cells clockwise seen from +z, the viewer's
        # side: reversed, the skin's front faces are counter-clockwise like the body's
        self.skin_face_counts, self.skin_face_indices = counts, reverse_faces(counts, indices)
        xh, yh = pre["half_extent"]
        self.texture_width = params.texture_width or int(8 * round(2 * xh * pre["texels_per_cm"] / 8))
        self.texture_height = int(8 * round(self.texture_width * yh / xh / 8))
        self._body: np.ndarray | None = None
        box_x, box_y = pre["view_box"]
        p = self.shape.vertex_params()
        inside = (np.abs(p[:, 0]) <= box_x) & (np.abs(p[:, 1]) <= box_y)
        self._fit_in_view(self.body_local(0)[inside])

    # ---------------------------------------------------------------- body
    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Body height ``z`` (cm) at chart ``(x, y)`` (cm), shape of ``x``."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        sx, sy = self._pre["socket_size"]
        surround = (-(x**2 / 12.0 + y**2 / 16.0)
                    + self.brow * np.exp(-(((y - 1.45) / 0.5) ** 2) - (x / 3.2) ** 2)
                    + 0.35 * np.exp(-(((y + 1.7) / 0.7) ** 2) - ((x - 0.6) / 2.2) ** 2)
                    + 0.9 / (1.0 + np.exp((x + 2.4) / 0.35))
                    - self.socket_depth * np.exp(-(((x / sx) ** 2 + ((y - 0.05) / sy) ** 2) ** 2)))
        r2 = self.globe_radius**2 - x**2 - y**2
        globe = np.where(r2 > 0, -self.globe_depth + np.sqrt(np.maximum(r2, 0.0)), -10.0)
        k = self._pre["blend"]
        top = np.maximum(surround, globe)
        return top + k * np.log(np.exp((surround - top) / k) + np.exp((globe - top) / k))

    def body_local(self, k: int) -> np.ndarray:
        """Body mesh vertices (fixed: every frame's are the same), parent space ``(V, 3)``."""
        if self._body is None:
            p = self.shape.vertex_params()
            pts = np.stack([p[:, 0], p[:, 1], self.height(p[:, 0], p[:, 1])], axis=1)
            self._body = np.round(pts, 4).astype(np.float32).astype(np.float64)
        return self._body

    # ---------------------------------------------------------------- time
    def slide_weight(self, k: int) -> float:
        """Lid closure of frame ``k`` in ``[0, 1]``: open, one blink (or ``motion_cycles``), open."""
        t0, t1 = self._pre["blink"]
        x = np.clip((k / (self.params.frames - 1) - t0) / (t1 - t0), 0.0, 1.0)
        return float(np.sin(np.pi * (self.params.motion_cycles or 1) * x) ** 2)

    # ---------------------------------------------------------------- skin and atlas
    @property
    def texels_per_cm(self) -> float:
        """Atlas texels per cm of the chart."""
        return self.texture_width / (2 * self.shape.x_half)

    @property
    def patch_rows(self) -> tuple[float, float]:
        """Fraction range of atlas rows (top = 0) that the reference skin covers."""
        y0, y1 = self._pre["skin_y"]
        yh = self.shape.y_half
        return 0.5 - y1 / (2 * yh), 0.5 - y0 / (2 * yh)

    @property
    def patch_columns(self) -> float:
        """Atlas column fraction at the centre of the reference skin."""
        return 0.5

    def material_to_st(self, alpha: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Atlas ``st (N, 2)`` of material ``(x, y)``: the chart rectangle onto ``[0, 1]^2``."""
        return np.stack([(np.asarray(alpha) + self.shape.x_half) / (2 * self.shape.x_half),
                         (np.asarray(sigma) + self.shape.y_half) / (2 * self.shape.y_half)], axis=1)

    @property
    def margin_vertices(self) -> np.ndarray:
        """Skin vertex of each eyelid-margin control point, ``(20,)`` (:mod:`.eyelid_margins`)."""
        return eyelid_margins.control_vertices(self.skin_material)

    def overlay_albedo(self, k: int, alpha: np.ndarray, sigma: np.ndarray,
                       albedo: np.ndarray) -> np.ndarray:
        """The atlas's albedo, with frame ``k``'s margin line and lashes when asked for."""
        if not self.params.eyelashes:
            return albedo
        return eyelid_margins.with_lashes(albedo, alpha, sigma, self.params.seed, k)

    def _material_axes(self, refine: int) -> tuple[np.ndarray, np.ndarray]:
        sh = self.shape
        n_x, n_y = refine * sh.n_x, refine * sh.n_y
        return (-sh.x_half + 2 * sh.x_half * np.arange(n_x + 1) / n_x,
                -sh.y_half + 2 * sh.y_half * np.arange(n_y + 1) / n_y)

    def generator_extras(self) -> dict:
        """What frames.json's ``generator`` records beside the parameters."""
        return dict(texture_width=self.texture_width,
                    body_resolution=[self.shape.n_x, self.shape.n_y])
