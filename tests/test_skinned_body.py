"""Bodies that USD composes or deforms: UsdSkel skinning, references, payloads, variants, clips.

Part one rigs the session shot's body by hand (``SkelRoot``, ``Skeleton``,
``SkelAnimation``, ``SkelBindingAPI``) so that the skinned answer is known in closed form,
and checks that the shot reader returns it: rigid and blended influences of any element
size, ``geomBindTransform``, joint hierarchies, a binding's own joint order, blend shapes,
linear and dual-quaternion skinning, placed in the world under the skeleton's and its
ancestors' transforms (the mesh's own transform has no effect, as UsdSkel renders it).

Part two takes the generator's UsdSkel rig (``skel_body``): its skinned body is the
rendered body (to the rig's deviation), and the rig tracks to the same result as the same
body baked to a point cache by ``UsdSkel.BakeSkinning``.

Part three breaks the rig the ways the contract refuses: each a one-line error naming the
prim, exit 3, nothing written. Part four delivers the point-cache body through a
reference, a payload, a variant and value clips.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable

import numpy as np
import pytest
from conftest import BODY, FIRST_FRAME, LAST_FRAME, REFERENCE, SHOT_PARAMS, Cli, run_script
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt
from test_cli import ShotCopy, assert_one_line_error, assert_same

from usdskin.errors import EXIT_SHOT, UsageError
from usdskin.evaluation.scoring import evaluate_layer
from usdskin.pipeline import track_shot
from usdskin.synthetic import make_shot
from usdskin.usd.shot_reader import ShotReader, find_requests, gf_to_np

GROUP = "/World/Finger"
SKEL = f"{GROUP}/Skel"
FRAMES = list(range(FIRST_FRAME, LAST_FRAME + 1))


# ------------------------------------------------------------------ helpers
def _copy(shot, tmp_path, edit: Callable[[Usd.Stage], object] | None = None) -> str:
    """A copy of a generated shot's folder with ``edit(stage)`` saved into its layer."""
    root = tmp_path / "copy"
    shutil.copytree(shot.root, root)
    path = str(root / "shot" / "shot.usda")
    if edit is not None:
        layer = Sdf.Layer.FindOrOpen(path)
        edit(Usd.Stage.Open(layer))
        assert layer.Save()
    return path


def _body_points(path: str) -> dict[int, np.ndarray]:
    """World body points per frame, as the shot reader gives them to the tracker."""
    reader = ShotReader(path)
    req = reader.read_request(find_requests(reader.stage, path)[0])
    return {f: reader.body_points(req, f) for f in req.frames}


def _mat(m: np.ndarray) -> Gf.Matrix4d:
    """Column-vector numpy 4x4 -> ``Gf.Matrix4d`` (row vectors)."""
    return Gf.Matrix4d(np.asarray(m, np.float64).T.tolist())


