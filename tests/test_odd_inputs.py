"""Plates and shots as studios hand them over, odd but legal or subtly broken: EXR data
windows (overscan, autocrop), multi-channel plates, impossible plate headers, frame tokens
in folder names, missing and self-referencing sublayers, ``.usdz`` packages, requests
under instanceable prims, relationships with two targets, frame numbers past 32 bits.

Each case runs on a copy of the session shot (real EXR plates written through
OpenImageIO, real USD layers) and is checked as ``tests/test_cli.py`` checks bad input:
the documented exit code, one line naming what is wrong, no traceback, nothing left
behind; or, for a legal plate, the very result the plain shot gives.
"""

from __future__ import annotations

import os
import resource
import shutil
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import BODY, CAMERA, REFERENCE, TRACKED, Cli, Tracked
from pxr import Sdf, Usd, UsdGeom
from test_cli import ShotCopy, assert_one_line_error

from usdskin.errors import EXIT_MEDIA, EXIT_OK, EXIT_OUTPUT, EXIT_SHOT
from usdskin.media.image_io import image_size, read_grey
from usdskin.pipeline import track_shot

FRAMES = range(1001, 1006)


@pytest.fixture
def copy(tracked: Tracked, tmp_path) -> ShotCopy:
    shutil.copytree(os.path.dirname(tracked.shot.shot), tmp_path / "shot")
    return ShotCopy(str(tmp_path))


def _pixels(path: str) -> np.ndarray:
    buf = oiio.ImageBuf(path)
    return np.asarray(buf.get_pixels(oiio.FLOAT))


def _write(path: str, pixels: np.ndarray, *, origin=(0, 0), frame=None, names=None) -> None:
    """A half EXR of ``pixels (H, W, C)`` as its data window at ``origin``, with the display
    window ``frame = (x, y, w, h)`` (default: the data window)."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, oiio.HALF)
    spec.x, spec.y = origin
    fx, fy, fw, fh = frame or (origin[0], origin[1], w, h)
    spec.full_x, spec.full_y, spec.full_width, spec.full_height = fx, fy, fw, fh
    if names:
        spec.channelnames = tuple(names)
    out = oiio.ImageOutput.create(path)
    assert out.open(path, spec), out.geterror()
    assert out.write_image(np.ascontiguousarray(pixels, np.float32)), out.geterror()
    out.close()


def _points(out: str) -> np.ndarray:
    stage = Usd.Stage.Open(out)
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(TRACKED)).GetPointsAttr()
    return np.stack([np.array(attr.Get(f), np.float64) for f in FRAMES])


# ------------------------------------------------------------------ EXR data windows
def test_an_overscan_plate_is_cropped_to_its_display_window(copy: ShotCopy, tracked: Tracked) -> None:
    """Overscan of 8 px left and right, 6 px top and bottom (the same 4:3 aspect, so the
    camera check cannot catch it), filled with noise: the track is the plain shot's."""
    rng = np.random.default_rng(7)
    for f in FRAMES:
        px = _pixels(copy.plate(f))
        h, w, c = px.shape
        big = rng.random((h + 12, w + 16, c)).astype(np.float32)
        big[6:6 + h, 8:8 + w] = px
        _write(copy.plate(f), big, origin=(-8, -6), frame=(0, 0, w, h))
        assert image_size(copy.plate(f)) == (w, h)
        np.testing.assert_array_equal(read_grey(copy.plate(f)), read_grey(tracked.shot.plates[f - 1001]))
    out = track_shot(copy.shot, os.path.join(copy.root, "out.usda")).output
    np.testing.assert_allclose(_points(out), _points(tracked.output), atol=1e-6)


