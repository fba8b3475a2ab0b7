"""Bad input that ``tests/test_cli.py`` does not cover yet, and faults inside a shot.

Part one extends ``test_cli.py``'s table of bad input (same copies of the session shot,
same checks: exit code, one error line naming the file, prim or frame, no traceback,
nothing left or changed in the shot's folder, the previous output included), with the
input a farm meets: an unreadable or truncated shot, degenerate faces, a body whose
samples or topology do not fit the frame range, a plate truncated or corrupt *inside*
the shot (found while tracking, after the header check passed), unreadable media,
impossible cameras, transforms and settings.

Part two breaks single plates of a small generated shot (12 frames, 128 x 96) the way
shoots break them: a black or blown-out frame, a cut to another shot, heavy motion
blur, a plate much darker than the texture; and checks that the tracker keeps going and
says so: the frame is flagged (``skinTracking:confidence`` below the warning threshold,
a warning line naming the frame), a frame with nothing to track against falls back to
following the body, nothing written is NaN or infinite, and the track after the bad
frame is still far better than the body-attached baseline (``evaluate_layer``).
Vertices leaving the plate and the forward-backward flow check are tested here too.
"""

from __future__ import annotations

import logging
import os
import re
import resource
import shlex
import shutil
import subprocess
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import BODY, CAMERA, REFERENCE, TRACKED, Cli, Tracked, run_script, script_path
from pxr import Gf, Sdf, Usd, UsdGeom, Vt
from test_cli import ShotCopy, assert_one_line_error, assert_same

from usdskin.errors import EXIT_MEDIA, EXIT_OUTPUT, EXIT_SHOT, EXIT_USAGE
from usdskin.evaluation.scoring import evaluate_layer
from usdskin.flow import get_backend
from usdskin.pipeline import track_shot
from usdskin.runs.checkpoint import checkpoint_folder
from usdskin.synthetic import make_shot
from usdskin.tracking.frame_quality import (
    FALLBACK_CONFIDENCE,
    WARN_CONFIDENCE,
    ForwardBackwardFlow,
    agreement,
)
from usdskin.usd.clips import clip_folder


# ------------------------------------------------------------------ part one: clear errors
def _edit(change: Callable[[Usd.Stage], object], *extra: str) -> Callable[[ShotCopy], list[str]]:
    return lambda c: (c.edit(change), ["track", c.shot, *extra])[1]


def _folder_named_like_a_shot(c: ShotCopy) -> list[str]:
    path = os.path.join(c.folder, "folder.usda")
    os.mkdir(path)
    return ["track", path]


def _truncated_usdc(c: ShotCopy) -> list[str]:
    path = os.path.join(c.folder, "crate.usdc")
    assert Sdf.Layer.FindOrOpen(c.shot).Export(path)
    data = Path(path).read_bytes()
    Path(path).write_bytes(data[: len(data) // 2])
    return ["track", path]


def _degenerate_face(stage: Usd.Stage) -> None:
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(REFERENCE)).GetFaceVertexIndicesAttr()
    idx = np.array(attr.Get())
    idx[1] = idx[0]  # face 0 is a triangle: (a, a, c) has no area
    attr.Set(Vt.IntArray.FromNumpy(idx.astype(np.int32)))


def _body_samples_short(stage: Usd.Stage) -> None:
    UsdGeom.Mesh(stage.GetPrimAtPath(BODY)).GetPointsAttr().ClearAtTime(1005)


def _body_topology_changes(stage: Usd.Stage) -> None:
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(BODY)).GetFaceVertexIndicesAttr()
    idx = np.array(attr.Get())
    for f in range(1001, 1006):
        v = idx.copy()
        if f == 1004:
            v[[0, 1]] = v[[1, 0]]  # one triangle turned over
        attr.Set(Vt.IntArray.FromNumpy(v.astype(np.int32)), f)