def _rot(axis: tuple[float, float, float], deg: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.array(Gf.Matrix3d(Gf.Rotation(Gf.Vec3d(*axis), deg)), np.float64).T
    return m


def _quat(m: np.ndarray) -> Gf.Quatf:
    return Gf.Quatf(Gf.Matrix4d(_mat(m)).ExtractRotationQuat())


def _world(stage: Usd.Stage, path: str, frame: int) -> np.ndarray:
    return gf_to_np(UsdGeom.Xformable(stage.GetPrimAtPath(path)).ComputeLocalToWorldTransform(frame))


class Rig:
    """A hand-made rig on the session shot's body: the group becomes the ``SkelRoot``.

    The body's first-frame points become its rest points (default time, no samples); the
    world above gets a translate and the skeleton one of its own, and the body a transform
    UsdSkel ignores.
    """

    def __init__(self, stage: Usd.Stage, joints: list[str], bind: list[np.ndarray]) -> None:
        self.stage = stage
        UsdGeom.Xformable(stage.GetPrimAtPath("/World")).AddTranslateOp().Set(Gf.Vec3d(0.7, -0.4, 1.1))
        stage.GetPrimAtPath(GROUP).SetTypeName("SkelRoot")
        self.skel = UsdSkel.Skeleton.Define(stage, SKEL)
        self.skel.AddTranslateOp().Set(Gf.Vec3d(0.3, 0.2, -0.5))
        self.skel.CreateJointsAttr(joints)
        self.skel.CreateBindTransformsAttr(Vt.Matrix4dArray([_mat(b) for b in bind]))
        self.skel.CreateRestTransformsAttr(Vt.Matrix4dArray([_mat(np.eye(4))] * len(joints)))
        self.anim = UsdSkel.Animation.Define(stage, f"{SKEL}/Anim")
        self.anim.CreateJointsAttr(joints)
        UsdSkel.BindingAPI.Apply(self.skel.GetPrim()).CreateAnimationSourceRel().SetTargets([self.anim.GetPath()])
        body = UsdGeom.Mesh(stage.GetPrimAtPath(BODY))
        self.rest = np.array(body.GetPointsAttr().Get(FIRST_FRAME), np.float64)
        body.GetPointsAttr().Clear()
        body.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(self.rest.astype(np.float32)))
        body.AddTranslateOp(opSuffix="ignored").Set(Gf.Vec3d(5.0, 5.0, 5.0))
        self.binding = UsdSkel.BindingAPI.Apply(body.GetPrim())
        self.binding.CreateSkeletonRel().SetTargets([self.skel.GetPath()])

    def animate(self, local: Callable[[int], list[np.ndarray]], scales: Callable[[int], list] | None = None):
        """Joint-local transforms per frame (rotation and translation; scales separately)."""
        n = len(self.skel.GetJointsAttr().Get())
        tr, rot, sc = (self.anim.CreateTranslationsAttr(), self.anim.CreateRotationsAttr(),
                       self.anim.CreateScalesAttr())
        for f in FRAMES:
            ms = local(f)
            tr.Set(Vt.Vec3fArray([Gf.Vec3f(*m[:3, 3]) for m in ms]), f)
            rot.Set(Vt.QuatfArray([_quat(m) for m in ms]), f)
            sc.Set(Vt.Vec3hArray([Gf.Vec3h(*(scales(f)[j] if scales else (1, 1, 1))) for j in range(n)]), f)

    def influences(self, indices: np.ndarray, weights: np.ndarray, size: int,
                   interpolation: str = UsdGeom.Tokens.vertex) -> None:
        constant = interpolation == UsdGeom.Tokens.constant
        self.binding.CreateJointIndicesPrimvar(constant, size).Set(Vt.IntArray.FromNumpy(
            np.asarray(indices, np.int32).reshape(-1)))
        self.binding.CreateJointWeightsPrimvar(constant, size).Set(Vt.FloatArray.FromNumpy(
            np.asarray(weights, np.float32).reshape(-1)))

    def skel_to_world(self, frame: int) -> np.ndarray:
        return _world(self.stage, SKEL, frame)


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


# ------------------------------------------------------------------ part one: skinning in closed form
def _rigid_motion(f: int) -> np.ndarray:
    k = f - FIRST_FRAME
    m = _rot((0.3, 1.0, 0.2), 7.0 * k)
    m[:3, 3] = (0.2 * k, -0.1 * k, 0.05 * k)
    return m


_SCALE = (1.0, 1.25, 0.875)  # exact in half precision (scales are half3[])


@pytest.mark.parametrize("layout", ["vertex, 1 a point", "vertex, 4 a point, 3 unused",
                                    "constant (rigid)"])
