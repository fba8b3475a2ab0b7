"""Optical flow for usdskin: backends are solvers, found by name in one registry.

A flow ``w`` from ``reference`` to ``moving`` satisfies ``reference(x) ≈ moving(x + w(x))``,
float32 ``(H, W, 2)``, ``(du, dv)`` in pixels on the reference grid (see
:mod:`usdskin.flow.base`). Built-in names: ``dis`` (default), ``deepflow``, ``tvl1``,
``farneback``, ``rlof`` and the sparse ``klt``; studios add theirs through the
``usdskin.flow_backends`` entry-point group (see :mod:`usdskin.flow.registry`) and check
them with ``python -m usdskin.flow.conformance NAME``.

Importing this package imports neither OpenCV nor the built-in backends; a backend's
module is imported when :func:`get_backend` first asks for it.
"""

from usdskin.flow.base import FlowBackend, PointFlow
from usdskin.flow.registry import ENTRY_POINT_GROUP, ENV_VAR, available, get_backend, refresh, register
from usdskin.flow.sampling import inside, sample_bilinear

__all__ = [
    "ENTRY_POINT_GROUP",
    "ENV_VAR",
    "FlowBackend",
    "PointFlow",
    "available",
    "get_backend",
    "inside",
    "refresh",
    "register",
    "sample_bilinear",
]
