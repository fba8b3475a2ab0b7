"""The ``usdskin`` command line, run in-process (``main``) and as the installed script.

Every test runs both ways and asserts the same exit code and the same message. Bad input
is made by editing a copy of the session's generated shot with pxr, or by deleting and
replacing its files; after every failure nothing may be left where the output would
have been and the previous output (a real ``shot.skin.usda`` in the copy) must be
byte-identical.
"""

from __future__ import annotations

import glob
import os
import re
import shutil
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import (
    BODY,
    CAMERA,
    FIRST_FRAME,
    LAST_FRAME,
    REFERENCE,
    TRACKED,
    Cli,
    CliRun,
    Tracked,
    run_script,
)
from pxr import Sdf, Usd, UsdGeom, Vt

from usdskin import __version__
from usdskin.errors import EXIT_INTERNAL, EXIT_MEDIA, EXIT_OK, EXIT_OUTPUT, EXIT_SHOT, EXIT_USAGE
from usdskin.flow import refresh
from usdskin.flow.base import FlowBackend
from usdskin.flow.registry import ENV_VAR

TRACEBACK = "Traceback (most recent call last)"


def assert_same(runs: list[CliRun], code: int) -> None:
    """Both runs exit with ``code`` and end stderr with the same line."""
    for r in runs:
        assert r.code == code, f"{r.how}: exit {r.code}, expected {code}\n{r.err}"
    assert runs[0].message == runs[1].message, (runs[0].err, runs[1].err)


#: A progress line (stderr is not a terminal here): "/World/Finger/Skin 1/5 frames ..."
_PROGRESS = re.compile(r"^/\S+ \d+/\d+ frames ")


def assert_one_line_error(runs: list[CliRun], *fragments: str) -> None:
    """One error line, last on stderr after progress lines only, naming every fragment;
    no traceback, no stray diagnostics; nothing on stdout."""
    for r in runs:
        assert r.message.startswith("usdskin: error: "), f"{r.how}: {r.err}"
        stray = [line for line in r.err_lines[:-1] if not _PROGRESS.match(line)]
        assert not stray, f"{r.how}: more than the one-line message on stderr: {stray}"
        for frag in fragments:
            assert frag in r.message, f"{r.how}: {frag!r} not in {r.message!r}"
        assert TRACEBACK not in r.err, f"{r.how}: {r.err}"
        assert r.out == "", f"{r.how}: {r.out}"


# ------------------------------------------------------------------ simple commands
def test_version(cli: Cli) -> None:
    runs = cli.both("--version")
    assert_same(runs, EXIT_OK)
    for r in runs:
        assert r.out == f"usdskin {__version__}\n", r.how


def test_help_exits_0(cli: Cli) -> None:
    runs = cli.both("track", "--help")
    assert_same(runs, EXIT_OK)
    for r in runs:
        assert r.out.startswith("usage: usdskin track"), r.out
        assert "--no-sublayer" in r.out


def test_track_help_lists_the_user_options_only(cli: Cli) -> None:
    """``usdskin track --help`` lists at most 15 options; every expert setting is given
    through ``--set`` (or the request's properties), not a flag of its own."""
    from usdskin.cli import build_parser

    [track] = [a for a in build_parser()._subparsers._group_actions[0].choices.items() if a[0] == "track"]
    options = [a for a in track[1]._actions if a.option_strings]
    assert len(options) <= 15, [a.option_strings for a in options]
    text = cli.inproc("track", "--help").out
    assert len(re.findall(r"^  -", text, re.MULTILINE)) == len(options)
    for gone in ("--lambda", "--smoothness", "--chunk", "--clip-dir", "--checkpoint-every", "--vectors"):
        assert gone not in text


def test_list_settings_prints_the_table(cli: Cli) -> None:
    """Every setting of the table, with its default, range and property, and the presets."""
    from usdskin.config import RunOptions, TrackingConfig, settings

    runs = cli.both("track", "--list-settings")
    assert_same(runs, EXIT_OK)
    for r in runs:
        for table in (TrackingConfig, RunOptions):
            for _, s in settings(table):
                assert f"  {s.name} = " in r.out, s.name
                assert s.describe() in r.out and s.help in r.out, s.name
                if s.prop:
                    assert f"skinTracking:{s.prop}" in r.out, s.name
        assert "  eq5_solver = gauss-newton  [gauss-newton | bfgs]" in r.out
        assert "paper: " in r.out and "eq5_solver=bfgs" in r.out


