"""The body as the camera sees it: visibility and first hits without a BVH, checked against embree."""

from __future__ import annotations

import numpy as np
import pytest
from test_body_map import icosphere, look_at, make_camera, plane_patch, random_pixels

from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.body_view import body_view
from usdskin.geometry.camera import PinholeCamera

TOL = 0.01


def _two_bodies() -> tuple[np.ndarray, np.ndarray]:
    """A sphere in front of a tilted plane: the sphere hides part of the plane and of itself."""
    sv, sf = icosphere(1.0, (0.4, -0.1, 2.5), 4)
    pv, pf, _, _ = plane_patch(61, 45)
    return np.concatenate([sv, pv]), np.concatenate([sf, pf + len(sv)])


def _surface_points(body: BodySurface, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tri = rng.integers(0, len(body.triangles), n)
    b = rng.dirichlet(np.ones(3), n)
    return body.points_at(tri, b)


def test_occlusion_from_the_view_equals_embree():
    verts, faces = _two_bodies()
    cam = make_camera()
    view_body = BodySurface(verts, faces)
    pts = _surface_points(view_body, 6000, 1)
    uv, depth = cam.project(pts)
    on_plate = cam.in_frame(uv, 2.0) & (depth > 0)
    pts = pts[on_plate]
    view = body_view(view_body, cam)
    got = view.occluded(pts, TOL)
    # only rays within a pixel or so of the sphere's outline over the plane are left to embree
    assert view.fallbacks < 0.03 * len(pts), (view.fallbacks, len(pts))
    want = BodySurface(verts, faces).occluded(cam.center, pts, TOL)
    assert 0.1 < want.mean() < 0.9  # both answers occur
    # the two differ only on rays tangent to the sphere, which float32 embree may slip past
    # (measured: 1 of 6,000, crossing the sphere's outline 6e-6 off tangent, found here)
    assert np.count_nonzero(got != want) <= 0.001 * len(pts)
    # the view is built once per frame and camera
    assert body_view(view_body, cam) is body_view(view_body, cam)


def test_first_hits_from_the_view_equal_embree():
    verts, faces = _two_bodies()
    cam = make_camera()
    body = BodySurface(verts, faces)
    uv = random_pixels(4000, 2)
    uv = uv[cam.in_frame(uv, 2.0)]
    view = body_view(body, cam)
    got = view.first_hits(uv)
    assert view.fallbacks < 0.03 * len(uv), (view.fallbacks, len(uv))
    want = BodySurface(verts, faces).raycast(*cam.rays(uv))
    assert 0.2 < want.hit.mean() < 1.0  # hits and misses
    np.testing.assert_array_equal(got.triangle, want.triangle)
    np.testing.assert_allclose(got.points[got.hit], want.points[want.hit], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.distance[got.hit], want.distance[want.hit], rtol=1e-14)
    assert np.isinf(got.distance[~got.hit]).all() and np.isnan(got.points[~got.hit]).all()


def test_a_view_of_one_surface_needs_no_bvh():
    verts, faces, _, _ = plane_patch(61, 45)
    cam = make_camera()
    body = BodySurface(verts, faces)
    pts = _surface_points(body, 3000, 4)
    uv, _ = cam.project(pts)
    pts = pts[cam.in_frame(uv, 2.0)]
    assert not body_view(body, cam).occluded(pts, TOL).any()
    hits = body_view(body, cam).first_hits(cam.project(pts)[0])
    np.testing.assert_allclose(hits.points, pts, atol=1e-9)
    assert body._bvh is None and body_view(body, cam).fallbacks == 0


def test_a_body_behind_the_camera_is_answered_by_embree():
    verts, faces = _two_bodies()
    # a camera inside the plane's extent, looking along it: part of the plane is behind it
    cam = PinholeCamera(look_at((0.3, -0.2, 0.6), (0.4, -0.1, 2.5)), 30.0, 36.0, 20.25, 0.0, 0.0, 320, 180)
    body = BodySurface(verts, faces)
    view = body_view(body, cam)
    assert not view.complete
    pts = _surface_points(body, 2000, 3)
    uv, depth = cam.project(pts)
    pts = pts[cam.in_frame(uv, 2.0) & (depth > 0)]
    np.testing.assert_array_equal(view.occluded(pts, TOL), body.occluded(cam.center, pts, TOL))
    assert body._bvh is not None


def test_off_plate_and_non_finite_targets_fall_back():
    verts, faces = _two_bodies()
    cam = make_camera()
    body = BodySurface(verts, faces)
    far_side = np.array([[0.4, -0.1, 1.5]])  # behind the sphere, seen through it
    beside = cam.center + 100.0 * (cam.rays(np.array([[-50.0, 20.0]]))[1])  # off the plate
    targets = np.concatenate([far_side, beside, [[np.nan, 0, 0]]])
    got = body_view(body, cam).occluded(targets, TOL)
    np.testing.assert_array_equal(got, body.occluded(cam.center, targets, TOL))
    assert got[0] and got[2]


def test_a_frame_s_body_and_its_view_are_freed_as_soon_as_they_are_dropped():
    """The body's memo holds its view; the view must not hold the body back, or every frame's
    body, BVH and rasters wait for Python's full collections (a long shot's memory grew by
    ~20 % before they came)."""
    import gc
    import weakref

    verts, faces = _two_bodies()
    cam = make_camera()
    gc.disable()
    try:
        body = BodySurface(verts, faces)
        view = body_view(body, cam)
        view.occluded(_surface_points(body, 100, 6), TOL)
        body.raycast(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))  # its BVH too
        gone_body, gone_view = weakref.ref(body), weakref.ref(view)
        del body, view
        assert gone_body() is None and gone_view() is None  # by reference counting alone
        body = BodySurface(verts, faces)
        view = body_view(body, cam)
        del body
        with pytest.raises(RuntimeError, match="gone"):
            view.occluded(np.zeros((1, 3)), TOL)  # a view kept past its body says so
    finally:
        gc.enable()
