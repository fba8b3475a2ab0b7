"""The automatic flow scale: chosen from the first plate's size when nothing sets one,
recorded as chosen, and never over a value the shot or the command line gives."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
from conftest import REFERENCE, TRACKED
from pxr import Usd

from usdskin.config import AUTO_FLOW_PIXELS, TrackingConfig, auto_flow_scale
from usdskin.errors import EXIT_OK, EXIT_USAGE, UsageError
from usdskin.media.image_io import image_size, write_image
from usdskin.pipeline import _setup
from usdskin.runs.timing import StageTimes
from usdskin.usd.shot_reader import ShotReader


@pytest.mark.parametrize(("size", "scale"), [
    ((128, 96), 1.0), ((1024, 1024), 1.0), ((2048, 1556), 1.0), ((AUTO_FLOW_PIXELS, 1440), 1.0),
    ((AUTO_FLOW_PIXELS + 1, 1440), 0.5), ((3840, 2160), 0.5), ((4096, 3112), 0.5), ((2160, 3840), 0.5),
    ((5200, 3000), 0.25), ((8192, 4320), 0.25), ((10300, 100), 0.125),
])
def test_auto_scale_keeps_the_long_side_within_the_limit_by_powers_of_two(size, scale):
    assert auto_flow_scale(*size) == scale
    assert max(size) * scale <= AUTO_FLOW_PIXELS < max(size) * scale * 2 or scale == 1.0


def test_only_an_automatic_scale_is_resolved():
    assert TrackingConfig().flow_scale == 0.0  # the default: from the plates
    assert TrackingConfig().at_plate_size(4096, 3112).flow_scale == 0.5
    assert TrackingConfig(flow_scale=1.0).at_plate_size(4096, 3112).flow_scale == 1.0
    assert TrackingConfig(flow_scale=0.25).at_plate_size(1024, 1024).flow_scale == 0.25
    for bad in (-0.5, 1.5, float("nan")):
        with pytest.raises(UsageError, match="flow scale must be 0"):
            TrackingConfig(flow_scale=bad)


def _recorded(out: str) -> float:
    stage = Usd.Stage.Open(out)
    return stage.GetPrimAtPath(TRACKED).GetAttribute("skinTracking:flowScale").Get()


def test_a_small_shot_records_the_full_resolution_it_ran_at(tracked):
    assert _recorded(tracked.output) == 1.0


@pytest.fixture
def wide_plates(shot, tmp_path):
    """A copy of the session shot whose plates are 2,720 x 2,040 (its 4:3, over the limit)."""
    root = tmp_path / "wide"
    shutil.copytree(shot.root, root)
    reader = ShotReader(str(root / "shot" / "shot.usda"))
    req = reader.read_request(reader.stage.GetPrimAtPath(REFERENCE), {"flow_scale": 1.0})
    grey = np.full((2040, 2720, 3), 0.25, np.float32)
    for f in req.frames:
        write_image(req.plates.path(f), grey)
    assert image_size(req.plates.path(req.frames[0])) == (2720, 2040)
    return str(root / "shot" / "shot.usda")


def _scale(path: str, overrides: dict[str, object] | None = None, authored: float | None = None) -> float:
    reader = ShotReader(path)
    prim = reader.stage.GetPrimAtPath(REFERENCE)
    if authored is not None:
        prim.GetAttribute("skinTracking:flowScale").Set(authored)
    return reader.read_request(prim, overrides).config.flow_scale


def test_the_reader_halves_the_scale_for_plates_over_the_limit(wide_plates):
    assert _scale(wide_plates) == 0.5
    assert _scale(wide_plates, {"flow_scale": 0.0}) == 0.5  # --flow-scale auto
    assert _scale(wide_plates, authored=1.0) == 1.0  # the shot's own value wins
    assert _scale(wide_plates, {"flow_scale": 0.25}, authored=1.0) == 0.25  # and the command line over it


def test_a_chosen_scale_is_said_once_per_request(wide_plates, caplog):
    reader = ShotReader(wide_plates)
    req = reader.read_request(reader.stage.GetPrimAtPath(REFERENCE))
    assert req.flow_scale_chosen and req.config.flow_scale == 0.5
    with caplog.at_level(logging.INFO, logger="usdskin"):
        _setup(reader, req, req.frames[:2], StageTimes(), "gauss-newton")
    said = [r.getMessage() for r in caplog.records if "flow scale" in r.getMessage()]
    assert said == [f"{REFERENCE}: 2720x2040 plates: registering at flow scale 0.5, chosen from the plate "
                    "size (--set flow_scale=1: full resolution)"]
    given = reader.read_request(reader.stage.GetPrimAtPath(REFERENCE), {"flow_scale": 0.5})
    assert not given.flow_scale_chosen  # a scale the user gave is not announced


def test_the_command_line_takes_auto_and_refuses_a_word(cli, tracked, tmp_path):
    out = str(tmp_path / "auto.usda")
    r = cli.inproc("track", tracked.shot.shot, "-o", out, "--set", "flow_scale=auto", "-q")
    assert r.code == EXIT_OK, r.err
    assert _recorded(out) == 1.0
    r = cli.inproc("track", tracked.shot.shot, "-o", str(tmp_path / "x.usda"), "--set", "flow_scale=half")
    assert r.code == EXIT_USAGE and "flow_scale: 'half' is not auto or a number" in r.err
    assert len(r.err.strip().splitlines()) == 1


def test_the_lattice_spacing_is_in_pixels_of_the_image_registered(wide_plates):
    """At half resolution a spacing of S is 2·S plate pixels: the lattice the registration
    fits is the same, in its own pixels, whatever the plate's size."""
    reader = ShotReader(wide_plates)

    def lattice(scale: float, spacing: float) -> float:
        req = reader.read_request(reader.stage.GetPrimAtPath(REFERENCE),
                                  {"flow_scale": scale, "grid_spacing": spacing, "refine_edge": 20.0})
        run = _setup(reader, req, req.frames[:2], StageTimes(), "gauss-newton")
        run.tracker._for_plates(run.cameras[req.frames[0]])
        grid = run.tracker._registrar.grid
        assert grid is not None  # the skin is denser than the lattice
        return grid.spacing

    assert lattice(0.5, 40.0) == pytest.approx(lattice(1.0, 80.0))
    assert lattice(0.5, 40.0) == pytest.approx(2.0 * lattice(1.0, 40.0))
