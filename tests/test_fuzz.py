"""Property-based tests (hypothesis): whatever the input, a clear error or a sound result.

Every outcome must be either a result that passes the contract's checks or a
:class:`~usdskin.errors.UsdSkinError` with a one-line message: never another exception,
a hang or, from the command line, a traceback. The readers are fuzzed directly (a whole
track per example would be too slow): malformed reference meshes written to real USD
layers (counts, indices, points and ``primvars:st`` with NaN, wrong lengths, negative
indices, zero-area faces), cameras (zero, negative or infinite lens values, orthographic,
huge offsets), frame patterns (``#``, ``%0Nd``, ``$FN``, no token, negative frames) and
plate headers (real images of odd sizes and channel counts, truncated and random bytes,
a zero-size PNG, sizes that change). The command line gets a few fuzzed argument lists.

Examples are derandomised (the same ones every run) and bounded so the file runs in a
few seconds; raise ``max_examples`` locally to search harder.
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import Cli, Tracked, run_script
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from pxr import Sdf, Usd, UsdGeom, Vt

from usdskin.errors import EXIT_INTERNAL, UsdSkinError
from usdskin.geometry.mesh import check_points, degenerate_triangles, st_per_corner, triangulate
from usdskin.media.image_io import image_size, read_grey
from usdskin.media.plates import PlateSequence, frame_path, has_frame_token
from usdskin.usd.shot_reader import MAX_FRAME_DIGITS, ShotReader, find_requests

FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
_names = itertools.count()


def _kind(exc: BaseException) -> str:
    """The error's class and words without numbers or paths (for hypothesis' statistics)."""
    words = re.sub(r"[-+]?\d[\d.e+-]*|/\S+", "_", str(exc).split(": ", 1)[-1])
    return f"{type(exc).__name__}: {words[:40]}"


def one_line_error(exc: BaseException) -> None:
    """A user error, one line, that says something."""
    assert isinstance(exc, UsdSkinError), f"{type(exc).__name__}: {exc}"
    msg = str(exc)
    assert msg and "\n" not in msg and len(msg) < 2000, repr(msg)


# ------------------------------------------------------------------ meshes, in numpy
small_ints = st.integers(-3, 12)
coords = st.floats(allow_nan=True, allow_infinity=True, width=32) | st.floats(-10, 10)


@FUZZ
@given(counts=st.lists(small_ints, max_size=6), indices=st.lists(small_ints, max_size=24),
       n_points=st.integers(0, 10), left=st.booleans())
def test_triangulate(counts, indices, n_points, left) -> None:
    try:
        tri = triangulate(np.array(counts, np.int64), np.array(indices, np.int64), n_points, left_handed=left)
    except Exception as exc:  # noqa: BLE001 - the property is about which exceptions
        one_line_error(exc)
        return
    assert tri.triangles.shape[1:] == (3,) and len(tri.triangles) == sum(c - 2 for c in counts)
    assert tri.triangles.min() >= 0 and tri.triangles.max() < n_points
    assert np.array_equal(tri.triangles, np.array(indices)[tri.corners])
    assert tri.faces.min() >= 0 and tri.faces.max() < len(counts)


@FUZZ
@given(points=st.lists(st.tuples(coords, coords, coords), max_size=8),
       st_values=st.lists(st.tuples(coords, coords), max_size=12),
       interp=st.sampled_from(["vertex", "varying", "faceVarying", "uniform", "constant", "bogus"]),
       st_indices=st.none() | st.lists(small_ints, max_size=12))
def test_points_and_st(points, st_values, interp, st_indices) -> None:
    counts, indices = np.array([3, 3]), np.array([0, 1, 2, 0, 2, 3])
    try:
        p = check_points(np.array(points, np.float64).reshape(-1, 3), "/Skin")
        tri = triangulate(counts, indices, len(p), where="/Skin")
        bad = degenerate_triangles(p, tri.triangles)
        idx = None if st_indices is None else np.array(st_indices, np.int64)
        corner = st_per_corner(np.array(st_values, np.float64).reshape(-1, 2), interp, idx, tri, len(p),
                               len(indices), "/Skin")
    except Exception as exc:  # noqa: BLE001
        one_line_error(exc)
        return
    assert np.all(np.isfinite(p)) and bad.shape == (len(tri.triangles),)
    assert corner.shape == (len(tri.triangles), 3, 2) and np.all(np.isfinite(corner))


# ------------------------------------------------------------------ meshes and cameras, in USD
def _write_shot(folder: str, *, counts, indices, points, st_values, st_interp, st_3d, focal, h_ap, v_ap,
                h_off, projection, plates) -> str:
    path = os.path.join(folder, f"fuzz{next(_names)}.usda")
    stage = Usd.Stage.CreateNew(path)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    body = UsdGeom.Mesh.Define(stage, "/Body")
    body.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.array(
        [[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], np.float32)))
    body.CreateFaceVertexCountsAttr([4])
    body.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    cam = UsdGeom.Camera.Define(stage, "/Cam")
    cam.AddTranslateOp().Set((0.0, 0.0, 20.0))
    cam.CreateFocalLengthAttr(focal)
    cam.CreateHorizontalApertureAttr(h_ap)
    cam.CreateVerticalApertureAttr(v_ap)
    cam.CreateHorizontalApertureOffsetAttr(h_off)
    cam.CreateProjectionAttr(projection)
    skin = UsdGeom.Mesh.Define(stage, "/Skin")
    skin.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.array(points, np.float32).reshape(-1, 3)))
    skin.CreateFaceVertexCountsAttr(Vt.IntArray(counts))
    skin.CreateFaceVertexIndicesAttr(Vt.IntArray(indices))
    if st_values is not None:
        typ = Sdf.ValueTypeNames.Float3Array if st_3d else Sdf.ValueTypeNames.TexCoord2fArray
        pv = UsdGeom.PrimvarsAPI(skin).CreatePrimvar("st", typ, st_interp)
        width = 3 if st_3d else 2
        vals = np.array(st_values, np.float32).reshape(-1, 2)
        vals = np.concatenate([vals, np.zeros((len(vals), width - 2), np.float32)], axis=1)
        pv.Set(Vt.Vec3fArray.FromNumpy(vals) if st_3d else Vt.Vec2fArray.FromNumpy(vals))
    prim = skin.GetPrim()
    prim.AddAppliedSchema("SkinTrackingAPI")
    prim.CreateRelationship("skinTracking:body").SetTargets(["/Body"])
    prim.CreateRelationship("skinTracking:camera").SetTargets(["/Cam"])
    if plates is not None:
        prim.CreateAttribute("skinTracking:plates", Sdf.ValueTypeNames.Asset, False,
                             Sdf.VariabilityUniform).Set(Sdf.AssetPath(plates))
    stage.Save()
    return path


lens = st.sampled_from([0.0, -1.0, float("nan"), float("inf"), 1e-30, 1e30]) | st.floats(0.5, 100.0)
patterns = st.sampled_from(["./p.####.exr", "./p.%04d.png", "./p.$F4.tif", "./p.$F.exr", "./p.exr",
                            "./p.%0999d.exr", "./p.#################.exr", "", "./p.%d.exr"])
#: A sound quad patch on the body plane (4 points, 2 triangles, st per vertex).
GOOD_POINTS = [(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)]
GOOD_ST = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]


@st.composite
def meshes(draw):
    """Mostly the sound patch with one thing broken, sometimes anything at all."""
    if draw(st.integers(0, 3)) == 0:  # a quarter: anything at all
        return dict(counts=draw(st.lists(st.integers(-1, 6), max_size=4)),
                    indices=draw(st.lists(st.integers(-2, 7), max_size=14)),
                    points=draw(st.lists(st.tuples(coords, coords, st.floats(-0.001, 0.001)), max_size=8)),
                    st_values=draw(st.none() | st.lists(st.tuples(coords, coords), max_size=14)),
                    st_interp=draw(st.sampled_from(["vertex", "faceVarying", "uniform", "constant"])),
                    st_3d=draw(st.booleans()))
    mesh = dict(counts=[3, 3], indices=[0, 1, 2, 0, 2, 3], points=list(GOOD_POINTS), st_values=list(GOOD_ST),
                st_interp="vertex", st_3d=False)
    fault = draw(st.sampled_from(["none"] * 4 + ["nan point", "zero area", "negative index", "short st",
                                                 "nan st", "no st", "3d st", "quad", "counts sum"]))
    if fault == "nan point":
        mesh["points"][draw(st.integers(0, 3))] = (float("nan"), 0.0, 0.0)
    elif fault == "zero area":
        mesh["indices"] = [0, 1, 1, 0, 2, 3]
    elif fault == "negative index":
        mesh["indices"] = [0, 1, -2, 0, 2, 3]
    elif fault == "short st":
        mesh["st_values"] = GOOD_ST[:3]
    elif fault == "nan st":
        mesh["st_values"] = [(float("nan"), 0.0), *GOOD_ST[1:]]
    elif fault == "no st":
        mesh["st_values"] = None
    elif fault == "3d st":
        mesh["st_3d"] = True
    elif fault == "quad":
        mesh["counts"], mesh["indices"] = [4], [0, 1, 2, 3]
    elif fault == "counts sum":
        mesh["counts"] = [3, 4]
    return mesh


@st.composite
def cameras(draw):
    """A lens for plates of ``size``: often consistent with it, often not."""
    size = draw(st.tuples(st.integers(0, 64), st.integers(0, 48)))
    if draw(st.integers(0, 3)) > 0 and size[0] > 0 and size[1] > 0:
        h_ap = draw(st.floats(1.0, 50.0))
        lens_values = dict(focal=draw(st.floats(1.0, 100.0)), h_ap=h_ap, v_ap=h_ap * size[1] / size[0])
    else:
        lens_values = dict(focal=draw(lens), h_ap=draw(lens), v_ap=draw(lens))
    projection = draw(st.sampled_from(["perspective"] * 7 + ["orthographic"]))
    return dict(size=size, h_off=draw(st.sampled_from([0.0] * 5 + [1e12, -1e12, float("nan")])),
                projection=projection, **lens_values)


@FUZZ
@given(mesh=meshes(), camera=cameras(), plates=st.just("./p.####.exr") | patterns | st.none())
def test_shot_reader(tmp_path_factory, mesh, camera, plates) -> None:
    size = camera.pop("size")
    folder = str(tmp_path_factory.getbasetemp())
    path = _write_shot(folder, plates=plates, **mesh, **camera)
    try:
        reader = ShotReader(path)
        (prim,) = find_requests(reader.stage, path)
        req = reader.read_request(prim)
        cam = reader.camera(req.camera_path, req.frames[0], size)
    except Exception as exc:  # noqa: BLE001
        one_line_error(exc)
        event(_kind(exc))
        return
    event("a request read")
    n = len(req.skin.points_local)
    assert np.all(np.isfinite(req.skin.points_local))
    t = req.skin.triangulation.triangles
    assert t.min() >= 0 and t.max() < n and not degenerate_triangles(req.skin.points_local, t).any()
    assert req.skin.corner_st.shape == (len(t), 3, 2) and np.all(np.isfinite(req.skin.corner_st))
    assert req.frames == [1, 2, 3]
    assert has_frame_token(req.plates.path(1)) is False and req.plates.path(1) != req.plates.path(2)
    lens_values = [cam.focal_length, cam.horizontal_aperture, cam.vertical_aperture]
    assert all(0 < v < np.inf for v in lens_values) and np.all(np.isfinite(cam.camera_to_world))
    assert np.isfinite(cam.horizontal_aperture_offset) and cam.width > 0 and cam.height > 0
    assert abs((cam.width / cam.height) / (cam.horizontal_aperture / cam.vertical_aperture) - 1) <= 1e-3


# ------------------------------------------------------------------ frame patterns
tokens = st.one_of(st.integers(1, MAX_FRAME_DIGITS).map(lambda n: "#" * n),
                   st.integers(0, MAX_FRAME_DIGITS).map(lambda n: f"%0{n}d" if n else "%d"),
                   st.integers(0, MAX_FRAME_DIGITS).map(lambda n: f"$F{n}" if n else "$F"))
text = st.text(st.characters(codec="ascii", exclude_characters="#%$\x00/"), max_size=6)


@FUZZ
@given(prefix=text, token=st.none() | tokens, suffix=text,
       frames=st.lists(st.integers(-10**6, 10**7), min_size=1, max_size=5, unique=True))
def test_frame_patterns(prefix, token, suffix, frames) -> None:
    if token and token.startswith("$F") and suffix[:1].isdigit():
        suffix = "_" + suffix  # "$F" then a digit reads as padding ("$F4"), as in Houdini
    pattern = f"/plates/{prefix}{token or ''}{suffix}.exr"
    try:
        seq = PlateSequence(pattern, sorted(frames))
    except Exception as exc:  # noqa: BLE001
        one_line_error(exc)
        assert token is None
        return
    assert token is not None and has_frame_token(pattern)
    paths = [seq.path(f) for f in seq.frames]
    assert len(set(paths)) == len(paths)  # one file per frame
    for f, p in zip(seq.frames, paths, strict=True):
        assert p == frame_path(pattern, f)
        assert p.startswith(f"/plates/{prefix}") and p.endswith(f"{suffix}.exr")
        number = p[len(f"/plates/{prefix}"):len(p) - len(f"{suffix}.exr")]
        assert int(number) == f, (pattern, f, p)


# ------------------------------------------------------------------ plate headers
def _png_zero_size() -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", 0, 0, 8, 2, 0, 0, 0)
    idat = chunk(b"IDAT", zlib.compress(b""))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + idat + chunk(b"IEND", b"")


def _write_image(path: str, w: int, h: int, c: int, seed: int) -> None:
    data = np.random.default_rng(seed).random((h, w, c)).astype(np.float32)
    out = oiio.ImageOutput.create(path)
    fmt = "half" if path.endswith(".exr") else oiio.UINT8
    assert out.open(path, oiio.ImageSpec(w, h, c, fmt)), out.geterror()
    assert out.write_image(data if fmt == "half" else (data * 255).astype(np.uint8))
    out.close()


@FUZZ
@given(ext=st.sampled_from([".exr", ".png", ".tif"]), w=st.integers(1, 24), h=st.integers(1, 24),
       c=st.integers(1, 5), damage=st.sampled_from(["none", "truncate", "random", "empty", "zero-size png"]),
       cut=st.floats(0.0, 1.0), seed=st.integers(0, 2**16))
def test_plate_headers(ext, w, h, c, damage, cut, seed) -> None:
    if ext == ".png" and c > 4:
        c = 4
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "plate.0001" + ext)
        _write_image(path, w, h, c, seed)
        data = Path(path).read_bytes()
        if damage == "truncate":
            Path(path).write_bytes(data[: int(cut * (len(data) - 1))])
        elif damage == "random":
            noise = np.random.default_rng(seed).integers(0, 256, 300, dtype=np.uint8)
            Path(path).write_bytes(noise.tobytes())
        elif damage == "empty":
            Path(path).write_bytes(b"")
        elif damage == "zero-size png":
            Path(path).write_bytes(_png_zero_size())
        try:
            size = image_size(path, "plate of frame 1")
            grey = read_grey(path, "plate of frame 1")
        except Exception as exc:  # noqa: BLE001
            one_line_error(exc)
            assert path in str(exc) and "frame 1" in str(exc)
            event(f"{damage}: {type(exc).__name__}")
            return
        event(f"{damage}: read")
        assert size == (w, h) and grey.shape == (h, w) and grey.dtype == np.float32
        assert np.all(np.isfinite(grey)) and grey.min() >= 0.0 and grey.max() <= 1.0


@FUZZ
@given(sizes=st.lists(st.tuples(st.integers(1, 6), st.integers(1, 6)), min_size=2, max_size=4))
def test_plate_sizes_that_change(sizes) -> None:
    with tempfile.TemporaryDirectory() as folder:
        frames = list(range(1, len(sizes) + 1))
        for f, (w, h) in zip(frames, sizes, strict=True):
            _write_image(os.path.join(folder, f"p.{f:04d}.png"), w, h, 3, f)
        seq = PlateSequence(os.path.join(folder, "p.####.png"), frames)
        try:
            got = seq.check()
        except Exception as exc:  # noqa: BLE001
            one_line_error(exc)
            assert len(set(sizes)) > 1
            first_bad = next(k for k, s in enumerate(sizes) if s != sizes[0])
            assert f"frame {frames[first_bad]} is {sizes[first_bad][0]}x{sizes[first_bad][1]}" in str(exc)
            return
        assert len(set(sizes)) == 1 and got == sizes[0]


# ------------------------------------------------------------------ the command line
flags = st.sampled_from([
    ["--frames", "1001:1002"], ["--frames", "1002:1001"], ["--frames", "-5:3"], ["--frames", "a:b"],
    ["--frames", "1001:99999999999"], ["--set", "lambda=nan"], ["--set", "lambda=-0"],
    ["--set", "lambda=1e400"],
    ["--set", "smoothness=inf"], ["--set", "correction_iterations=0"], ["--set", "checkpoint_every=x"],
    ["--flow", "klt"], ["--flow", "ünïcode"], ["--set", "body_map=linear"], ["--prim", "/World"],
    ["--prim", "not a path"], ["--prim", "/World/Finger/Skin"], ["--set", "drift_correction=false"],
    ["-o", "/"],
    ["-o", "out.txt"], ["--resume"], ["--set", "eq5_solver=bfgs"], ["--bogus"], ["-q"]])


@settings(max_examples=14, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(picked=st.lists(flags, min_size=1, max_size=3))
def test_cli_never_shows_a_traceback(cli: Cli, tracked: Tracked, tmp_path_factory, picked) -> None:
    folder = tmp_path_factory.mktemp("cli")
    shutil.copytree(os.path.dirname(tracked.shot.shot), folder / "shot")
    argv = ["track", str(folder / "shot" / "shot.usda"), "-o", str(folder / "out.usda")]
    for f in picked:
        if f[0] == "-o":  # the last -o wins
            argv += ["-o", f[1] if f[1].startswith("/") else str(folder / f[1])]
        else:
            argv += f
    if not any(f[0] == "--frames" for f in picked):
        argv += ["--frames", "1001:1002"]  # keep the runs that succeed short
    r = cli.inproc(*argv)
    assert r.code != EXIT_INTERNAL and "Traceback" not in r.err, r.err
    if r.code:
        assert r.message.startswith("usdskin: error: ") and "\n" not in r.message, r.err
    else:
        assert r.out.splitlines()[-1].startswith("wrote "), r.out


@pytest.mark.parametrize("argv", [["track", "\x7f"], ["track", "-o"],
                                  ["track", "shot.usda", "--frames", ":"]])
def test_the_script_never_shows_a_traceback(tmp_path, monkeypatch: pytest.MonkeyPatch, argv) -> None:
    monkeypatch.chdir(tmp_path)
    r = run_script(*argv)
    assert r.code not in (0, EXIT_INTERNAL) and "Traceback" not in r.err, r.err
    assert r.message.startswith("usdskin: error: "), r.err
