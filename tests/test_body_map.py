"""The body surface and the body map M_t against analytic surfaces: a sphere and a plane.

Seen by a rotated, translated PinholeCamera on a non-square plate with aperture offsets.
Tolerances: raycast lifts are exact up to float64 rounding (1e-9 scene units, 1e-6 px);
on the tessellated sphere they lie between the inscribed polyhedron's sagitta and the
sphere. The interpolants are affine combinations of body vertices: exact on a plane,
within a few sagittas of the sphere away from its silhouette.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Voronoi

from usdskin.errors import ShotError, UsageError
from usdskin.geometry.body_map import ImageSamples, image_samples, lift, visible_vertices
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.camera import PinholeCamera

W, H = 640, 360


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """camera_to_world (column vectors) of a camera at ``eye`` looking down -Z at ``target``."""
    eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, eye
    return m


def make_camera(eye=(3.0, 1.5, 9.0), target=(0.2, -0.1, 0.0)) -> PinholeCamera:
    # 16:9 plate and aperture, off-centre by a few percent in both axes
    return PinholeCamera(look_at(eye, target), 30.0, 36.0, 20.25, 1.3, -0.7, W, H)


def icosphere(radius: float, center, level: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices on the sphere and outward CCW triangles (20 * 4**level)."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = np.array(v, float)
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    faces = np.array(f, np.int64)
    for _ in range(level):
        edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = verts[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(verts) + inv.reshape(3, -1).T  # midpoints of edges 01, 12, 20
        a, b, c = faces.T
        faces = np.concatenate([np.stack(s, 1) for s in (
            (a, m[:, 0], m[:, 2]), (m[:, 0], b, m[:, 1]), (m[:, 2], m[:, 1], c),
            (m[:, 0], m[:, 1], m[:, 2]))])
        verts = np.concatenate([verts, mid])
    return verts * radius + np.asarray(center, float), faces


def sagitta(verts, faces, radius) -> float:
    """Largest gap between the sphere and a flat triangle inscribed in it."""
    p = verts[faces]
    a = np.linalg.norm(p[:, 1] - p[:, 2], axis=1)
    b = np.linalg.norm(p[:, 2] - p[:, 0], axis=1)
    c = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    rho = a * b * c / (2.0 * area2)  # circumradius
    return float(radius - np.sqrt(radius**2 - rho.max() ** 2))


def plane_patch(nx=41, ny=31) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A tilted 6 x 4 rectangle through ``origin`` with unit ``normal``, CCW towards +normal."""
    origin = np.array([0.3, -0.2, 0.5])
    ex = np.array([np.cos(0.4), 0.0, -np.sin(0.4)])
    ey = np.array([0.1, 1.0, 0.05])
    ey -= ex * (ex @ ey)
    ey /= np.linalg.norm(ey)
    s, t = np.meshgrid(np.linspace(-3, 3, nx), np.linspace(-2, 2, ny), indexing="ij")
    verts = origin + s.reshape(-1, 1) * ex + t.reshape(-1, 1) * ey
    i = np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None, :]
    i = i.reshape(-1)
    faces = np.concatenate([np.stack([i, i + ny, i + ny + 1], 1),
                            np.stack([i, i + ny + 1, i + 1], 1)])
    return verts, faces, origin, np.cross(ex, ey)


@pytest.fixture(scope="module")
def sphere():
    verts, faces = icosphere(2.0, (0.1, -0.2, 0.3), 5)  # 20480 triangles
    return BodySurface(verts, faces, name="sphere"), np.array([0.1, -0.2, 0.3]), 2.0, sagitta(
        verts, faces, 2.0)


@pytest.fixture(scope="module")
def plane():
    verts, faces, origin, normal = plane_patch()
    return BodySurface(verts, faces, name="plane"), origin, normal


