"""Skin behind occluders and skin out of view (docs/occlusion.md).

The scene tests run the real tracker on a small ``finger-occluded`` shot: a skin-coloured
sphere crosses in front of a flexing finger mid-shot, hiding up to a third of its skin.
Each is scored against the generator's truth, with and without the sphere named in the
request's ``skinTracking:occluders``.
"""

import shutil

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from usdskin.evaluation import evaluate_layer
from usdskin.hidden_skin import SlideFill
from usdskin.mesh_registration import OUTLIER_SHARE, outlier_weight
from usdskin.pipeline import track_shot
from usdskin.synthetic import make_shot

#: The test shot: finger-occluded shrunk (the crossing keeps its share of the shot).
SIZE, FRAMES = 384, 17


def grid_mesh(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(nx*ny, 2)`` on the unit lattice and its triangles."""
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
    pts = np.stack([x.ravel(), y.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    v = (i * nx + j).ravel()
    tris = np.concatenate([np.stack([v, v + 1, v + nx + 1], 1), np.stack([v, v + nx + 1, v + nx], 1)])
    return pts, tris


# ------------------------------------------------------------------ the membrane fill
def test_fill_reproduces_a_linear_slide_under_a_hole():
    pts, tris = grid_mesh(12, 10)
    slide = np.column_stack([0.3 * pts[:, 0] - 0.1 * pts[:, 1], 0.05 * pts[:, 1], np.zeros(len(pts))])
    hole = (np.abs(pts[:, 0] - 5.5) < 3) & (np.abs(pts[:, 1] - 4.5) < 3)
    filled = SlideFill(tris, len(pts)).fill(~hole, np.where(hole[:, None], 99.0, slide))
    # the uniform Laplacian is exact for a linear field on a regular lattice's interior
    np.testing.assert_allclose(filled[hole], slide[hole], atol=1e-5)
    np.testing.assert_array_equal(filled[~hole], slide[~hole])


def test_fill_is_reused_for_one_pattern_and_gives_no_slide_where_nothing_is_seen():
    pts, tris = grid_mesh(6, 6)
    far = np.concatenate([tris, grid_mesh(3, 3)[1] + len(pts)])  # a second, unconnected patch
    fill = SlideFill(far, len(pts) + 9)
    known = np.r_[np.ones(len(pts), bool), np.zeros(9, bool)]
    known[14] = False
    values = np.ones((len(known), 2))
    out = fill.fill(known, values)
    np.testing.assert_allclose(out[14], [1.0, 1.0], atol=1e-5)  # the neighbours' slide
    np.testing.assert_allclose(out[len(pts):], 0.0, atol=1e-9)  # the unseen patch follows the body
    factor = fill._factor
    fill.fill(known, 2 * values)
    assert fill._factor is factor  # one factorisation per visibility pattern


# ------------------------------------------------------------------ the robust weight
def _residual_image(rng, block: bool) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    shape = (80, 120)
    r = rng.normal(0.0, 0.05, shape)
    if block:  # something covering a patch: its residual stays large whatever the slide
        r[20:50, 30:70] = rng.normal(0.0, 0.25, (30, 40))
    pix = np.arange(shape[0] * shape[1])
    return r.ravel(), pix, shape


def test_outlier_weight_leaves_plain_residuals_alone():
    rng = np.random.default_rng(1)
    r, pix, shape = _residual_image(rng, block=False)
    assert outlier_weight(r, pix, shape) is None


def test_outlier_weight_leaves_out_a_covered_patch():
    rng = np.random.default_rng(1)
    r, pix, shape = _residual_image(rng, block=True)
    w = outlier_weight(r, pix, shape)
    assert w is not None
    img = w.reshape(shape)
    assert np.mean(img[25:45, 35:65] == 0.0) > 0.95  # inside the patch: left out
    outside = np.ones(shape, bool)
    outside[10:60, 20:80] = False
    assert np.median(img[outside]) > 0.7 and np.mean(img[outside] == 0) < OUTLIER_SHARE


# ------------------------------------------------------------------ the shot
@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("occluded"), preset="finger-occluded", width=SIZE, height=SIZE,
                     frames=FRAMES, supersample=1)


def _copy(shot, tmp_path, edit=None) -> str:
    root = tmp_path / "copy"
    shutil.copytree(shot.root, root)
    path = str(root / "shot" / "shot.usda")
    if edit is not None:
        stage = Usd.Stage.Open(path)
        edit(stage)
        stage.GetRootLayer().Save()
    return path


def _skin(stage):
    return next(p for p in stage.Traverse() if p.GetName() == "Skin")


def _no_occluders(stage):
    _skin(stage).RemoveProperty("skinTracking:occluders")


def test_generator_hides_a_third_of_the_skin_mid_shot(occluded):
    truth = np.load(f"{occluded.truth}/visibility.npy")
    hidden = 1.0 - truth.mean(axis=1) / truth[0].mean()
    assert hidden[0] == 0.0 and hidden[-1] < 0.03
    assert 0.28 < hidden.max() < 0.45
    assert np.sum(hidden > 0.1) >= 4  # the crossing lasts (8 frames at 25 frames)
    stage = Usd.Stage.Open(occluded.shot)
    targets = _skin(stage).GetRelationship("skinTracking:occluders").GetTargets()
    assert len(targets) == 1
    sphere = UsdGeom.Mesh(stage.GetPrimAtPath(targets[0]))
    assert sphere.GetPointsAttr().GetNumTimeSamples() == FRAMES


@pytest.fixture(scope="module")
def tracked(occluded, tmp_path_factory):
    """``{"occluders": rows, "plates only": rows}``: the shot tracked with and without the
    sphere named in the request (the plates are the same)."""
    out = {}
    for name, edit in (("occluders", None), ("plates only", _no_occluders)):
        tmp = tmp_path_factory.mktemp(name.replace(" ", "_"))
        shot = _copy(occluded, tmp, edit)
        layer = str(tmp / "out.usda")
        track_shot(shot, layer)
        out[name] = (layer, evaluate_layer(layer, occluded.truth))
    return out


def _crossing(occluded):
    truth = np.load(f"{occluded.truth}/visibility.npy")
    hidden = 1.0 - truth.mean(axis=1) / truth[0].mean()
    during = np.flatnonzero(hidden > 0.05)
    return during, np.arange(during[-1] + 1, FRAMES)


@pytest.mark.slow
def test_occluded_vertices_are_not_visible_in_the_output(occluded, tracked):
    layer, _ = tracked["occluders"]
    truth = np.load(f"{occluded.truth}/visibility.npy")
    stage = Usd.Stage.Open(layer)
    prim = next(p for p in stage.Traverse() if p.GetName() == "Skin_tracked")
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("skinTracking:visible")
    during, _ = _crossing(occluded)
    for k in during:
        vis = np.array(pv.Get(stage.GetStartTimeCode() + k), bool)
        behind = ~truth[k] & truth[0]  # hidden by the sphere, not by the body
        assert behind.any()
        assert np.mean(vis[behind]) < 0.1, k


@pytest.mark.slow
@pytest.mark.parametrize("how", ["occluders", "plates only"])
def test_visible_skin_is_not_dragged_by_the_occluder(occluded, tracked, how):
    _, rows = tracked[how]
    during, after = _crossing(occluded)
    px = np.array([r.px.rmse for r in rows])
    assert px[during].max() <= PX_LIMIT, px[during]
    assert px[after].max() <= PX_LIMIT, px[after]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["occluders", "plates only"])
def test_hidden_skin_moves_with_the_skin_around_it(occluded, tracked, how):
    _, rows = tracked[how]
    during, after = _crossing(occluded)
    all_mm = np.array([r.all_mm.rmse for r in rows])
    assert all_mm[during].max() <= MM_LIMIT, all_mm[during]
    assert all_mm[after[3:]].max() <= MM_LIMIT, all_mm[after]


#: Limits of the scene tests (this test shot's figures: docs/occlusion.md).
PX_LIMIT = 0.3
MM_LIMIT = 0.1