def test_an_autocropped_plate_is_black_outside_its_data_window(copy: ShotCopy, tmp_path) -> None:
    """Plates black outside a box, once stored whole and once autocropped to the box (the
    data window inside the display window, not at its origin): one and the same track."""
    whole = ShotCopy(str(tmp_path / "whole"))
    shutil.copytree(copy.folder, whole.folder)
    for f in FRAMES:
        px = _pixels(copy.plate(f))
        h, w, _ = px.shape
        box = px[10:h - 14, 20:w - 12].copy()
        px[:] = 0.0
        px[10:h - 14, 20:w - 12] = box
        _write(whole.plate(f), px)
        _write(copy.plate(f), box, origin=(20, 10), frame=(0, 0, w, h))
        assert image_size(copy.plate(f)) == (w, h)
        np.testing.assert_array_equal(read_grey(copy.plate(f)), read_grey(whole.plate(f)))
    a = track_shot(whole.shot, os.path.join(whole.root, "out.usda")).output
    b = track_shot(copy.shot, os.path.join(copy.root, "out.usda")).output
    np.testing.assert_array_equal(_points(a), _points(b))


def test_a_display_window_off_the_origin_frames_the_plate(tmp_path) -> None:
    """The display window's top-left pixel is the plate's (0, 0), wherever it lies."""
    px = np.random.default_rng(3).random((12, 16, 3)).astype(np.float32)
    _write(str(tmp_path / "a.exr"), px, origin=(100, 50), frame=(96, 48, 16, 12))
    got = read_grey(str(tmp_path / "a.exr"))
    _write(str(tmp_path / "b.exr"), px)
    want = read_grey(str(tmp_path / "b.exr"))
    assert got.shape == (12, 16)
    np.testing.assert_array_equal(got[2:, 4:], want[:10, :12])
    assert not got[:2].any() and not got[:, :4].any()


# ------------------------------------------------------------------ plate channels
def _aov_only(path: str) -> None:
    """Rewrite a plate as an AOV file: depth, ids, normals and positions, no picture."""
    px = _pixels(path)
    h, w, _ = px.shape
    names = ("Z", "id", "N.x", "N.y", "N.z", "P.x", "P.y", "P.z")
    _write(path, np.repeat(px[..., :1], len(names), axis=2), names=names)


def _alpha_only(path: str) -> None:
    _write(path, _pixels(path)[..., :1], names=("A",))


@pytest.mark.parametrize(("damage", "channels"), [(_aov_only, "Z, id, N.x"), (_alpha_only, "A")],
                         ids=["aov-only", "alpha-only"])
def test_a_plate_without_a_picture_channel_is_refused(cli: Cli, copy: ShotCopy, damage, channels) -> None:
    damage(copy.plate(1003))
    run = cli.inproc("track", copy.shot, "-o", os.path.join(copy.root, "out.usda"))
    assert run.code == EXIT_MEDIA, run.err
    assert_one_line_error([run], "plate of frame 1003", "no R, G, B or Y channel", channels,
                          "finger.1003.exr")
    assert not os.path.exists(os.path.join(copy.root, "out.usda"))


def test_picture_channels_are_picked_by_name_among_others(copy: ShotCopy, tracked: Tracked) -> None:
    """A plate with depth, ids and normals beside R, G, B reads as its R, G, B."""
    px = _pixels(copy.plate(1002))
    h, w, _ = px.shape
    extra = np.random.default_rng(1).random((h, w, 5)).astype(np.float32)
    names = ("Z", "id", "R", "N.x", "G", "N.y", "B", "N.z")
    stack = np.concatenate([extra[..., :2], px[..., :1], extra[..., 2:3], px[..., 1:2], extra[..., 3:4],
                            px[..., 2:3], extra[..., 4:5]], axis=2)
    _write(copy.plate(1002), stack, names=names)
    np.testing.assert_array_equal(read_grey(copy.plate(1002)), read_grey(tracked.shot.plates[1]))
    grey = np.ascontiguousarray(px[..., :1])
    _write(copy.plate(1004), np.concatenate([extra[..., :1], grey], axis=2), names=("Z", "Y"))
    assert read_grey(copy.plate(1004)).shape == (h, w)


