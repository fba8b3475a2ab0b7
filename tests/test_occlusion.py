"""Skin behind occluders and skin out of view (docs/occlusion.md).

The scene tests run the real tracker on a small ``finger-occluded`` shot: a skin-coloured
sphere crosses in front of a flexing finger mid-shot, hiding up to a third of its skin.
Each is scored against the generator's truth, with and without the sphere named in the
request's ``skinTracking:occluders``.
"""

import shutil

import cv2
import numpy as np
import pytest
from pxr import Usd, UsdGeom

from usdskin.errors import EXIT_SHOT
from usdskin.evaluation.scoring import evaluate_layer
from usdskin.pipeline import track_shot
from usdskin.registration.mesh_registration import OUTLIER_SHARE, outlier_weight
from usdskin.synthetic import make_shot
from usdskin.tracking.hidden_skin import SlideFill

#: The test shot: finger-occluded at its full size with 11 frames and one ray per pixel (the
#: crossing keeps its share of the shot). At 384 px the skin's texture is too fine for the
#: plate, nothing tells the sphere from the skin, and main's tracker is not dragged either.
SIZE, FRAMES = 1024, 11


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
def _registered(rng, block: bool, noise: float = 0.02):
    """A textured ``I*`` (normalised: mid-grey ± ~0.15) and a plate showing it, registered;
    with ``block``, something else (an untextured thing, sensor noise normalised up to the
    same contrast) covers a patch of the plate."""
    shape = (80, 120)
    texture = cv2.GaussianBlur(rng.normal(0.0, 1.0, shape).astype(np.float32), (0, 0), 1.5)
    template = 0.5 + 0.15 * texture / texture.std()
    plate = template + rng.normal(0.0, noise, shape)
    if block:
        plate[20:50, 30:70] = 0.5 + 0.15 * rng.normal(0.0, 1.0, (30, 40))
    pix = np.arange(shape[0] * shape[1])
    return template.ravel().astype(np.float64), (template - plate).ravel().astype(np.float64), pix, shape


@pytest.mark.parametrize("noise", [0.02, 0.15])
def test_outlier_weight_leaves_registered_skin_alone(noise):
    t, r, pix, shape = _registered(np.random.default_rng(1), block=False, noise=noise)
    assert outlier_weight(t, r, pix, shape) is None  # plain least squares, clean or noisy plate


def test_outlier_weight_leaves_out_a_covered_patch():
    t, r, pix, shape = _registered(np.random.default_rng(1), block=True)
    w = outlier_weight(t, r, pix, shape)
    assert w is not None
    img = w.reshape(shape)
    assert np.mean(img[25:45, 35:65] == 0.0) > 0.95  # inside the patch: left out
    outside = np.ones(shape, bool)
    outside[10:60, 20:80] = False
    assert np.median(img[outside]) > 0.9 and np.mean(img[outside] == 0) < OUTLIER_SHARE


# ------------------------------------------------------------------ bad occluders
@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("plain"), scene="finger", width=48, height=48, frames=2,
                     supersample=1)


@pytest.mark.parametrize("target, says", [("/World/Nothing", "does not exist"),
                                           ("/World/Camera", "a Camera, not a Mesh")])
def test_a_bad_occluder_is_a_one_line_shot_error(plain, tmp_path, cli, target, says):
    def edit(stage):
        _skin(stage).CreateRelationship("skinTracking:occluders").SetTargets([target])

    shot = _copy(plain, tmp_path, edit)
    out = tmp_path / "out.usda"
    run = cli.inproc("track", shot, "-o", out)
    assert run.code == EXIT_SHOT
    assert "skinTracking:occluders" in run.message and target in run.message and says in run.message
    assert "Traceback" not in run.err and not out.exists()


def test_an_occluder_mesh_is_read_at_every_frame(plain, tmp_path):
    def edit(stage):  # a small square in front of the skin, moving
        mesh = UsdGeom.Mesh.Define(stage, "/World/Card")
        mesh.CreateFaceVertexCountsAttr([4])
        mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
        for f in (1001, 1002):
            mesh.CreatePointsAttr().Set([(0, 0, f - 1001), (1, 0, 0), (1, 1, 0), (0, 1, 0)], f)
        _skin(stage).CreateRelationship("skinTracking:occluders").SetTargets(["/World/Card"])

    from usdskin.usd.shot_reader import ShotReader, find_requests

    reader = ShotReader(_copy(plain, tmp_path, edit))
    req = reader.read_request(find_requests(reader.stage, reader.path)[0])
    assert req.occluder_paths == ("/World/Card",) and req.occluder_point_counts == (4,)
    np.testing.assert_array_equal(np.sort(req.occluder_triangles.ravel()), [0, 0, 1, 2, 2, 3])
    assert reader.occluder_points(req, 1002)[0, 2] == 1.0 and reader.occluder_points(req, 1001)[0, 2] == 0.0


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


@pytest.mark.slow
def test_generator_hides_a_third_of_the_skin_mid_shot(occluded):
    truth = np.load(f"{occluded.truth}/visibility.npy")
    hidden = 1.0 - truth.mean(axis=1) / truth[0].mean()
    assert hidden[0] == 0.0 and hidden[-1] < 0.03
    assert 0.28 < hidden.max() < 0.45
    assert np.sum(hidden > 0.1) >= 3  # the crossing lasts (8 frames of the preset's 25)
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
    assert all_mm[during].max() <= MM_LIMIT_DURING, all_mm[during]
    assert all_mm[after].max() <= MM_LIMIT_AFTER, all_mm[after]


#: The issue's targets: visible vertices' 2D RMSE (px) during and after the crossing, and
#: all vertices' 3D RMSE (mm) during it; after it, within 0.1 mm (this shot's figures and
#: main's, which fails every one: docs/occlusion.md).
PX_LIMIT = 0.35
MM_LIMIT_DURING = 0.30
MM_LIMIT_AFTER = 0.10


# ------------------------------------------------------------------ skin out of view, no occluder
@pytest.fixture(scope="module")
def turning(tmp_path_factory):
    """A small clear shot (no occluder): the finger's far side faces away from the camera."""
    return make_shot(tmp_path_factory.mktemp("turning"), scene="finger", width=96, height=96, frames=4,
                     supersample=1)


def test_skin_out_of_view_without_an_occluder_keeps_its_body_surface_point(turning):
    """Only skin an occluder or the body hides is filled: skin facing away or off the plate
    keeps its body-surface coordinates while the skin in view slides (docs/occlusion.md,
    "Which hidden skin is filled": the fill measured worse there)."""
    from usdskin.pipeline import _setup, _track_frames
    from usdskin.runs.timing import StageTimes
    from usdskin.usd.shot_reader import ShotReader, find_requests

    reader = ShotReader(turning.shot)
    req = reader.read_request(find_requests(reader.stage, reader.path)[0])
    times = StageTimes()
    run = _setup(reader, req, req.frames, times)
    tracker, hidden_rows, slid = run.tracker, 0, 0.0
    before = None
    for _ in _track_frames(reader, run, req.frames, times, start=True):
        after = tracker._anchor_tri.copy(), tracker._anchor_bary.copy()
        if before is not None:
            hidden = ~tracker._visible
            hidden_rows += int(hidden.sum())
            np.testing.assert_array_equal(after[0][hidden], before[0][hidden])
            np.testing.assert_array_equal(after[1][hidden], before[1][hidden])
            slid = max(slid, float(np.abs(after[1][~hidden] - before[1][~hidden]).max()))
        before = after
    assert hidden_rows > 0 and slid > 0  # the shot has skin out of view, and the skin in view slides
