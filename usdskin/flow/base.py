"""What a flow backend is: a solver from a pair of grey images to a displacement field.

Convention, for every backend: a flow ``w`` from ``reference`` to ``moving`` satisfies
``reference(x) ≈ moving(x + w(x))`` (OpenCV's ``calc(prev=reference, next=moving)``). It is
defined on the reference's pixel grid, ``w[r, c]`` being the displacement in pixels
``(du, dv)`` of the reference point at the pixel centre ``(c + 0.5, r + 0.5)``; ``u`` grows
to the right, ``v`` down. Images are float32 ``(H, W)``, grey, display-encoded, in
``[0, 1]``; a backend converts them to what its solver needs.

A backend knows nothing of shots, meshes or USD (STYLE.md principle 3); the tracker asks it
for displacements at points with :meth:`FlowBackend.flow_at`, which every backend, dense or
sparse, answers the same way.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, NamedTuple

import numpy as np

from usdskin.errors import UsageError
from usdskin.flow.sampling import check_points, inside, sample_bilinear


class PointFlow(NamedTuple):
    """Displacements at points, with which of them the backend could follow.

    Unpacks as ``displacement, valid = backend.flow_at(...)``.

    Attributes
    ----------
    displacement : np.ndarray
        float64, shape ``(N, 2)``, ``(du, dv)`` in pixels; always finite, 0 where not valid.
    valid : np.ndarray
        bool, shape ``(N,)``: the point lies on the reference image and the backend has a
        displacement for it (a sparse tracker may lose points).
    """

    displacement: np.ndarray
    valid: np.ndarray


class FlowBackend(ABC):
    """An optical-flow method: ``(reference, moving, initial) -> flow``.

    Subclasses set :attr:`name`, take their parameters as constructor keywords with
    documented defaults, keep them (as plain ``int``/``float``/``bool``/``str`` values) in
    ``self._params`` so that :meth:`params` can record them, and implement :meth:`compute`.
    A sparse method sets ``dense = False``, overrides :meth:`flow_at` and lets
    :meth:`compute` raise :class:`~usdskin.errors.UsageError`. Run
    :func:`usdskin.flow.conformance.check_backend` on a new backend.
    """

    #: Registry name, recorded in the output as ``skinTracking:flow``.
    name: str = ""
    #: True if :meth:`compute` gives a whole field; False for point trackers.
    dense: bool = True
    #: True if the method uses ``initial`` as a warm start (otherwise it is ignored).
    uses_initial: bool = False

    def __init__(self) -> None:
        self._params: dict[str, Any] = {}

    def params(self) -> dict[str, Any]:
        """The backend's parameters as plain values, keyed like its constructor keywords.

        ``get_backend(b.name, **b.params())`` makes an equivalent backend.
        """
        return dict(getattr(self, "_params", {}))

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({args})"

    @abstractmethod
    def compute(
        self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
    ) -> np.ndarray:
        """Dense flow from ``reference`` to ``moving``.

        Parameters
        ----------
        reference, moving : np.ndarray
            float32, shape ``(H, W)``, grey, display-encoded, in ``[0, 1]``.
        initial : np.ndarray, optional
            float32 ``(H, W, 2)``, a guess of the flow, used as a warm start by methods that
            support one (:attr:`uses_initial`) and ignored by the others.

        Returns
        -------
        np.ndarray
            float32, shape ``(H, W, 2)``: ``(du, dv)`` in pixels at each reference pixel
            centre, with ``reference(x) ≈ moving(x + w(x))``; finite everywhere.
        """

    def flow_at(
        self,
        reference: np.ndarray,
        moving: np.ndarray,
        points: np.ndarray,
        initial: np.ndarray | None = None,
    ) -> PointFlow:
        """Where each reference point is in ``moving``, as a displacement.

        Parameters
        ----------
        reference, moving : np.ndarray
            As for :meth:`compute`.
        points : np.ndarray
            Shape ``(N, 2)``, pixel coordinates ``(u, v)`` on the reference, from its
            top-left corner.
        initial : np.ndarray, optional
            As for :meth:`compute`.

        Returns
        -------
        PointFlow
            ``displacement (N, 2)`` such that ``points + displacement`` is the point's
            position in ``moving``, and ``valid (N,)``. This default computes the dense
            field and samples it bilinearly; a point is valid when it lies on the image.
        """
        pts = check_points(points)
        field = self.compute(reference, moving, initial)
        valid = inside(pts, field.shape)
        disp = sample_bilinear(field, pts)
        valid &= np.isfinite(disp).all(axis=1)
        disp[~valid] = 0.0
        return PointFlow(disp, valid)


def check_pair(
    reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate an image pair (and initial flow) and return them as contiguous float32.

    Raises :class:`~usdskin.errors.UsageError` for a wrong shape, a size mismatch or
    non-finite pixels. ``initial`` comes back as a fresh copy, safe to hand to OpenCV
    functions that write their result into it.
    """
    ref = np.ascontiguousarray(reference, dtype=np.float32)
    mov = np.ascontiguousarray(moving, dtype=np.float32)
    if ref.ndim != 2 or ref.shape[0] < 2 or ref.shape[1] < 2:
        raise UsageError(f"flow images must be grey (H, W) arrays, got shape {ref.shape}")
    if mov.shape != ref.shape:
        raise UsageError(f"flow images differ in shape: {ref.shape} and {mov.shape}")
    if not (np.isfinite(ref).all() and np.isfinite(mov).all()):
        raise UsageError("flow images contain NaN or infinite pixels")
    init = None
    if initial is not None:
        init = np.array(initial, dtype=np.float32, order="C", copy=True)
        if init.shape != (*ref.shape, 2):
            raise UsageError(f"initial flow must have shape {(*ref.shape, 2)}, got {init.shape}")
        if not np.isfinite(init).all():
            raise UsageError("initial flow contains NaN or infinite values")
    return ref, mov, init


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A ``[0, 1]`` image as uint8 ``0..255``, rounded to nearest and clipped, same shape."""
    return np.clip(np.rint(np.asarray(image, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