def test_one_joint_moves_the_body_rigidly(shot, tmp_path, layout):
    """Translation, rotation and non-uniform scale of one joint, a bind transform and a
    geomBindTransform: skel space = J S B^-1 G p, world = skeleton's local-to-world."""
    bind = np.eye(4)
    bind[:3, 3] = (1.0, 0.5, 0.0)
    geom = _rot((1.0, 0.0, 0.0), 10.0)
    geom[:3, 3] = (0.0, 0.3, 0.1)
    expected = {}

    def edit(stage):
        rig = Rig(stage, ["root", "spare"], [bind, np.eye(4)])
        rig.animate(lambda f: [_rigid_motion(f), np.eye(4)], lambda f: [_SCALE, (1, 1, 1)])
        n = len(rig.rest)
        if layout.startswith("vertex, 1"):
            rig.influences(np.zeros(n), np.ones(n), 1)
        elif layout.startswith("vertex, 4"):
            rig.influences(np.tile([0, 1, 1, 1], n), np.tile([1.0, 0, 0, 0], n), 4)
        else:
            rig.influences([0], [1.0], 1, UsdGeom.Tokens.constant)
        rig.binding.CreateGeomBindTransformAttr(_mat(geom))
        for f in FRAMES:
            joint = _rigid_motion(f) @ np.diag([*_SCALE, 1.0])
            expected[f] = _apply(rig.skel_to_world(f) @ joint @ np.linalg.inv(bind) @ geom, rig.rest)

    got = _body_points(_copy(shot, tmp_path, edit))
    for f in FRAMES:
        np.testing.assert_allclose(got[f], expected[f], atol=2e-5)


@pytest.mark.parametrize("method", ["classicLinear", "dualQuaternion"])
def test_two_joints_blend_linearly_or_by_dual_quaternions(shot, tmp_path, method):
    """A chain ``a``, ``a/b``: the parent turns about Y (both follow), the child turns 90
    degrees about X by the last frame; every point half on each. Linear blending averages
    the two images (the body shrinks towards the axis), dual quaternions turn it half way.
    The binding lists the joints in its own order (``skel:joints``)."""
    expected = {}

    def edit(stage):
        rig = Rig(stage, ["a", "a/b"], [np.eye(4), np.eye(4)])
        turn = {f: _rot((0, 1, 0), 5.0 * (f - FIRST_FRAME)) for f in FRAMES}
        bend = {f: 90.0 * (f - FIRST_FRAME) / (LAST_FRAME - FIRST_FRAME) for f in FRAMES}
        rig.animate(lambda f: [turn[f], _rot((1, 0, 0), bend[f])])
        n = len(rig.rest)
        rig.binding.CreateJointsAttr(["a/b", "a"])  # index 0 is b here
        rig.influences(np.tile([0, 1], n), np.full(2 * n, 0.5), 2)
        rig.binding.CreateSkinningMethodAttr(method)
        for f in FRAMES:
            p = rig.rest
            if method == "classicLinear":
                skel = 0.5 * (p + _apply(_rot((1, 0, 0), bend[f]), p))
            else:
                skel = _apply(_rot((1, 0, 0), 0.5 * bend[f]), p)
            expected[f] = _apply(rig.skel_to_world(f) @ turn[f], skel)

    got = _body_points(_copy(shot, tmp_path, edit))
    for f in FRAMES:
        np.testing.assert_allclose(got[f], expected[f], atol=2e-5)
    # the two methods differ by far more than the tolerance at the last frame
    r = np.linalg.norm(expected[LAST_FRAME] - expected[LAST_FRAME].mean(axis=0), axis=1)
    assert r.max() > 1.0