# ------------------------------------------------------------------ impossible headers
def _huge_header(path: str, side: int) -> None:
    """A real EXR header claiming ``side``² pixels in a 5 MB file: a 16² zip EXR whose
    data and display windows are rewritten, then padded (OpenImageIO refuses a header
    that claims far more than a tiny file could hold, not one in a file of this size)."""
    _write(path, np.zeros((16, 16, 3), np.float32))
    with open(path, "rb") as fh:
        data = fh.read()
    box = struct.pack("<iiii", 0, 0, 15, 15)
    assert data.count(box) == 2
    with open(path, "wb") as fh:
        fh.write(data.replace(box, struct.pack("<iiii", 0, 0, side - 1, side - 1)) + bytes(5_000_000))


def test_a_plate_header_too_big_for_memory_is_refused_before_frame_1(copy: ShotCopy) -> None:
    """50000² float RGB needs 28 GiB: run under a 16 GiB address-space limit (``ulimit
    -v``, as farms set), the plate is refused from its header, in one line, exit 4."""
    _huge_header(copy.plate(1004), 50000)
    limit = 16 * 2**30

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    script = os.path.join(os.path.dirname(sys.executable), "usdskin")
    proc = subprocess.run([script, "track", copy.shot, "-o", os.path.join(copy.root, "out.usda")],
                          capture_output=True, text=True, preexec_fn=cap, timeout=300, check=False)
    assert proc.returncode == EXIT_MEDIA, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    for frag in ("plate of frame 1004", "50000x50000", "GiB of memory", "finger.1004.exr"):
        assert frag in lines[0], lines[0]
    assert not os.path.exists(os.path.join(copy.root, "out.usda"))


def test_the_plain_shot_still_tracks_under_the_same_limit(copy: ShotCopy) -> None:
    """The limit of the test above leaves room for a real shot (the check is not a refusal
    of everything under ``ulimit -v``)."""
    limit = 16 * 2**30

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    script = os.path.join(os.path.dirname(sys.executable), "usdskin")
    proc = subprocess.run([script, "track", copy.shot, "-q", "-o", os.path.join(copy.root, "out.usda")],
                          capture_output=True, text=True, preexec_fn=cap, timeout=300, check=False)
    assert proc.returncode == EXIT_OK, proc.stderr
    assert REFERENCE in proc.stdout


# ------------------------------------------------------------------ what the shot composes
def _script(*argv: object) -> subprocess.CompletedProcess[str]:
    """``usdskin ARGV`` through the installed script: USD prints its own diagnostics on the
    process's stderr, where only a subprocess sees them."""
    script = os.path.join(os.path.dirname(sys.executable), "usdskin")
    return subprocess.run([script, *map(str, argv)], capture_output=True, text=True, timeout=300, check=False)


def _one_line(proc: subprocess.CompletedProcess[str], code: int, *fragments: str) -> None:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == code, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("usdskin: error: "), proc.stderr
    for frag in fragments:
        assert frag in lines[0], lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def _sublayer(shot: str, *paths: str) -> None:
    layer = Sdf.Layer.FindOrOpen(shot)
    for p in paths:
        layer.subLayerPaths.append(p)
    assert layer.Save()


def test_a_missing_sublayer_is_an_error(copy: ShotCopy) -> None:
    """USD skips a sublayer it cannot load with a warning; the shot is then not what its
    author composed: exit 3, one line naming the sublayer and the layer that lists it."""
    grade = os.path.join(copy.folder, "grade.usda")
    Sdf.Layer.CreateNew(grade).Save()
    _sublayer(grade, "./lighting_v003.usda")
    _sublayer(copy.shot, "./grade.usda")
    out = os.path.join(copy.root, "out.usda")
    _one_line(_script("track", copy.shot, "-o", out), EXIT_SHOT, "could not load sublayer",
              "lighting_v003.usda", "grade.usda")
    assert not os.path.exists(out)


