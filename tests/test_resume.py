"""``--resume``: a killed run continues from its last checkpoint to the same bytes.

The main test kills a real ``usdskin track`` process with SIGKILL as soon as its first
checkpoint is on disk (polled), resumes it, and compares the layer with an uninterrupted
run byte for byte. The others stop in-process runs at a chosen frame through real
mechanisms (a plate corrupt at that frame; a progress callback that raises, as a
studio's may) to check resuming with the flow predictor, the refusal of a checkpoint
that does not fit the run, a damaged checkpoint, and the documented on-disk format.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REFERENCE, Cli, script_path

from usdskin.errors import EXIT_MEDIA, EXIT_OK, EXIT_OUTPUT, EXIT_USAGE, OutputError, UsageError
from usdskin.pipeline import track_shot
from usdskin.runs import run_record
from usdskin.runs.checkpoint import DEFAULT_EVERY, FORMAT, MANIFEST, VERSION, checkpoint_folder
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
    proc = subprocess.Popen([script_path(), "track", copy, "-o", out, "--set", "checkpoint_every=3", "-q"],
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
    argv = ["track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}", "--set", "checkpoint_every=3"]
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
    r = cli.inproc("track", copy, "-o", out, *frames, "--set", "lambda=0.5", "--resume")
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
    assert msg.endswith("; run without --resume to start over") and "\n" not in msg


def test_resume_without_a_checkpoint_starts_from_the_first_frame(copy: str, reference, cli: Cli) -> None:
    out = os.path.join(os.path.dirname(copy), "fresh.usda")
    r = cli.inproc("track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}", "--resume")
    assert r.code == EXIT_OK and "no checkpoint in" in r.err, r.err
    assert Path(out).read_bytes() == reference["short"]


def test_a_run_without_resume_starts_over_and_removes_the_old_checkpoint(copy: str, reference,
                                                                         cli: Cli) -> None:
    out = _checkpointed(copy, "again.usda")
    r = cli.inproc("track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}",
                   "--set", "checkpoint_every=3")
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
        assert sorted(z.files) == ["anchor_bary", "anchor_tri", "last_agreement", "uv", "visible"]
        tracked = len(z["uv"])  # the reference's vertices first, then the refined skin's
        assert tracked > n and z["uv"].shape == (tracked, 2) and z["anchor_bary"].shape == (tracked, 3)


def test_checkpoint_every_default_is_documented(cli: Cli) -> None:
    r = cli.inproc("track", "--list-settings")
    assert f"  checkpoint_every = {DEFAULT_EVERY}  [" in r.out


def test_the_tracker_state_is_all_in_the_checkpoint(shot) -> None:
    """Every attribute a SkinTracker carries is either made again from the shot when a run
    resumes or saved by ``export_state``: a new piece of state must be added to one."""
    from usdskin.config import TrackingConfig
    from usdskin.flow import get_backend
    from usdskin.tracking.tracker import SkinMesh, SkinTracker

    tris = np.array([[0, 1, 2]])
    skin = SkinMesh(np.eye(3), tris, np.zeros((1, 3, 2)))
    tracker = SkinTracker(TrackingConfig(), skin, np.zeros((8, 8), np.float32), get_backend("dis"))
    # made from the skin and the settings again on resume (the previous plate: read from disk)
    rebuilt = {"config", "skin", "texture", "flow", "times", "eq5_solver", "_laplacian", "_registrar",
               "_reduced_texture", "constraint", "_prev_plate"}
    rebuilt |= {"last_fit"}  # each step's own measurement, set afresh by every step
    rebuilt |= {"_slide_fill"}  # the skin's Laplacian and a factor cached per visibility pattern
    rebuilt |= {"plate_motion"}  # its OpenCV solvers, made again; nothing carried between frames
    saved = {f"_{k}" for k in SkinTracker.STATE_ARRAYS} | {"last_agreement"}  # export_state's 0-d array
    unknown = set(vars(tracker)) - rebuilt - saved
    assert not unknown, (f"SkinTracker has new state {sorted(unknown)}: save it in export_state/import_state "
                         "(and usdskin.runs.checkpoint) or list it here as rebuilt on resume")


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


# ------------------------------------------------------------------ tampered checkpoints
@pytest.fixture(scope="module")
def tampered(shot, tmp_path_factory: pytest.TempPathFactory):
    """One real checkpoint (6 of 12 frames: chunks 1001-1003 and 1004-1006, the state after
    1006), with a pristine copy to restore before each case edits it."""
    root = tmp_path_factory.mktemp("tampered")
    shutil.copytree(os.path.dirname(shot.shot), root / "shot")
    copy = str(root / "shot" / "shot.usda")
    out = _checkpointed(copy, "tampered.usda")
    pristine = str(root / "pristine")
    shutil.copytree(checkpoint_folder(out), pristine)
    return copy, out, pristine


def _fix_sums(folder: str, edit=None) -> None:
    """Rewrite the manifest with every file's SHA-256 fixed up (after ``edit(manifest)``)."""
    path = os.path.join(folder, MANIFEST)
    m = json.loads(Path(path).read_text())
    for r in m["requests"]:
        for ref in [*r["chunks"], *([r["state"]] if "state" in r else [])]:
            with open(os.path.join(folder, ref["file"]), "rb") as fh:
                ref["sha256"] = hashlib.sha256(fh.read()).hexdigest()
    if edit is not None:
        edit(m)
    Path(path).write_text(json.dumps(m, indent=1))


