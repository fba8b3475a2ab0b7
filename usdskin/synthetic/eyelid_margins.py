"""Eyelid margins of the eye-region scene: their true control points, and eyelashes.

The paper (Sec. III-A) tracks the eyelid margins apart from the skin, as 20 control
points, because eyelashes and lid folds hide them from optical flow. The eye-region
scene has one eye; its two margins (upper and lower lid) are curves in the skin's
*material* coordinates ``(alpha, sigma)`` (cm, the chart's ``x`` right and ``y`` up at
the first frame), so they slide with the lid skin during a blink:

- upper margin ``y = 0.10 + 0.45 c(x)``, lower margin ``y = -0.80 - 0.20 c(x)``,
  ``c(x) = 1 - x^2`` (cm), over ``-0.9 <= x <= 0.9``: the upper one on the upper-lid
  window of the slide, the lower one on the lower-lid window (both on the globe).

Each margin has :data:`POINTS_PER_MARGIN` control points at evenly spaced ``x``; each
control point *is* the reference skin vertex nearest to that curve point, so a control
point's truth is exactly that vertex's truth (``uv_px``, ``skin_world``), and the binding
of control points to skin vertices is exact by construction.

With ``SceneParams.eyelashes`` the ray caster draws, over a band of the skin around
each margin, a dark margin line and eyelash strands that are re-drawn at random every
frame (seeded by the frame): an exaggeration of real lashes, which move apart from the
skin, that leaves the band without any texture that flow could follow from one plate to
the next, while the band as a whole (and so the margin) stays plain to see. The shot's
reference atlas has no lashes. Numpy only.
"""

from __future__ import annotations

import json
import os

import numpy as np

#: Margin names, in the order their control points are numbered.
MARGIN_NAMES = ("upper", "lower")
#: Control points per margin (the paper's 20 in all over two margins).
POINTS_PER_MARGIN = 10
#: ``x`` range of the control points along each margin (cm).
MARGIN_X = (-0.9, 0.9)
#: Half width of the eyelash band around each margin, cm of material ``y``.
LASH_HALF_BAND = 0.08
#: Strands per margin and frame, their Gaussian half width (cm) and darkness.
LASH_STRANDS, LASH_WIDTH, LASH_OPACITY = 110, 0.012, 0.9
#: The margin line's half width (cm) and darkness.
LINE_WIDTH, LINE_OPACITY = 0.012, 0.7
#: Linear albedo of lashes and margin line.
LASH_RGB = np.array([0.025, 0.018, 0.014])


def margin_y(name: str, x: np.ndarray) -> np.ndarray:
    """Material ``y`` (cm) of margin ``name`` at material ``x`` (cm), shape of ``x``."""
    c = 1.0 - np.asarray(x, np.float64) ** 2
    if name == "upper":
        return 0.10 + 0.45 * c
    if name == "lower":
        return -0.80 - 0.20 * c
    raise ValueError(f"unknown margin {name!r}")


def control_vertices(material: np.ndarray) -> np.ndarray:
    """Skin vertex index of each control point, ``(20,)`` int, upper margin first.

    ``material (N, 2)`` are the skin vertices' material coordinates (cm); each control
    point takes the vertex nearest to its curve point that no earlier point took (on a
    skin coarser than the points' spacing, about 2 mm, two points could share one).
    """
    xs = np.linspace(MARGIN_X[0], MARGIN_X[1], POINTS_PER_MARGIN)
    taken: list[int] = []
    for name in MARGIN_NAMES:
        for x, y in zip(xs, margin_y(name, xs), strict=True):
            d = np.linalg.norm(material - [x, y], axis=1)
            d[taken] = np.inf
            taken.append(int(np.argmin(d)))
    return np.asarray(taken, np.int64)


def lash_coverage(alpha: np.ndarray, sigma: np.ndarray, seed: int, frame: int) -> np.ndarray:
    """How much lashes and margin line cover material points ``(alpha, sigma)`` ``(N,)``.

    Returns ``(N,)`` in ``[0, 1]`` (0: bare skin). The strands of frame ``frame`` are
    drawn from a generator seeded by ``(seed, frame)``: each crosses the band at a
    random ``x`` with a random tilt.
    """
    alpha, sigma = np.asarray(alpha, np.float64), np.asarray(sigma, np.float64)
    cover = np.zeros(alpha.shape)
    for m, name in enumerate(MARGIN_NAMES):
        d = sigma - margin_y(name, alpha)
        inside = (np.abs(d) < LASH_HALF_BAND) & (np.abs(alpha) < 1.0)
        if not inside.any():
            continue
        a, dd = alpha[inside], d[inside]
        rng = np.random.default_rng([seed, 53, frame, m])
        x0 = rng.uniform(-1.0, 1.0, LASH_STRANDS)
        tilt = rng.uniform(-0.7, 0.7, LASH_STRANDS)
        off = (a[:, None] - x0[None, :] - tilt[None, :] * dd[:, None]) / LASH_WIDTH
        strands = LASH_OPACITY * np.exp(-np.min(off**2, axis=1))
        envelope = 1.0 - (dd / LASH_HALF_BAND) ** 4
        line = LINE_OPACITY * np.exp(-((dd / LINE_WIDTH) ** 2))
        cover[inside] = np.maximum(strands * envelope, line)
    return np.clip(cover, 0.0, 1.0)


def with_lashes(albedo: np.ndarray, alpha: np.ndarray, sigma: np.ndarray, seed: int,
                frame: int) -> np.ndarray:
    """Linear ``albedo (N, 3)`` at material ``(alpha, sigma)`` with frame ``frame``'s lashes."""
    c = lash_coverage(alpha, sigma, seed, frame)[:, None]
    return albedo * (1.0 - c) + LASH_RGB[None, :] * c


def write_margin_truth(folder: str, vertex_indices: np.ndarray, uv_px: np.ndarray,
                       skin_world: np.ndarray, visibility: np.ndarray, time_codes: list[int],
                       material: np.ndarray) -> None:
    """Write ``margins.json``, ``margins_uv_px.npy`` and ``margins_world.npy`` into ``folder``.

    ``uv_px (T, N, 2)``, ``skin_world (T, N, 3)`` and ``visibility (T, N)`` are the skin
    truth; the control points' rows are taken at ``vertex_indices (20,)``.
    """
    idx = np.asarray(vertex_indices, np.int64)
    np.save(os.path.join(folder, "margins_uv_px.npy"), uv_px[:, idx])
    np.save(os.path.join(folder, "margins_world.npy"), skin_world[:, idx])
    record = dict(
        description="true eyelid-margin control points of the eye-region scene, one eye "
                    "(usdskin.synthetic.eyelid_margins)",
        eye="eye",
        margins=[dict(name=n, points=list(range(i * POINTS_PER_MARGIN, (i + 1) * POINTS_PER_MARGIN)))
                 for i, n in enumerate(MARGIN_NAMES)],
        vertex_indices=[int(i) for i in idx],
        material_xy_cm=np.round(material[idx], 6).tolist(),
        time_codes=list(time_codes),
        uv_px="margins_uv_px.npy (T, 20, 2): plate pixels, (x, y) from the top-left corner, "
              "pixel i spans [i, i + 1); the contract projection of margins_world",
        world="margins_world.npy (T, 20, 3): world space, scene units (cm)",
        visible_fraction=float(visibility[:, idx].mean()),
    )
    with open(os.path.join(folder, "margins.json"), "w") as fh:
        json.dump(record, fh, indent=1)
        fh.write("\n")