def test_self_sublayering_layers_give_one_warning_line_each(copy: ShotCopy, tracked: Tracked) -> None:
    """A shot and a layer it sublayers that both sublayer themselves: USD skips the repeats;
    the track is the plain shot's, and each cycle is one warning line (no C++ dump)."""
    extra = os.path.join(copy.folder, "extra.usda")
    Sdf.Layer.CreateNew(extra).Save()
    _sublayer(extra, "./extra.usda")
    _sublayer(copy.shot, "./shot.usda", "./extra.usda")
    out = os.path.join(copy.root, "out.usda")
    proc = _script("track", copy.shot, "-q", "-o", out)
    assert proc.returncode == EXIT_OK, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 2, proc.stderr
    assert all(line.startswith("usdskin: warning: ") and "cycles" in line for line in lines), proc.stderr
    assert any("shot.usda@ has cycles" in line for line in lines) and any("extra.usda@ has cycles" in line
                                                                          for line in lines), proc.stderr
    np.testing.assert_allclose(_points(out), _points(tracked.output), atol=1e-6)


def test_a_usdz_shot_is_refused_in_one_line(copy: ShotCopy) -> None:
    """A ``.usdz`` package: its plates (were they packaged) cannot be read from inside it."""
    usdz = os.path.join(copy.folder, "shot.usdz")
    assert Sdf.Layer.FindOrOpen(copy.shot).Export(os.path.join(copy.folder, "inner.usdc"))
    with zipfile.ZipFile(usdz, "w", zipfile.ZIP_STORED) as z:
        z.write(os.path.join(copy.folder, "inner.usdc"), "inner.usdc")
        for f in FRAMES:
            z.write(copy.plate(f), f"plates/finger.{f}.exr")
    assert Usd.Stage.Open(usdz).GetPrimAtPath(REFERENCE)  # a real package, with the shot inside
    _one_line(_script("track", usdz), EXIT_SHOT, "shot.usdz", ".usdz package", "unzip")


def _second_target(rel: str, kind: str):
    def edit(stage: Usd.Stage) -> None:
        skin = stage.GetPrimAtPath(REFERENCE)
        first = skin.GetRelationship(rel).GetTargets()[0]
        twin = first.ReplaceName(first.name + "B")
        Sdf.CopySpec(stage.GetRootLayer(), first, stage.GetRootLayer(), twin)
        skin.GetRelationship(rel).AddTarget(twin)
        assert stage.GetPrimAtPath(twin).GetTypeName() == kind
    return edit


@pytest.mark.parametrize(("rel", "kind", "first", "second"),
                         [("skinTracking:camera", "Camera", CAMERA, CAMERA + "B"),
                          ("skinTracking:body", "Mesh", BODY, BODY + "B")], ids=["camera", "body"])
def test_a_relationship_with_two_targets_is_refused_naming_both(cli: Cli, copy: ShotCopy, rel, kind, first,
                                                                 second) -> None:
    copy.edit(_second_target(rel, kind))
    run = cli.inproc("track", copy.shot, "-o", os.path.join(copy.root, "out.usda"))
    assert run.code == EXIT_SHOT, run.err
    assert_one_line_error([run], REFERENCE, rel, first, second)


def test_frames_past_32_bits_are_refused_in_one_line(copy: ShotCopy) -> None:
    """The shot retimed past frame 2³¹ − 1 (a root layer sublayering it with an offset):
    ``skinTracking:frameRange`` is an int2, so the range is refused before anything runs."""
    offset = 2**31
    root = Sdf.Layer.CreateNew(os.path.join(copy.folder, "late.usda"))
    root.subLayerPaths.append("./shot.usda")
    root.subLayerOffsets[0] = Sdf.LayerOffset(offset)
    root.startTimeCode, root.endTimeCode = offset + 1001, offset + 1005
    assert root.Save()
    out = os.path.join(copy.root, "out.usda")
    _one_line(_script("track", root.identifier, "-o", out), EXIT_SHOT, REFERENCE, str(offset + 1001),
              "2147483647", "frameRange")
    assert not os.path.exists(out)