def test_set_values_read_back_exactly() -> None:
    """What ``usdskin farm`` writes as ``--set`` reads back as the same settings."""
    from usdskin.config import PRESETS, TrackingConfig, parse_assignments, to_assignments

    overrides = dict(PRESETS["paper"], lambda_=0.1 + 1e-12, drift_correction=False, frame_range=(3, 9),
                     flow_scale=0.0, landmarks_radius=7.25)
    tracking, run = parse_assignments(to_assignments(overrides))
    assert tracking == overrides and run == {}
    assert TrackingConfig(**tracking).eq5_solver == "bfgs"


def test_no_command_prints_help_and_is_a_usage_error(cli: Cli) -> None:
    runs = cli.both()
    for r in runs:
        assert r.code == EXIT_USAGE
        assert "usage: usdskin" in r.err


@pytest.mark.parametrize("shell", ["sh", "plain"])
def test_plugin_path(cli: Cli, shell: str) -> None:
    from usdskin.usd.schema import plugin_dir

    runs = cli.both("plugin-path", "--shell", shell)
    assert_same(runs, EXIT_OK)
    folder = str(plugin_dir())
    assert os.path.isfile(os.path.join(folder, "plugInfo.json"))
    for r in runs:
        lines = r.out.splitlines()
        assert len(lines) == 1, r.out
        if shell == "sh":
            assert lines[0].startswith("export PXR_PLUGINPATH_NAME="), lines[0]
            assert folder in lines[0]
        else:
            assert lines[0].split(os.pathsep)[0] == folder
    assert runs[0].out == runs[1].out


def test_flows_lists_the_builtins(cli: Cli) -> None:
    runs = cli.both("flows")
    assert_same(runs, EXIT_OK)
    for r in runs:
        names = r.out.split()
        assert {"dis", "klt"} <= set(names), r.out
        assert names == sorted(names)


# ------------------------------------------------------------------ success
_SUMMARY = re.compile(
    rf"^{TRACKED}: (\d+) frames, ([0-9.]+) s/frame, correction mean ([0-9.]+) px, "
    r"max ([0-9.]+) px, ([0-9.]+)% of vertices tracked$"
)


def test_track_writes_the_default_output_and_a_summary(cli: Cli, tracked: Tracked, tmp_path) -> None:
    shutil.copytree(os.path.dirname(tracked.shot.shot), tmp_path / "shot")
    shot = str(tmp_path / "shot" / "shot.usda")
    out = str(tmp_path / "shot" / "shot.skin.usda")
    os.remove(out)
    first = cli.inproc("track", shot)
    written = Path(out).read_bytes()
    second = cli.run_script("track", shot)
    frames = LAST_FRAME - FIRST_FRAME + 1
    for r in (first, second):
        assert r.code == EXIT_OK, r.err
        lines = r.out.splitlines()
        assert len(lines) == 2, r.out
        m = _SUMMARY.match(lines[0])
        assert m, lines[0]
        n, spf, mean, worst, pct = (float(g) for g in m.groups())
        assert n == frames
        assert spf > 0 and 0 <= mean <= worst and 0 < pct <= 100
        assert lines[1] == f"wrote {out}"
        # progress on stderr (plain lines, not a terminal): the first and the last frame
        assert f"{REFERENCE} 1/{frames} frames" in r.err and f"{REFERENCE} {frames}/{frames} frames" in r.err
        assert "error" not in r.err
    # the script wrote the same bytes as the in-process run, over that run's output
    assert Path(out).read_bytes() == written
    assert not glob.glob(str(tmp_path / "shot" / ".*.tmp-*"))
    quiet = cli.inproc("track", shot, "-q", "--frames", "1001:1002")
    assert quiet.code == EXIT_OK and quiet.err == "", quiet.err
    assert quiet.out.startswith(f"{TRACKED}: 2 frames"), quiet.out


