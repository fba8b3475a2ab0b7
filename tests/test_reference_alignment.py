"""The registration step (the paper's Sec. II-B): a reference skin off the body at the first
tracked frame is aligned to it before tracking (usdskin.registration.reference_alignment), on real
generated shots: ray-cast EXR plates, USD layers, the real tracker.

Tolerances: the rigid 3D stage undoes the generator's offset to 1e-4 mm (the generator's skin
lies exactly on its body, whose taper, flattening and bend fix the pose); an off-body shot's
track stays within 0.03 mm RMS and 0.15 mm at worst of the same shot's track with the
reference on the body (measured: 0.019 / 0.065 mm at 192 px, docs/studio-shots.md).
"""

from __future__ import annotations

import filecmp
import json
import logging
import os
import shutil

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, Vt
from test_cli import ShotCopy

from usdskin.errors import ShotError, UsageError
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.refine import refine_skin
from usdskin.media.texture import load_texture
from usdskin.pipeline import track_shot
from usdskin.registration.reference_alignment import align_in_plate, align_to_body, fit_rigid
from usdskin.runs.run_record import flow_backend, read_requests
from usdskin.synthetic import make_scene, make_shot
from usdskin.synthetic.params import SceneParams
from usdskin.synthetic.shot_writer import offset_reference
from usdskin.tracking.tracker import FrameInput, SkinMesh, body_coordinates
from usdskin.usd.layer_writer import ALIGNMENT_KEY

SHOT = dict(scene="finger", width=160, height=160, frames=4, seed=2, supersample=1)
OFFSET = (1.5, 3.0)  # mm, degrees: a scan registered by hand
SKIN = "/World/Finger/Skin"
TRACKED = "/World/Finger/Skin_tracked"
MM = 10.0  # mm per scene unit (metersPerUnit 0.01)


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    """The same shot twice: the reference on the body, and off it by :data:`OFFSET`."""
    on = make_shot(tmp_path_factory.mktemp("on"), **SHOT)
    off = make_shot(tmp_path_factory.mktemp("off"), **SHOT, reference_offset=OFFSET)
    return on, off


def _prim(path: str, prim: str) -> Usd.Prim:
    stage = Usd.Stage.Open(path)
    _STAGES.append(stage)  # a prim is valid only while its stage lives
    return stage.GetPrimAtPath(prim)


_STAGES: list[Usd.Stage] = []


def _points(path: str, prim: str = TRACKED) -> dict[int, np.ndarray]:
    attr = UsdGeom.Mesh(_prim(path, prim)).GetPointsAttr()
    return {int(t): np.array(attr.Get(t), np.float64) for t in attr.GetTimeSamples()}


# ------------------------------------------------------------------ the generator
def test_reference_offset_moves_only_the_reference(shots):
    on, off = shots
    for a, b in zip(on.plates, off.plates, strict=True):
        assert filecmp.cmp(a, b, shallow=False)
    for name in ("skin_world.npy", "uv_px.npy", "visibility.npy"):
        assert filecmp.cmp(os.path.join(on.truth, name), os.path.join(off.truth, name), shallow=False)
    with open(os.path.join(off.truth, "frames.json")) as fh:
        assert json.load(fh)["generator"]["params"]["reference_offset"] == list(OFFSET)
    with open(os.path.join(on.truth, "frames.json")) as fh:
        assert "reference_offset" not in json.load(fh)["generator"]["params"]  # on-body shots unchanged
    # in the layer the reference moved rigidly: 3 degrees and 1.5 mm for its centroid
    a, b = (np.array(UsdGeom.Mesh(_prim(f.shot, SKIN)).GetPointsAttr().Get(), np.float64) for f in shots)
    motion = fit_rigid(a, b)
    assert motion.angle_deg == pytest.approx(3.0, abs=1e-3)
    assert np.linalg.norm(b.mean(axis=0) - a.mean(axis=0)) * MM == pytest.approx(1.5, abs=1e-3)
    np.testing.assert_allclose(motion.apply(a), b, atol=1e-5)


@pytest.mark.parametrize("offset", [(-1.0, 3.0), (1.5, 200.0), (1.5,)])
def test_a_bad_reference_offset_is_a_usage_error(offset, tmp_path):
    with pytest.raises(UsageError, match="reference offset"):
        make_shot(tmp_path, **SHOT, reference_offset=offset)
    assert not os.listdir(tmp_path)  # refused before anything is written


# ------------------------------------------------------------------ the two stages
def test_the_3d_stage_undoes_a_rigid_offset():
    scene = make_scene(SceneParams(**SHOT))
    body = BodySurface(scene.body_world(0), scene.shape.faces())
    true, _ = scene.skin_world(0)
    off = offset_reference(true, *OFFSET)
    assert body_coordinates(body, off)[2].max() > 0.1  # a millimetre or more off the body
    fit = align_to_body(off, body)
    assert fit.residual < 1e-5
    assert np.abs(fit.points - true).max() * MM < 1e-3
    assert fit.motion.angle_deg == pytest.approx(3.0, abs=0.01)


