"""The atlas lattice that carries the registration's unknowns on dense meshes."""

import numpy as np
import pytest
import scipy.sparse as sp
from test_drift_correction import grid_mesh, shifted, textured

from usdskin.flow.sampling import sample_bilinear
from usdskin.registration.control_grid import BlockPattern, ControlGrid, bilinear
from usdskin.registration.mesh_registration import MeshRegistrar, MeshRegistration
from usdskin.tracking.drift_correction import synthesize

SIZE = 160
DENSE = 61  # vertices per side over 128 px: ~2.1 px apart, denser than an 8 px lattice


def _dense(shift, noise=0.0, seed=0):
    tex = textured(SIZE, seed)
    pts, tris = grid_mesh(DENSE, 16.0, 144.0)
    plate = shifted(tex, shift)
    if noise:
        plate = plate + np.random.default_rng(seed + 1).normal(scale=noise, size=plate.shape)

    def warp(u):
        return synthesize(u, np.ones(len(u)), tris, pts[tris], tex, (SIZE, SIZE))

    return pts, tris, plate.astype(np.float32), warp


def _inner(pts):
    return np.all((pts > 30) & (pts < 130), axis=1)


def test_block_pattern_laplacian_is_the_graph_laplacian_per_coordinate():
    pts, tris = grid_mesh(5, 0.0, 4.0)
    n = len(pts)
    pattern = BlockPattern(tris, n, np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]))
    got = pattern.matrix(pattern.laplacian).toarray()
    e = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1), axis=0)
    adj = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), (n, n))
    lap = np.diag(np.asarray(adj.sum(1)).ravel()) - adj.toarray()
    np.testing.assert_array_equal(got, np.kron(lap, np.eye(2)))


def test_lattice_reproduces_linear_slide_fields_at_the_vertices():
    """Bilinear interpolation is exact for affine fields: no lattice artefact in a uniform slide."""
    pts, tris = grid_mesh(23, 3.0, 97.0)
    grid = ControlGrid(pts[tris], tris, len(pts), spacing=12.0)
    assert grid.nodes < len(pts)
    const = grid.to_vertices @ np.ones(grid.nodes)
    np.testing.assert_allclose(const, 1.0, atol=1e-12)
    # an affine field given at the nodes' true lattice positions comes back exactly at the vertices
    lattice = _node_positions(grid)
    field = 0.3 * lattice[:, 0] - 0.1 * lattice[:, 1] + 2.0
    np.testing.assert_allclose(grid.to_vertices @ field, 0.3 * pts[:, 0] - 0.1 * pts[:, 1] + 2.0, atol=1e-9)


def _node_positions(grid: ControlGrid) -> np.ndarray:
    """Atlas position of every node, recovered from the cells' corners."""
    pos = np.zeros((grid.nodes, 2))
    cells = np.flatnonzero(grid._cell_index >= 0)
    for lattice_cell in cells:
        cx, cy = lattice_cell % grid.shape[0], lattice_cell // grid.shape[0]
        nodes = grid.cell_nodes[grid._cell_index[lattice_cell]]
        for (dx, dy), node in zip([(0, 0), (1, 0), (0, 1), (1, 1)], nodes, strict=True):
            pos[node] = grid.origin + grid.spacing * np.array([cx + dx, cy + dy])
    return pos


def test_islands_apart_in_the_atlas_share_no_node():
    a_pts, a_tris = grid_mesh(15, 0.0, 40.0)
    b_pts = a_pts + [200.0, 0.0]
    pts = np.concatenate([a_pts, b_pts])
    tris = np.concatenate([a_tris, a_tris + len(a_pts)])
    grid = ControlGrid(pts[tris], tris, len(pts), spacing=10.0)
    w = grid.to_vertices.toarray()
    nodes_a = set(np.flatnonzero(w[: len(a_pts)].any(0)))
    nodes_b = set(np.flatnonzero(w[len(a_pts):].any(0)))
    assert nodes_a and nodes_b and not nodes_a & nodes_b
    assert grid.nodes <= 2 * 36 < np.prod(grid.shape + 1)  # the empty atlas between them has no nodes