def _body_loses_a_point(stage: Usd.Stage) -> None:
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(BODY)).GetPointsAttr()
    p = np.array(attr.Get(1004), np.float32)
    attr.Set(Vt.Vec3fArray.FromNumpy(p[:-1]), 1004)


def _truncate(path: str) -> None:
    data = Path(path).read_bytes()
    Path(path).write_bytes(data[: len(data) // 2])


def _scramble(path: str) -> None:
    data = bytearray(Path(path).read_bytes())
    mid = len(data) // 2
    data[mid:mid + 256] = np.random.default_rng(5).integers(0, 256, 256, dtype=np.uint8).tobytes()
    Path(path).write_bytes(bytes(data))


def _garbage(path: str) -> None:
    Path(path).write_bytes(b"not an image at all\n" * 8)


def _set_plates(value: str) -> Callable[[Usd.Stage], None]:
    return lambda s: s.GetPrimAtPath(REFERENCE).GetAttribute("skinTracking:plates").Set(Sdf.AssetPath(value))


def _st_3d(stage: Usd.Stage) -> None:
    prim = stage.GetPrimAtPath(REFERENCE)
    n = len(UsdGeom.Mesh(prim).GetPointsAttr().Get())
    prim.RemoveProperty("primvars:st")
    pv = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("st", Sdf.ValueTypeNames.Float3Array, UsdGeom.Tokens.vertex)
    pv.Set(Vt.Vec3fArray.FromNumpy(np.zeros((n, 3), np.float32)))


def _zero_scale(stage: Usd.Stage) -> None:
    UsdGeom.Xformable(stage.GetPrimAtPath(REFERENCE)).AddScaleOp().Set(Gf.Vec3f(0.0, 0.0, 0.0))


# id -> (make the bad case in the copy and return argv, exit code, fragments of the message)
BAD: dict[str, tuple[Callable[[ShotCopy], list[str]], int, tuple[str, ...]]] = {
    "shot is a folder": (_folder_named_like_a_shot, EXIT_SHOT, ("shot unreadable", "folder.usda")),
    "truncated usdc": (_truncated_usdc, EXIT_SHOT, ("not a readable USD layer", "crate.usdc", "truncated")),
    "degenerate face": (_edit(_degenerate_face), EXIT_SHOT, (REFERENCE, "face 0", "degenerate")),
    "body samples short": (_edit(_body_samples_short), EXIT_SHOT,
                           (BODY, "sampled over 1001:1004", "does not cover frames 1001:1005")),
    "body topology changes": (_edit(_body_topology_changes), EXIT_SHOT,
                              (BODY, "topology changes at frame 1004")),
    "body loses a point mid-shot": (_edit(_body_loses_a_point), EXIT_SHOT,
                                    (BODY, "at frame 1004", "topology changed")),
    "plate truncated mid-shot": (lambda c: (_truncate(c.plate(1004)), ["track", c.shot])[1], EXIT_MEDIA,
                                 ("plate of frame 1004", "truncated or corrupt", "finger.1004.exr")),
    "plate corrupt mid-shot": (lambda c: (_scramble(c.plate(1003)), ["track", c.shot])[1], EXIT_MEDIA,
                               ("plate of frame 1003", "truncated or corrupt", "finger.1003.exr")),
    "plate not an image": (lambda c: (_garbage(c.plate(1002)), ["track", c.shot])[1], EXIT_MEDIA,
                           ("plate of frame 1002", "unreadable", "finger.1002.exr")),
    "texture not an image": (lambda c: (_garbage(c.texture), ["track", c.shot])[1], EXIT_MEDIA,
                             ("texture unreadable", "finger_albedo.png")),
    "plates without a frame token": (_edit(_set_plates("./plates/finger.1001.exr")), EXIT_MEDIA,
                                     ("no frame token", "finger.1001.exr")),
    "frame padding too wide": (_edit(_set_plates("./plates/finger.%0999d.exr")), EXIT_SHOT,
                               (REFERENCE, "999 digits")),
    "zero focal length": (_edit(lambda s: UsdGeom.Camera(s.GetPrimAtPath(CAMERA)).GetFocalLengthAttr()
                                .Set(0.0)), EXIT_SHOT, (CAMERA, "focal length", "frame 1001")),
    "body target missing": (_edit(lambda s: s.GetPrimAtPath(REFERENCE).GetRelationship("skinTracking:body")
                                  .SetTargets(["/World/Nope"])), EXIT_SHOT,
                            (REFERENCE, "/World/Nope", "does not exist")),
    "st is not 2D": (_edit(_st_3d), EXIT_SHOT, (REFERENCE, "primvars:st", "2D texture coordinates")),
    "reference scaled to zero": (_edit(_zero_scale), EXIT_SHOT, (REFERENCE, "singular", "frame 1001")),
    "one-frame range": (lambda c: ["track", c.shot, "--frames", "1003:1003"], EXIT_SHOT,
                        ("1003:1003", "at least two frames")),
    "negative checkpoint interval": (lambda c: ["track", c.shot, "--set", "checkpoint_every=-1"], EXIT_USAGE,
                                     ("checkpoint_every", "-1")),
}


#: Cases also run through the installed script (the others in-process only, since each
#: script run costs about a second of imports): the failures found while tracking.
SCRIPTED = {"truncated usdc", "body loses a point mid-shot", "plate truncated mid-shot",
            "plate corrupt mid-shot", "negative checkpoint interval"}


@pytest.fixture(scope="module")
def bad_runs(tracked: Tracked, tmp_path_factory: pytest.TempPathFactory):
    """Every case's copy, argv and snapshot, with the script run of the ``SCRIPTED`` ones
    started in the background (two at a time) while the in-process runs go on."""
    cases = {}
    for name, (make, _, _) in BAD.items():
        root = tmp_path_factory.mktemp("fault")
        shutil.copytree(os.path.dirname(tracked.shot.shot), root / "shot")
        c = ShotCopy(str(root))
        argv = make(c)
        cases[name] = (c, argv, c.snapshot())
    with ThreadPoolExecutor(max_workers=2) as pool:
        yield {name: (c, argv, before, pool.submit(run_script, *argv) if name in SCRIPTED else None)
               for name, (c, argv, before) in cases.items()}


@pytest.mark.parametrize("case", list(BAD))
def test_more_bad_input(cli: Cli, bad_runs, case: str) -> None:
    _, code, fragments = BAD[case]
    copy, argv, before, script = bad_runs[case]
    # the script's run first: both runs of a case write the same output, which a run locks
    scripted = script.result() if script is not None else None
    runs = [cli.inproc(*argv)]
    if scripted is not None:
        runs.append(scripted)
        assert_same(runs, code)
    assert runs[0].code == code, runs[0].err
    assert_one_line_error(runs, *fragments)
    after = copy.snapshot()
    assert sorted(after) == sorted(before), "a failed run left or removed files"
    assert not [n for n in after if after[n] != before[n]], "a failed run changed files"


# ------------------------------------------------------------------ part two: faults in a shot
FRAMES = 12
FIRST = 1001
BAD_FRAME = 1005
SHOT = dict(scene="finger", width=128, height=96, frames=FRAMES, seed=1, supersample=1,
            body_resolution=(24, 32))


def read_exr(path: str) -> np.ndarray:
    buf = oiio.ImageBuf(path)
    return np.asarray(buf.get_pixels(oiio.FLOAT))


def write_exr(path: str, pixels: np.ndarray) -> None:
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(path)
    assert out.open(path, oiio.ImageSpec(w, h, c, "half")), out.geterror()
    assert out.write_image(np.ascontiguousarray(pixels, np.float16))
    out.close()


def streak(pixels: np.ndarray, length: int) -> np.ndarray:
    """Horizontal motion blur: a box streak of ``length`` pixels."""
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0 / length
    return cv2.filter2D(pixels, -1, kernel)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory):
    """The 12-frame shot, a shot of another scene (for the cut), and the clean track."""
    files = make_shot(tmp_path_factory.mktemp("faults"), **SHOT)
    other = make_shot(tmp_path_factory.mktemp("other"), **dict(SHOT, scene="forearm", seed=5))
    out = os.path.join(files.root, "clean.usda")
    summary = track_shot(files.shot, out)
    return files, other, summary.requests[0], out


def _confidence(out: str) -> dict[int, float]:
    stage = Usd.Stage.Open(out)
    attr = stage.GetPrimAtPath(TRACKED).GetAttribute("skinTracking:confidence")
    return {int(t): float(attr.Get(t)) for t in attr.GetTimeSamples()}


def _all_finite(out: str) -> bool:
    stage = Usd.Stage.Open(out)
    prim = UsdGeom.Mesh(stage.GetPrimAtPath(TRACKED))
    return all(np.all(np.isfinite(np.array(prim.GetPointsAttr().Get(t))))
               and np.all(np.isfinite(np.array(prim.GetExtentAttr().Get(t))))
               for t in prim.GetPointsAttr().GetTimeSamples())


#: fault -> (change of the plate's scene-linear pixels, must fall back, words of the warning)
FAULTS: dict[str, tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], bool, str]] = {
    "black frame": (lambda p, o: np.zeros_like(p), True, "plate is black"),
    "blown-out frame": (lambda p, o: np.full_like(p, 20.0), True, "plate is blown out"),
    "cut to another shot": (lambda p, o: o, True, "does not match"),
    "motion blur": (lambda p, o: streak(p, 25), True, "does not match"),
    "plate much darker than the texture": (lambda p, o: p * 0.02, False, "darker than the texture"),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_fault_is_flagged_and_the_track_goes_on(clean, tmp_path, caplog, fault: str) -> None:
    files, other, clean_summary, _ = clean
    change, falls_back, words = FAULTS[fault]
    root = tmp_path / "shot"
    shutil.copytree(os.path.dirname(files.shot), root)
    plate = root / "plates" / f"finger.{BAD_FRAME}.exr"
    cut = os.path.join(os.path.dirname(other.shot), "plates", f"forearm.{BAD_FRAME}.exr")
    write_exr(str(plate), change(read_exr(str(plate)), read_exr(cut)))
    out = str(tmp_path / "out.usda")
    with caplog.at_level(logging.WARNING, logger="usdskin"):
        summary = track_shot(str(root / "shot.usda"), out).requests[0]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    mine = [w for w in warnings if f"frame {BAD_FRAME}:" in w]
    assert len(mine) == 1 and words in mine[0], warnings
    assert REFERENCE in mine[0] and mine[0].startswith("warning: ")
    assert ("fell back to following the body" in mine[0]) == falls_back, mine[0]
    assert BAD_FRAME in summary.flagged
    assert (BAD_FRAME in summary.fell_back) == falls_back
    assert not [f for f in summary.flagged if f < BAD_FRAME], summary.flagged  # nothing flagged before
    conf = _confidence(out)
    assert sorted(conf) == list(range(FIRST, FIRST + FRAMES))
    assert all(0.0 <= c <= 1.0 for c in conf.values()), conf
    if falls_back:
        assert conf[BAD_FRAME] < WARN_CONFIDENCE, conf
    assert _all_finite(out)
    # the frames after the bad one: still far better than gluing the skin to the body
    rows = {r.frame: r for r in evaluate_layer(out, files.truth)}
    after = [rows[f] for f in range(BAD_FRAME + 2, FIRST + FRAMES)]
    assert np.mean([r.px_rmse for r in after]) < 0.5 * np.mean([r.baseline_px_rmse for r in after])
    assert rows[FIRST + FRAMES - 1].px_rmse < 0.5 * rows[FIRST + FRAMES - 1].baseline_px_rmse


def test_clean_shot_is_not_flagged(clean) -> None:
    """The thresholds leave an ordinary shot alone: no warning, confidence above them."""
    _, _, summary, out = clean
    assert summary.flagged == [] and summary.fell_back == []
    conf = _confidence(out)
    assert conf[FIRST] == 1.0
    assert min(conf.values()) >= WARN_CONFIDENCE, conf
    assert WARN_CONFIDENCE > FALLBACK_CONFIDENCE


def test_the_cli_prints_the_warning_and_a_count(clean, tmp_path, cli: Cli) -> None:
    files, _, _, _ = clean
    shutil.copytree(os.path.dirname(files.shot), tmp_path / "shot")
    plate = tmp_path / "shot" / "plates" / f"finger.{BAD_FRAME}.exr"
    write_exr(str(plate), np.zeros_like(read_exr(str(plate))))
    r = cli.inproc("track", tmp_path / "shot" / "shot.usda", "-o", tmp_path / "out.usda", "-q")
    assert r.code == 0, r.err
    lines = r.err_lines
    want = (rf"^usdskin: warning: {REFERENCE} frame {BAD_FRAME}: confidence 0\.\d\d, plate is black; "
            "fell back to following the body$")
    assert any(re.match(want, line) for line in lines), lines
    assert any(f"{TRACKED}: 1 of {FRAMES} frames flagged, 1 of them followed the body" in line
               for line in lines), lines
    assert "error" not in r.err and "Traceback" not in r.err
    assert r.out.splitlines()[0].startswith(f"{TRACKED}: {FRAMES} frames")


def test_without_drift_correction_frames_are_scored_but_never_changed(clean, tmp_path, caplog) -> None:
    """Nothing is read from the plates, so nothing can be thrown off: no flags, but the
    confidence is still written (and says how far the body alone is from the plate)."""
    files, _, _, _ = clean
    out = str(tmp_path / "nodrift.usda")
    with caplog.at_level(logging.WARNING, logger="usdskin"):
        summary = track_shot(files.shot, out, overrides=dict(drift_correction=False)).requests[0]
    assert summary.flagged == [] and not [r for r in caplog.records if r.levelno >= logging.WARNING]
    conf = _confidence(out)
    assert len(conf) == FRAMES and conf[FIRST] == 1.0
    assert min(conf.values()) < 0.6  # the skin slid away from the body: the plate disagrees


def test_flow_that_disagrees_with_itself_is_reported(clean, tmp_path, caplog) -> None:
    """The flow predictor across a cut: the forward-backward check rejects most points,
    which follow the body instead, and the frame is flagged with the count."""
    files, other, _, _ = clean
    shutil.copytree(os.path.dirname(files.shot), tmp_path / "shot")
    plate = tmp_path / "shot" / "plates" / f"finger.{BAD_FRAME}.exr"
    cut = os.path.join(os.path.dirname(other.shot), "plates", f"forearm.{BAD_FRAME}.exr")
    write_exr(str(plate), read_exr(cut))
    out = str(tmp_path / "flow.usda")
    with caplog.at_level(logging.WARNING, logger="usdskin"):
        overrides = dict(prediction="flow", frame_range=(FIRST, BAD_FRAME + 2))
        summary = track_shot(str(tmp_path / "shot" / "shot.usda"), out, overrides=overrides).requests[0]
    text = " ".join(r.getMessage() for r in caplog.records if f"frame {BAD_FRAME}:" in r.getMessage())
    m = re.search(r"flow disagrees forward-backward at (\d+) of (\d+) points", text)
    assert m, text
    assert int(m.group(1)) > 0.2 * int(m.group(2))
    assert BAD_FRAME in summary.fell_back
    assert _all_finite(out)


def test_forward_backward_check_on_real_flow() -> None:
    """DIS on a seeded texture shifted by (2, 1) px keeps the points; against unrelated
    noise most points fail the check and are reported invalid with a zero displacement."""
    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(rng.random((96, 128)).astype(np.float32), (0, 0), 2.0)
    base = (base - base.min()) / np.ptp(base)
    moved = np.roll(base, (1, 2), axis=(0, 1))
    pts = np.stack(np.meshgrid(np.arange(20, 100, 8.0), np.arange(20, 70, 8.0)), -1).reshape(-1, 2) + 0.5
    fb = ForwardBackwardFlow(get_backend("dis"))
    disp, ok = fb.flow_at(base, moved, pts)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(disp[ok], np.broadcast_to([2.0, 1.0], disp[ok].shape), atol=0.25)
    assert fb.reset_counts() == (len(pts), int((~ok).sum()))
    noise = rng.random((96, 128)).astype(np.float32)
    disp, ok = fb.flow_at(base, noise, pts)
    assert ok.mean() < 0.5 and np.all(disp[~ok] == 0.0)
    assert fb.params() == get_backend("dis").params() and fb.name == "dis"


def test_agreement_is_zero_for_flat_or_empty_images() -> None:
    rng = np.random.default_rng(0)
    img = rng.random((40, 50)).astype(np.float32)
    mask = np.zeros((40, 50), bool)
    mask[5:35, 5:45] = True
    assert agreement(img, mask, img) == pytest.approx(1.0, abs=1e-6)
    assert agreement(img, mask, np.zeros_like(img)) == 0.0
    assert agreement(img, np.zeros_like(mask), img) == 0.0
    assert agreement(img, mask, 1.0 - img) < -0.9  # a negative film is the opposite


def test_vertices_leaving_the_plate_follow_the_body(tmp_path) -> None:
    """A lens offset that puts part of the skin off the plate: those vertices are marked
    not visible, follow the body, and everything written is finite."""
    files = make_shot(tmp_path, **dict(SHOT, frames=6, aperture_offset=(6.0, 0.0), patch_angle_deg=80.0))
    out = str(tmp_path / "out.usda")
    summary = track_shot(files.shot, out).requests[0]
    stage = Usd.Stage.Open(out)
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(TRACKED)).GetPrimvar("skinTracking:visible")
    vis = np.array([np.array(pv.Get(t)) for t in pv.GetAttr().GetTimeSamples()])
    assert 0.05 < 1.0 - vis.mean() < 0.95, vis.mean()  # some vertices are off the plate or turned away
    assert _all_finite(out)
    rows = evaluate_layer(out, files.truth)
    assert rows[-1].px_rmse < 0.6 * rows[-1].baseline_px_rmse
    assert summary.visible_fraction == pytest.approx(vis.mean(), abs=1e-6)