def test_the_plate_stage_finds_a_slide_the_body_leaves_free(shots):
    """A slide along the finger keeps the skin on the body, where the 3D stage cannot see it:
    the first plate, against the texture, puts it back."""
    on, _ = shots
    reader, (req,) = read_requests(on.shot)
    size = req.plates.check()
    first = req.frames[0]
    cam = reader.camera(req.camera_path, first, size)
    true = reader.skin_world_points(req, first)
    body = BodySurface(reader.body_points(req, first), req.body_triangles)
    v = body.vertices - body.vertices.mean(axis=0)
    axis = np.linalg.eigh(v.T @ v)[1][:, -1]  # the finger's long axis
    tri, bary, _ = body_coordinates(body, true + axis * 1.0 / MM)  # 1 mm along it, on the body
    slid = body.points_at(tri, bary)
    texture = load_texture(req.texture_asset.absolute, req.texture_space)
    fine = refine_skin(slid, req.skin.triangulation.triangles, texture.st_to_texel(req.skin.corner_st),
                       cam.project(slid)[0], body, req.config.refine_edge)
    skin = SkinMesh(fine.points, fine.triangles, fine.corner_texel, cam.project(fine.points)[0])
    fin = FrameInput(first, cam, body, req.plates.read(first))
    backend = flow_backend(req.config.at_plate_size(*size))
    fit = align_in_plate(req.config, skin, texture.image, fin, backend, 8.0)
    n = len(true)

    def rms_px(points):
        d = cam.project(points[:n])[0] - cam.project(true)[0]
        return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))

    assert rms_px(slid) > 1.5
    assert rms_px(fit.points) < 0.25
    assert fit.seen.any() and fit.agreement is not None


# ------------------------------------------------------------------ tracking
def test_an_off_body_shot_tracks_like_the_on_body_shot(shots, tmp_path, caplog):
    on, off = shots
    a = track_shot(on.shot, str(tmp_path / "on.usda"), checkpoint_every=0)
    with caplog.at_level(logging.INFO, logger="usdskin"):
        b = track_shot(off.shot, str(tmp_path / "off.usda"), checkpoint_every=0)
    line = next(r.getMessage() for r in caplog.records if "aligned: rotated" in r.getMessage())
    assert "off the body at frame 1001" in line and "residual off the body" in line
    pa, pb = _points(a.output), _points(b.output)
    assert sorted(pa) == sorted(pb) == [1001, 1002, 1003, 1004]
    for f in pa:  # both in the reference's own space, which is the same prim transform
        d = np.linalg.norm(pa[f] - pb[f], axis=1) * MM
        assert np.sqrt(np.mean(d**2)) < 0.03 and d.max() < 0.15, (f, d.max())
    record = _prim(b.output, TRACKED).GetCustomDataByKey(ALIGNMENT_KEY)
    assert record["rotationDegrees"] == pytest.approx(3.0, abs=0.2)
    assert np.linalg.norm(np.array(record["centroidShift"])) * MM == pytest.approx(1.5, abs=0.1)
    assert record["residual"] <= record["tolerance"] and record["stages"] == "body, plate"
    assert record["plateAgreement"] > 0.5 and isinstance(record["plateKept"], bool)
    assert record["offBody"] * MM > 1.5
    # the recorded transform (world space, p' = p M) takes the reference to where it lies on the body
    ref_off, ref_on = _world_reference(off.shot), _world_reference(on.shot)
    moved = np.c_[ref_off, np.ones(len(ref_off))] @ np.array(record["transform"])
    d = np.linalg.norm(moved[:, :3] - ref_on, axis=1) * MM
    assert np.sqrt(np.mean(d**2)) < 0.03 and d.max() < 0.15, (np.sqrt(np.mean(d**2)), d.max())
    assert np.linalg.norm(ref_off - ref_on, axis=1).max() * MM > 1.5
    assert _prim(a.output, TRACKED).GetCustomDataByKey(ALIGNMENT_KEY) is None


def _world_reference(shot: str) -> np.ndarray:
    """The reference skin's points in world space, as authored in ``shot``."""
    prim = _prim(shot, SKIN)
    p = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), np.float64)
    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    return p @ m[:3, :3] + m[3, :3]


def test_a_hopeless_reference_is_refused_with_its_distance(tmp_path, cli):
    far = make_shot(tmp_path / "far", **dict(SHOT, frames=2), reference_offset=(20.0, 30.0))
    out = tmp_path / "far.usda"
    before = ShotCopy(str(tmp_path)).snapshot()
    for run in cli.both("track", far.shot, "-o", out):
        assert run.code == ShotError.exit_code, run.err
        assert "scene units off the body" in run.message and "too far to align" in run.message
        assert len(run.err_lines) == 1 and "Traceback" not in run.err
        assert ShotCopy(str(tmp_path)).snapshot() == before, "a refused shot left or changed files"