def _arrays(folder: str, name: str, change, save=np.savez) -> None:
    """Edit the arrays of ``name`` with ``change(dict) -> dict`` and save them back."""
    path = os.path.join(folder, name)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: np.array(z[k]) for k in z.files}
    with open(path, "wb") as fh:
        save(fh, **change(arrays))
    _fix_sums(folder)


def _set(arrays: dict, **new) -> dict:
    return {**arrays, **new}


def _grow_state(arrays: dict) -> dict:
    return {k: np.concatenate([v, v[:1]]) if v.ndim else v for k, v in arrays.items()}


def _nan_points(arrays: dict) -> dict:
    arrays["points"][1, 0, 0] = np.nan
    return arrays


def _raw_manifest(folder: str, old: str, new: str) -> None:
    path = Path(folder, MANIFEST)
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def _symlinked_chunk(folder: str) -> None:
    chunk = os.path.join(folder, "r0-frames-1001-1003.npz")
    shutil.move(chunk, chunk + ".elsewhere")
    os.symlink(chunk + ".elsewhere", chunk)


STATE, FIRST_CHUNK, SECOND_CHUNK = "r0-state-1006.npz", "r0-frames-1001-1003.npz", "r0-frames-1004-1006.npz"
#: case -> (edit of the checkpoint folder, words of the reason); the ``.npz`` edits keep the
#: manifest's checksums right, as a deliberate edit would
TAMPERED = {
    "body triangle index 2**40": (lambda d: _arrays(d, STATE, lambda a: _set(
        a, anchor_tri=np.full_like(a["anchor_tri"], 2 ** 40))), "body triangles outside the body's"),
    "points of 5 vertices": (lambda d: [_arrays(d, c, lambda a: _set(
        a, points=a["points"][:, :5], visible=a["visible"][:, :5])) for c in (FIRST_CHUNK, SECOND_CHUNK)],
        "the shot needs (3, 220, 3)"),
    "done is a string": (lambda d: _fix_sums(d, lambda m: m["requests"][0].update(done="6")),
                         "'6' frames done of 12"),
    "done is null": (lambda d: _fix_sums(d, lambda m: m["requests"][0].update(done=None)),
                     "None frames done of 12"),
    "done is 1e999": (lambda d: _raw_manifest(d, '"done": 6', '"done": 1e999'), "inf frames done of 12"),
    "no previous plate frame": (lambda d: _fix_sums(d, lambda m: m["requests"][0]["state"].pop(
        "prev_plate_frame")), "previous plate frame None was not tracked"),
    "requests is [5]": (lambda d: _fix_sums(d, lambda m: m.update(requests=[5])),
                        "its requests do not match the shot's"),
    "confidences as strings": (lambda d: _arrays(d, FIRST_CHUNK, lambda a: _set(
        a, confidence=np.array(["0.9", "0.8", "0.7"]))), "array confidence is <U3 (3,)"),
    "flags out of range": (lambda d: _arrays(d, FIRST_CHUNK, lambda a: _set(
        a, flags=np.full(3, 7, np.int8))), "out of range"),
    "manifest nested 100000 deep": (lambda d: _raw_manifest(d, '"fingerprint": {', '"fingerprint": '
                                                            + "[" * 100000 + "]" * 100000 + ', "x": {'),
                                    "manifest.json unreadable"),
    # 72 MB of zeros in a 70 kB file: refused from its zip entry, before it is inflated
    "compressed array": (lambda d: _arrays(d, FIRST_CHUNK, lambda a: _set(
        a, points=np.zeros((3, 2_000_000, 3), np.float32)), save=np.savez_compressed), "is compressed"),
    "NaN points in the second chunk": (lambda d: _arrays(d, SECOND_CHUNK, _nan_points),
                                       f"{SECOND_CHUNK} holds NaN or infinite points"),
    "a state of one more vertex": (lambda d: _arrays(d, STATE, _grow_state),
                                   f"its tracker state does not fit {REFERENCE}"),
    "a chunk that is a link": (_symlinked_chunk, f"{FIRST_CHUNK} is not a plain file"),
}
#: through the installed script: these crashed the process or wrote a wrong result
SCRIPTED_TAMPER = {"body triangle index 2**40", "points of 5 vertices"}