# ------------------------------------------------------------------ odd folder names
@pytest.mark.parametrize("folder", ["take#2", "grade_100%d", "$FX_elements"])
def test_frame_tokens_in_folder_names_are_taken_as_written(tracked: Tracked, tmp_path, folder) -> None:
    """Only the plate pattern's file name carries a frame token: a shot in ``take#2/``
    tracks its own plates, as the plain shot does."""
    shot_dir = tmp_path / folder / "shot"
    shutil.copytree(os.path.dirname(tracked.shot.shot), shot_dir)
    out = track_shot(str(shot_dir / "shot.usda"), str(tmp_path / "out.usda")).output
    np.testing.assert_allclose(_points(out), _points(tracked.output), atol=1e-6)


def test_a_newline_in_the_shot_folder_is_refused_before_frame_1(tracked: Tracked, tmp_path, cli: Cli) -> None:
    """USD cannot record a path holding a newline as the output's sublayer: exit 5, one
    line, before anything is tracked (no checkpoint, no clip, no output)."""
    shot_dir = tmp_path / "day\n2" / "shot"
    shutil.copytree(os.path.dirname(tracked.shot.shot), shot_dir)
    os.remove(shot_dir / "shot.skin.usda")
    before = sorted(os.listdir(shot_dir))
    run = cli.inproc("track", shot_dir / "shot.usda", "--set", "checkpoint_every=1")
    assert run.code == EXIT_OUTPUT, run.err
    assert_one_line_error([run], "shot path", "day\\n2", "control character 0x0a")
    assert not [line for line in run.err_lines if "frames" in line], run.err  # frame 1 was not tracked
    assert sorted(os.listdir(shot_dir)) == before


# ------------------------------------------------------------------ instanced reference skins
def _instance_the_skin(shot: str) -> str:
    """Move the reference skin into a prototype (``class "SkinAsset"``) that an
    instanceable ``/World/Finger/SkinGroup`` references; returns the skin's new path."""
    layer = Sdf.Layer.FindOrOpen(shot)
    asset = Sdf.CreatePrimInLayer(layer, "/SkinAsset")
    asset.specifier, asset.typeName = Sdf.SpecifierClass, "Xform"
    assert Sdf.CopySpec(layer, REFERENCE, layer, "/SkinAsset/Skin")
    edit = Sdf.BatchNamespaceEdit()
    edit.Add(REFERENCE, Sdf.Path.emptyPath)
    assert layer.Apply(edit)
    group = Sdf.CreatePrimInLayer(layer, "/World/Finger/SkinGroup")
    group.specifier, group.typeName, group.instanceable = Sdf.SpecifierDef, "Xform", True
    group.referenceList.Prepend(Sdf.Reference(primPath="/SkinAsset"))
    assert layer.Save()
    stage = Usd.Stage.Open(shot)
    skin = stage.GetPrimAtPath("/World/Finger/SkinGroup/Skin")
    assert skin.IsInstanceProxy()
    return str(skin.GetPath())


