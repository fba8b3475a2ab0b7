"""Where plates and textures come from when the request does not name them."""

import shutil

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade

from usdskin.evaluation.scoring import evaluate_layer
from usdskin.pipeline import track_shot
from usdskin.synthetic import make_shot

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    return make_shot(str(tmp_path_factory.mktemp("inputs")), scene="finger", width=96, height=96, frames=4,
                     seed=3)


def _edit(shot, tmp_path, edit):
    """A copy of the shot folder, with ``edit(stage)`` applied to its layer."""
    root = tmp_path / "copy"
    shutil.copytree(shot.root, root)
    path = str(root / "shot" / "shot.usda")
    stage = Usd.Stage.Open(path)
    edit(stage)
    stage.GetRootLayer().Save()
    return path, str(root / "truth")


def _skin(stage):
    return next(p for p in stage.Traverse() if p.GetName() == "Skin")


def _camera(stage):
    return next(p for p in stage.Traverse() if p.IsA(UsdGeom.Camera))


def _recorded(out, name):
    stage = Usd.Stage.Open(out)
    prim = next(p for p in stage.Traverse() if p.GetName() == "Skin_tracked")
    return prim.GetAttribute(f"skinTracking:{name}").Get()


@pytest.mark.parametrize("time_sampled", [False, True])
def test_plates_from_the_camera_back_plate(shot, tmp_path, time_sampled):
    def edit(stage):
        skin = _skin(stage)
        pattern = skin.GetAttribute("skinTracking:plates").Get().path
        skin.RemoveProperty("skinTracking:plates")
        bp = UsdGeom.BackPlateAPI.Apply(_camera(stage), "main")
        attr = bp.CreateImageAttr()
        if time_sampled:
            for f in range(int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode()) + 1):
                attr.Set(Sdf.AssetPath(pattern.replace("####", f"{f:04d}")), f)
        else:
            attr.Set(Sdf.AssetPath(pattern))

    path, truth = _edit(shot, tmp_path, edit)
    out = str(tmp_path / "out.usda")
    track_shot(path, out)
    rows = evaluate_layer(out, truth)
    assert rows[-1].px_rmse < 0.6 * rows[-1].baseline_px_rmse


def test_texture_from_the_bound_material(shot, tmp_path):
    path, _ = _edit(shot, tmp_path, lambda st: _skin(st).RemoveProperty("skinTracking:texture"))
    out = str(tmp_path / "out.usda")
    track_shot(path, out)
    assert _recorded(out, "textureSource") == "material"
    assert _recorded(out, "texture").path.endswith("finger_albedo.png")


def test_texture_baked_from_the_first_plate(shot, tmp_path):
    def edit(stage):
        skin = _skin(stage)
        skin.RemoveProperty("skinTracking:texture")
        UsdShade.MaterialBindingAPI(skin).UnbindAllBindings()

    path, truth = _edit(shot, tmp_path, edit)
    out = str(tmp_path / "out.usda")
    track_shot(path, out)
    assert _recorded(out, "textureSource") == "baked"
    rows = evaluate_layer(out, truth)
    assert np.isfinite([r.px_rmse for r in rows]).all()
    assert rows[-1].px_rmse < 0.6 * rows[-1].baseline_px_rmse
