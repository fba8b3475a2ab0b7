"""The whole tracker on generated shots with known truth (plates ray cast, not warped)."""

import numpy as np
import pytest

from usdskin.evaluation.scoring import evaluate_layer
from usdskin.pipeline import track_shot
from usdskin.synthetic import make_shot

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def finger(tmp_path_factory):
    root = tmp_path_factory.mktemp("finger")
    return make_shot(str(root), scene="finger", width=128, height=128, frames=8, seed=1)


def _run(shot, out, **overrides):
    track_shot(shot.shot, str(out), overrides=overrides or None)
    return evaluate_layer(str(out), shot.truth)


def test_tracking_recovers_the_slide(finger, tmp_path):
    rows = _run(finger, tmp_path / "out.usda")
    px = np.array([r.px_rmse for r in rows])
    base = np.array([r.baseline_px_rmse for r in rows])
    assert px[0] == pytest.approx(0.0, abs=1e-4)  # u_0 = P(x̃_0)
    # measured 0.95 px against 4.38 px at the last frame, 0.44 against 1.81 on average
    assert px[-1] < 0.35 * base[-1]
    assert px[1:].mean() < 0.4 * base[1:].mean()
    mm = np.array([r.mm_rmse for r in rows])
    assert np.all(np.isfinite(mm))
    assert mm[1:].mean() < 0.4 * np.array([r.baseline_mm_rmse for r in rows])[1:].mean()


def test_without_drift_correction_the_skin_follows_the_body(finger, tmp_path):
    """With the body predictor and no correction, nothing measures the slide: the result
    is the body-attached baseline, to float32 precision."""
    rows = _run(finger, tmp_path / "nodrift.usda", drift_correction=False)
    for r in rows:
        assert r.px_rmse == pytest.approx(r.baseline_px_rmse, abs=2e-3)


def test_tracking_is_deterministic(finger, tmp_path):
    a, b = tmp_path / "a.usda", tmp_path / "b.usda"
    track_shot(finger.shot, str(a))
    track_shot(finger.shot, str(b))
    strip = [ln for ln in a.read_text().splitlines() if "tmp" not in ln]
    assert strip == [ln for ln in b.read_text().splitlines() if "tmp" not in ln]


def test_still_shot_stays_put(tmp_path):
    """No body motion, no slide, no noise: the tracker must not invent motion. What it
    finds is the disagreement between the ray-cast, lit plate and the warped atlas
    (measured 0.157 px at 128 px, 0.067 px at 256 px)."""
    shot = make_shot(str(tmp_path / "still"), scene="finger", width=128, height=128, frames=3, seed=2,
                     slide_scale=0.0, body_motion_scale=0.0, noise=0.0)
    rows = _run(shot, tmp_path / "still.usda")
    assert max(r.px_rmse for r in rows) < 0.25


def test_skin_slides_where_the_normals_turn_sideways(tmp_path):
    """The eye-region scene, small: the lid skin at the socket's side, whose normals point
    far to the side (|n_x| near 0.9), slides with the rest. With a tangent frame that switches
    axis there (n × x̂ switching to n × ŷ at |n_x| = 0.9) the vertices there keep 114 % of
    their slide as error at the fullest frame; with the one-axis frame, 32 %."""
    from usdskin.evaluation.scoring import Truth, evaluate

    shot = make_shot(str(tmp_path / "eye"), preset="eye-region", width=512, height=320, frames=12,
                     renderer="raycast", texture_source="procedural", supersample=1, seed=1)
    track_shot(shot.shot, str(tmp_path / "eye.usda"))
    truth = Truth.load(shot.truth)
    ev = evaluate(str(tmp_path / "eye.usda"), shot.truth, truth=truth)
    k = int(np.argmax([np.linalg.norm(truth.uv[i] - truth.uv[0], axis=1).mean() for i in ev.indices]))
    uv, _ = truth.cameras[ev.indices[k]].project(ev.points[k])
    error = np.linalg.norm(uv - truth.uv[ev.indices[k]], axis=1)
    slide = np.linalg.norm(truth.uv[ev.indices[k]] - truth.uv[0], axis=1)
    sliding = truth.visible[ev.indices[k]] & (slide > 2.0)
    assert sliding.sum() > 500
    assert np.max(error[sliding] / slide[sliding]) < 0.6


