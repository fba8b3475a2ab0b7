"""SIGINT and SIGTERM sent to a real ``usdskin track`` process in the middle of a run.

Either ends the run with exit code 130 and one line saying nothing was written; the
previous output stays byte for byte as it was and no partial or temporary file is left.
A checkpoint the run had written is kept, holding only complete files, and the last
line before the message says how to resume from it. (SIGKILL, which nothing can catch,
is ``tests/test_resume.py``'s.)
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from conftest import REFERENCE, script_path

from usdskin.errors import EXIT_INTERRUPTED
from usdskin.pipeline import track_shot
from usdskin.runs.checkpoint import MANIFEST, checkpoint_folder
from usdskin.synthetic import make_shot

#: Long enough that a run is still going when the signal arrives, on a loaded machine too
#: (at 128×96 the tracker did 40 frames a second, and a loaded CI run finished first).
FRAMES = 60
SHOT = dict(scene="finger", width=384, height=288, frames=FRAMES, seed=1, supersample=1,
            body_resolution=(24, 32))


@pytest.fixture(scope="module")
def shot(tmp_path_factory: pytest.TempPathFactory):
    """A 60-frame shot with a previous output (three frames tracked) beside it."""
    files = make_shot(tmp_path_factory.mktemp("signals"), **SHOT)
    track_shot(files.shot, overrides=dict(frame_range=(1001, 1003)))
    return files


def snapshot(folder: str) -> dict[str, bytes]:
    files = {}
    for root, _, names in os.walk(folder):
        for n in names:
            p = os.path.join(root, n)
            files[os.path.relpath(p, folder)] = Path(p).read_bytes()
    return files


class Run:
    """``usdskin track`` in a subprocess, its stderr collected line by line."""

    def __init__(self, *argv: str) -> None:
        # SIGINT at its default in the child: a disposition of SIG_IGN is inherited across exec
        # (a shell's background job, or something earlier in this process), and Python then
        # leaves Ctrl-C ignored, which is the parent's choice and not what this test is about
        self.proc = subprocess.Popen([script_path(), "track", *argv], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True,
                                     preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, ready, what: str, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                code, lines, _ = self.finish()
                pytest.fail(f"no {what} before the run ended (exit {code}) or {timeout} s: {lines}")
            time.sleep(0.005)

    def finish(self) -> tuple[int, list[str], str]:
        try:
            code = self.proc.wait(timeout=60)
            self._reader.join(timeout=10)
            return code, self.lines, self.proc.stdout.read()
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self.proc.stdout.close()
            self.proc.stderr.close()


@pytest.fixture
def copy(shot, tmp_path) -> str:
    shutil.copytree(os.path.dirname(shot.shot), tmp_path / "shot")
    out = tmp_path / "shot" / "shot.skin.usda"
    assert out.is_file()  # the previous output
    return str(tmp_path / "shot" / "shot.usda")


def test_sigint_mid_run_leaves_the_previous_output(copy: str) -> None:
    folder = os.path.dirname(copy)
    before = snapshot(folder)
    run = Run(copy, "--set", "checkpoint_every=0")
    run.wait_for(lambda: any(line.startswith(f"{REFERENCE} 1/{FRAMES} frames") for line in run.lines),
                 "the first frame")
    run.proc.send_signal(signal.SIGINT)
    code, lines, out = run.finish()
    assert code == EXIT_INTERRUPTED, lines
    assert lines[-1] == "usdskin: interrupted; no output was written", lines
    assert "Traceback" not in "\n".join(lines) and out == ""
    assert snapshot(folder) == before  # the previous output untouched, nothing new


def test_sigterm_mid_run_keeps_a_complete_checkpoint(copy: str) -> None:
    folder = os.path.dirname(copy)
    before = snapshot(folder)
    out = os.path.join(folder, "shot.skin.usda")
    manifest = Path(checkpoint_folder(out), MANIFEST)
    run = Run(copy, "--set", "checkpoint_every=2")
    run.wait_for(manifest.is_file, "a checkpoint")
    run.proc.send_signal(signal.SIGTERM)
    code, lines, stdout = run.finish()
    assert code == EXIT_INTERRUPTED, lines
    assert lines[-1] == "usdskin: interrupted; no output was written", lines
    assert "rerun with --resume to continue from it" in lines[-2], lines
    assert stdout == "" and "Traceback" not in "\n".join(lines)
    after = snapshot(folder)
    ckpt = os.path.relpath(checkpoint_folder(out), folder)
    # everything but the checkpoint is as it was: the previous output too
    assert {k: v for k, v in after.items() if not k.startswith(ckpt + os.sep)} == before
    names = sorted(os.listdir(checkpoint_folder(out)))
    assert not [n for n in names if n.endswith(".tmp")], names
    m = json.loads(manifest.read_text())
    listed = {MANIFEST, m["requests"][0]["state"]["file"], *(c["file"] for c in m["requests"][0]["chunks"])}
    assert set(names) == listed  # nothing but what the manifest names
    for name in names:
        if name.endswith(".npz"):
            with np.load(os.path.join(checkpoint_folder(out), name), allow_pickle=False) as z:
                assert z.files


def test_an_interrupt_inside_numbas_loader_waits_until_it_has_returned() -> None:
    """SIGINT landing in numba's cache loader (llvmlite's ctypes callbacks swallow exceptions,
    and LLVM then crashed the run with a segmentation fault) is sent again once it returns."""
    from usdskin import cli

    loader = os.path.join(os.sep, "site-packages", "numba", "core", "caching.py")
    namespace: dict = {}
    exec(compile("def load(handler, frame_of):\n    handler(2, frame_of())\n    return 'loaded'\n",
                 loader, "exec"), namespace)
    previous = signal.signal(signal.SIGINT, cli.interrupt)
    try:
        with pytest.raises(KeyboardInterrupt):
            cli.interrupt(signal.SIGINT, sys._getframe())  # anywhere else: at once
        assert not cli.in_native_loader(sys._getframe())
        assert namespace["load"](cli.interrupt, sys._getframe) == "loaded"  # not raised in there
        start = time.monotonic()
        with pytest.raises(KeyboardInterrupt):  # but delivered again, out here
            while time.monotonic() - start < 5.0:
                time.sleep(0.001)
        assert time.monotonic() - start < 2.0
    finally:
        signal.signal(signal.SIGINT, previous)


# ------------------------------------------------------------------ signals during start-up
#: Runs the console script's entry with a profile hook that counts Python calls and, at call
#: N, sends the process a real SIGTERM or SIGINT (os.kill): start-up moments sampled
#: uniformly over its 10^5-10^6 calls, inside every import and loader, which wall-clock
#: delays hit too rarely to test (USD's module loader and trimesh's guarded imports
#: swallowed the interrupt, and the run wrote its output with exit 0).
DRIVER = """
import os, signal, sys
n, signum = int(sys.argv[1]), int(sys.argv[2])
calls, startup = [0], [0]
def count(frame, event, arg):
    if event != "call":
        return
    calls[0] += 1
    if not startup[0] and frame.f_code.co_name == "_track_frames":
        startup[0] = calls[0]
    if calls[0] == n:
        os.kill(os.getpid(), signum)
