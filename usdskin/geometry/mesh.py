"""The reference skin mesh as arrays: its own topology triangulated, its atlas per corner.

The skin keeps its authored topology in the output (UV-preserving); triangles exist only
inside the tracker, for warping the atlas and for USD's n-gons. ``primvars:st`` may be
``vertex`` or ``faceVarying``, indexed or not: every case becomes one ``(u, v)`` per
triangle corner, so the warp never needs to know which it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdskin.errors import ShotError


@dataclass(frozen=True)
class Triangulation:
    """Fan triangulation of a polygon mesh.

    triangles:
        ``(F, 3)`` int64 vertex indices, counter-clockwise when ``orientation`` is
        ``rightHanded`` (USD's front face), flipped here for ``leftHanded``.
    corners:
        ``(F, 3)`` int64 indices into ``faceVertexIndices`` (face-varying slots).
    faces:
        ``(F,)`` int64 index of the source face of each triangle.
    """

    triangles: np.ndarray
    corners: np.ndarray
    faces: np.ndarray


def triangulate(
    counts: np.ndarray, indices: np.ndarray, n_points: int, *, left_handed: bool = False,
    where: str = "mesh",
) -> Triangulation:
    """Fan-triangulate ``faceVertexCounts`` / ``faceVertexIndices``.

    Faces with fewer than three vertices are an error (a degenerate face cannot hold skin).
    ``where`` names the prim in error messages.
    """
    counts = np.asarray(counts, dtype=np.int64).ravel()
    indices = np.asarray(indices, dtype=np.int64).ravel()
    if counts.size == 0:
        raise ShotError(f"{where}: mesh has no faces")
    if np.any(counts < 3):
        bad = int(np.flatnonzero(counts < 3)[0])
        raise ShotError(f"{where}: face {bad} has {int(counts[bad])} vertices (a face needs at least 3)")
    if int(counts.sum()) != indices.size:
        raise ShotError(
            f"{where}: faceVertexCounts sum to {int(counts.sum())} but there are "
            f"{indices.size} faceVertexIndices"
        )
    if indices.size and (indices.min() < 0 or indices.max() >= n_points):
        raise ShotError(f"{where}: faceVertexIndices refer to points outside 0..{n_points - 1}")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n_tris = counts - 2
    faces = np.repeat(np.arange(counts.size), n_tris)
    # k-th triangle of a face: corners (start, start+k+1, start+k+2)
    first_tri = np.concatenate([[0], np.cumsum(n_tris)[:-1]])
    k = np.arange(faces.size) - np.repeat(first_tri, n_tris)
    s = starts[faces]
    corners = np.stack([s, s + k + 1, s + k + 2], axis=1)
    if left_handed:
        corners = corners[:, [0, 2, 1]]
    return Triangulation(triangles=indices[corners], corners=corners, faces=faces)


def st_per_corner(
    values: np.ndarray, interpolation: str, indices: np.ndarray | None,
    tri: Triangulation, n_points: int, n_face_vertices: int, where: str = "mesh",
) -> np.ndarray:
    """``primvars:st`` as ``(F, 3, 2)`` float64 atlas coordinates per triangle corner.

    Handles ``vertex``/``varying`` (one per point), ``faceVarying`` (one per face-vertex),
    ``uniform`` (one per face) and ``constant``; ``indices`` when the primvar is indexed.
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1, 2)
    if indices is not None and len(indices):
        idx = np.asarray(indices, dtype=np.int64)
        if idx.min() < 0 or idx.max() >= len(values):
            raise ShotError(f"{where}: primvars:st indices refer past its {len(values)} values")
        values = values[idx]
    expected = {
        "vertex": n_points, "varying": n_points, "faceVarying": n_face_vertices,
        "uniform": int(tri.faces.max()) + 1 if tri.faces.size else 0, "constant": 1,
    }
    if interpolation not in expected:
        raise ShotError(f"{where}: primvars:st has unsupported interpolation {interpolation!r}")
    if len(values) < expected[interpolation]:
        raise ShotError(
            f"{where}: primvars:st ({interpolation}) has {len(values)} values, "
            f"needs {expected[interpolation]}"
        )
    if interpolation in ("vertex", "varying"):
        out = values[tri.triangles]
    elif interpolation == "faceVarying":
        out = values[tri.corners]
    elif interpolation == "uniform":
        out = np.repeat(values[tri.faces][:, None, :], 3, axis=1)
    else:
        out = np.broadcast_to(values[0], (len(tri.faces), 3, 2)).copy()
    if not np.all(np.isfinite(out)):
        raise ShotError(f"{where}: primvars:st holds NaN or infinite values")
    return out


def check_points(points: np.ndarray, where: str) -> np.ndarray:
    """Points ``(N, 3)`` as float64, refusing NaN/inf (they would poison every frame)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.size == 0:
        raise ShotError(f"{where}: mesh has no points")
    if not np.all(np.isfinite(p)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(p), axis=1))[0])
        raise ShotError(f"{where}: point {bad} is NaN or infinite")
    return p


def degenerate_triangles(points: np.ndarray, triangles: np.ndarray, rel_eps: float = 1e-12) -> np.ndarray:
    """Mask of triangles whose area is ~0 relative to the mesh's size."""
    a, b, c = (points[triangles[:, i]] for i in range(3))
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    scale = float(np.ptp(points, axis=0).max()) or 1.0
    return area2 <= rel_eps * scale * scale