@pytest.mark.parametrize("case", list(TAMPERED))
def test_a_tampered_checkpoint_is_damaged(tampered, cli: Cli, case: str) -> None:
    """Every value read back is checked against the shot: exit 2, one line that says the
    checkpoint is damaged and gives one instruction, nothing written."""
    copy, out, pristine = tampered
    folder = checkpoint_folder(out)
    shutil.rmtree(folder, ignore_errors=True)  # (a run that took a tampered checkpoint removed it)
    with contextlib.suppress(FileNotFoundError):
        os.remove(out)
    shutil.copytree(pristine, folder, symlinks=True)
    edit, why = TAMPERED[case]
    edit(folder)
    argv = ("track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}", "--resume")
    r = cli.run_script(*argv) if case in SCRIPTED_TAMPER else cli.inproc(*argv)
    assert r.code == EXIT_USAGE, (r.code, r.err[-2000:])
    assert r.message.startswith(f"usdskin: error: checkpoint {folder} is damaged ("), r.err[-2000:]
    assert why in r.message and r.message.endswith("; run without --resume to start over"), r.message
    assert len(r.err_lines) <= 2 and "Traceback" not in r.err, r.err  # an info line at most, then the error
    assert "rerun with --resume" not in r.err and "delete it" not in r.err
    assert not os.path.exists(out)


# ------------------------------------------------------------------ links, locks and leftovers
def _victim(tmp_path) -> tuple[str, dict[str, bytes]]:
    """Another folder with files of its own, that a link will point at."""
    victim = tmp_path / "elsewhere"
    victim.mkdir()
    for name in ("keep.txt", "manifest.json", "r0-frames-1001-1003.npz"):
        (victim / name).write_text(f"not usdskin's: {name}\n")
    return str(victim), {n: (victim / n).read_bytes() for n in sorted(os.listdir(victim))}


@pytest.mark.parametrize("which", ["checkpoint folder", "clip folder"])
def test_a_linked_checkpoint_or_clip_folder_is_refused(copy: str, tmp_path, cli: Cli, which: str) -> None:
    """A link where usdskin keeps its own folder is never written through nor emptied: exit 5."""
    from usdskin.usd.clips import clip_folder

    out = os.path.join(os.path.dirname(copy), "linked.usda")
    victim, before = _victim(tmp_path)
    link = checkpoint_folder(out) if which == "checkpoint folder" else clip_folder(out)
    os.symlink(victim, link)
    r = cli.inproc("track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}",
                   "--set", "checkpoint_every=3",
                   "--set", "clip_frames=4")
    assert r.code == EXIT_OUTPUT, r.err
    assert r.message == (f"usdskin: error: {which} {link} is a symbolic link (to {victim}); usdskin writes "
                         "only into a folder of its own: remove the link"), r.err
    assert {n: Path(victim, n).read_bytes() for n in sorted(os.listdir(victim))} == before
    assert os.path.islink(link) and not os.path.exists(out)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="giving a folder away needs root")
def test_another_users_checkpoint_folder_is_refused(copy: str, cli: Cli) -> None:
    out = _checkpointed(copy, "theirs.usda")
    folder = checkpoint_folder(out)
    os.chown(folder, 12345, 12345)
    r = cli.inproc("track", copy, "-o", out, "--frames", f"{SHORT[0]}:{SHORT[1]}")
    assert r.code == EXIT_OUTPUT and r.message.startswith(
        f"usdskin: error: checkpoint folder {folder} belongs to another user (uid 12345)"), r.err
    assert os.path.isfile(os.path.join(folder, MANIFEST))


def test_links_planted_for_a_run_are_not_written_through(copy: str, tmp_path, reference) -> None:
    """A staging folder, temporary file or lock file named for this process's id, made links
    to another folder: removed as links or refused, never followed."""
    from usdskin.runs.run_files import lock_path, staging_folder, temp_path
    from usdskin.usd.clips import clip_folder

    out = os.path.join(os.path.dirname(copy), "planted.usda")
    victim, before = _victim(tmp_path)
    os.mkdir(clip_folder(out))
    os.symlink(victim, staging_folder(clip_folder(out)))
    os.symlink(os.path.join(victim, "keep.txt"), temp_path(out))
    track_shot(copy, out, overrides=dict(frame_range=SHORT), checkpoint_every=0, clip_frames=4)
    assert {n: Path(victim, n).read_bytes() for n in sorted(os.listdir(victim))} == before
    assert not os.path.lexists(staging_folder(clip_folder(out))) and not os.path.lexists(temp_path(out))
    os.symlink(os.path.join(victim, "keep.txt"), lock_path(out))
    with pytest.raises(OutputError, match="is a symbolic link"):
        track_shot(copy, out, overrides=dict(frame_range=SHORT), checkpoint_every=0)
    assert {n: Path(victim, n).read_bytes() for n in sorted(os.listdir(victim))} == before


