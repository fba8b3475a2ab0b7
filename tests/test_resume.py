"""``--resume``: a killed run continues from its last checkpoint to the same bytes.

The main test kills a real ``usdskin track`` process with SIGKILL as soon as its first
checkpoint is on disk (polled), resumes it, and compares the layer with an uninterrupted
run byte for byte. The others stop in-process runs at a chosen frame through real
mechanisms (a plate corrupt at that frame; a progress callback that raises, as a
studio's may) to check resuming with the flow predictor, the refusal of a checkpoint
that does not fit the run, a damaged checkpoint, and the documented on-disk format.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REFERENCE, Cli, script_path

from usdskin import run_record
from usdskin.checkpoint import DEFAULT_EVERY, FORMAT, MANIFEST, VERSION, checkpoint_folder
from usdskin.errors import EXIT_MEDIA, EXIT_OK, EXIT_USAGE, UsageError
from usdskin.pipeline import track_shot
from usdskin.synthetic import make_shot

FRAMES = 24
FIRST = 1001
SHOT = dict(scene="finger", width=128, height=96, frames=FRAMES, seed=1, supersample=1,
            body_resolution=(24, 32))
#: the in-process tests track only these frames
SHORT = (FIRST, FIRST + 11)


@pytest.fixture(scope="module")
def shot(tmp_path_factory: pytest.TempPathFactory):
    return make_shot(tmp_path_factory.mktemp("resume"), **SHOT)


@pytest.fixture(scope="module")
def reference(shot) -> dict[str, bytes]:
    """Uninterrupted runs, written beside the shot (the bytes do not depend on the name)."""
    folder = os.path.dirname(shot.shot)
    out = {}
    for key, overrides in (("full", None), ("short", dict(frame_range=SHORT)),
                           ("flow", dict(frame_range=SHORT, prediction="flow", correction="flow"))):
        path = os.path.join(folder, f"reference_{key}.usda")
        track_shot(shot.shot, path, overrides=overrides, checkpoint_every=0)
        out[key] = Path(path).read_bytes()
    return out


@pytest.fixture
def copy(shot, tmp_path) -> str:
    """A copy of the shot folder; returns its shot layer."""
    shutil.copytree(os.path.dirname(shot.shot), tmp_path / "shot")
    return str(tmp_path / "shot" / "shot.usda")


def _manifest(out: str) -> dict | None:
    try:
        return json.loads(Path(checkpoint_folder(out), MANIFEST).read_text())
    except (OSError, ValueError):
        return None


def _stop_at(frame_count: int):
    def on_frame(prim, done, total, res):  # noqa: ARG001
        if done == frame_count:
            raise KeyboardInterrupt  # what Ctrl-C raises
    return on_frame


def test_killed_run_resumes_to_the_same_bytes(copy: str, reference, cli: Cli) -> None:
    out = os.path.join(os.path.dirname(copy), "killed.usda")
    proc = subprocess.Popen([script_path(), "track", copy, "-o", out, "--checkpoint-every", "3", "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            m = _manifest(out)
            if m and m["requests"][0]["done"] >= 3:
                break
            time.sleep(0.005)
        assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read()}"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert not os.path.exists(out), "a killed run must not leave an output"
    done = _manifest(out)["requests"][0]["done"]
    assert 3 <= done < FRAMES and done % 3 == 0
    r = cli.inproc("track", copy, "-o", out, "--resume")
    assert r.code == EXIT_OK, r.err
    assert f"{REFERENCE}: resuming after frame {FIRST + done - 1} ({done} of {FRAMES} frames" in r.err
    assert Path(out).read_bytes() == reference["full"]
    assert not os.path.exists(checkpoint_folder(out)), "a successful run removes its checkpoint"
    assert not [n for n in os.listdir(os.path.dirname(out)) if ".tmp" in n]


def test_resume_with_the_flow_predictor(copy: str, reference) -> None:
    """Plate-to-plate flow needs the previous plate, read back from disk on resume."""
    out = os.path.join(os.path.dirname(copy), "flow.usda")
    overrides = dict(frame_range=SHORT, prediction="flow", correction="flow")
    with pytest.raises(KeyboardInterrupt):
        track_shot(copy, out, overrides=overrides, checkpoint_every=4, on_frame=_stop_at(10))
    assert _manifest(out)["requests"][0]["done"] == 8
    summary = track_shot(copy, out, overrides=overrides, resume=True)
    assert Path(out).read_bytes() == reference["flow"]
    assert summary.requests[0].frames == 12 and len(summary.requests[0].confidence) == 12


def test_a_corrupt_plate_stops_the_run_keeps_the_checkpoint_and_resume_continues(
        copy: str, reference, cli: Cli) -> None:
    """The error names the frame and the checkpoint; fixing the plate and resuming gives
    the uninterrupted result (later plates may change, tracked ones may not)."""
    plate = os.path.join(os.path.dirname(copy), "plates", "finger.1010.exr")
    good = Path(plate).read_bytes()
    Path(plate).write_bytes(good[: len(good) // 2])
    out = os.path.join(os.path.dirname(copy), "corrupt.usda")
    argv = ["track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}", "--checkpoint-every", "3"]
    r = cli.inproc(*argv)
    assert r.code == EXIT_MEDIA
    assert r.message.startswith("usdskin: error: plate of frame 1010 truncated or corrupt: "), r.err
    assert f"a checkpoint after frame 1009 of {REFERENCE} is kept in {checkpoint_folder(out)}" in r.message
    assert "--resume" in r.message and sum("error" in line for line in r.err_lines) == 1
    assert not os.path.exists(out)
    Path(plate).write_bytes(good)
    r = cli.inproc(*argv, "--resume")
    assert r.code == EXIT_OK, r.err
    assert Path(out).read_bytes() == reference["short"]


def _checkpointed(copy: str, name: str) -> str:
    out = os.path.join(os.path.dirname(copy), name)
    with pytest.raises(KeyboardInterrupt):
        track_shot(copy, out, overrides=dict(frame_range=SHORT), checkpoint_every=3, on_frame=_stop_at(7))
    assert _manifest(out)["requests"][0]["done"] == 6
    return out


def test_a_checkpoint_of_another_run_is_refused(copy: str, cli: Cli) -> None:
    out = _checkpointed(copy, "other.usda")
    frames = ["--frames", f"{SHORT[0]}:{SHORT[1]}"]
    r = cli.inproc("track", copy, "-o", out, *frames, "--lambda", "0.5", "--resume")
    assert r.code == EXIT_USAGE
    assert r.message == (f"usdskin: error: checkpoint {checkpoint_folder(out)} was written for another run "
                         f"(settings lambda_ of {REFERENCE} differs); run without --resume to start over")
    r = cli.inproc("track", copy, "-o", out, "--resume")  # the stage's whole range
    assert r.code == EXIT_USAGE and f"frames of {REFERENCE} differs" in r.message, r.err
    with open(copy, "a") as fh:  # the shot layer itself changed (a comment is enough)
        fh.write("\n# edited\n")
    r = cli.inproc("track", copy, "-o", out, *frames, "--resume")
    assert r.code == EXIT_USAGE and f"shot layers {copy} differs" in r.message, r.err
    assert os.path.isdir(checkpoint_folder(out)), "a refused checkpoint is left alone"


def test_a_checkpoint_of_another_results_revision_is_refused(copy: str, monkeypatch) -> None:
    """A build that tracks the same settings differently does not continue an older one's run."""
    out = _checkpointed(copy, "revision.usda")
    monkeypatch.setattr(run_record, "RESULTS_REVISION", run_record.RESULTS_REVISION + 1)
    with pytest.raises(UsageError, match=r"\(results revision differs\)"):
        track_shot(copy, out, overrides=dict(frame_range=SHORT), resume=True)


