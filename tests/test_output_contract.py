"""The skin layer's contract (SHOT_FORMAT.md, "Output") on real tracked output.

Everything is read back with pxr from the files ``track_shot`` wrote: the new sibling
mesh and what it copies from the reference, its time samples, the recorded settings,
the stage metadata, sublayering, re-anchored asset paths, OpenUSD validation, ``.usdc``
output, determinism, and a golden file of the layer (STYLE principle 6).

Golden file: ``baselines/finger_nodrift.usda`` is the layer written for the session shot
without drift correction (so that the numbers depend on the body map and Eq. 5, not on
the tuning of the corrective step), with the version masked and every points / extent /
visibility time sample replaced by ``[...]``; the samples themselves are compared with
``baselines/finger_nodrift_points.npy`` (float32, frames x points x 3, the prim's own
space, scene units) to ``POINTS_ATOL`` and ``finger_nodrift_visible.npy``. After an
intended change, regenerate both with::

    USDSKIN_UPDATE_BASELINES=1 pytest tests/test_output_contract.py -k golden

and review the diff of ``tests/baselines/`` before committing it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import BODY, CAMERA, FIRST_FRAME, LAST_FRAME, REFERENCE, SHOT_PARAMS, TRACKED, Tracked
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdValidation, Vt

from usdskin import __version__
from usdskin.config import TrackingConfig, settings
from usdskin.flow import get_backend
from usdskin.pipeline import track_shot
from usdskin.synthetic import make_shot

FRAMES = list(range(FIRST_FRAME, LAST_FRAME + 1))
BASELINES = Path(__file__).parent / "baselines"
GOLDEN = "finger_nodrift"
#: Tolerance of the golden points, scene units (cm): 0.01 mm, far below the tracker's
#: accuracy but far above float32 rounding and BLAS summation order.
POINTS_ATOL = 1e-3
#: Golden visibility: at most this fraction of (frame, vertex) flags may flip.
VISIBLE_FLIPS = 0.01
#: Every setting the table of settings records (usdskin.config), and what the writer adds.
SETTINGS = (*(s.prop for _, s in settings() if s.recorded), "frameRange", "textureSource", "version",
            "plates", "texture")


def mesh(stage: Usd.Stage, path: str) -> UsdGeom.Mesh:
    prim = stage.GetPrimAtPath(path)
    assert prim and prim.IsA(UsdGeom.Mesh), path
    return UsdGeom.Mesh(prim)


def arr(value) -> np.ndarray:
    return np.array(value)


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def out(tracked: Tracked) -> Usd.Stage:
    return Usd.Stage.Open(tracked.output)


@pytest.fixture(scope="module")
def shot_stage(tracked: Tracked) -> Usd.Stage:
    return Usd.Stage.Open(tracked.shot.shot)


@pytest.fixture(scope="module")
def elsewhere(tracked: Tracked) -> dict[str, str]:
    """The shot tracked into another folder: sublayered, bare, again (same folder), .usdc."""
    folder = Path(tracked.shot.root) / "out" / "sub"
    folder.mkdir(parents=True, exist_ok=True)
    paths = {k: str(folder / name) for k, name in
             (("usda", "result.usda"), ("bare", "bare.usda"), ("again", "again.usda"),
              ("usdc", "result.usdc"))}
    track_shot(tracked.shot.shot, paths["usda"])
    track_shot(tracked.shot.shot, paths["bare"], sublayer=False)
    track_shot(tracked.shot.shot, paths["again"])
    track_shot(tracked.shot.shot, paths["usdc"])
    return paths


# ------------------------------------------------------------------ the new prim
def test_a_new_sibling_mesh_is_defined(tracked: Tracked, out: Usd.Stage) -> None:
    prim = out.GetPrimAtPath(TRACKED)
    assert prim and prim.IsA(UsdGeom.Mesh)
    assert prim.GetParent().GetPath() == out.GetPrimAtPath(REFERENCE).GetParent().GetPath()
    spec = out.GetRootLayer().GetPrimAtPath(TRACKED)
    assert spec.specifier == Sdf.SpecifierDef and spec.typeName == "Mesh"
    assert [r.output_prim for r in tracked.summary.requests] == [TRACKED]


def test_topology_st_and_shading_are_the_references(out: Usd.Stage) -> None:
    o, r = mesh(out, TRACKED), mesh(out, REFERENCE)
    for get in ("GetFaceVertexCountsAttr", "GetFaceVertexIndicesAttr"):
        a, b = getattr(o, get)(), getattr(r, get)()
        assert np.array_equal(arr(a.Get()), arr(b.Get())), get
        assert a.GetTypeName() == b.GetTypeName()
    assert o.GetOrientationAttr().Get() == r.GetOrientationAttr().Get()
    assert o.GetSubdivisionSchemeAttr().Get() == r.GetSubdivisionSchemeAttr().Get()
    assert o.GetSubdivisionSchemeAttr().IsAuthored()
    _assert_same_st(o.GetPrim(), r.GetPrim())
    _assert_same_binding(o.GetPrim(), r.GetPrim())


def _assert_same_st(o: Usd.Prim, r: Usd.Prim) -> None:
    so, sr = UsdGeom.PrimvarsAPI(o).GetPrimvar("st"), UsdGeom.PrimvarsAPI(r).GetPrimvar("st")
    assert so and so.HasAuthoredValue()
    assert so.GetTypeName() == sr.GetTypeName()
    assert so.GetInterpolation() == sr.GetInterpolation()
    assert np.array_equal(arr(so.Get()), arr(sr.Get()))
    assert so.IsIndexed() == sr.IsIndexed()
    if sr.IsIndexed():
        assert np.array_equal(arr(so.GetIndices()), arr(sr.GetIndices()))
    assert np.array_equal(arr(so.ComputeFlattened()), arr(sr.ComputeFlattened()))


def _assert_same_binding(o: Usd.Prim, r: Usd.Prim) -> None:
    mo, _ = UsdShade.MaterialBindingAPI(o).ComputeBoundMaterial()
    mr, _ = UsdShade.MaterialBindingAPI(r).ComputeBoundMaterial()
    assert mr and mo.GetPath() == mr.GetPath()
    assert o.HasAPI(UsdShade.MaterialBindingAPI)
    rel = "material:binding"
    assert o.GetRelationship(rel).GetTargets() == r.GetRelationship(rel).GetTargets()


def test_points_and_extent_are_sampled_at_every_frame(out: Usd.Stage) -> None:
    m = mesh(out, TRACKED)
    n = len(mesh(out, REFERENCE).GetPointsAttr().Get())
    assert m.GetPointsAttr().GetTimeSamples() == FRAMES
    assert m.GetExtentAttr().GetTimeSamples() == FRAMES
    for f in FRAMES:
        p = arr(m.GetPointsAttr().Get(f))
        assert p.shape == (n, 3) and p.dtype == np.float32
        assert np.all(np.isfinite(p)), f
        ext = arr(m.GetExtentAttr().Get(f))
        assert np.array_equal(ext, np.stack([p.min(axis=0), p.max(axis=0)])), f
    # the skin moves: the last frame is not the first
    assert not np.allclose(arr(m.GetPointsAttr().Get(FIRST_FRAME)), arr(m.GetPointsAttr().Get(LAST_FRAME)))


def test_visibility_is_a_bool_per_point_and_frame(out: Usd.Stage) -> None:
    pv = UsdGeom.PrimvarsAPI(out.GetPrimAtPath(TRACKED)).GetPrimvar("skinTracking:visible")
    assert pv and pv.GetTypeName() == Sdf.ValueTypeNames.BoolArray
    assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
    assert pv.GetAttr().GetTimeSamples() == FRAMES
    n = len(mesh(out, REFERENCE).GetPointsAttr().Get())
    for f in FRAMES:
        v = arr(pv.Get(f))
        assert v.shape == (n,) and v.dtype == bool
        assert 0.5 < v.mean() <= 1.0, f  # most of the patch faces the camera


def test_the_reference_is_untouched_but_hidden(tracked: Tracked, out: Usd.Stage,
                                                shot_stage: Usd.Stage) -> None:
    """The output layer's one opinion on the reference: ``visibility = invisible`` (it lies
    where the tracked skin starts and would hide it in a viewer); the shot keeps it visible."""
    spec = out.GetRootLayer().GetPrimAtPath(REFERENCE)
    assert spec.specifier == Sdf.SpecifierOver, spec
    assert list(spec.properties.keys()) == ["visibility"], spec.properties
    assert spec.properties["visibility"].default == UsdGeom.Tokens.invisible
    assert UsdGeom.Imageable(out.GetPrimAtPath(REFERENCE)).ComputeVisibility(1003) == UsdGeom.Tokens.invisible
    assert UsdGeom.Imageable(out.GetPrimAtPath(TRACKED)).ComputeVisibility(1003) == UsdGeom.Tokens.inherited
    assert UsdGeom.Imageable(shot_stage.GetPrimAtPath(REFERENCE)).ComputeVisibility(1003) == \
        UsdGeom.Tokens.inherited
    ro, rs = mesh(out, REFERENCE), mesh(shot_stage, REFERENCE)
    assert ro.GetPointsAttr().GetNumTimeSamples() == 0
    assert np.array_equal(arr(ro.GetPointsAttr().Get()), arr(rs.GetPointsAttr().Get()))
    assert sorted(out.GetPrimAtPath(REFERENCE).GetAppliedSchemas()) == sorted(
        shot_stage.GetPrimAtPath(REFERENCE).GetAppliedSchemas())


# ------------------------------------------------------------------ what it records
def test_every_setting_is_recorded(tracked: Tracked, out: Usd.Stage, shot_stage: Usd.Stage) -> None:
    prim = out.GetPrimAtPath(TRACKED)
    assert "SkinTrackingAPI" in prim.GetAppliedSchemas()
    definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("SkinTrackingAPI")
    spec = out.GetRootLayer().GetPrimAtPath(TRACKED)
    for name in SETTINGS:
        attr = prim.GetAttribute(f"skinTracking:{name}")
        assert attr and f"skinTracking:{name}" in spec.properties, name  # authored in the output
        want = definition.GetAttributeDefinition(f"skinTracking:{name}")
        assert attr.GetTypeName() == want.GetTypeName(), name
        assert attr.GetVariability() == want.GetVariability(), name
    # the values used: the request's authored values over the schema fallbacks
    ref = shot_stage.GetPrimAtPath(REFERENCE)
    cfg = TrackingConfig()
    for f, s in settings():  # every recorded setting: the request's authored value, else the default
        if not s.recorded or f.name == "flow_scale":  # the flow scale is recorded as chosen (below)
            continue
        a = ref.GetAttribute(f"skinTracking:{s.prop}")
        value = a.Get() if a and a.HasAuthoredValue() else getattr(cfg, f.name)
        got = prim.GetAttribute(f"skinTracking:{s.prop}").Get()
        assert got == (pytest.approx(value) if isinstance(value, float) else value), s.name
    assert prim.GetAttribute("skinTracking:smoothness").Get() == pytest.approx(cfg.smoothness)
    assert prim.GetAttribute("skinTracking:frameRange").Get() == Gf.Vec2i(FIRST_FRAME, LAST_FRAME)
    assert prim.GetAttribute("skinTracking:textureSource").Get() == "attribute"
    assert prim.GetAttribute("skinTracking:version").Get() == __version__
    params = prim.GetAttribute("skinTracking:flow").GetCustomDataByKey("usdskin:params")
    assert params, "the flow backend's parameters are recorded beside its name"
    assert params == get_backend(cfg.flow).params()
    for rel, target in (("source", REFERENCE), ("body", BODY), ("camera", CAMERA)):
        assert prim.GetRelationship(f"skinTracking:{rel}").GetTargets() == [Sdf.Path(target)], rel


def test_flags_are_recorded_as_used(tracked: Tracked, tmp_path) -> None:
    path = str(tmp_path / "flags.usda")
    track_shot(tracked.shot.shot, path, overrides=dict(
        lambda_=0.25, frame_range=(1001, 1003), body_map="linear", drift_correction=False, smoothness=5.0))
    stage = Usd.Stage.Open(path)
    prim = stage.GetPrimAtPath(TRACKED)
    get = {n: prim.GetAttribute(f"skinTracking:{n}").Get() for n in SETTINGS}
    assert get["lambda"] == pytest.approx(0.25)
    assert get["frameRange"] == Gf.Vec2i(1001, 1003)
    assert get["bodyMap"] == "linear" and get["driftCorrection"] is False
    assert get["smoothness"] == pytest.approx(5.0)
    assert UsdGeom.Mesh(prim).GetPointsAttr().GetTimeSamples() == [1001, 1002, 1003]


def test_stage_metadata_is_carried(out: Usd.Stage, shot_stage: Usd.Stage) -> None:
    lo, ls = out.GetRootLayer(), shot_stage.GetRootLayer()
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "framesPerSecond",
                "metersPerUnit", "upAxis", "defaultPrim"):
        assert ls.pseudoRoot.HasInfo(key), key
        assert lo.pseudoRoot.HasInfo(key), f"{key} not authored on the output layer"
        assert lo.pseudoRoot.GetInfo(key) == ls.pseudoRoot.GetInfo(key), key
    assert (lo.startTimeCode, lo.endTimeCode) == (FIRST_FRAME, LAST_FRAME)


# ------------------------------------------------------------------ layering and assets
def test_the_shot_is_sublayered_by_a_relative_path(tracked: Tracked, out: Usd.Stage) -> None:
    layer = out.GetRootLayer()
    assert list(layer.subLayerPaths) == ["./shot.usda"]
    stack = [os.path.realpath(x.realPath) for x in out.GetLayerStack() if x.realPath]
    assert os.path.realpath(tracked.shot.shot) in stack
    assert out.GetPrimAtPath(BODY) and out.GetPrimAtPath(CAMERA)  # opening the output alone shows all


def test_output_in_another_folder_still_finds_the_shots_files(tracked: Tracked, elsewhere) -> None:
    from usdskin.usd.shot_reader import ResultReader

    shot = tracked.shot
    for key in ("usda", "bare"):
        layer = Sdf.Layer.FindOrOpen(elsewhere[key])
        if key == "usda":
            (sub,) = layer.subLayerPaths
            assert not os.path.isabs(sub) and sub.startswith("../")
            assert os.path.normpath(layer.ComputeAbsolutePath(sub)) == shot.shot
        spec = layer.GetPrimAtPath(TRACKED)
        plates = spec.properties["skinTracking:plates"].default.path
        texture = spec.properties["skinTracking:texture"].default.path
        assert not os.path.isabs(plates) and not os.path.isabs(texture)
        want_plates = os.path.join(os.path.dirname(shot.plates[0]), "finger.####.exr")
        assert os.path.normpath(layer.ComputeAbsolutePath(plates)) == want_plates
        assert os.path.normpath(layer.ComputeAbsolutePath(texture)) == shot.texture
    # and the result reads back with its plates found (what `usdskin preview` does)
    (res,) = ResultReader(elsewhere["usda"]).tracked()
    assert res.plates.check() == (SHOT_PARAMS["width"], SHOT_PARAMS["height"])
    assert res.frames == FRAMES


def test_no_sublayer_writes_a_bare_overlay_that_composes_over_the_shot(tracked: Tracked, elsewhere) -> None:
    bare = Sdf.Layer.FindOrOpen(elsewhere["bare"])
    full = Sdf.Layer.FindOrOpen(elsewhere["usda"])
    assert list(bare.subLayerPaths) == []
    alone = Usd.Stage.Open(bare)
    assert not alone.GetPrimAtPath(BODY)  # an overlay: nothing of the shot in it
    # the same layer but for the sublayer
    def without_sublayers(layer: Sdf.Layer) -> str:
        return re.sub(r"\n    subLayers = \[\n[^\]]*\]", "", layer.ExportToString())

    assert without_sublayers(bare) == without_sublayers(full)
    # sublayered by the user over the shot, it composes like the sublayered output
    user = Sdf.Layer.CreateAnonymous("user.usda")
    user.subLayerPaths.append(elsewhere["bare"])
    user.subLayerPaths.append(tracked.shot.shot)
    composed, ref = Usd.Stage.Open(user), Usd.Stage.Open(full)
    for f in FRAMES:
        a = UsdGeom.Xformable(composed.GetPrimAtPath(TRACKED)).ComputeLocalToWorldTransform(f)
        b = UsdGeom.Xformable(ref.GetPrimAtPath(TRACKED)).ComputeLocalToWorldTransform(f)
        assert a == b
        assert np.array_equal(arr(mesh(composed, TRACKED).GetPointsAttr().Get(f)),
                              arr(mesh(ref, TRACKED).GetPointsAttr().Get(f)))
    _assert_same_binding(composed.GetPrimAtPath(TRACKED), composed.GetPrimAtPath(REFERENCE))


def test_usdc_output(elsewhere) -> None:
    with open(elsewhere["usdc"], "rb") as fh:
        assert fh.read(8) == b"PXR-USDC"
    crate = Sdf.Layer.FindOrOpen(elsewhere["usdc"])
    assert crate.GetFileFormat().formatId == "usdc"
    text = Sdf.Layer.FindOrOpen(elsewhere["usda"])
    assert crate.ExportToString() == text.ExportToString()  # the same content, in crate


def test_tracking_twice_writes_the_same_bytes(elsewhere) -> None:
    assert Path(elsewhere["usda"]).read_bytes() == Path(elsewhere["again"]).read_bytes()


# ------------------------------------------------------------------ validation
def _validation_errors(path: str, roots: list[str]) -> set[tuple[str, str]]:
    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    found = set()
    for e in ctx.Validate(Usd.Stage.Open(path)):
        if e.GetType() != UsdValidation.ValidationErrorType.Error:
            continue
        msg = e.GetMessage()
        for i, root in enumerate(roots):
            msg = msg.replace(os.path.realpath(root), f"<{i}>").replace(root, f"<{i}>")
        found.add((str(e.GetName()), msg))
    return found


@pytest.mark.parametrize("which", ["default", "usda", "usdc"])
def test_validation_adds_no_error(tracked: Tracked, elsewhere, which: str) -> None:
    assert UsdValidation.ValidationRegistry().GetOrLoadAllValidators(), "no validator registered"
    path = tracked.output if which == "default" else elsewhere[which]
    roots = [os.path.dirname(tracked.shot.shot), os.path.dirname(path)]
    before = _validation_errors(tracked.shot.shot, roots)
    after = _validation_errors(path, roots)
    assert not after - before, sorted(after - before)


# ------------------------------------------------------------------ the reference's own transform
@pytest.fixture(scope="module")
def moved(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    """The session's shot with faceVarying, indexed ``st`` and transform ops of its own on the
    reference (a time-sampled translate, a static rotateX), its points moved to compensate
    at the first frame; tracked. Returns (shot, output)."""
    files = make_shot(tmp_path_factory.mktemp("moved"), **dict(SHOT_PARAMS, st_interpolation="faceVarying"))
    layer = Sdf.Layer.FindOrOpen(files.shot)
    stage = Usd.Stage.Open(layer)
    skin = UsdGeom.Mesh(stage.GetPrimAtPath(REFERENCE))
    translate = skin.AddTranslateOp()
    translate.Set(Gf.Vec3d(0.3, -0.2, 0.1), FIRST_FRAME)
    translate.Set(Gf.Vec3d(0.1, 0.4, -0.3), LAST_FRAME)
    skin.AddRotateXOp().Set(30.0)
    m = np.array(skin.GetLocalTransformation(FIRST_FRAME))  # row vectors: p_parent = p @ m
    p = arr(skin.GetPointsAttr().Get()).astype(np.float64)
    local = (np.c_[p, np.ones(len(p))] @ np.linalg.inv(m))[:, :3].astype(np.float32)
    skin.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(local))
    skin.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([local.min(0), local.max(0)])))
    assert layer.Save()
    out = str(Path(files.root) / "moved.skin.usda")
    track_shot(files.shot, out)
    return files.shot, out


def test_xform_ops_are_copied_with_their_values(moved) -> None:
    stage = Usd.Stage.Open(moved[1])
    o, r = mesh(stage, TRACKED), mesh(stage, REFERENCE)
    assert list(o.GetXformOpOrderAttr().Get()) == list(r.GetXformOpOrderAttr().Get()) == [
        "xformOp:translate", "xformOp:rotateX"]
    for op_o, op_r in zip(o.GetOrderedXformOps(), r.GetOrderedXformOps(), strict=True):
        assert op_o.GetOpName() == op_r.GetOpName() and op_o.GetPrecision() == op_r.GetPrecision()
        assert op_o.GetTimeSamples() == op_r.GetTimeSamples()
        for t in [Usd.TimeCode.Default(), *op_r.GetTimeSamples()]:
            assert op_o.Get(t) == op_r.Get(t)
    for f in FRAMES:
        assert o.GetLocalTransformation(f) == r.GetLocalTransformation(f)
    _assert_same_st(o.GetPrim(), r.GetPrim())  # faceVarying, indexed
    assert UsdGeom.PrimvarsAPI(o.GetPrim()).GetPrimvar("st").IsIndexed()


def test_points_are_in_the_references_own_space(tracked: Tracked, out: Usd.Stage, moved) -> None:
    """The same skin tracked with and without the reference's own transform lands at the
    same world positions: the output's points are written in the reference's space."""
    stage = Usd.Stage.Open(moved[1])
    a, b = mesh(stage, TRACKED), mesh(out, TRACKED)
    for f in FRAMES:
        wa, wb = (np.array(m.ComputeLocalToWorldTransform(f)) for m in (a, b))
        pa, pb = (np.c_[arr(m.GetPointsAttr().Get(f)), np.ones(len(arr(m.GetPointsAttr().Get(f))))]
                  for m in (a, b))
        np.testing.assert_allclose((pa @ wa)[:, :3], (pb @ wb)[:, :3], atol=1e-3, err_msg=f"frame {f}")


# ------------------------------------------------------------------ golden file
_SAMPLED = re.compile(
    r"(points|extent|primvars:skinTracking:visible|skinTracking:confidence)\.timeSamples = \{$"
)
_SAMPLE = re.compile(r"^(\s*-?[0-9.e+]+): \[.*\],?$")


def masked(text: str) -> str:
    """The layer's text with the version masked and the numeric time samples elided."""
    text = text.replace(f"usdskin {__version__} from", "usdskin <VERSION> from")
    text = re.sub(r'(skinTracking:version = )"[^"]*"', r'\1"<VERSION>"', text)
    lines, inside = [], False
    for line in text.splitlines():
        if inside and line.strip() == "}":
            inside = False
        elif inside:
            line = _SAMPLE.sub(r"\1: [...],", line)
        elif _SAMPLED.search(line):
            inside = True
        lines.append(line)
    return "\n".join(lines) + "\n"


