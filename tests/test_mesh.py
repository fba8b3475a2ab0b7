"""Triangulation of n-gons and primvars:st in every interpolation."""

import numpy as np
import pytest

from usdskin.errors import ShotError
from usdskin.geometry.mesh import st_per_corner, triangulate


def test_fan_triangulation_of_mixed_faces():
    counts = [3, 4, 5]
    indices = [0, 1, 2, 2, 1, 3, 4, 4, 3, 5, 6, 7]
    tri = triangulate(counts, indices, 8)
    assert tri.triangles.shape == (1 + 2 + 3, 3)
    np.testing.assert_array_equal(tri.faces, [0, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(tri.triangles[1], [2, 1, 3])
    np.testing.assert_array_equal(tri.triangles[5], [4, 6, 7])
    left = triangulate(counts, indices, 8, left_handed=True)
    np.testing.assert_array_equal(left.triangles[0], [0, 2, 1])


@pytest.mark.parametrize(
    ("counts", "indices", "match"),
    [([2], [0, 1], "face 0 has 2 vertices"), ([3], [0, 1], "sum to 3"), ([3], [0, 1, 9], "outside")],
)
def test_bad_topology_is_a_clear_error(counts, indices, match):
    with pytest.raises(ShotError, match=match):
        triangulate(counts, indices, 3, where="/Skin")


def test_st_interpolations_agree():
    counts, indices = [4], [0, 1, 2, 3]
    tri = triangulate(counts, indices, 4)
    st_vertex = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    a = st_per_corner(st_vertex, "vertex", None, tri, 4, 4)
    b = st_per_corner(st_vertex[indices], "faceVarying", None, tri, 4, 4)
    c = st_per_corner(st_vertex[[3, 0, 1, 2]], "faceVarying", np.array([1, 2, 3, 0]), tri, 4, 4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    with pytest.raises(ShotError, match="needs 4"):
        st_per_corner(st_vertex[:2], "vertex", None, tri, 4, 4)
    with pytest.raises(ShotError, match="NaN"):
        st_per_corner(np.full((4, 2), np.nan), "vertex", None, tri, 4, 4)