def test_a_changed_plate_of_a_tracked_frame_is_refused(copy: str) -> None:
    out = _checkpointed(copy, "plate.usda")
    plate = os.path.join(os.path.dirname(copy), "plates", "finger.1004.exr")
    os.utime(plate, ns=(0, 0))
    with pytest.raises(UsageError, match=r"the plate of frame 1004 changed since it was tracked"):
        track_shot(copy, out, overrides=dict(frame_range=SHORT), resume=True)


@pytest.mark.parametrize("damage", ["chunk bytes", "manifest", "missing state"])
def test_a_damaged_checkpoint_is_refused(copy: str, damage: str) -> None:
    out = _checkpointed(copy, f"damaged_{damage.replace(' ', '_')}.usda")
    folder = checkpoint_folder(out)
    if damage == "chunk bytes":
        chunk = os.path.join(folder, "r0-frames-1001-1003.npz")
        data = bytearray(Path(chunk).read_bytes())
        data[-40] ^= 0xFF
        Path(chunk).write_bytes(bytes(data))
        why = "r0-frames-1001-1003.npz does not match its checksum"
    elif damage == "manifest":
        Path(folder, MANIFEST).write_text("{ not json")
        why = "manifest.json unreadable"
    else:
        os.remove(os.path.join(folder, "r0-state-1006.npz"))
        why = "r0-state-1006.npz is missing"
    with pytest.raises(UsageError) as info:
        track_shot(copy, out, overrides=dict(frame_range=SHORT), resume=True)
    msg = str(info.value)
    assert msg.startswith(f"checkpoint {folder} is damaged (") and why in msg, msg
    assert msg.endswith("delete it or run without --resume") and "\n" not in msg


def test_resume_without_a_checkpoint_starts_from_the_first_frame(copy: str, reference, cli: Cli) -> None:
    out = os.path.join(os.path.dirname(copy), "fresh.usda")
    r = cli.inproc("track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}", "--resume")
    assert r.code == EXIT_OK and "no checkpoint in" in r.err, r.err
    assert Path(out).read_bytes() == reference["short"]


def test_a_run_without_resume_starts_over_and_removes_the_old_checkpoint(copy: str, reference,
                                                                         cli: Cli) -> None:
    out = _checkpointed(copy, "again.usda")
    r = cli.inproc("track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}", "--checkpoint-every", "3")
    assert r.code == EXIT_OK and "starting over (--resume continues it)" in r.err, r.err
    assert Path(out).read_bytes() == reference["short"]
    assert not os.path.exists(checkpoint_folder(out))