# ------------------------------------------------------------------ part three: a full disk
def _entries(folder: str) -> dict[str, bytes | None]:
    """Every file (with its bytes) and folder (None) under ``folder``: an empty folder left counts."""
    found: dict[str, bytes | None] = {}
    for root, dirs, names in os.walk(folder):
        for d in dirs:
            found[os.path.relpath(os.path.join(root, d), folder)] = None
        for n in names:
            found[os.path.relpath(os.path.join(root, n), folder)] = Path(root, n).read_bytes()
    return found


def _limited(limit: int, *argv: str) -> subprocess.CompletedProcess:
    """``usdskin ARGV`` with files limited to ``limit`` bytes (RLIMIT_FSIZE: a write past it
    fails with EFBIG, as a full disk fails with ENOSPC)."""
    def limit_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return subprocess.run([script_path(), *argv], capture_output=True, text=True, timeout=300,
                          preexec_fn=limit_files, check=False)


@pytest.fixture
def full_disk_copy(tracked: Tracked, tmp_path) -> ShotCopy:
    shutil.copytree(os.path.dirname(tracked.shot.shot), tmp_path / "shot")
    return ShotCopy(str(tmp_path))


def test_an_output_that_does_not_fit_is_exit_5_and_leaves_nothing(full_disk_copy: ShotCopy) -> None:
    """The 5-frame output (a 59 kB .usda) past a 32 kB limit: one line with the system's reason,
    exit 5. The checkpoints (a 41 kB state) did not fit either: a warning each time, then none."""
    c = full_disk_copy
    before = _entries(c.folder)
    out = os.path.join(c.folder, "big.usda")
    r = _limited(32 << 10, "track", c.shot, "-o", out, "--set", "checkpoint_every=2", "-q")
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == EXIT_OUTPUT, r.stderr
    assert lines[-1] == f"usdskin: error: cannot write output {out}: File too large", r.stderr
    warned = [line for line in lines[:-1] if "cannot save a checkpoint" in line]
    assert warned == [f"usdskin: warning: cannot save a checkpoint in {checkpoint_folder(out)}: File too "
                      "large; going on without checkpoints"], lines
    assert len(lines) == 2 and "Traceback" not in r.stderr
    assert _entries(c.folder) == before, "a failed run left or changed files or folders"


