"""How the skin slides over the body: material coordinates to body parameters and back.

A skin point has fixed *material coordinates* ``(alpha, sigma)`` (rad, cm), equal to its
body parameters ``(a, s)`` at the first frame. At a later frame it sits at body
parameters ``(a, s) = slide(alpha, sigma)``, built from two steps that can both be
inverted in closed form, so the renderer inverts the slide exactly for every ray:

1. around the tube: ``a = alpha + weight * (-lag * twist(sigma) + swirl * g(sigma))``,
   the skin lagging a fraction ``lag`` of the body's twist (linear along the axis) plus
   a smooth angular drift ``swirl`` (rad) under a Gaussian ``g`` centred on the joint;
2. along the tube, inside the window ``[s_lo, s_hi]`` (identity outside): with
   ``x = (sigma - s_lo) / (s_hi - s_lo)``, ``s = s_lo + (s_hi - s_lo) (x + k x (1 - x))``,
   ``k = weight * stretch * (1 + skew cos a) / (1 + |skew|)``; ``|k| < 1`` keeps it
   monotone, the largest slide is ``|k| (s_hi - s_lo) / 4`` at the window centre and it
   varies around the tube through ``skew``.

``weight`` is the frame's slide weight in ``[0, 1]`` (0 at the first frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into ``[-pi, pi)``."""
    return np.mod(np.asarray(a, np.float64) + np.pi, 2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class SkinSlide:
    """Parameters of the slide; see the module docstring. Lengths in cm, angles in rad.

    tip_twist: the body's twist at the tip at weight 1 (rad), over the rest length
    ``length``; the lag is measured against it. skew_phase: the angle ``a`` (rad) where
    the skew makes the slide largest (``cos(a - skew_phase)``). periodic: ``a`` is an
    angle and wraps into ``[-pi, pi)``; ``False`` for a chart whose first coordinate is a
    length (the eye region's ``x``, cm), where it is left as it is.
    """

    length: float
    tip_twist: float
    lag: float
    swirl: float
    swirl_centre: float
    swirl_width: float
    s_lo: float
    s_hi: float
    stretch: float
    skew: float
    skew_phase: float = 0.0
    periodic: bool = True

    def _wrap(self, a: np.ndarray) -> np.ndarray:
        return wrap_angle(a) if self.periodic else np.asarray(a, np.float64)

    def angular_offset(self, sigma: np.ndarray, weight: float) -> np.ndarray:
        """Step 1's offset ``a - alpha`` (rad) at material ``sigma`` (cm), shape of ``sigma``."""
        sigma = np.asarray(sigma, np.float64)
        twist = self.tip_twist * sigma / self.length
        g = np.exp(-(((sigma - self.swirl_centre) / self.swirl_width) ** 2))
        return weight * (-self.lag * twist + self.swirl * g)

    def _k(self, a: np.ndarray, weight: float) -> np.ndarray:
        return weight * self.stretch * (1.0 + self.skew * np.cos(a - self.skew_phase)) / (
            1.0 + abs(self.skew))

    def forward(
        self, alpha: np.ndarray, sigma: np.ndarray, weight: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Material ``(alpha, sigma)`` to body parameters ``(a, s)`` at ``weight``; shapes kept."""
        sigma = np.asarray(sigma, np.float64)
        a = self._wrap(np.asarray(alpha, np.float64) + self.angular_offset(sigma, weight))
        span = self.s_hi - self.s_lo
        x = (sigma - self.s_lo) / span
        inside = (x >= 0.0) & (x <= 1.0)
        y = x + self._k(a, weight) * x * (1.0 - x)
        s = np.where(inside, self.s_lo + span * y, sigma)
        return a, s

    def inverse(
        self, a: np.ndarray, s: np.ndarray, weight: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Body parameters ``(a, s)`` to material ``(alpha, sigma)`` at ``weight``; shapes kept.

        Exact: solves ``k x^2 - (1 + k) x + y = 0`` for the root in ``[0, 1]`` in the form
        ``x = 2 y / (1 + k + sqrt((1 + k)^2 - 4 k y))``, stable as ``k`` goes to 0.
        """
        a, s = np.asarray(a, np.float64), np.asarray(s, np.float64)
        span = self.s_hi - self.s_lo
        y = (s - self.s_lo) / span
        inside = (y >= 0.0) & (y <= 1.0)
        k = self._k(a, weight)
        disc = np.sqrt(np.maximum((1.0 + k) ** 2 - 4.0 * k * np.clip(y, 0.0, 1.0), 0.0))
        x = 2.0 * y / (1.0 + k + disc)
        sigma = np.where(inside, self.s_lo + span * x, s)
        alpha = self._wrap(a - self.angular_offset(sigma, weight))
        return alpha, sigma