# ------------------------------------------------------------------ bad input
@dataclass
class ShotCopy:
    """A copy of the generated shot folder (plates, texture, previous output included)."""

    root: str

    @property
    def folder(self) -> str:
        return os.path.join(self.root, "shot")

    @property
    def shot(self) -> str:
        return os.path.join(self.folder, "shot.usda")

    def plate(self, frame: int) -> str:
        return os.path.join(self.folder, "plates", f"finger.{frame:04d}.exr")

    @property
    def texture(self) -> str:
        return os.path.join(self.folder, "textures", "finger_albedo.png")

    def edit(self, change: Callable[[Usd.Stage], object]) -> None:
        layer = Sdf.Layer.FindOrOpen(self.shot)
        change(Usd.Stage.Open(layer))
        assert layer.Save()

    def snapshot(self) -> dict[str, bytes]:
        """Every file under the copy's root, with its bytes."""
        files = {}
        for folder, _, names in os.walk(self.root):
            for n in names:
                p = os.path.join(folder, n)
                with open(p, "rb") as fh:
                    files[os.path.relpath(p, self.root)] = fh.read()
        return files


@pytest.fixture
def copy(tracked: Tracked, tmp_path) -> ShotCopy:
    shutil.copytree(os.path.dirname(tracked.shot.shot), tmp_path / "shot")
    c = ShotCopy(str(tmp_path))
    assert os.path.isfile(os.path.join(c.folder, "shot.skin.usda"))  # the previous output
    return c


def _set_nan(stage: Usd.Stage) -> None:
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(REFERENCE)).GetPointsAttr()
    p = np.array(attr.Get(), np.float32)
    p[5] = np.nan
    attr.Set(Vt.Vec3fArray.FromNumpy(p))


def _body_nan_at_1003(stage: Usd.Stage) -> None:
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(BODY)).GetPointsAttr()
    p = np.array(attr.Get(1003), np.float32)
    p[7] = np.nan
    attr.Set(Vt.Vec3fArray.FromNumpy(p), 1003)


def _shrink_plate(path: str) -> None:
    buf = oiio.ImageBuf(path)
    small = oiio.ImageBufAlgo.resize(buf, roi=oiio.ROI(0, 64, 0, 48, 0, 1, 0, buf.nchannels))
    assert small.write(path), small.geterror()


def _garbage(c: ShotCopy) -> list[str]:
    with open(c.shot, "w") as fh:
        fh.write("this is not a layer\n{ garbage ]\n")
    return ["track", c.shot]


def _not_a_folder(c: ShotCopy) -> list[str]:
    blocker = os.path.join(c.root, "a_file")
    with open(blocker, "w") as fh:
        fh.write("I am a file, not a folder\n")
    return ["track", c.shot, "-o", os.path.join(blocker, "out.usda")]