def test_golden_layer(tracked: Tracked) -> None:
    folder = Path(tracked.shot.root) / "golden"
    folder.mkdir(exist_ok=True)
    path = folder / f"{GOLDEN}.usda"
    track_shot(tracked.shot.shot, str(path), overrides=dict(drift_correction=False))
    text = masked(path.read_text())
    stage = Usd.Stage.Open(str(path))
    m = mesh(stage, TRACKED)
    pv = UsdGeom.PrimvarsAPI(m.GetPrim()).GetPrimvar("skinTracking:visible")
    points = np.stack([arr(m.GetPointsAttr().Get(f)) for f in FRAMES]).astype(np.float32)
    visible = np.stack([arr(pv.Get(f)) for f in FRAMES]).astype(bool)
    base_text = BASELINES / f"{GOLDEN}.usda"
    base_points = BASELINES / f"{GOLDEN}_points.npy"
    base_visible = BASELINES / f"{GOLDEN}_visible.npy"
    if os.environ.get("USDSKIN_UPDATE_BASELINES") == "1":
        BASELINES.mkdir(exist_ok=True)
        base_text.write_text(text)
        np.save(base_points, points)
        np.save(base_visible, visible)
        pytest.skip(f"baselines {GOLDEN} written to {BASELINES}; review and commit them")
    assert base_text.is_file(), f"no baseline {base_text}: run with USDSKIN_UPDATE_BASELINES=1"
    want = base_text.read_text()
    if text != want:
        import difflib

        diff = "".join(difflib.unified_diff(want.splitlines(True), text.splitlines(True),
                                            str(base_text), "written", n=1))
        pytest.fail(f"layer differs from its baseline (USDSKIN_UPDATE_BASELINES=1 to accept):\n{diff[:4000]}")
    want_points = np.load(base_points)
    assert points.shape == want_points.shape
    np.testing.assert_allclose(points, want_points, rtol=0, atol=POINTS_ATOL)
    want_visible = np.load(base_visible)
    assert visible.shape == want_visible.shape
    assert np.mean(visible != want_visible) <= VISIBLE_FLIPS


def test_masking_keeps_everything_but_the_samples_and_version() -> None:
    text = (f'    doc = "Sliding skin tracked by usdskin {__version__} from shot.usda"\n'
            "            point3f[] points.timeSamples = {\n"
            "                1001: [(1, 2, 3), (4, 5, 6)],\n"
            "                1002: [(1, 2, 3), (4, 5, 7)],\n"
            "            }\n"
            "            int[] faceVertexCounts = [3, 4]\n"
            f'            uniform string skinTracking:version = "{__version__}"\n')
    assert masked(text) == (
        '    doc = "Sliding skin tracked by usdskin <VERSION> from shot.usda"\n'
        "            point3f[] points.timeSamples = {\n"
        "                1001: [...],\n"
        "                1002: [...],\n"
        "            }\n"
        "            int[] faceVertexCounts = [3, 4]\n"
        '            uniform string skinTracking:version = "<VERSION>"\n')

