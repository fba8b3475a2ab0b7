"""Farm scale (issue 6): value clips, chunk tasks, the assemble step and the Open Job
Description job, run for real with ``openjd run`` on the bundled finger example.

Tolerance: the farm result's per-frame 2D RMSE against truth is within 0.05 px of the
single-process run's (the issue's target); frames before the first chunk boundary's lead-in
are identical, and the layer holds the same attributes, topology and time samples.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import run_script
from pxr import Sdf, Usd

from usdskin.evaluation.scoring import evaluate
from usdskin.farm.assemble import assemble_shot
from usdskin.farm.job import build_template, chunks, validate, work_names
from usdskin.pipeline import track_chunk, track_shot
from usdskin.runs.timing import StageTimes
from usdskin.usd.clips import read_clip_info

ROOT = Path(__file__).resolve().parents[1]
FINGER = ROOT / "studio_examples" / "finger"
SHOT = str(FINGER / "shot" / "shot.usda")
TRUTH = str(FINGER / "truth")
PRIM = "/World/Finger/Skin_tracked"
RMSE_TOLERANCE_PX = 0.05
CHUNK = 6  # 1001-1006, 1007-1012, 1013-1016: two boundaries, a short last chunk

pytestmark = pytest.mark.slow


def _openjd() -> str:
    found = shutil.which("openjd", path=os.path.dirname(sys.executable)) or shutil.which("openjd")
    assert found, "openjd-cli is part of the test extra"
    return found


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> str:
    out = str(tmp_path_factory.mktemp("single") / "shot.skin.usda")
    track_shot(SHOT, out)
    return out


@pytest.fixture(scope="module")
def job(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The finger shot as a farm job, its Track tasks run by two `openjd run` sessions at
    the same time, then its Assemble step."""
    jobdir = tmp_path_factory.mktemp("farm") / "job"
    r = run_script("farm", SHOT, "-o", jobdir, "--chunk", CHUNK)
    assert r.code == 0, r.err
    template = str(jobdir / "template.yaml")
    env = {**os.environ, "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}
    copy = str(jobdir / "shot" / "shot.shot.usdc")  # the tasks open the job's crate copy of the shot
    tasks = [{"Shot": copy, "Work": "shot", "Frames": f"{a}:{b}"} for a, b in chunks(1001, 1016, CHUNK)]
    # the second session with a kernel cache of its own, empty: its environment compiles into it
    sessions = [
        subprocess.Popen([_openjd(), "run", template, "--step", "Track", "--tasks", json.dumps(part), *param],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for part, param in ((tasks[:1] + tasks[2:], []),
                            (tasks[1:2], ["-p", f"KernelCache={jobdir.parent / 'kernels'}"]))
    ]
    for s in sessions:
        log, _ = s.communicate(timeout=600)
        assert s.returncode == 0, log
        # the step environment, once a session: compiled, loaded, or found stamped in the cache
        assert log.count("kernels compiled or loaded") + log.count("kernels already in the cache") == 1, log
    r = subprocess.run([_openjd(), "run", template, "--step", "Assemble", "--no-run-dependencies"],
                       env=env, capture_output=True, text=True, timeout=600, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "usdskin warm" not in r.stdout and "kernels" not in r.stdout  # the Assemble step compiles nothing
    return jobdir


_STAGES: dict[str, Usd.Stage] = {}


def _attr(path: str, name: str) -> Usd.Attribute:
    stage = _STAGES.setdefault(path, Usd.Stage.Open(path))  # kept open: attributes hold no stage
    return stage.GetPrimAtPath(PRIM).GetAttribute(name)


def test_clip_stream_reads_back_exactly_like_the_single_layer(single: str, tmp_path: Path) -> None:
    out = str(tmp_path / "clips.usda")
    track_shot(SHOT, out, clip_frames=5)
    clips = sorted(os.listdir(tmp_path / "clips.clips"))
    assert clips == [f"World_Finger_Skin_tracked.frames.{a}-{b}.usdc"
                     for a, b in ((1001, 1005), (1006, 1010), (1011, 1015), (1016, 1016))] + [
        "World_Finger_Skin_tracked.manifest.usda"]
    stages = Usd.Stage.Open(single), Usd.Stage.Open(out)
    a, b = (s.GetPrimAtPath(PRIM) for s in stages)
    assert sorted(x.GetName() for x in a.GetAttributes()) == sorted(x.GetName() for x in b.GetAttributes())
    for attr in a.GetAttributes():
        other = b.GetAttribute(attr.GetName())
        assert attr.GetTimeSamples() == other.GetTimeSamples(), attr.GetName()
        # whole frames, sub-frames across a clip boundary, and outside the range
        for t in [Usd.TimeCode.Default(), 990, *attr.GetTimeSamples(), 1005.5, 1010.25, 1016, 1020]:
            x, y = attr.Get(t), other.Get(t)
            assert (x is None and y is None) or np.array_equal(np.asarray(x), np.asarray(y)), (attr, t)
    # the output layer itself holds no samples: memory does not grow with the shot
    assert not stages[1].GetRootLayer().ListTimeSamplesForPath(f"{PRIM}.points")


def test_openjd_job_matches_single_process(single: str, job: Path) -> None:
    out = str(job / "shot" / "shot.skin.usda")
    layer = Sdf.Layer.FindOrOpen(out)  # over the shot, not the job's copy of it
    assert [layer.ComputeAbsolutePath(p) for p in layer.subLayerPaths] == [SHOT]
    ref, got = _attr(single, "points"), _attr(out, "points")
    frames = ref.GetTimeSamples()
    assert frames == got.GetTimeSamples() == [float(f) for f in range(1001, 1017)]
    assert _attr(out, "extent").GetTimeSamples() == frames
    # the first chunk is the single-process run itself through the held half of the blend
    # (1002-1006, of which 1002-1003 keep the first chunk's points)
    for f in (1001, 1002, 1003):
        assert np.array_equal(np.asarray(ref.Get(f)), np.asarray(got.Get(f))), f
    blends = sorted(p.name for p in (job / "shot" / "clips").glob("*.blend.*.usdc"))
    assert blends == ["World_Finger_Skin_tracked.blend.1002-1006.usdc",
                      "World_Finger_Skin_tracked.blend.1008-1012.usdc"]
    a, b = evaluate(single, TRUTH).rows, evaluate(out, TRUTH).rows
    worst = max(abs(x.px.rmse - y.px.rmse) for x, y in zip(a, b, strict=True))
    assert worst <= RMSE_TOLERANCE_PX, f"farm 2D RMSE differs by up to {worst:.3f} px"
    # continuity: no step at a chunk boundary beyond the single-process run's own steps
    steps = [np.linalg.norm(np.asarray(s.Get(f + 1)) - np.asarray(s.Get(f)), axis=1).max()
             for s in (ref, got) for f in (1006.0, 1012.0)]
    assert max(steps[2:]) <= 1.05 * max(steps[:2])
    # the static part is the single-process output's
    sa, sb = _attr(single, "points").GetPrim(), _attr(out, "points").GetPrim()
    for attr in sa.GetAttributes():
        if not attr.GetTimeSamples():
            x, y = attr.Get(), sb.GetAttribute(attr.GetName()).Get()
            if isinstance(x, Sdf.AssetPath):  # relative to each output's own folder
                x, y = x.resolvedPath, y.resolvedPath
            assert x == y, attr.GetName()
    assert sb.HasAPI("SkinTrackingAPI") or "SkinTrackingAPI" in sb.GetAppliedSchemas()
    assert sb.GetRelationship("skinTracking:source").GetTargets() == [PRIM.replace("_tracked", "")]


def test_a_retried_task_reuses_its_clip(job: Path) -> None:
    clip = job / "shot" / "clips" / "World_Finger_Skin_tracked.frames.1007-1012.usdc"
    before = clip.stat().st_mtime_ns
    # tracked from the job's copy of the shot; retried from the shot itself: the same run
    r = run_script("track-chunk", SHOT, "--chunk", "1007:1012", "--clip-dir", clip.parent)
    assert r.code == 0, r.err
    assert "reused" in r.out and clip.stat().st_mtime_ns == before


class _KillAt(StageTimes):
    """Stage timing that interrupts the run at its n-th USD-free stage, as SIGTERM would
    (the console script turns SIGTERM into KeyboardInterrupt)."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at, self.seen = at, 0

    def __call__(self, stage: str):
        if stage == "body map":
            self.seen += 1
            if self.seen == self.at:
                raise KeyboardInterrupt
        return super().__call__(stage)


def test_killed_chunk_reruns_to_the_same_clip(tmp_path: Path) -> None:
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    track_chunk(SHOT, str(whole), (1007, 1012))
    with pytest.raises(KeyboardInterrupt):
        track_chunk(SHOT, str(killed), (1007, 1012), times=_KillAt(9))
    assert os.listdir(killed) == []  # nothing half-written: the clip appears by rename
    track_chunk(SHOT, str(killed), (1007, 1012))
    name = "World_Finger_Skin_tracked.frames.1007-1012.usdc"
    a, b = read_clip_info(str(whole / name)), read_clip_info(str(killed / name))
    assert a is not None and b is not None and a.fingerprint == b.fingerprint
    for f in range(1001, 1013):
        pa, pb = _clip_points(whole / name, f), _clip_points(killed / name, f)
        assert (pa is None and pb is None) or np.array_equal(pa, pb), f


def test_a_failed_clip_run_leaves_the_earlier_output_and_clips(tmp_path: Path) -> None:
    out = tmp_path / "clips.usda"
    track_shot(SHOT, str(out), clip_frames=5, overrides={"frame_range": (1001, 1012)})
    before = {p.name: p.read_bytes() for p in (tmp_path / "clips.clips").iterdir()}
    layer = out.read_bytes()
    with pytest.raises(KeyboardInterrupt):  # past the first block, which is then staged
        track_shot(SHOT, str(out), clip_frames=5, times=_KillAt(20),
                   overrides={"frame_range": (1001, 1012), "lambda_": 0.5})
    assert {p.name: p.read_bytes() for p in (tmp_path / "clips.clips").iterdir()} == before
    assert out.read_bytes() == layer


def _clip_points(path: Path, frame: int) -> np.ndarray | None:
    v = Sdf.Layer.FindOrOpen(str(path)).QueryTimeSample(f"{PRIM}.points", frame)
    return None if v is None else np.asarray(v)


def test_assemble_refuses_a_missing_chunk_and_writes_nothing(tmp_path: Path) -> None:
    track_chunk(SHOT, str(tmp_path / "c"), (1001, 1003))
    out = tmp_path / "out.usda"
    r = run_script("assemble", SHOT, "--clip-dir", tmp_path / "c", "-o", out)
    assert r.code == 2 and not out.exists()
    assert len(r.err.strip().splitlines()) == 1 and "frame 1004" in r.err and PRIM in r.err
    # clips of other settings are not taken for this run's
    track_chunk(SHOT, str(tmp_path / "c"), (1004, 1005), overrides={"lambda_": 0.5}, lead_in=1)
    r = run_script("assemble", SHOT, "--clip-dir", tmp_path / "c", "-o", out)
    assert r.code == 2 and "another run" in r.err and not out.exists()
    with pytest.raises(Exception, match="frame 1004"):
        assemble_shot(SHOT, str(tmp_path / "c"), str(out))


def test_template_has_a_task_per_chunk_and_shot() -> None:
    from usdskin.farm.job import FarmShot

    names = work_names(["/a/shot.usda", "/b/shot.usda", "/c/other.usda"])
    assert names == ["00_shot", "01_shot", "other"]
    shots = [FarmShot("/a/shot.usda", names[0], 1001, 1016), FarmShot("/c/other.usda", names[2], 1, 30)]
    t = build_template(shots, 10, ["--set", "lambda=0.2"], 8, [])
    assert validate(t, "/tmp") == 2 + 3 + 2  # Track 2 + 3 chunks, Assemble one per shot
    track, assemble = t["steps"]
    assert track["parameterSpace"]["taskParameterDefinitions"][2]["range"] == [
        "1001:1010", "1011:1016", "1:10", "11:20", "21:30"]
    assert assemble["dependencies"] == [{"dependsOn": "Track"}]
    [environment] = t["jobEnvironments"]
    assert environment["variables"] == {"NUMBA_CACHE_DIR": "{{Param.KernelCache}}"}
    [warm] = track["stepEnvironments"]  # only the Track step compiles kernels
    assert warm["script"]["actions"]["onEnter"] == {"command": "{{Param.Usdskin}}", "args": ["warm"]}
    assert "stepEnvironments" not in assemble
    for step in t["steps"]:
        args = step["script"]["actions"]["onRun"]["args"]
        assert step["script"]["actions"]["onRun"]["command"] == "{{Param.Usdskin}}"
        assert args[0] in ("track-chunk", "assemble") and args[-2:] == ["--set", "lambda=0.2"]


def test_farm_commands_carry_every_tracking_setting(tmp_path: Path) -> None:
    """Settings given to ``usdskin farm`` (a preset, ``--set``, the direct flags) reach every
    command of the job resolved, as ``--set NAME=VALUE`` in the table's order, so a worker
    tracks with them; the default preset and unset settings add nothing."""
    import yaml

    argv = ["--preset", "fast", "--set", "refine_edge=2", "--set", "grid_spacing=12", "--flow", "klt",
            "--set", "significance=2", "--set", "smoothness=5", "--set", "lambda=0.25"]
    job = tmp_path / "job"
    r = run_script("farm", SHOT, "-o", job, "--chunk", 8, *argv)
    assert r.code == 0, r.err
    with open(job / "template.yaml", encoding="utf-8") as fh:
        steps = yaml.safe_load(fh)["steps"]
    expected = ["flow=klt", "lambda=0.25", "correction_iterations=1", "smoothness=5.0", "significance=2.0",
                "grid_spacing=12.0", "refine_edge=2.0", "flow_scale=0.5"]
    for step in steps:
        args = step["script"]["actions"]["onRun"]["args"]
        given = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
        assert given == expected, step["name"]
    plain = tmp_path / "plain"
    assert run_script("farm", SHOT, "-o", plain, "--chunk", 8).code == 0
    text = (plain / "template.yaml").read_text(encoding="utf-8")
    assert "--preset" not in text and "--set" not in text


def test_farm_command_errors_are_one_line(tmp_path: Path) -> None:
    r = run_script("farm", tmp_path / "missing.usda", "-o", tmp_path / "job")
    assert r.code != 0 and len(r.err.strip().splitlines()) == 1 and "missing.usda" in r.err
    assert not (tmp_path / "job").exists()
    r = run_script("farm", SHOT, "-o", tmp_path / "nowhere" / "job")
    assert r.code == 5 and "does not exist" in r.err


def test_motion_vectors_are_the_flow_and_are_read_back(tmp_path: Path) -> None:
    from usdskin.flow import get_backend
    from usdskin.flow.cache import CachedFlow, vectors_path
    from usdskin.media.image_io import read_channels, write_channels
    from usdskin.media.plates import PlateSequence
    from usdskin.pipeline import shot_vectors

    cache = str(tmp_path / "vectors")
    assert shot_vectors(SHOT, cache, (1003, 1005)) == (3, 0)
    assert shot_vectors(SHOT, cache, (1003, 1006)) == (1, 3)  # a retried task reuses its frames
    plates = PlateSequence(str(FINGER / "shot" / "plates" / "finger.####.exr"), list(range(1001, 1017)))
    a, b = plates.read(1004), plates.read(1005)
    dis = get_backend("dis")
    ch, meta = read_channels(vectors_path(cache, "dis", 1004), ("forward.u", "forward.v", "backward.u"))
    live = dis.compute(a, b)
    assert np.array_equal(ch["forward.u"], live[..., 0]) and np.array_equal(ch["forward.v"], -live[..., 1])
    assert json.loads(meta["usdskin:flow"])["name"] == "dis"

    cached = CachedFlow(dis, cache, list(range(1001, 1017)), plates.identity)  # what the entries are keyed on
    cached.bind(1004, a)
    cached.bind(1005, b)
    assert np.array_equal(cached.compute(a, b), live) and cached.hits == 1
    assert np.array_equal(cached.compute(b, a), dis.compute(b, a)) and cached.hits == 2
    assert np.array_equal(cached.compute(a, a.copy()), dis.compute(a, a)) and cached.misses == 1
    # an entry from other plates or another backend is not trusted
    write_channels(vectors_path(cache, "dis", 1004), {**ch, "forward.u": ch["forward.u"] + 5.0,
                                                      "backward.v": ch["forward.v"]},
                   {**meta, "usdskin:plates": "[]"})
    assert np.array_equal(cached.compute(a, b), live) and cached.misses == 2


def test_motion_vectors_at_a_reduced_flow_scale_are_what_the_tracker_computes(tmp_path: Path) -> None:
    """At ``--flow-scale 0.5`` the farm's Vectors step computes the half-resolution flow the
    tracker would, and a cache of the full-resolution flow is not taken for it."""
    from usdskin.pipeline import shot_vectors

    half = {"prediction": "flow", "frame_range": (1001, 1004), "flow_scale": 0.5}
    cache = str(tmp_path / "vectors")
    assert shot_vectors(SHOT, cache, overrides=half) == (4, 0)
    live, cached = str(tmp_path / "live.usda"), str(tmp_path / "cached.usda")
    track_shot(SHOT, live, overrides=half)
    track_shot(SHOT, cached, overrides=half, vectors=cache)
    assert Path(live).read_bytes() == Path(cached).read_bytes()
    full = {**half, "flow_scale": 1.0}
    assert shot_vectors(SHOT, cache, overrides=full) == (4, 0)  # another field: computed again
    assert shot_vectors(SHOT, cache, overrides=half) == (4, 0)  # and back


def test_track_reads_the_motion_vectors_for_the_flow_predictor(tmp_path: Path) -> None:
    from usdskin.flow.cache import vectors_path
    from usdskin.media.image_io import read_channels, write_channels
    from usdskin.pipeline import shot_vectors

    cache = str(tmp_path / "vectors")
    flow = {"prediction": "flow", "frame_range": (1001, 1006)}
    shot_vectors(SHOT, cache, overrides=flow)
    live, cached = str(tmp_path / "live.usda"), str(tmp_path / "cached.usda")
    track_shot(SHOT, live, overrides=flow)
    track_shot(SHOT, cached, overrides=flow, vectors=cache)
    points = {p: _attr(p, "points") for p in (live, cached)}
    for f in range(1001, 1007):
        assert np.array_equal(np.asarray(points[live].Get(f)), np.asarray(points[cached].Get(f)))
    # the cache is what the tracker used: vectors moved by 3 px move the track
    for f in range(1001, 1006):
        path = vectors_path(cache, "dis", f)
        names = ("forward.u", "forward.v") + (("backward.u", "backward.v") if f > 1001 else ())
        ch, meta = read_channels(path, names)
        write_channels(path, {**ch, "forward.u": ch["forward.u"] + 3.0}, meta)
    moved = str(tmp_path / "moved.usda")
    track_shot(SHOT, moved, overrides=flow, vectors=cache)
    shifted = np.asarray(_attr(moved, "points").Get(1005))
    assert not np.array_equal(np.asarray(points[live].Get(1005)), shifted)


def _cache_files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def test_warm_compiles_every_kernel_a_track_calls(job: Path, tmp_path: Path) -> None:
    """The job's second Track session entered its environment with an empty ``KernelCache``:
    ``usdskin warm`` filled it; the bundled example tracked with that cache compiles nothing
    (it would write the kernel to the cache), so a worker's first task starts at full speed."""
    cache = job.parent / "kernels"
    env = {"NUMBA_CACHE_DIR": str(cache)}
    warmed = _cache_files(cache)
    assert any(name.endswith(".nbc") for name in warmed)
    r = run_script("track", SHOT, "-o", tmp_path / "out.usda", "-q", env=env)
    assert r.code == 0, r.err
    assert _cache_files(cache) == warmed, "compiled by the track, missing from kernel_cache.KERNELS"
    again = run_script("warm", "--jobs", 1, env=env)  # a warm worker's enter action finds its stamp
    assert again.code == 0 and "kernels already in the cache" in again.err and _cache_files(cache) == warmed
    stamp = cache / "usdskin-warm.json"
    stamp.write_text(stamp.read_text().replace('"cpu": "', '"cpu": "other-'))  # another CPU's stamp
    again = run_script("warm", "--jobs", 1, env=env)  # loads every kernel again, compiles none
    assert again.code == 0 and "kernels compiled or loaded" in again.err and _cache_files(cache) == warmed


def _run_step(template: dict, name: str, values: dict[str, str]) -> None:
    """Run the one task of step ``name`` of a written job as a worker would, its arguments
    with the job's and the task's parameters put in."""
    [step] = [s for s in template["steps"] if s["name"] == name]
    args = [str(a) for a in step["script"]["actions"]["onRun"]["args"]]
    for key, value in values.items():
        args = [a.replace("{{" + key + "}}", value) for a in args]
    r = run_script(*args)
    assert r.code == 0, r.err


def test_farm_with_the_paper_preset_tracks_as_track_does(tmp_path: Path) -> None:
    """``usdskin farm --preset paper`` writes the paper's settings, its Eq. 5 solver included,
    into every task: the job's Track and Assemble commands, run as written, give the points of
    ``usdskin track --preset paper`` on the bundled example, and both record the solver."""
    import yaml

    single, job = tmp_path / "single.usda", tmp_path / "job"
    r = run_script("track", SHOT, "-o", single, "--preset", "paper", "-q")
    assert r.code == 0, r.err
    r = run_script("farm", SHOT, "-o", job, "--preset", "paper", "--chunk", 100)  # one chunk: no blend
    assert r.code == 0, r.err
    with open(job / "template.yaml", encoding="utf-8") as fh:
        template = yaml.safe_load(fh)
    values = {"Param.JobDir": str(job), "Task.Param.Shot": SHOT, "Task.Param.Work": "shot",
              "Task.Param.Frames": "1001:1016"}
    for step in template["steps"]:
        args = step["script"]["actions"]["onRun"]["args"]
        assert "--preset" not in args and "eq5_solver=bfgs" in args, step["name"]
    _run_step(template, "Track", values)
    _run_step(template, "Assemble", values)
    a, b = Usd.Stage.Open(str(single)), Usd.Stage.Open(str(job / "shot" / "shot.skin.usda"))
    pa, pb = a.GetPrimAtPath(PRIM), b.GetPrimAtPath(PRIM)
    solvers = [p.GetAttribute("skinTracking:eq5Solver").Get() for p in (pa, pb)]
    assert solvers == ["bfgs", "bfgs"]
    for f in range(1001, 1017):
        assert np.array_equal(np.asarray(pa.GetAttribute("points").Get(f)),
                              np.asarray(pb.GetAttribute("points").Get(f))), f


def test_a_studio_environment_gives_the_sessions_their_usdskin(job: Path) -> None:
    """docs/examples/usdskin-venv-environment.yaml (a queue environment activating a venv) runs
    a Track task in a session whose PATH holds no usdskin: the activation puts the install's first."""
    activate = Path(sys.prefix) / "bin" / "activate"
    if not activate.exists():
        pytest.skip("this interpreter is not a venv")
    import yaml
    from openjd.model import decode_environment_template

    env_file = ROOT / "docs" / "examples" / "usdskin-venv-environment.yaml"
    decode_environment_template(template=yaml.safe_load(env_file.read_text()))
    task = {"Shot": str(job / "shot" / "shot.shot.usdc"), "Work": "shot", "Frames": "1001:1006"}
    clip = job / "shot" / "clips" / "World_Finger_Skin_tracked.frames.1001-1006.usdc"
    before = clip.stat().st_mtime_ns
    bare = {k: v for k, v in os.environ.items() if k not in ("PATH", "VIRTUAL_ENV")}
    bare["PATH"] = "/usr/bin:/bin"
    r = subprocess.run([_openjd(), "run", str(job / "template.yaml"), "--step", "Track", "--tasks",
                        json.dumps([task]), "--environment", str(env_file),
                        "-p", f"UsdskinVenv={sys.prefix}"],
                       env=bare, capture_output=True, text=True, timeout=600, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Entering Environment: StudioUsdskin" in r.stdout
    assert clip.stat().st_mtime_ns == before  # the task ran, and found its clip done


def test_the_blend_holds_the_first_half_of_the_lead_in(tmp_path: Path) -> None:
    """Chunk k's first lead-in frames, just restarted from the body, keep chunk k-1's points;
    the later half ramps to chunk k's: ``w = max(0, j - K//2) / (K - K//2 + 1)``."""
    from usdskin.usd.clips import ClipInfo, ClipWriter, FrameSample, blend_chunks, read_samples

    prim, lead = "/World/Skin_tracked", 8
    paths = [str(tmp_path / "a.usdc"), str(tmp_path / "b.usdc")]
    for path, (first, last), value, own in zip(paths, ((1, 20), (21, 30)), (0.0, 1.0), ((1, 20), (13, 30)),
                                               strict=True):
        w = ClipWriter(path, prim, first, last, lead_in=lead if first > 1 else 0)
        for f in range(own[0], own[1] + 1):
            w.add(FrameSample(f, np.full((3, 3), value, np.float32), np.ones(3, bool), value))
        w.save()
    chunks = [ClipInfo(paths[0], prim, 1, 20, 0, ""), ClipInfo(paths[1], prim, 21, 30, lead, "")]
    clips = blend_chunks(chunks, str(tmp_path), prim, "")
    assert [s for _, s in clips] == [1, 13, 21]
    got = [float(s.points[0, 0]) for s in read_samples(clips[1][0], prim, list(range(13, 21)))]
    assert got == pytest.approx([0, 0, 0, 0, 1 / 5, 2 / 5, 3 / 5, 4 / 5])