def test_the_format_is_plain_data(copy: str) -> None:
    """What the module docstring promises: a JSON manifest and ``.npz`` files that load
    without pickle, with the documented keys, shapes and dtypes."""
    out = _checkpointed(copy, "format.usda")
    folder = checkpoint_folder(out)
    assert folder == os.path.join(os.path.dirname(out), ".format.usda.checkpoint")
    m = _manifest(out)
    assert (m["format"], m["version"]) == (FORMAT, VERSION)
    (req,) = m["requests"]
    assert req["prim"] == REFERENCE and req["done"] == 6
    assert [(c["first"], c["last"]) for c in req["chunks"]] == [(1001, 1003), (1004, 1006)]
    assert len(req["plates"]) == 6 and req["state"]["prev_plate_frame"] == 1006
    assert 0 < req["state"]["reference"] <= 1
    assert sorted(os.listdir(folder)) == sorted(
        [MANIFEST, "r0-frames-1001-1003.npz", "r0-frames-1004-1006.npz", "r0-state-1006.npz"])
    with np.load(os.path.join(folder, "r0-frames-1004-1006.npz"), allow_pickle=False) as z:
        assert sorted(z.files) == ["confidence", "flags", "frames", "points", "stats", "visible"]
        n = z["points"].shape[1]
        assert z["points"].shape == (3, n, 3) and z["points"].dtype == np.float32
        assert z["visible"].shape == (3, n) and z["visible"].dtype == bool
        assert z["frames"].tolist() == [1004, 1005, 1006] and z["stats"].shape == (3, 3)
        assert np.all((z["confidence"] >= 0) & (z["confidence"] <= 1))
    with np.load(os.path.join(folder, "r0-state-1006.npz"), allow_pickle=False) as z:
        assert sorted(z.files) == ["anchor_bary", "anchor_tri", "rest_bary", "rest_tri", "uv", "visible"]
        tracked = len(z["uv"])  # the reference's vertices first, then the refined skin's
        assert tracked > n and z["uv"].shape == (tracked, 2) and z["anchor_bary"].shape == (tracked, 3)
        assert z["rest_tri"].shape == (tracked,) and z["rest_bary"].shape == (tracked, 3)


def test_checkpoint_every_default_is_documented(cli: Cli) -> None:
    r = cli.inproc("track", "--help")
    assert f"default {DEFAULT_EVERY})" in " ".join(r.out.split())


def test_the_tracker_state_is_all_in_the_checkpoint(shot) -> None:
    """Every attribute a SkinTracker carries is either made again from the shot when a run
    resumes or saved by ``export_state``: a new piece of state must be added to one."""
    from usdskin.config import TrackingConfig
    from usdskin.flow import get_backend
    from usdskin.tracker import SkinMesh, SkinTracker

    tris = np.array([[0, 1, 2]])
    skin = SkinMesh(np.eye(3), tris, np.zeros((1, 3, 2)))
    tracker = SkinTracker(TrackingConfig(), skin, np.zeros((8, 8), np.float32), get_backend("dis"))
    # made from the skin and the settings again on resume (the previous plate: read from disk)
    rebuilt = {"config", "skin", "texture", "flow", "times", "eq5_solver", "_laplacian", "_registrar",
               "_reduced_texture", "constraint", "_prev_plate"}
    rebuilt |= {"last_fit"}  # each step's own measurement, set afresh by every step
    saved = {f"_{k}" for k in SkinTracker.STATE_ARRAYS + SkinTracker.REST_ARRAYS}
    saved |= {"momentum"}  # the slide prior's memory: its momentum_* arrays (tests/test_slide_momentum.py)
    unknown = set(vars(tracker)) - rebuilt - saved
    assert not unknown, (f"SkinTracker has new state {sorted(unknown)}: save it in export_state/import_state "
                         "(and usdskin.checkpoint) or list it here as rebuilt on resume")


def test_two_requests_resume_inside_the_second(copy: str) -> None:
    """A finished request's frames are kept in the checkpoint while the next one runs."""
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(copy)
    assert Sdf.CopySpec(layer, REFERENCE, layer, REFERENCE + "2") and layer.Save()
    frames = dict(frame_range=(FIRST, FIRST + 5))
    full, out = (os.path.join(os.path.dirname(copy), n) for n in ("two_full.usda", "two.usda"))
    track_shot(copy, full, overrides=frames)
    with pytest.raises(KeyboardInterrupt):
        count = iter(range(100))
        track_shot(copy, out, overrides=frames, checkpoint_every=2,
                   on_frame=lambda *a: next(count) == 6 + 4 and _raise())  # frame 5 of the second
    m = _manifest(out)
    assert [(r["prim"], r["done"], "state" in r) for r in m["requests"]] == [
        (REFERENCE, 6, False), (REFERENCE + "2", 4, True)]
    track_shot(copy, out, overrides=frames, resume=True)
    assert Path(out).read_bytes() == Path(full).read_bytes()


def _raise() -> None:
    raise KeyboardInterrupt