# id -> (make the bad case in the copy and return argv, exit code, fragments of the message)
BAD: dict[str, tuple[Callable[[ShotCopy], list[str]], int, tuple[str, ...]]] = {
    "shot missing": (lambda c: ["track", os.path.join(c.root, "absent", "shot.usda")], EXIT_SHOT,
                     ("shot not found", "absent/shot.usda")),
    "not a USD layer": (_garbage, EXIT_SHOT, ("not a readable USD layer", "shot/shot.usda")),
    "no request prim": (
        lambda c: (c.edit(lambda s: s.GetPrimAtPath(REFERENCE).RemoveAppliedSchema("SkinTrackingAPI")),
                   ["track", c.shot])[1],
        EXIT_SHOT, ("shot/shot.usda", "SkinTrackingAPI")),
    "body targets nothing": (
        lambda c: (c.edit(lambda s: s.GetPrimAtPath(REFERENCE).GetRelationship("skinTracking:body")
                          .ClearTargets(True)), ["track", c.shot])[1],
        EXIT_SHOT, (REFERENCE, "skinTracking:body targets nothing")),
    "body is not a mesh": (
        lambda c: (c.edit(lambda s: s.GetPrimAtPath(REFERENCE).GetRelationship("skinTracking:body")
                          .SetTargets([CAMERA])), ["track", c.shot])[1],
        EXIT_SHOT, (REFERENCE, CAMERA, "not a Mesh")),
    "orthographic camera": (
        lambda c: (c.edit(lambda s: UsdGeom.Camera(s.GetPrimAtPath(CAMERA)).GetProjectionAttr()
                          .Set(UsdGeom.Tokens.orthographic)), ["track", c.shot])[1],
        EXIT_SHOT, (CAMERA, "orthographic", "perspective")),
    "no primvars:st": (
        lambda c: (c.edit(lambda s: s.GetPrimAtPath(REFERENCE).RemoveProperty("primvars:st")),
                   ["track", c.shot])[1],
        EXIT_SHOT, (REFERENCE, "primvars:st")),
    "NaN points": (lambda c: (c.edit(_set_nan), ["track", c.shot])[1],
                   EXIT_SHOT, (REFERENCE, "point 5", "NaN")),
    "NaN body points mid-shot": (lambda c: (c.edit(_body_nan_at_1003), ["track", c.shot])[1],
                                 EXIT_SHOT, (BODY, "NaN", "frame 1003")),
    "missing plate": (lambda c: (os.remove(c.plate(1003)), ["track", c.shot])[1],
                      EXIT_MEDIA, ("frame 1003", "finger.1003.exr")),
    "plate size changes": (lambda c: (_shrink_plate(c.plate(1004)), ["track", c.shot])[1],
                           EXIT_MEDIA, ("frame 1004", "64x48", "128x96", "finger.1004.exr")),
    "plate aspect != camera": (
        lambda c: (c.edit(lambda s: UsdGeom.Camera(s.GetPrimAtPath(CAMERA)).GetVerticalApertureAttr()
                          .Set(36.0)), ["track", c.shot])[1],
        EXIT_MEDIA, (CAMERA, "128x96", "aspect", "frame 1001")),
    "missing texture": (lambda c: (os.remove(c.texture), ["track", c.shot])[1],
                        EXIT_MEDIA, ("texture not found", "finger_albedo.png")),
    "frames outside the stage": (lambda c: ["track", c.shot, "--frames", "990:1003"],
                                 EXIT_SHOT, ("990:1003", "1001:1005", REFERENCE)),
    "output is the input": (lambda c: ["track", c.shot, "-o", c.shot], EXIT_OUTPUT,
                            ("is the input shot", "shot/shot.usda")),
    "output under a file": (_not_a_folder, EXIT_OUTPUT, ("is not a folder", "a_file")),
    "output folder missing": (lambda c: ["track", c.shot, "-o", os.path.join(c.root, "no", "out.usda")],
                              EXIT_OUTPUT, ("does not exist", "/no")),
    "output not USD": (lambda c: ["track", c.shot, "-o", os.path.join(c.root, "out.txt")],
                       EXIT_OUTPUT, ("out.txt", "USD extension")),
    "lambda < 0": (lambda c: ["track", c.shot, "--set", "lambda=-1"], EXIT_USAGE, ("lambda", "-1")),
    "significance < 0": (lambda c: ["track", c.shot, "--set", "significance=-0.5"], EXIT_USAGE,
                         ("significance", "-0.5")),
    "frames not A:B": (lambda c: ["track", c.shot, "--frames", "5"], EXIT_USAGE, ("--frames", "'5'")),
    "unknown flow": (lambda c: ["track", c.shot, "--flow", "nope"], EXIT_USAGE, ("nope", "dis", "klt")),
    "unknown flag": (lambda c: ["track", c.shot, "--speed", "11"], EXIT_USAGE, ("--speed",)),
    "unknown setting": (lambda c: ["track", c.shot, "--set", "speed=11"], EXIT_USAGE,
                        ("unknown setting 'speed'", "--list-settings")),
    "setting not a number": (lambda c: ["track", c.shot, "--set", "smoothness=soft"], EXIT_USAGE,
                             ("smoothness", "'soft'", "a number")),
    "setting out of its choices": (lambda c: ["track", c.shot, "--set", "eq5_solver=newton"], EXIT_USAGE,
                                   ("eq5 solver 'newton'", "gauss-newton, bfgs")),
    "setting without a value": (lambda c: ["track", c.shot, "--set", "lambda"], EXIT_USAGE,
                                ("'lambda' is not NAME=VALUE",)),
}


