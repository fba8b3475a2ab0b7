"""The atlas lattice that carries the registration's unknowns on dense meshes."""

import numpy as np
import pytest
import scipy.sparse as sp
from test_drift_correction import grid_mesh, shifted, textured

from usdskin.control_grid import BlockPattern, ControlGrid
from usdskin.drift_correction import synthesize
from usdskin.mesh_registration import MeshRegistrar, MeshRegistration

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