@pytest.mark.parametrize(("shift", "noise", "tol"), [((1.3, -0.7), 0.0, 0.1), ((-0.6, 0.9), 0.1, 0.15)])
def test_dense_mesh_is_solved_on_the_lattice_and_recovers_a_known_shift(shift, noise, tol):
    pts, tris, plate, warp = _dense(shift, noise)
    reg = MeshRegistrar(tris, len(pts), pts[tris])
    uv, has_data = reg.register(warp, plate, pts, np.ones(len(pts), bool), MeshRegistration(grid_px=8.0))
    assert reg.grid is not None and reg.grid.nodes < len(pts) / 6
    inner = _inner(pts)
    assert has_data[inner].all()
    err = np.sqrt(np.mean(np.sum((uv - pts - np.asarray(shift))[inner] ** 2, axis=1)))
    assert err < tol, err


def test_lattice_gate_leaves_pure_noise_alone():
    pts, tris, plate, warp = _dense((0.0, 0.0), noise=0.15, seed=4)
    reg = MeshRegistrar(tris, len(pts), pts[tris])
    uv, _ = reg.register(warp, plate, pts, np.ones(len(pts), bool), MeshRegistration(grid_px=8.0))
    assert reg.grid is not None
    np.testing.assert_array_equal(uv, pts)


def test_a_mesh_coarser_than_the_lattice_keeps_one_unknown_per_vertex():
    pts, tris = grid_mesh(17, 16.0, 144.0)  # 8 px apart
    reg = MeshRegistrar(tris, len(pts), pts[tris])
    assert reg.control_grid(pts, 8.0) is None
    assert reg.control_grid(pts * 0 + 1, 100.0) is None  # decided once, for the whole shot


def test_the_lattice_has_enough_cells_across_a_small_skin():
    """A 10 px lattice over a 128 px skin would be too coarse: it shrinks to 128 / 20 px."""
    pts, tris = grid_mesh(DENSE, 16.0, 144.0)
    grid = MeshRegistrar(tris, len(pts), pts[tris]).control_grid(pts, 10.0)
    assert grid is not None and grid.spacing == pytest.approx(128.0 / 20, rel=1e-3)


def test_lattice_spacing_must_be_positive():
    pts, tris = grid_mesh(5, 0.0, 4.0)
    with pytest.raises(ValueError, match="spacing"):
        ControlGrid(pts[tris], tris, len(pts), spacing=0.0)



def test_samples_and_chord_residual_match_their_definitions():
    """The compiled per-pixel passes equal the lattice's definitions written out in numpy:
    cells and bilinear weights of ``locate``; the residual ``template - I(x + J s(x))``
    with ``I`` read bilinearly in float64 (clamped at the border); ``b = Σ (w_a J ∇I) r``."""
    pts, tris, plate, _ = _dense((0.0, 0.0))
    grid = ControlGrid(pts[tris], tris, len(pts), 8.0)
    rng = np.random.default_rng(2)
    texel = rng.uniform(10, 150, size=(500, 2))
    texel[0] = [-50.0, -50.0]  # beyond the atlas: clamped into the corner cell, as locate does
    samples, inside = grid.samples(texel)
    cell, frac = grid.locate(texel)
    np.testing.assert_array_equal(inside, cell >= 0)
    np.testing.assert_array_equal(samples.cell, cell[inside])
    np.testing.assert_allclose(samples.weights, bilinear(frac[inside]), rtol=0, atol=1e-15)

    m = len(samples.cell)
    slide = rng.normal(scale=0.5, size=(grid.nodes, 2))
    pixel_jac = rng.normal(size=(m, 2, 2)) + 2 * np.eye(2)
    centres = texel[inside] + 0.25
    centres[0] = [-40.0, 500.0]  # read past the border: clamped
    template = rng.uniform(size=m)
    grad = rng.normal(size=(m, 2))
    r, rhs = grid.chord_residual(samples, slide, pixel_jac, centres, plate, template, grad)
    s_px = np.einsum("ma,mac->mc", samples.weights, slide[grid.cell_nodes[samples.cell]])
    moved = centres + np.einsum("mij,mj->mi", pixel_jac, s_px)
    want_r = template - sample_bilinear(plate.astype(np.float64), moved)
    np.testing.assert_allclose(r, want_r, rtol=0, atol=1e-6)
    want_b = np.zeros(2 * grid.nodes)
    nodes = grid.cell_nodes[samples.cell]
    for a in range(4):
        for c in range(2):
            np.add.at(want_b, 2 * nodes[:, a] + c, samples.weights[:, a] * grad[:, c] * r)
    np.testing.assert_allclose(rhs, want_b, rtol=1e-12, atol=1e-12)