@pytest.fixture(scope="module")
def bad_scripts(request: pytest.FixtureRequest, tracked: Tracked, tmp_path_factory: pytest.TempPathFactory):
    """Each selected bad case's copy, argv and snapshot, and its script run started in
    the background: the script's start-up (about a second of imports) is most of each
    case's time, so two run at once while the in-process runs go on."""
    wanted = [item.callspec.params["case"] for item in request.session.items
              if getattr(item, "originalname", "") == "test_bad_input" and hasattr(item, "callspec")]
    cases = {}
    for name in dict.fromkeys(wanted):
        root = tmp_path_factory.mktemp("bad")
        shutil.copytree(os.path.dirname(tracked.shot.shot), root / "shot")
        c = ShotCopy(str(root))
        argv = BAD[name][0](c)
        cases[name] = (c, argv, c.snapshot())
    with ThreadPoolExecutor(max_workers=2) as pool:
        yield {name: (c, argv, before, pool.submit(run_script, *argv))
               for name, (c, argv, before) in cases.items()}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input(cli: Cli, bad_scripts, case: str) -> None:
    _, code, fragments = BAD[case]
    copy, argv, before, script = bad_scripts[case]
    runs = [script.result(), cli.inproc(*argv)]
    assert_same(runs, code)
    assert_one_line_error(runs, *fragments)
    after = copy.snapshot()
    assert not [n for n in after if re.search(r"(^|/)\.[^/]*\.tmp-", n)], sorted(after)
    assert sorted(after) == sorted(before), "a failed run left or removed files"
    changed = [n for n in after if after[n] != before[n]]
    assert not changed, f"a failed run changed {changed}"  # the previous output included


def test_verbose_user_error_adds_a_traceback_before_the_same_line(cli: Cli, copy: ShotCopy) -> None:
    os.remove(copy.plate(1002))
    quiet = cli.inproc("track", copy.shot)
    runs = cli.both("track", copy.shot, "-v")
    assert_same(runs, EXIT_MEDIA)
    for r in runs:
        assert TRACEBACK in r.err and "MediaError" in r.err, r.err
        assert r.message == quiet.message


# ------------------------------------------------------------------ internal errors
class BrokenFlow(FlowBackend):
    """A flow plug-in with a bug: what the CLI does with an error that is not the user's."""

    name = "broken"

    def compute(self, reference, moving, initial=None):  # noqa: ARG002
        raise ZeroDivisionError("the studio flow divided by zero")


@pytest.fixture
def broken_flow(monkeypatch: pytest.MonkeyPatch):
    """``broken`` from the plug-in environment variable, for this process and the script."""
    env = {ENV_VAR: "broken=test_cli:BrokenFlow",
           "PYTHONPATH": os.pathsep.join(filter(None, [os.path.dirname(__file__),
                                                       os.environ.get("PYTHONPATH")]))}
    monkeypatch.setenv(ENV_VAR, env[ENV_VAR])
    refresh()
    yield env
    monkeypatch.delenv(ENV_VAR)
    refresh()


@pytest.mark.parametrize("verbose", [False, True], ids=["quiet", "verbose"])
def test_internal_error(cli: Cli, copy: ShotCopy, broken_flow: dict[str, str], verbose: bool) -> None:
    before = copy.snapshot()
    argv = ["track", copy.shot, "--flow", "broken", "--set", "prediction=flow"] + (["-v"] if verbose else [])
    runs = cli.both(*argv, env=broken_flow)
    assert_same(runs, EXIT_INTERNAL)
    for r in runs:
        assert r.message == ("usdskin: internal error: ZeroDivisionError: the studio flow divided by zero "
                             "(run with -v for a traceback)"), r.err
        assert (TRACEBACK in r.err) == verbose, r.err
        if verbose:
            assert "in compute" in r.err  # the traceback reaches the plug-in's frame
    assert copy.snapshot() == before