def _reshaped(shot: str, folder) -> str:
    """A copy of ``shot`` whose reference is 15 % larger than the body's skin, 1 mm off it."""
    shutil.copytree(os.path.dirname(shot), folder)
    path = os.path.join(folder, os.path.basename(shot))
    stage = Usd.Stage.Open(path)
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(SKIN)).GetPointsAttr()
    p = np.array(attr.Get(), np.float64)
    c = p.mean(axis=0)
    attr.Set(Vt.Vec3fArray.FromNumpy(((p - c) * 1.15 + c + 0.1).astype(np.float32)))
    stage.GetRootLayer().Save()
    return path


def test_a_reference_of_another_shape_is_refused(shots, tmp_path, cli):
    path = _reshaped(shots[0].shot, tmp_path / "shot")
    out = tmp_path / "big.usda"
    run = cli.inproc("track", path, "-o", out)
    assert run.code == ShotError.exit_code, run.err
    assert "aligned rigidly to the body they still lie up to" in run.message
    assert "does not fit the body's shape" in run.message and not out.exists()


def test_a_baked_texture_keeps_the_3d_fit(shots, tmp_path, caplog):
    """Without a texture the atlas is baked from the first plate where the skin lies, so the
    plate says nothing about the slide: only the 3D stage runs, and the line says so."""
    _, off = shots
    shutil.copytree(os.path.dirname(off.shot), tmp_path / "shot")
    path = str(tmp_path / "shot" / "shot.usda")
    stage = Usd.Stage.Open(path)
    stage.GetPrimAtPath(SKIN).RemoveProperty("skinTracking:texture")
    stage.GetPrimAtPath(SKIN).GetRelationship("material:binding").ClearTargets(True)
    stage.GetRootLayer().Save()
    with caplog.at_level(logging.INFO, logger="usdskin"):
        summary = track_shot(path, str(tmp_path / "out.usda"), checkpoint_every=0)
    assert any("its slide along the body is the 3D fit's" in r.getMessage() for r in caplog.records)
    record = _prim(summary.output, TRACKED).GetCustomDataByKey(ALIGNMENT_KEY)
    assert record["stages"] == "body" and "plateSlidePixels" not in record



def test_strict_refuses_a_reference_off_the_body_with_its_distance(shots, tmp_path, cli):
    """``reference_alignment`` ``strict`` (``--set`` or the request's
    ``skinTracking:referenceAlignment``) keeps the contract's refusal: a reference 1.5 mm off
    the body is exit 3 naming the distance, nothing written; the default aligns it."""
    _, off = shots
    out = tmp_path / "strict.usda"
    for run in cli.both("track", off.shot, "-o", out, "--set", "reference_alignment=strict"):
        assert run.code == ShotError.exit_code, run.err
        assert "scene units off the body" in run.message and "referenceAlignment is strict" in run.message
        assert len(run.err.strip().splitlines()) == 1 and not out.exists()
    folder = tmp_path / "authored"
    shutil.copytree(os.path.dirname(off.shot), folder)
    path = str(folder / os.path.basename(off.shot))
    stage = Usd.Stage.Open(path)
    stage.GetPrimAtPath(SKIN).CreateAttribute("skinTracking:referenceAlignment",
                                              Sdf.ValueTypeNames.Token).Set("strict")
    stage.GetRootLayer().Save()
    run = cli.inproc("track", path, "-o", out, "--frames", "1001:1002")
    assert run.code == ShotError.exit_code and "referenceAlignment is strict" in run.message
    assert not out.exists()
    # the command line wins over the request: register aligns it and records what it did
    run = cli.inproc("track", path, "-o", out, "--frames", "1001:1002",
                     "--set", "reference_alignment=register")
    assert run.code == 0, run.err
    assert _prim(str(out), TRACKED).GetAttribute("skinTracking:referenceAlignment").Get() == "register"
    assert _prim(str(out), TRACKED).GetCustomDataByKey(ALIGNMENT_KEY) is not None


def test_strict_tracks_a_reference_on_the_body_as_register_does(shots, tmp_path):
    on, _ = shots
    a = track_shot(on.shot, str(tmp_path / "register.usda"), checkpoint_every=0,
                   overrides={"frame_range": (1001, 1002)})
    b = track_shot(on.shot, str(tmp_path / "strict.usda"), checkpoint_every=0,
                   overrides={"frame_range": (1001, 1002), "reference_alignment": "strict"})
    pa, pb = _points(a.output), _points(b.output)
    assert all(np.array_equal(pa[f], pb[f]) for f in pa) and sorted(pa) == [1001, 1002]
    assert _prim(b.output, TRACKED).GetAttribute("skinTracking:referenceAlignment").Get() == "strict"