def test_the_registration_reports_how_well_it_fits():
    """``last_fit`` is the agreement the frame guard would measure with a warp of its own
    at the registered positions, and it tells a matching plate from an unrelated one."""
    from usdskin.tracking.frame_quality import agreement

    pts, tris, plate, warp = _dense((1.1, -0.6), noise=0.05)
    reg = MeshRegistrar(tris, len(pts), pts[tris])
    uv, _ = reg.register(warp, plate, pts, np.ones(len(pts), bool), MeshRegistration(grid_px=8.0))
    fit = reg.last_fit
    synth = warp(uv)
    assert fit is not None and fit.pixels > 5000
    # the plate read between pixels averages some of its noise: the fit reads a little higher
    # (0.966 against 0.925 here; equal to 1e-3 on a clean plate)
    assert 0.0 <= fit.agreement - agreement(synth.image, synth.covered, plate) < 0.05
    assert fit.agreement > 0.8
    assert abs(fit.plate_mean - float(plate[synth.covered].mean())) < 0.02
    assert abs(fit.texture_mean - float(synth.image[synth.covered].mean())) < 0.02
    other = textured(SIZE, seed=9)  # another skin altogether
    reg.register(warp, other, pts, np.ones(len(pts), bool), MeshRegistration(grid_px=8.0))
    assert reg.last_fit.agreement < 0.3


def test_a_skin_band_thinner_than_the_old_erosion_still_registers():
    """Skin seen edge-on is a band a few pixels wide on the plate; on the lattice its border
    pixels take part (an erosion of 2 px, as per-vertex unknowns keep, would leave none)."""
    tex = textured(SIZE, 3)
    xs, ys = np.meshgrid(np.linspace(20.0, 140.0, 61), np.linspace(78.0, 81.0, 4))
    pts = np.stack([xs, ys], -1).reshape(-1, 2)
    i = np.arange(pts.shape[0]).reshape(4, 61)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    plate = shifted(tex, (1.2, 0.0)).astype(np.float32)

    def warp(u):
        return synthesize(u, np.ones(len(u)), tris, pts[tris], tex, (SIZE, SIZE))

    reg = MeshRegistrar(tris, len(pts), pts[tris])
    uv, has_data = reg.register(warp, plate, pts, np.ones(len(pts), bool), MeshRegistration(grid_px=8.0))
    assert reg.grid is not None
    middle = (pts[:, 0] > 40) & (pts[:, 0] < 120)
    assert has_data[middle].all()
    assert abs(float(np.median((uv - pts)[middle, 0])) - 1.2) < 0.2
    # without the border (the tracker's choice at a reduced flow resolution) nothing is left of it
    again = MeshRegistrar(tris, len(pts), pts[tris])
    uv, has_data = again.register(warp, plate, pts, np.ones(len(pts), bool),
                                  MeshRegistration(grid_px=8.0, border=False))
    assert not has_data.any() and np.array_equal(uv, pts)