def random_pixels(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform([0, 0], [W, H], (n, 2))


# ----------------------------------------------------------------------------- raycast


def test_raycast_lands_on_the_plane_and_projects_back(plane):
    surface, origin, normal = plane
    cam = make_camera()
    uv = random_pixels(4000, 1)
    res = lift("raycast", cam, surface, uv)
    assert 0.3 < res.valid.mean() < 1.0  # the patch fills part of the plate: hits and misses
    p = res.points[res.valid]
    assert np.isfinite(p).all()
    np.testing.assert_allclose((p - origin) @ normal, 0.0, atol=1e-9)
    back, depth = cam.project(p)
    assert (depth > 0).all()
    np.testing.assert_allclose(back, uv[res.valid], atol=1e-6)
    # body coordinates give the same points
    np.testing.assert_allclose(surface.points_at(res.triangle, res.barycentric)[res.valid], p,
                               atol=1e-12)
    assert np.isnan(res.points[~res.valid]).all() and (res.triangle[~res.valid] == -1).all()


def test_raycast_on_the_sphere_within_sagitta(sphere):
    surface, c, r, sag = sphere
    cam = make_camera()
    uv = random_pixels(20000, 2)
    res = lift("raycast", cam, surface, uv)
    p = res.points[res.valid]
    assert np.isfinite(p).all()
    dist = np.linalg.norm(p - c, axis=1)
    assert dist.max() <= r + 1e-9 and dist.min() >= r - sag - 1e-9
    np.testing.assert_allclose(cam.project(p)[0], uv[res.valid], atol=1e-6)
    # a ray that clears the sphere misses; one that passes inside the inscribed ball hits
    o, d = cam.rays(uv)
    clearance = np.linalg.norm(np.cross(c - o, d), axis=1)
    assert not res.valid[clearance > r + 1e-9].any()
    assert res.valid[clearance < r - sag - 1e-9].all()
    assert np.isnan(res.points[~res.valid]).all()
    # hit points face the camera
    n = surface.face_normals[res.triangle[res.valid]]
    assert (np.einsum("nd,nd->n", n, cam.center - p) > 0).all()


def test_raycast_refinement_is_exact_on_the_convex_sphere(sphere):
    surface, c, r, _ = sphere
    rng = np.random.default_rng(3)
    n = 50000
    origins = c + rng.normal(size=(n, 3)) * 4.0
    origins += (origins - c) * (r / np.linalg.norm(origins - c, axis=1, keepdims=True))
    targets = c + rng.uniform(-1.5, 1.5, (n, 3))
    dirs = (targets - origins) * rng.uniform(0.1, 10.0, (n, 1))  # not unit length
    hits = surface.raycast(origins, dirs)
    h = hits.hit
    assert h.mean() > 0.95
    unit = dirs[h] / np.linalg.norm(dirs[h], axis=1, keepdims=True)
    off_ray = np.linalg.norm(np.cross(hits.points[h] - origins[h], unit), axis=1)
    assert (off_ray <= 1e-9 * hits.distance[h]).all()
    tri = hits.triangle[h]
    corners = surface.vertices[surface.triangles[tri]]
    off_plane = np.einsum("nd,nd->n", hits.points[h] - corners[:, 0], surface.face_normals[tri])
    assert np.abs(off_plane).max() <= 1e-12 * r * 10
    np.testing.assert_allclose(hits.barycentric[h].sum(axis=1), 1.0, atol=1e-12)
    assert hits.barycentric[h].min() >= -1e-12
    np.testing.assert_allclose(surface.points_at(tri, hits.barycentric[h]), hits.points[h],
                               atol=1e-12 * 10)
    # the exact first hit of a ray entering a convex polyhedron: the last entering face plane
    fn = surface.face_normals
    v0 = surface.vertices[surface.triangles[:, 0]]
    some = np.flatnonzero(h)[:300]
    for i in some:
        u = dirs[i] / np.linalg.norm(dirs[i])
        dn = fn @ u
        entering = dn < 0
        t = np.einsum("fd,fd->f", fn[entering], v0[entering] - origins[i]) / dn[entering]
        assert abs(t.max() - hits.distance[i]) <= 1e-12 * 10 * r


def test_raycast_through_vertices_and_edges(sphere):
    surface, c, r, _ = sphere
    v = surface.vertices
    e = surface.triangles[:, :2]
    targets = np.concatenate([v, 0.5 * (v[e[:, 0]] + v[e[:, 1]])])
    # outside each target, aimed straight back at it: the target itself is the first hit
    origins = c + (targets - c) * 3.0
    hits = surface.raycast(origins, targets - origins)
    assert hits.hit.all()
    np.testing.assert_allclose(hits.points, targets, atol=1e-12 * 10)
    assert hits.barycentric.min() >= -1e-12


def test_misses_and_bad_rays_are_flagged(sphere):
    surface, c, r, _ = sphere
    origins = np.array([c + [0, 0, 10.0], c + [0, 0, 10.0], [np.nan, 0, 0], c + [0, 0, 10.0]])
    dirs = np.array([[0, 0, 1.0], [0, 0, 0.0], [0, 0, -1.0], [0, 0, -1.0]])
    hits = surface.raycast(origins, dirs)
    np.testing.assert_array_equal(hits.hit, [False, False, False, True])
    assert np.isinf(hits.distance[:3]).all() and np.isnan(hits.points[:3]).all()
    np.testing.assert_allclose(hits.distance[3], 10.0 - r, atol=1e-9)
    empty = surface.raycast(np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty.triangle.shape == (0,) and empty.points.shape == (0, 3)


def test_occluded_agrees_with_the_exact_first_hit(sphere):
    """The visibility query: a point on the far side of the sphere is behind the near side,
    a point on the near side is not (its own surface ends the segment), and a point in
    open space beyond the sphere's silhouette is not; the float32 query agrees with the
    exact first hit of ``raycast`` on every one of a few thousand points on the sphere."""
    surface, c, r, _ = sphere
    eye = c + np.array([0.0, 0.0, 10.0])
    near, far, beside = c + [0, 0, r], c - [0, 0, r], c + [3 * r, 0, 0]
    np.testing.assert_array_equal(surface.occluded(eye, np.array([near, far, beside]), 0.01),
                                  [False, True, False])
    rng = np.random.default_rng(3)
    d = rng.normal(size=(3000, 3))
    pts = c + r * d / np.linalg.norm(d, axis=1, keepdims=True)
    to = pts - eye
    dist = np.linalg.norm(to, axis=1)
    hits = surface.raycast(np.broadcast_to(eye, pts.shape), to)
    exact = hits.distance < dist * (1.0 - 0.01)
    np.testing.assert_array_equal(surface.occluded(eye, pts, 0.01), exact)
    # a target that is not a point cannot be seen
    assert surface.occluded(eye, np.array([[np.nan, 0.0, 0.0]]), 0.01).tolist() == [True]


@pytest.mark.parametrize("method", ["raycast", "linear", "natural"])
def test_non_finite_pixels_are_not_valid(sphere, method):
    surface, *_ = sphere
    cam = make_camera()
    uv = np.array([[np.nan, 10.0], [W / 2, H / 2], [np.inf, 0.0]])
    res = lift(method, cam, surface, uv)
    np.testing.assert_array_equal(res.valid, [False, True, False])
    assert np.isnan(res.points[[0, 2]]).all() and np.isfinite(res.points[1]).all()


# ----------------------------------------------------------------------------- visibility


def test_occluded_and_back_facing_vertices_are_not_samples():
    cam = make_camera()
    big_v, big_f = icosphere(2.0, (0.0, 0.0, 0.0), 4)
    # a small sphere between the camera and the big one
    sc = 0.45 * cam.center
    small_r = 0.6
    small_v, small_f = icosphere(small_r, sc, 3)
    s_sag = sagitta(small_v, small_f, small_r)
    surface = BodySurface(np.concatenate([big_v, small_v]),
                          np.concatenate([big_f, small_f + len(big_v)]))
    vis = visible_vertices(cam, surface)
    big = vis[vis < len(big_v)]
    p = big_v[big]
    to_cam = cam.center - p
    # front-facing (by the mesh's own vertex normals) on the big sphere
    assert (np.einsum("nd,nd->n", surface.vertex_normals[big], to_cam) > 0).all()
    d = to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)
    s = np.einsum("nd,nd->n", sc - p, d)
    clearance = np.linalg.norm(sc - p - s[:, None] * d, axis=1)
    assert (clearance >= small_r - s_sag - 1e-9).all()  # none seen through the small sphere
    # every clearly unoccluded, clearly front-facing vertex is a sample
    all_to_cam = cam.center - big_v
    all_d = all_to_cam / np.linalg.norm(all_to_cam, axis=1, keepdims=True)
    s_all = np.einsum("nd,nd->n", sc - big_v, all_d)
    clear_all = np.linalg.norm(sc - big_v - s_all[:, None] * all_d, axis=1)
    cos = np.einsum("nd,nd->n", big_v / 2.0, all_d)
    expected = np.flatnonzero((clear_all > small_r * 1.01) & (cos > 0.05))
    assert np.isin(expected, big).all()
    hidden = np.flatnonzero(clear_all < small_r * 0.9)
    assert len(hidden) > 50 and not np.isin(hidden, vis).any()
    # an interpolated lift through the small sphere's image lands on the small sphere
    uv_small, _ = cam.project(sc[None])
    for method in ("linear", "natural"):
        res = lift(method, cam, surface, uv_small)
        assert abs(np.linalg.norm(res.points[0] - sc) - small_r) < 2e-2 * small_r


# ----------------------------------------------------------------------------- interpolants


@pytest.mark.parametrize("method", ["linear", "natural"])
def test_interpolants_reproduce_the_plane(plane, method):
    surface, origin, normal = plane
    cam = make_camera()
    uv = random_pixels(5000, 4)
    res = lift(method, cam, surface, uv)
    assert res.valid.all()
    np.testing.assert_allclose((res.points - origin) @ normal, 0.0, atol=1e-9)
    # inside ũ_t's hull, image-space interpolation is off the perspective-correct lift
    # by a fraction of a pixel on this 0.15-unit grid
    inside = ~res.extrapolated
    assert 0.3 < inside.mean() < 1.0
    back, _ = cam.project(res.points[inside])
    assert np.abs(back - uv[inside]).max() < 0.05


@pytest.mark.parametrize("method", ["linear", "natural"])
def test_interpolants_on_the_sphere(sphere, method):
    surface, c, r, sag = sphere
    cam = make_camera()
    uv = random_pixels(20000, 5)
    exact = lift("raycast", cam, surface, uv)
    res = lift(method, cam, surface, uv)
    # away from the silhouette (view cosine > 0.5) the lift is within 3 sagittas of the
    # sphere and within 0.25 px of the pixel it came from
    p = exact.points
    cosv = np.full(len(uv), -1.0)
    h = exact.valid
    cosv[h] = np.einsum("nd,nd->n", (p[h] - c) / r, (cam.center - p[h]) / np.linalg.norm(
        cam.center - p[h], axis=1, keepdims=True))
    core = cosv > 0.5
    assert core.sum() > 2000 and not res.extrapolated[core].any()
    dist = np.linalg.norm(res.points[core] - c, axis=1)
    assert np.abs(dist - r).max() <= 3.0 * sag
    assert np.abs(cam.project(res.points[core])[0] - uv[core]).max() < 0.25
    # off the body, nearest-neighbour extrapolation returns a visible vertex exactly
    samples = image_samples(cam, surface)
    far = res.extrapolated
    assert far.any()
    _, nearest = samples.tree.query(uv[far])
    np.testing.assert_array_equal(res.points[far], surface.vertices[samples.vertex[nearest]])


def test_samples_are_built_once_per_frame_and_camera(sphere):
    surface, *_ = sphere
    cam = make_camera()
    assert image_samples(cam, surface) is image_samples(cam, surface)
    other = make_camera(eye=(-3.0, 1.0, 9.0))
    assert image_samples(other, surface) is not image_samples(cam, surface)


def _scattered(seed: int, n: int = 400):
    rng = np.random.default_rng(seed)
    return rng, rng.uniform(0.0, 100.0, (n, 2))


@pytest.mark.parametrize("method", ["linear", "natural"])
def test_linear_precision_on_scattered_and_cocircular_samples(method):
    rng, pts = _scattered(6)
    grid = np.stack(np.meshgrid(np.arange(20.0), np.arange(15.0)), -1).reshape(-1, 2) * 5.0
    a, b = rng.normal(size=(2, 3)), rng.normal(size=3)
    for uv in (pts, grid):
        s = ImageSamples.build(uv, uv @ a + b)
        t = s.simplices
        # random points, Delaunay edge midpoints, samples, and (grid) cell centres
        q = np.concatenate([rng.uniform(uv.min(0), uv.max(0), (3000, 2)),
                            0.5 * (uv[t[:, 0]] + uv[t[:, 1]]), uv, uv + 2.5])
        val, outside = s.interpolate(method, q)
        inside = ~outside
        assert inside.mean() > 0.8
        np.testing.assert_allclose(val[inside], q[inside] @ a + b, atol=1e-10)


def test_natural_interpolates_at_samples_and_is_continuous_there():
    rng, pts = _scattered(7)
    vals = rng.normal(size=(len(pts), 2))
    s = ImageSamples.build(pts, vals)
    got, outside = s.interpolate("natural", pts)
    assert not outside.any()
    np.testing.assert_array_equal(got, vals)
    near, _ = s.interpolate("natural", pts + [3e-7, -4e-7])
    assert np.abs(near - vals).max() < 1e-4


def test_natural_matches_voronoi_areas():
    """Sibson weights are the Voronoi area a query steals from each sample (brute force)."""
    rng, pts = _scattered(8, 200)
    ring = np.linspace(-300.0, 400.0, 8)
    frame = np.array([[x, y] for x in ring for y in ring if min(x, y) < 0 or max(x, y) > 100])
    allp = np.concatenate([pts, frame])
    vals = rng.normal(size=(len(allp), 3))

    def areas(points):
        vor = Voronoi(points)
        out = np.zeros(len(points))
        for i, reg in enumerate(vor.point_region):
            cell = vor.regions[reg]
            if not cell or -1 in cell:
                continue
            v = vor.vertices[cell]
            v = v[np.argsort(np.arctan2(*(v - v.mean(0)).T[::-1]))]
            x, y = v.T
            out[i] = 0.5 * abs(np.sum(x * np.roll(y, -1) - y * np.roll(x, -1)))
        return out

    base = areas(allp)
    s = ImageSamples.build(allp, vals)
    for x in rng.uniform(25.0, 75.0, (8, 2)):
        stolen = base - areas(np.concatenate([allp, x[None]]))[:-1]
        stolen[np.abs(stolen) < 1e-9] = 0.0
        expect = stolen @ vals / stolen.sum()
        got, _ = s.interpolate("natural", x[None])
        np.testing.assert_allclose(got[0], expect, atol=1e-10)


@pytest.mark.parametrize("method", ["linear", "natural"])
def test_nearest_neighbour_outside_the_hull(method):
    rng, pts = _scattered(9)
    vals = rng.normal(size=(len(pts), 3))
    s = ImageSamples.build(pts, vals)
    q = np.concatenate([rng.uniform(-50, 150, (2000, 2))])
    far = (q < 0).any(axis=1) | (q > 100).any(axis=1)
    got, outside = s.interpolate(method, q)
    assert outside[far].all()
    nearest = np.argmin(np.linalg.norm(q[outside, None] - pts[None], axis=2), axis=1)
    np.testing.assert_array_equal(got[outside], vals[nearest])


def test_degenerate_sample_sets():
    line = np.stack([np.arange(5.0), np.arange(5.0)], 1)
    s = ImageSamples.build(line, np.arange(5.0))
    got, outside = s.interpolate("natural", np.array([[1.2, 0.9], [10.0, 10.0]]))
    assert outside.all()
    np.testing.assert_array_equal(got[:, 0], [1.0, 4.0])
    none = ImageSamples.build(np.zeros((0, 2)), np.zeros((0, 3)))
    got, _ = none.interpolate("linear", np.array([[1.0, 2.0]]))
    assert np.isnan(got).all()


# ----------------------------------------------------------------------------- errors


def test_unknown_method_is_a_usage_error(plane):
    surface, *_ = plane
    with pytest.raises(UsageError, match="body map 'cubic'"):
        lift("cubic", make_camera(), surface, np.zeros((1, 2)))


@pytest.mark.parametrize(("verts", "faces", "match"), [
    (np.zeros((3, 2)), np.array([[0, 1, 2]]), "shape"),
    (np.zeros((3, 3)), np.array([[0, 1, 3]]), "outside"),
    (np.full((3, 3), np.nan), np.array([[0, 1, 2]]), "not finite"),
    (np.zeros((3, 3)), np.zeros((0, 3), int), "no faces"),
    (np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]]), "integers"),
])
def test_bad_meshes_are_shot_errors(verts, faces, match):
    with pytest.raises(ShotError, match=f"/Body at 1001: .*{match}"):
        BodySurface(verts, faces, name="/Body at 1001")