def _holder_written(path: str) -> bool:
    try:
        return len(Path(path).read_text().split()) >= 2
    except OSError:
        return False


def test_a_second_run_on_the_same_output_is_refused_at_once(copy: str, reference, cli: Cli) -> None:
    """The first run holds a lock on its output (stopped with SIGSTOP while it does); a second
    run is refused in one line naming it, and the first then finishes as if alone."""
    from usdskin.runs.run_files import lock_path

    out = os.path.join(os.path.dirname(copy), "twice.usda")
    proc = subprocess.Popen([script_path(), "track", copy, "-o", out, "-q"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        # the lock is taken, then the holder's PID written: stop the run once both are there
        while not _holder_written(lock_path(out)) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        proc.send_signal(signal.SIGSTOP)
        assert proc.poll() is None and os.path.exists(lock_path(out)), "the first run ended before the test"
        start = time.monotonic()
        r = cli.inproc("track", copy, "-o", out, "-q")
        assert time.monotonic() - start < 10
        assert r.code == EXIT_OUTPUT, r.err
        holder = f"process {proc.pid} on {socket.gethostname()}"
        assert r.message == (f"usdskin: error: output {out} is being written by another usdskin run "
                             f"({holder}); wait for it to end or stop it, or choose another output"), r.err
        assert len(r.err_lines) == 1
    finally:
        proc.send_signal(signal.SIGCONT)
        code = proc.wait(timeout=120)
        err = proc.stderr.read()
        proc.stderr.close()
    assert code == EXIT_OK, err
    assert Path(out).read_bytes() == reference["full"]
    assert not os.path.exists(lock_path(out)) and not os.path.exists(checkpoint_folder(out))


def test_what_a_killed_run_left_is_cleaned_up(copy: str, reference, cli: Cli) -> None:
    """A run killed while streaming clips leaves its staging folder; a temporary output named
    for a process that is gone (a kill during the export) and a farm task's temporary clip
    too. The next run of the output (or task in the folder) removes them; a live process's
    temporaries stay."""
    from usdskin.runs.run_files import host_tag
    from usdskin.usd.clips import clip_folder

    out = os.path.join(os.path.dirname(copy), "leftover.usda")
    clips = clip_folder(out)
    proc = subprocess.Popen([script_path(), "track", copy, "-o", out, "-q", "--set", "clip_frames=4",
                             "--set", "checkpoint_every=0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and not (
            os.path.isdir(clips) and [n for n in os.listdir(clips) if n.startswith(".staging-")]):
        time.sleep(0.002)
    proc.kill()
    assert proc.wait(timeout=30) == -signal.SIGKILL
    assert [n for n in os.listdir(clips) if n.startswith(".staging-")], "the kill left no staging folder"
    ended = subprocess.Popen(["true"])  # a process id that has ended
    ended.wait()
    dead = str(ended.pid)
    folder = os.path.dirname(out)
    left = {os.path.join(folder, f".leftover.tmp-{dead}-{host_tag()}.usda"),
            os.path.join(clips, f".World_Finger_Skin_tracked.frames.1001-1004.tmp-{dead}-{host_tag()}.usdc")}
    live = os.path.join(folder, f".leftover.tmp-{os.getpid()}-{host_tag()}.usda")  # this test's own process
    for path in (*left, live):
        Path(path).write_text("#usda 1.0\n")
    r = cli.run_script("track", copy, "-o", out, "-q", "--set", "clip_frames=4")
    assert r.code == EXIT_OK, r.err
    assert not [n for n in os.listdir(clips) if n.startswith(".staging-") or ".tmp-" in n], os.listdir(clips)
    assert sorted(n for n in os.listdir(folder) if ".tmp-" in n) == [os.path.basename(live)]
    farm = os.path.join(os.path.dirname(copy), "farm_clips")
    os.mkdir(farm)
    stale = os.path.join(farm, f".World_Finger_Skin_tracked.frames.1001-1003.tmp-{dead}-{host_tag()}.usdc")
    Path(stale).write_text("#usda 1.0\n")
    r = cli.inproc("track-chunk", copy, "--chunk", "1001:1003", "--clip-dir", farm)
    assert r.code == EXIT_OK, r.err
    assert not [n for n in os.listdir(farm) if ".tmp-" in n], os.listdir(farm)