def test_blend_shapes_then_skinning(shot, tmp_path):
    """A blend shape on ten points with an in-between at weight 0.5, weighted 0 -> 1 over
    the shot, applied before a joint translation: piecewise linear through the in-between."""
    offset = np.array([0.0, 0.4, -0.2])
    half = np.array([0.3, 0.0, 0.1])
    expected = {}

    def edit(stage):
        rig = Rig(stage, ["root"], [np.eye(4)])

        def move(f):
            m = np.eye(4)
            m[:3, 3] = (0.1 * (f - FIRST_FRAME), 0.0, 0.0)
            return [m]

        rig.animate(move)
        n = len(rig.rest)
        rig.influences(np.zeros(n), np.ones(n), 1)
        shape = UsdSkel.BlendShape.Define(stage, f"{BODY}/Bulge")
        shape.CreateOffsetsAttr(Vt.Vec3fArray([Gf.Vec3f(*offset)] * 10))
        shape.CreatePointIndicesAttr(Vt.IntArray(list(range(10))))
        between = shape.CreateInbetween("half")
        between.SetWeight(0.5)
        between.SetOffsets(Vt.Vec3fArray([Gf.Vec3f(*half)] * 10))
        rig.binding.CreateBlendShapesAttr(["bulge"])
        rig.binding.CreateBlendShapeTargetsRel().SetTargets([shape.GetPath()])
        rig.anim.CreateBlendShapesAttr(["bulge"])
        for f in FRAMES:
            w = (f - FIRST_FRAME) / (LAST_FRAME - FIRST_FRAME)
            rig.anim.CreateBlendShapeWeightsAttr().Set(Vt.FloatArray([w]), f)
            p = rig.rest.copy()
            p[:10] += 2 * w * half if w <= 0.5 else half + (2 * w - 1) * (offset - half)
            expected[f] = _apply(rig.skel_to_world(f) @ move(f)[0], p)

    got = _body_points(_copy(shot, tmp_path, edit))
    for f in FRAMES:
        np.testing.assert_allclose(got[f], expected[f], atol=2e-5)


# ------------------------------------------------------------------ part two: the generator's rig
@pytest.fixture(scope="module")
def skel_shot(tmp_path_factory):
    """The session shot's parameters with the body written as a UsdSkel rig."""
    return make_shot(tmp_path_factory.mktemp("skel"), skel_body="classicLinear", **SHOT_PARAMS)


def test_a_skel_body_needs_a_tube_scene_and_a_known_method(tmp_path):
    for bad in (dict(scene="eye-region", skel_body="classicLinear"), dict(skel_body="linear")):
        with pytest.raises(UsageError, match="skel body"):
            make_shot(tmp_path, **{**SHOT_PARAMS, **bad})
    assert not os.listdir(tmp_path)


def test_the_rig_is_the_rendered_body(shot, skel_shot):
    """The generator's rig, skinned by the reader, lies within 0.02 mm of the body the
    plates were rendered from (read as its rest pose it would be centimetres off)."""
    rig, cache = _body_points(skel_shot.shot), _body_points(shot.shot)
    for f in FRAMES:
        assert np.linalg.norm(rig[f] - cache[f], axis=1).max() < 2e-3  # cm
    stage = Usd.Stage.Open(skel_shot.shot)
    rest = np.array(UsdGeom.Mesh(stage.GetPrimAtPath(BODY)).GetPointsAttr().Get(), np.float64)
    as_rest = _apply(_world(stage, GROUP, LAST_FRAME), rest)
    assert np.linalg.norm(as_rest - cache[LAST_FRAME], axis=1).max() > 1.0


@pytest.mark.slow
def test_the_rig_and_its_bake_track_the_same(shot, skel_shot, tracked, tmp_path):
    """``UsdSkel.BakeSkinning`` bakes the rig to a point cache (time-sampled points, the
    SkelRoot turned into an Xform); the rig and the bake track to the same points (float
    precision), and as well as the point cache the plates were rendered from."""

    def bake(stage):
        assert UsdSkel.BakeSkinning(UsdSkel.Root(stage.GetPrimAtPath(GROUP)),
                                    Gf.Interval(FIRST_FRAME, LAST_FRAME))

    baked = _copy(skel_shot, tmp_path, bake)
    assert Usd.Stage.Open(baked).GetPrimAtPath(GROUP).GetTypeName() == "Xform"
    rig_out, baked_out = str(tmp_path / "rig.usda"), str(tmp_path / "baked.usda")
    track_shot(skel_shot.shot, rig_out)
    track_shot(baked, baked_out)
    a, b = Usd.Stage.Open(rig_out), Usd.Stage.Open(baked_out)
    pa = UsdGeom.Mesh(a.GetPrimAtPath(f"{REFERENCE}_tracked")).GetPointsAttr()
    pb = UsdGeom.Mesh(b.GetPrimAtPath(f"{REFERENCE}_tracked")).GetPointsAttr()
    for f in FRAMES:
        np.testing.assert_allclose(np.array(pa.Get(f)), np.array(pb.Get(f)), atol=1e-4)  # 1 um
    rig_rows = evaluate_layer(rig_out, skel_shot.truth)
    cache_rows = evaluate_layer(tracked.output, shot.truth)
    for r, c in zip(rig_rows, cache_rows, strict=True):
        assert abs(r.px_rmse - c.px_rmse) < 0.02, (r.frame, r.px_rmse, c.px_rmse)


