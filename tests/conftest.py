"""Shared fixtures: one tiny generated shot per session, its tracked output, and a runner
that calls the command line both in-process and through the installed ``usdskin`` script.

The shot is real (ray-cast EXR plates, a USD layer, a PNG atlas) and small: 128 x 96
pixels, 5 frames, one ray per pixel, so that generating and tracking it take well under
a second each.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass

import pytest

from usdskin.cli import main
from usdskin.pipeline import TrackSummary, track_shot
from usdskin.synthetic import ShotFiles, make_shot

#: The session's shot: 4:3 plates (so an aspect error is visible), a coarse body.
SHOT_PARAMS = dict(scene="finger", width=128, height=96, frames=5, seed=1, supersample=1,
                   body_resolution=(24, 32))
FIRST_FRAME, LAST_FRAME = 1001, 1005
REFERENCE = "/World/Finger/Skin"
TRACKED = "/World/Finger/Skin_tracked"
BODY = "/World/Finger/Body"
CAMERA = "/World/Camera"


@pytest.fixture(scope="session")
def shot(tmp_path_factory: pytest.TempPathFactory) -> ShotFiles:
    """The generated shot; its folder must stay as generated (copy it to change it)."""
    return make_shot(tmp_path_factory.mktemp("generated"), **SHOT_PARAMS)


@dataclass(frozen=True)
class Tracked:
    """A tracked result of the session shot."""

    shot: ShotFiles
    output: str
    summary: TrackSummary


@pytest.fixture(scope="session")
def tracked(shot: ShotFiles) -> Tracked:
    """The shot tracked with its own settings to the default output (``shot.skin.usda``
    beside the shot, which is then also the "previous output" in every copy of the shot)."""
    summary = track_shot(shot.shot)
    return Tracked(shot, summary.output, summary)


# ---------------------------------------------------------------- the command line
def script_path() -> str:
    """The installed console script beside this interpreter (the venv's ``bin``)."""
    found = shutil.which("usdskin", path=os.path.dirname(sys.executable))
    assert found, f"usdskin console script not installed beside {sys.executable}"
    return found


def run_script(*argv: object, env: dict[str, str] | None = None) -> CliRun:
    """``usdskin ARGV`` through the installed console script (thread-safe)."""
    proc = subprocess.run([script_path(), *map(str, argv)], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=300, check=False)
    return CliRun("script", proc.returncode, proc.stdout, proc.stderr)


@dataclass(frozen=True)
class CliRun:
    """One run of the command line: how it was run, exit code, stdout, stderr."""

    how: str
    code: int
    out: str
    err: str

    @property
    def err_lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.strip()]

    @property
    def message(self) -> str:
        """The last stderr line (errors are reported last, after any progress lines)."""
        lines = self.err_lines
        return lines[-1] if lines else ""


class Cli:
    """Runs ``usdskin ARGS`` in-process (``main``, output captured by capsys) and as the
    installed script (``subprocess``); both see the same arguments and environment."""

    def __init__(self, capsys: pytest.CaptureFixture[str]) -> None:
        self.capsys = capsys
        self.script = script_path()

    def inproc(self, *argv: object) -> CliRun:
        root = logging.getLogger()
        handlers, level = root.handlers[:], root.level
        self.capsys.readouterr()
        try:
            code = main([str(a) for a in argv])
        finally:  # main() points the root logger at this test's captured stderr: undo that
            for h in root.handlers[:]:
                root.removeHandler(h)
            for h in handlers:
                root.addHandler(h)
            root.setLevel(level)
        out, err = self.capsys.readouterr()
        return CliRun("in-process", code, out, err)

    def run_script(self, *argv: object, env: dict[str, str] | None = None) -> CliRun:
        return run_script(*argv, env=env)

    def both(self, *argv: object, env: dict[str, str] | None = None) -> list[CliRun]:
        """In-process first, then the script; ``env`` is added to the script's environment
        (set it in this process yourself, e.g. with monkeypatch, for the in-process run)."""
        return [self.inproc(*argv), self.run_script(*argv, env=env)]


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Cli:
    return Cli(capsys)