sys.argv = ["usdskin", *sys.argv[3:]]
import atexit
atexit.register(lambda: print(f"calls {calls[0]} startup {startup[0]}", file=sys.stderr))
sys.setprofile(count)
from usdskin.cli import main_entry
main_entry()
"""


def _storm_run(driver: str, n: int, signum: int, argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, driver, str(n), str(signum), *argv], capture_output=True,
                          text=True, timeout=600, check=False,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.mark.slow
def test_an_interrupt_at_any_moment_of_start_up_stops_the_run(copy: str, tmp_path) -> None:
    """A signal at a random Python call of start-up (from the first of usdskin's to the first
    frame), eight times: exit 130, one line, nothing written, every time."""
    import random

    folder, shot_file = os.path.dirname(copy), copy
    driver = str(tmp_path / "driver.py")
    Path(driver).write_text(DRIVER)

    def argv(k: int) -> list[str]:  # an output each: the runs go two at a time
        out = os.path.join(folder, f"storm{k}.usda")
        return ["track", shot_file, "-o", out, "-q", "--frames", "1001:1002"]

    probe = _storm_run(driver, 0, signal.SIGTERM, argv(0))  # no signal: how many calls start-up takes
    assert probe.returncode == 0, probe.stderr
    startup = int(probe.stderr.split("startup ")[-1].split()[0])
    assert startup > 10_000, probe.stderr
    os.remove(os.path.join(folder, "storm0.usda"))
    before = snapshot(folder)
    rng = random.Random(19)
    moments = [(rng.randint(1, startup), rng.choice([signal.SIGTERM, signal.SIGINT])) for _ in range(8)]
    with ThreadPoolExecutor(max_workers=2) as pool:
        runs = list(pool.map(lambda k: _storm_run(driver, *moments[k], argv(k)), range(len(moments))))
    failed = []
    for (n, signum), r in zip(moments, runs, strict=True):
        lines = [line for line in r.stderr.splitlines() if line.strip() and not line.startswith("calls ")]
        if (r.returncode != EXIT_INTERRUPTED or lines != ["usdskin: interrupted; no output was written"]
                or r.stdout):
            failed.append((n, signal.Signals(signum).name, r.returncode, lines[-3:], r.stdout[-200:]))
    assert not failed, f"{len(failed)} of {len(moments)} start-up interrupts (of {startup} calls): {failed}"
    assert snapshot(folder) == before, "an interrupted start-up wrote or left files"
