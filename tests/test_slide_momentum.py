"""The slide's motion prior (``skinTracking:slideMomentum``): its formula on a body with a known
motion, its memory through the tracker's state and checkpoints, and its setting end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pxr import Usd

from usdskin.body_surface import BodySurface
from usdskin.camera import PinholeCamera
from usdskin.config import TrackingConfig
from usdskin.errors import UsageError
from usdskin.pipeline import track_shot
from usdskin.slide_momentum import R_MAX, SlideMomentum
from usdskin.synthetic import make_shot

# a flat body (z = 0) seen face-on from z = 10, and a 5 x 5 skin grid on it
BODY = BodySurface(np.array([[-5.0, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]]),
                   np.array([[0, 1, 2], [0, 2, 3]]))
CAM = PinholeCamera(np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 10], [0, 0, 0, 1]]),
                    50.0, 36.0, 36.0, 0.0, 0.0, 256, 256)
_g = np.linspace(-1.0, 1.0, 5)
SKIN = np.stack(np.meshgrid(_g, _g), -1).reshape(-1, 2)
SKIN = np.column_stack([SKIN, np.zeros(len(SKIN))])
_i = np.arange(25).reshape(5, 5)
TRIS = np.concatenate([np.stack([_i[:-1, :-1].ravel(), _i[:-1, 1:].ravel(), _i[1:, 1:].ravel()], 1),
                       np.stack([_i[:-1, :-1].ravel(), _i[1:, 1:].ravel(), _i[1:, :-1].ravel()], 1)])
ON_BODY = np.zeros(len(SKIN), np.int64)
ALL = np.ones(len(SKIN), bool)
MOVE = np.array([0.2, 0.0, 0.0])  # the body's motion per frame at every vertex
SLIDE = np.array([0.0, 0.05, 0.0])  # the slide the registration found on the second frame


def _after_one_frame(gain: float, tracked: np.ndarray = ALL) -> tuple[SlideMomentum, np.ndarray]:
    """The prior after frame 2, whose skin slid by SLIDE while the body moved by MOVE."""
    prior = SlideMomentum(TRIS, SKIN, gain)
    prior.reset(SKIN)
    anchor = SKIN + MOVE
    assert prior.predict(CAM, BODY, anchor, ON_BODY, ALL) is None  # nothing known yet
    points = anchor + SLIDE
    prior.observe(points, anchor, tracked)
    np.testing.assert_allclose(prior.motion, np.broadcast_to(MOVE, SKIN.shape))
    return prior, points


@pytest.mark.parametrize(("body_step", "expected_ratio"), [
    (1.0, 1.0),  # the body moves on as before: the slide goes on
    (-1.0, -1.0),  # it turns back: so does the slide
    (0.5, 0.5),  # it slows down
    (3.0, R_MAX),  # a jump is clipped
])
def test_the_slide_continues_as_the_body_moves_on(body_step: float, expected_ratio: float) -> None:
    prior, points = _after_one_frame(0.5)
    anchor = points + body_step * MOVE  # the body carries the points it holds
    pred = prior.predict(CAM, BODY, anchor, ON_BODY, ALL)
    np.testing.assert_allclose(pred, anchor + 0.5 * expected_ratio * SLIDE, atol=1e-9)


def test_a_still_body_predicts_nothing() -> None:
    prior, points = _after_one_frame(0.7)
    assert prior.predict(CAM, BODY, points.copy(), ON_BODY, ALL) is None


def test_a_vertex_not_seen_takes_its_neighbours_slide() -> None:
    unseen = ALL.copy()
    unseen[12] = False  # the grid's centre
    prior, points = _after_one_frame(1.0, unseen)
    assert not prior.slide[12].any()  # its own slide was not observed
    anchor = points + MOVE
    pred = prior.predict(CAM, BODY, anchor, ON_BODY, unseen)
    np.testing.assert_allclose(pred[12], anchor[12] + SLIDE, atol=1e-9)


def test_the_spread_favours_skin_seen_face_on() -> None:
    prior = SlideMomentum(TRIS, SKIN, 1.0)
    values = np.zeros((len(SKIN), 3))
    values[:, 0] = np.arange(len(SKIN))
    weight = np.full(len(SKIN), 1e-6)
    weight[0] = 1.0  # one corner seen face-on, the rest nearly edge-on
    out = prior.spread(values, weight)
    np.testing.assert_allclose(out[[1, 5, 6], 0], 0.0, atol=1e-3)  # its neighbours take its value, 0
    assert out[24, 0] > 10  # the far corner is averaged among its own kind: the spread is local


def test_the_memory_survives_export_and_import() -> None:
    prior, points = _after_one_frame(0.6)
    again = SlideMomentum(TRIS, SKIN, 0.6)
    again.load(prior.state())
    anchor = points + MOVE
    np.testing.assert_array_equal(again.predict(CAM, BODY, anchor, ON_BODY, ALL),
                                  prior.predict(CAM, BODY, anchor, ON_BODY, ALL))
    assert SlideMomentum(TRIS, SKIN, 0.0).state() == {}  # off: nothing to save


@pytest.mark.parametrize("gain", [-0.1, 1.5, float("nan")])
def test_the_gain_must_be_a_fraction(gain: float) -> None:
    with pytest.raises(UsageError, match="slide momentum must be in"):
        TrackingConfig(slide_momentum=gain)


def test_tracking_with_the_prior_records_it_and_resumes_to_the_same_bytes(tmp_path) -> None:
    shot = make_shot(tmp_path / "shot", scene="finger", width=128, height=96, frames=12, seed=1,
                     supersample=1, body_resolution=(24, 32))
    on = dict(slide_momentum=0.7)
    full, plain = str(tmp_path / "full.usda"), str(tmp_path / "plain.usda")
    track_shot(shot.shot, full, overrides=on, checkpoint_every=0)
    track_shot(shot.shot, plain, checkpoint_every=0)
    stage = Usd.Stage.Open(full)
    recorded = [p.GetAttribute("skinTracking:slideMomentum").Get() for p in stage.Traverse()
                if p.GetAttribute("skinTracking:slideMomentum").HasAuthoredValue()]
    assert recorded == [pytest.approx(0.7)]
    assert Path(full).read_bytes() != Path(plain).read_bytes()  # the prior moved the skin

    def stop_at(prim, done, total, res):  # noqa: ARG001
        if done == 9:
            raise KeyboardInterrupt

    out = str(tmp_path / "resumed.usda")
    with pytest.raises(KeyboardInterrupt):
        track_shot(shot.shot, out, overrides=on, checkpoint_every=4, on_frame=stop_at)
    track_shot(shot.shot, out, overrides=on, resume=True)
    assert Path(out).read_bytes() == Path(full).read_bytes()


def test_the_shot_can_ask_for_the_prior(tmp_path) -> None:
    """``skinTracking:slideMomentum`` authored on the request prim is used and recorded, as the
    command-line flag is; the flag still wins over it."""
    from usdskin.shot_reader import find_requests

    shot = make_shot(tmp_path / "shot", scene="finger", width=96, height=72, frames=4, seed=2,
                     supersample=1, body_resolution=(16, 24))
    stage = Usd.Stage.Open(shot.shot)
    request = find_requests(stage, shot.shot)[0]
    request.GetAttribute("skinTracking:slideMomentum").Set(0.4)
    stage.GetRootLayer().Save()

    def recorded(path: str) -> list[float]:
        out = Usd.Stage.Open(path)
        return [p.GetAttribute("skinTracking:slideMomentum").Get() for p in out.Traverse()
                if p.GetName().endswith("_tracked")]

    asked, flagged = str(tmp_path / "asked.usda"), str(tmp_path / "flagged.usda")
    track_shot(shot.shot, asked, checkpoint_every=0)
    track_shot(shot.shot, flagged, overrides=dict(slide_momentum=0.0), checkpoint_every=0)
    assert recorded(asked) == [pytest.approx(0.4)]
    assert recorded(flagged) == [0.0]