# ------------------------------------------------------------------ part three: what is refused
def _set_primvar(name: str, index: int, value) -> Callable[[Usd.Stage], None]:
    def change(stage):
        pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(BODY)).GetPrimvar(f"skel:{name}")
        v = np.array(pv.Get())
        v[index] = value
        pv.Set(type(pv.Get()).FromNumpy(v.astype(np.int32 if name == "jointIndices" else np.float32)))
    return change


def _weights_of_point(point: int, values: tuple[float, float]) -> Callable[[Usd.Stage], None]:
    def change(stage):
        pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(BODY)).GetPrimvar("skel:jointWeights")
        v = np.array(pv.Get(), np.float32)
        v[2 * point:2 * point + 2] = values
        pv.Set(Vt.FloatArray.FromNumpy(v))
    return change


def _attr(path: str, name: str, value) -> Callable[[Usd.Stage], None]:
    return lambda stage: stage.GetPrimAtPath(path).GetAttribute(name).Set(value)


def _anim_short(stage):
    anim = UsdSkel.Animation(stage.GetPrimAtPath(f"{GROUP}/Skeleton/Animation"))
    for attr in (anim.GetTranslationsAttr(), anim.GetRotationsAttr()):
        attr.ClearAtTime(LAST_FRAME)


def _anim_without_scales(stage):
    stage.GetPrimAtPath(f"{GROUP}/Skeleton/Animation").GetAttribute("scales").Clear()


def _no_skel_root(stage):
    stage.GetPrimAtPath(GROUP).SetTypeName("Xform")


def _deformer(stage):
    stage.GetPrimAtPath(BODY).AddAppliedSchema("PhysxDeformableBodyAPI")


def _element_sizes_differ(stage):
    UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(BODY)).GetPrimvar("skel:jointWeights").SetElementSize(1)


def _animation_elsewhere(stage):
    UsdSkel.BindingAPI(stage.GetPrimAtPath(f"{GROUP}/Skeleton")).GetAnimationSourceRel().SetTargets(
        [Sdf.Path(REFERENCE)])


def _unknown_joint(stage):
    joints = list(stage.GetPrimAtPath(f"{GROUP}/Skeleton").GetAttribute("joints").Get())
    UsdSkel.BindingAPI(stage.GetPrimAtPath(BODY)).CreateJointsAttr(joints[:-1] + ["nowhere"])