@pytest.mark.parametrize("named", [False, True], ids=["found", "--prim"])
def test_a_reference_skin_inside_an_instance_is_tracked(cli: Cli, copy: ShotCopy, tracked: Tracked,
                                                        named: bool) -> None:
    """Requests are found in instance proxies; the output layer un-instances the enclosing
    prim (the shot stays as it was) so the tracked skin is authored beside the reference."""
    skin = _instance_the_skin(copy.shot)
    shot_bytes = Path(copy.shot).read_bytes()
    out = os.path.join(copy.root, "out.usda")
    run = cli.inproc("track", copy.shot, "-q", "-o", out, *(["--prim", skin] if named else []))
    assert run.code == EXIT_OK, run.err
    assert run.out.startswith(f"{skin}_tracked: 5 frames"), run.out
    stage = Usd.Stage.Open(out)
    prim = stage.GetPrimAtPath(skin + "_tracked")
    assert prim and not prim.IsInstanceProxy()
    assert not stage.GetPrimAtPath("/World/Finger/SkinGroup").IsInstance()
    attr = UsdGeom.Mesh(prim).GetPointsAttr()
    got = np.stack([np.array(attr.Get(f), np.float64) for f in FRAMES])
    np.testing.assert_allclose(got, _points(tracked.output), atol=1e-6)
    assert Path(copy.shot).read_bytes() == shot_bytes
    assert Usd.Stage.Open(copy.shot).GetPrimAtPath("/World/Finger/SkinGroup").IsInstance()


# ------------------------------------------------------------------ what a viewer shows
_FLATTEN = """
import sys
from pxr import Usd, Sdf
stage = Usd.Stage.Open(sys.argv[1])
assert not Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("SkinTrackingAPI")  # no plugin path
flat = stage.Flatten()
attr = flat.GetAttributeAtPath(sys.argv[2] + ".skinTracking:confidence")
print(sorted(flat.ListTimeSamplesForPath(attr.path)) if attr else "missing")
"""


def test_a_clip_output_flattened_without_the_plugin_keeps_its_confidence(copy: ShotCopy) -> None:
    """The clip root declares ``skinTracking:confidence`` like the other clip attributes:
    ``Usd.Stage.Flatten`` in a process that does not know the schema keeps every frame's
    confidence."""
    out = os.path.join(copy.root, "out.usda")
    track_shot(copy.shot, out, clip_frames=2)
    layer = Sdf.Layer.FindOrOpen(out)
    spec = layer.GetPrimAtPath(TRACKED)
    assert spec.HasInfo("clips")
    assert spec.properties["skinTracking:confidence"].typeName == Sdf.ValueTypeNames.Float
    env = {k: v for k, v in os.environ.items() if k != "PXR_PLUGINPATH_NAME"}
    proc = subprocess.run([sys.executable, "-c", _FLATTEN, out, TRACKED], capture_output=True, text=True,
                          env=env, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[0] == str([float(f) for f in FRAMES]), proc.stdout


def test_the_output_shows_the_tracked_skin_not_the_reference(tracked: Tracked) -> None:
    """Opened in a viewer, the superseded reference skin (which lies where the tracked skin
    starts) is invisible, by one opinion of the output layer; the tracked skin is shown."""
    stage = Usd.Stage.Open(tracked.output)
    shown = [p.GetPath() for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)
             and UsdGeom.Imageable(p).ComputeVisibility(1001) != UsdGeom.Tokens.invisible]
    assert Sdf.Path(TRACKED) in shown and Sdf.Path(REFERENCE) not in shown


@pytest.mark.parametrize("name", ["skinTracking:smothness", "skinTracking:slideMomentum"],
                         ids=["misspelt", "not a setting of this build"])
def test_a_request_property_the_schema_lacks_is_refused(cli: Cli, copy: ShotCopy, name: str) -> None:
    """An authored ``skinTracking:*`` property the schema does not declare would otherwise be
    ignored and the request tracked with the default instead: it is one line, exit 3, nothing
    written."""
    copy.edit(lambda stage: stage.GetPrimAtPath(REFERENCE).CreateAttribute(name, Sdf.ValueTypeNames.Float)
              .Set(30.0))
    before = copy.snapshot()
    out = os.path.join(copy.root, "out.usda")
    runs = cli.both("track", copy.shot, "-o", out)
    assert all(r.code == EXIT_SHOT for r in runs), [r.err for r in runs]
    assert_one_line_error(runs, REFERENCE, name, "--list-settings")
    assert copy.snapshot() == before and not os.path.exists(out)
