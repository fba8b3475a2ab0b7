"""The mesh registration (the default corrective step) on images with a known answer."""

import numpy as np
import pytest
from test_drift_correction import grid_mesh, shifted, textured

from usdskin.registration.mesh_registration import MeshRegistrar, MeshRegistration, add_slide
from usdskin.tracking.drift_correction import synthesize

SIZE = 160


def _setup(shift, noise=0.0, seed=0, shading=None):
    tex = textured(SIZE, seed)
    pts, tris = grid_mesh(17, 16.0, 144.0)
    plate = shifted(tex, shift)
    if shading is not None:
        plate = plate * shading
    if noise:
        plate = plate + np.random.default_rng(seed + 1).normal(scale=noise, size=plate.shape)
    plate = plate.astype(np.float32)

    def warp(u):
        return synthesize(u, np.ones(len(u)), tris, pts[tris], tex, (SIZE, SIZE))

    return pts, tris, plate, warp


def _inner(pts):
    return np.all((pts > 30) & (pts < 130), axis=1)


@pytest.mark.parametrize(("shift", "noise", "tol"), [((1.3, -0.7), 0.0, 0.1), ((-0.6, 0.9), 0.1, 0.2)])
def test_recovers_a_known_shift(shift, noise, tol):
    pts, tris, plate, warp = _setup(shift, noise)
    reg = MeshRegistrar(tris, len(pts))
    uv, has_data = reg.register(warp, plate, pts, np.ones(len(pts), bool), MeshRegistration())
    d = (uv - pts)[_inner(pts)]
    assert has_data[_inner(pts)].all()
    err = np.sqrt(np.mean(np.sum((d - np.asarray(shift)) ** 2, axis=1)))
    assert err < tol, err


def test_no_motion_under_noise_is_not_invented():
    """The significance gate: fitting noise alone must leave the points where they were."""
    pts, tris, plate, warp = _setup((0.0, 0.0), noise=0.15, seed=4)
    reg = MeshRegistrar(tris, len(pts))
    uv, _ = reg.register(warp, plate, pts, np.ones(len(pts), bool), MeshRegistration())
    np.testing.assert_array_equal(uv, pts)
    ungated = MeshRegistration(significance=0.0)
    uv2, _ = reg.register(warp, plate, pts, np.ones(len(pts), bool), ungated)
    assert np.abs(uv2 - pts).max() > 0  # without the gate the noise does move them


def test_inactive_vertices_do_not_move_and_a_smooth_ramp_does_not_bias():
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    pts, tris, plate, warp = _setup((0.8, 0.4), shading=0.4 + 0.5 * xx / SIZE)
    active = np.ones(len(pts), bool)
    active[::7] = False
    reg = MeshRegistrar(tris, len(pts))
    uv, _ = reg.register(warp, plate, pts, active, MeshRegistration())
    np.testing.assert_array_equal(uv[~active], pts[~active])
    inner = _inner(pts) & active
    assert np.sqrt(np.mean(np.sum((uv - pts - [0.8, 0.4])[inner] ** 2, axis=1))) < 0.15


def test_tangent_jacobian_maps_slide_to_pixels():
    """With J = 2·I (2 px per scene unit) the unknowns are in scene units, the result in px."""
    pts, tris, plate, warp = _setup((1.0, 0.5))
    reg = MeshRegistrar(tris, len(pts))
    jac = np.broadcast_to(2.0 * np.eye(2), (len(pts), 2, 2))
    uv, _ = reg.register(warp, plate, pts, np.ones(len(pts), bool), MeshRegistration(), jac)
    d = (uv - pts)[_inner(pts)]
    assert np.sqrt(np.mean(np.sum((d - [1.0, 0.5]) ** 2, axis=1))) < 0.1


def test_a_slide_moves_the_active_vertices_by_their_jacobian():
    """``add_slide``: ``uv += J · slide`` where the vertex is active and the step finite;
    every other vertex keeps its position."""
    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 100, size=(50, 2))
    jac = rng.normal(size=(50, 2, 2))
    slide = rng.normal(size=(50, 2))
    slide[4] = np.nan
    jac[9, 1, 0] = np.inf
    active = rng.random(50) > 0.3
    active[[4, 9]] = True
    want = uv.copy()
    step = np.einsum("nij,nj->ni", jac, slide)
    move = active & np.isfinite(step).all(axis=1)
    want[move] += step[move]
    got = uv.copy()
    add_slide(got, jac, slide, active)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got[~move], uv[~move])
    assert move.sum() > 20 and not move[4] and not move[9]
