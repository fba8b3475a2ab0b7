"""``usdskin track --preset``: named settings, recorded like any other, flags win."""

from pxr import Usd

from usdskin.config import PRESETS, TrackingConfig
from usdskin.errors import EXIT_OK, EXIT_USAGE

TRACKED = "/World/Finger/Skin_tracked"


def _recorded(path: str) -> dict[str, object]:
    stage = Usd.Stage.Open(path)
    prim = stage.GetPrimAtPath(TRACKED)
    return {a.GetName().split(":", 1)[1]: a.Get() for a in prim.GetAttributes()
            if a.GetName().startswith("skinTracking:")}


def test_every_preset_is_valid_settings():
    for name, values in PRESETS.items():
        TrackingConfig().replace(**values)  # raises on a bad value
        assert name == "default" or values


def test_fast_preset_is_recorded_and_a_flag_beside_it_wins(cli, tracked, tmp_path):
    out = str(tmp_path / "fast.usda")
    r = cli.inproc("track", tracked.shot.shot, "-o", out, "--preset", "fast",
                   "--set", "grid_spacing=12", "-q")
    assert r.code == EXIT_OK, r.err
    got = _recorded(out)
    assert got["flowScale"] == PRESETS["fast"]["flow_scale"] and got["refineEdge"] == 0.0
    assert got["significance"] == PRESETS["fast"]["significance"] == 3.0
    assert got["gridSpacing"] == 12.0  # the flag, not the preset's 8


def test_unknown_preset_is_a_usage_error(cli, tracked, tmp_path):
    r = cli.inproc("track", tracked.shot.shot, "-o", str(tmp_path / "x.usda"), "--preset", "turbo")
    assert r.code == EXIT_USAGE and "turbo" in r.err