def test_a_checkpoint_that_does_not_fit_is_a_warning_and_the_run_goes_on(full_disk_copy: ShotCopy,
                                                                          tracked: Tracked) -> None:
    """A 20 kB .usdc output fits under the limit that the 41 kB checkpoint state does not."""
    c = full_disk_copy
    out = os.path.join(c.folder, "small.usdc")
    r = _limited(32 << 10, "track", c.shot, "-o", out, "--set", "checkpoint_every=2", "-q")
    assert r.returncode == 0, r.stderr
    assert "cannot save a checkpoint" in r.stderr and "going on without checkpoints" in r.stderr
    assert r.stdout.splitlines()[-1] == f"wrote {out}"
    assert not os.path.exists(checkpoint_folder(out))
    reference = os.path.join(c.root, "reference.usdc")
    track_shot(c.shot, reference, checkpoint_every=0)
    assert Usd.Stage.Open(out).ExportToString().replace(out, "") == Usd.Stage.Open(
        reference).ExportToString().replace(reference, "")


def test_a_clip_that_does_not_fit_leaves_no_clip_folder(full_disk_copy: ShotCopy) -> None:
    c = full_disk_copy
    before = _entries(c.folder)
    out = os.path.join(c.folder, "clipped.usda")
    r = _limited(8 << 10, "track", c.shot, "-o", out, "--set", "clip_frames=2",
                 "--set", "checkpoint_every=0", "-q")
    assert r.returncode == EXIT_OUTPUT, r.stderr
    message = r.stderr.splitlines()[-1]  # the clip, in the run's staging folder of the clip folder
    assert message.startswith(f"usdskin: error: cannot write output {clip_folder(out)}{os.sep}"), r.stderr
    assert message.endswith("World_Finger_Skin_tracked.frames.1001-1002.usdc: File too large"), r.stderr
    assert _entries(c.folder) == before


def _tmpfs_works() -> bool:
    try:
        return subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                              capture_output=True, timeout=30, check=False).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@pytest.mark.skipif(not _tmpfs_works(), reason="no user namespace to mount a small tmpfs in")
def test_a_full_disk_is_no_space_left_on_device(full_disk_copy: ShotCopy, tmp_path) -> None:
    """A real 48 kB tmpfs (mounted in a user namespace) as the output's folder."""
    c = full_disk_copy
    disk = tmp_path / "disk"
    disk.mkdir()
    out = disk / "out.usda"
    script = (f"mount -t tmpfs -o size=48k tmpfs {shlex.quote(str(disk))} && "
              f"{shlex.quote(script_path())} track {shlex.quote(c.shot)} -o {shlex.quote(str(out))} "
              f"--set checkpoint_every=2 -q; echo \"exit $?\"; ls -A {shlex.quote(str(disk))}")
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=300,
                       check=False)
    assert r.stdout.splitlines() == ["exit 5"], (r.stdout, r.stderr)  # and nothing left on the disk
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert lines[-1] == f"usdskin: error: cannot write output {out}: No space left on device", r.stderr
    assert all(line.startswith("usdskin: warning: cannot save a checkpoint") for line in lines[:-1]), lines