@pytest.mark.parametrize(
    ("overrides", "bound"),
    [({"body_map": "natural"}, 0.5), ({"body_map": "linear"}, 0.5),
     ({"prediction": "flow"}, 1.0),
     ({"prediction": "flow", "correction": "flow", "flow": "klt"}, 1.0),
     # the paper's pipeline with Farneback flow ends worse than the baseline here (5.6 px
     # against 4.4): measured, not hidden; it must still run and stay finite
     ({"prediction": "flow", "correction": "flow", "flow": "farneback"}, None)],
    ids=["natural", "linear", "flow-prediction", "klt", "farneback"],
)
def test_every_selectable_method_tracks(finger, tmp_path, overrides, bound):
    """The paper's alternatives run end to end and stay finite."""
    rows = _run(finger, tmp_path / "alt.usda", **overrides)
    assert all(np.isfinite(r.mm_rmse) for r in rows)
    if bound is not None:
        assert rows[-1].px_rmse < bound * rows[-1].baseline_px_rmse


def test_compiled_visibility_and_lift_checks_match_their_definitions():
    from usdskin.tracking.tracker import _facing, _same_distance

    rng = np.random.default_rng(5)
    center = np.array([0.3, -1.0, 8.0])
    pts = rng.normal(size=(500, 3))
    normals = rng.normal(size=(40, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    tri = rng.integers(0, 40, 500)
    got = np.empty(500, bool)
    _facing(center, pts, normals, tri, 0.05, got)
    to_cam = center - pts
    want = np.einsum("ij,ij->i", normals[tri], to_cam) > 0.05 * np.linalg.norm(to_cam, axis=1)
    np.testing.assert_array_equal(got, want)
    assert 0.2 < got.mean() < 0.8
    hit = pts + rng.normal(scale=0.05, size=pts.shape)
    hit[:5] = np.nan
    got = np.empty(500, bool)
    _same_distance(center, hit, pts, 0.02, np.zeros(500), got)
    d_hit, d_anchor = np.linalg.norm(hit - center, axis=1), np.linalg.norm(pts - center, axis=1)
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(got, np.abs(d_hit - d_anchor) <= d_anchor * 0.02)
    assert not got[:5].any() and got.any() and not got.all()
    slack = rng.uniform(0.0, 0.02, 500)  # a fast slide's own depth change widens each point's test
    wide = np.empty(500, bool)
    _same_distance(center, hit, pts, 0.02, slack, wide)
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(wide, np.abs(d_hit - d_anchor) <= d_anchor * (0.02 + slack))
    assert np.all(wide >= got) and wide.sum() > got.sum()


def test_each_frame_s_body_is_freed_when_the_frame_ends(finger, tmp_path):
    """Nothing a frame builds (its body, BVH, views, rasters) may outlive it through a reference
    cycle: with Python's cycle collector off, a run holds only the first frame's body and the
    current one. A cycle between the body and its view from the camera held every frame's until a
    full collection, and a 1,000-frame run peaked ~20 % above a 100-frame one (docs/farm.md)."""
    import gc

    from usdskin.geometry.body_surface import BodySurface

    def bodies() -> int:  # of this process: other tests' fixtures may hold some
        return sum(isinstance(o, BodySurface) for o in gc.get_objects())

    alive: list[int] = []

    def on_frame(prim, k, total, res):
        if k == total:
            alive.append(bodies())

    gc.collect()
    gc.disable()
    try:
        before = bodies()
        track_shot(finger.shot, str(tmp_path / "out.usda"), on_frame=on_frame)
    finally:
        gc.enable()
    assert alive and alive[0] - before <= 2, (before, alive)