# id -> (change to the rig shot, fragments of the one-line message)
BAD: dict[str, tuple[Callable[[Usd.Stage], object], tuple[str, ...]]] = {
    "unknown skinning method": (_attr(BODY, "primvars:skel:skinningMethod", "weightedBlend"),
                                (BODY, "skel:skinningMethod", "weightedBlend")),
    "joint index out of range": (_set_primvar("jointIndices", 7, 999),
                                 (BODY, "jointIndices holds 999", "point 3", "out of range")),
    "weights sum to zero": (_weights_of_point(5, (0.0, 0.0)), (BODY, "point 5", "sum to zero")),
    "weights not normalised": (_weights_of_point(6, (0.5, 0.2)), (BODY, "point 6", "sum to 0.7", "not 1")),
    "no SkelRoot": (_no_skel_root, (BODY, "not under a SkelRoot")),
    "a deformer it does not know": (_deformer, (BODY, "PhysxDeformableBodyAPI", "does not evaluate")),
    "element sizes differ": (_element_sizes_differ, (BODY, "elementSize 2", "jointWeights 1")),
    "animation source not an animation": (_animation_elsewhere, (BODY, REFERENCE, "not a SkelAnimation")),
    "animation short of the frames": (_anim_short, (BODY, "samples its joint transforms over 1001:1004",
                                                    "does not cover frames 1001:1005")),
    "animation without scales": (_anim_without_scales, (BODY, "gives no joint transforms", "frame 1001")),
    "binding names an unknown joint": (_unknown_joint, (BODY, "nowhere", "does not have")),
}
#: Cases also run through the installed script, whose stderr shows what UsdSkel itself prints.
SCRIPTED = {"unknown skinning method", "joint index out of range", "element sizes differ"}


@pytest.mark.parametrize("case", list(BAD))
def test_a_body_it_cannot_evaluate_is_refused(cli: Cli, skel_shot, tmp_path, case):
    change, fragments = BAD[case]
    shutil.copytree(os.path.dirname(skel_shot.shot), tmp_path / "shot")
    c = ShotCopy(str(tmp_path))
    c.edit(change)
    before = c.snapshot()
    runs = [cli.inproc("track", c.shot)]
    if case in SCRIPTED:
        runs.append(run_script("track", c.shot))
        assert_same(runs, EXIT_SHOT)
    assert runs[0].code == EXIT_SHOT, runs[0].err
    assert_one_line_error(runs, *fragments)
    assert c.snapshot() == before, "a refused shot left or changed files"


def test_a_point_cache_with_a_deformer_schema_is_refused(cli: Cli, shot, tmp_path):
    shutil.copytree(os.path.dirname(shot.shot), tmp_path / "shot")
    c = ShotCopy(str(tmp_path))
    c.edit(_deformer)
    runs = [cli.inproc("track", c.shot)]
    assert runs[0].code == EXIT_SHOT
    assert_one_line_error(runs, BODY, "PhysxDeformableBodyAPI")


# ------------------------------------------------------------------ part four: composed point caches
def _move_body_to(layer_path: str, stage: Usd.Stage) -> Sdf.Layer:
    """The body's spec (points, topology) moved into its own layer as ``/Body``."""
    src = stage.GetRootLayer()
    layer = Sdf.Layer.CreateNew(layer_path)
    assert Sdf.CopySpec(src, BODY, layer, "/Body")
    body = layer.GetPrimAtPath("/Body")
    for name in ("material:binding",):
        if name in body.relationships:
            body.RemoveProperty(body.relationships[name])
    layer.defaultPrim = "Body"
    layer.Save()
    spec = src.GetPrimAtPath(BODY)
    for prop in list(spec.properties):
        if prop.name != "material:binding":
            spec.RemoveProperty(prop)
    return layer


def _by_reference(stage, folder):
    _move_body_to(os.path.join(folder, "body.usda"), stage)
    stage.GetPrimAtPath(BODY).GetReferences().AddReference("./body.usda")


def _by_payload(stage, folder):
    _move_body_to(os.path.join(folder, "body.usda"), stage)
    stage.GetPrimAtPath(BODY).GetPayloads().AddPayload("./body.usda")


def _by_variant(stage, folder):
    src = stage.GetRootLayer()
    spec = src.GetPrimAtPath(BODY)
    tmp = Sdf.Layer.CreateAnonymous()
    assert Sdf.CopySpec(src, BODY, tmp, "/Body")
    for prop in list(spec.properties):
        if prop.name != "material:binding":
            spec.RemoveProperty(prop)
    vset = stage.GetPrimAtPath(BODY).GetVariantSets().AddVariantSet("cache")
    vset.AddVariant("rest")
    vset.AddVariant("capture")
    vset.SetVariantSelection("capture")
    with vset.GetVariantEditContext():
        pass
    variant = src.GetPrimAtPath(f"{BODY}{{cache=capture}}")
    for prop in tmp.GetPrimAtPath("/Body").properties:
        if prop.name != "material:binding":
            assert Sdf.CopySpec(tmp, prop.path, src, variant.path.AppendProperty(prop.name))