def test_a_moved_body_is_the_body_built_again():
    """``moved`` (every frame after the first) gives what a new surface of the same mesh
    gives: the same normals and edge neighbours, the neighbours shared, not rebuilt."""
    verts, faces = icosphere(1.0, (0.0, 0.0, 0.0), 2)
    first = BodySurface(verts, faces, name="/Body at 1001")
    bent = verts * np.array([1.3, 0.8, 1.0]) + np.array([0.2, -0.1, 0.4])
    moved, built = first.moved(bent, "/Body at 1002"), BodySurface(bent, faces, name="/Body at 1002")
    assert moved.edge_neighbors is first.edge_neighbors
    np.testing.assert_array_equal(moved.edge_neighbors, built.edge_neighbors)
    np.testing.assert_array_equal(moved.face_normals, built.face_normals)
    np.testing.assert_array_equal(moved.vertices, built.vertices)
    cross = np.cross(bent[faces[:, 1]] - bent[faces[:, 0]], bent[faces[:, 2]] - bent[faces[:, 0]])
    np.testing.assert_allclose(moved.face_normals, cross / np.linalg.norm(cross, axis=1, keepdims=True),
                               rtol=0, atol=1e-15)
    origins, dirs = np.zeros((1, 3)) + [0.0, 0.0, 5.0], np.array([[0.0, 0.0, -1.0]])
    np.testing.assert_allclose(moved.raycast(origins, dirs).points, built.raycast(origins, dirs).points)
    assert moved.name == "/Body at 1002" and first.moved(bent).name == "/Body at 1001"
    with pytest.raises(ShotError, match="/Body at 1003: points must have shape"):
        first.moved(bent[:-1], "/Body at 1003")
    with pytest.raises(ShotError, match="/Body at 1004: 1 points are not finite"):
        first.moved(np.where(np.arange(len(bent))[:, None] == 3, np.nan, bent), "/Body at 1004")


def test_a_degenerate_triangle_has_a_zero_normal():
    verts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    surface = BodySurface(verts, np.array([[0, 1, 2], [0, 1, 3]]))
    np.testing.assert_array_equal(surface.face_normals, [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