def _by_clips(stage, folder):
    """The points' samples in a value clip; topology stays in the shot."""
    src = stage.GetRootLayer()
    clip = Sdf.Layer.CreateNew(os.path.join(folder, "body_clip.usda"))
    Sdf.CreatePrimInLayer(clip, BODY).specifier = Sdf.SpecifierOver
    assert Sdf.CopySpec(src, f"{BODY}.points", clip, f"{BODY}.points")
    clip.Save()
    prim = stage.GetPrimAtPath(BODY)
    prim.GetAttribute("points").Clear()
    prim.GetAttribute("extent").Clear()
    clips = Usd.ClipsAPI(prim)
    clips.SetClipAssetPaths(Sdf.AssetPathArray(["./body_clip.usda"]))
    clips.SetClipPrimPath(BODY)
    clips.SetClipActive(Vt.Vec2dArray([Gf.Vec2d(FIRST_FRAME, 0)]))
    clips.SetClipTimes(Vt.Vec2dArray([Gf.Vec2d(FIRST_FRAME, FIRST_FRAME), Gf.Vec2d(LAST_FRAME, LAST_FRAME)]))


COMPOSED = {"reference": _by_reference, "payload": _by_payload, "variant": _by_variant,
            "value clips": _by_clips}


@pytest.mark.parametrize("how", list(COMPOSED))
def test_a_composed_point_cache_reads_as_the_flat_one(shot, tmp_path, how):
    folder = tmp_path / "copy" / "shot"
    path = _copy(shot, tmp_path, lambda stage: COMPOSED[how](stage, str(folder)))
    layer = Sdf.Layer.FindOrOpen(path)
    spec = layer.GetPrimAtPath(BODY).attributes.get("points")  # no value in the shot itself
    assert spec is None or not (spec.HasDefaultValue() or layer.GetNumTimeSamplesForPath(spec.path))
    got, flat = _body_points(path), _body_points(shot.shot)
    for f in FRAMES:
        assert np.array_equal(got[f], flat[f]), f


def test_a_rig_whose_animation_comes_in_value_clips_reads_as_the_rig(skel_shot, tmp_path):
    """A studio's rig with the animation cache in a value clip: the same body at every frame."""

    def clip_animation(stage):
        anim_path = f"{GROUP}/Skeleton/Animation"
        src = stage.GetRootLayer()
        folder = os.path.dirname(src.realPath)
        clip = Sdf.Layer.CreateNew(os.path.join(folder, "anim_clip.usda"))
        Sdf.CreatePrimInLayer(clip, anim_path).specifier = Sdf.SpecifierOver
        for name in ("translations", "rotations"):  # scales hold a default: clips give samples only
            assert Sdf.CopySpec(src, f"{anim_path}.{name}", clip, f"{anim_path}.{name}")
            stage.GetPrimAtPath(anim_path).GetAttribute(name).Clear()
        clip.Save()
        clips = Usd.ClipsAPI(stage.GetPrimAtPath(anim_path))
        clips.SetClipAssetPaths(Sdf.AssetPathArray(["./anim_clip.usda"]))
        clips.SetClipPrimPath(anim_path)
        clips.SetClipActive(Vt.Vec2dArray([Gf.Vec2d(FIRST_FRAME, 0)]))
        clips.SetClipTimes(Vt.Vec2dArray([Gf.Vec2d(FIRST_FRAME, FIRST_FRAME),
                                          Gf.Vec2d(LAST_FRAME, LAST_FRAME)]))

    path = _copy(skel_shot, tmp_path, clip_animation)
    got, rig = _body_points(path), _body_points(skel_shot.shot)
    for f in FRAMES:
        assert np.array_equal(got[f], rig[f]), f
