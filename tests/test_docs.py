"""The project's prose says what is and why, once: no history, no path of one machine.

Every tracked text file of the docs, the package, the tests, the benchmarks, the schemas and
the studio examples is read as git tracks it. A line may not tell in which round of work
something was done or measured (that is what ``git log`` is for), and may not name a folder
of one machine (a user's clone has neither). Figures in the docs come with the command that
produced them; placeholders such as ``OUT/`` or ``BENCH/`` stand for the user's folders.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: What is checked: every file git tracks under these folders, and these top-level files.
CHECKED = ("docs", "usdskin", "tests", "benchmarks", "schemas", "studio_examples", "README.md")


#: Words that date a line to a round of work.
HISTORY = re.compile(
    r"\bsessions? \d+"  # pattern-line
    r"|\b(?:before|after|until|since|in) (?:the )?(?:last |previous |this )?session\b"  # pattern-line
    r"|\buntil now\b|\bwe tried\b|\bformer defaults?\b|\bused to be\b",  # pattern-line
    re.IGNORECASE,
)
#: Folders of one machine.
MACHINE_PATH = re.compile(r"/work/|/tmp/farm|/home/|/Users/")  # pattern-line

#: Extensions read as text; anything else git tracks here (images, EXR plates) is not prose.
TEXT_SUFFIXES = frozenset({".md", ".py", ".usda", ".txt", ".toml", ".json", ".cfg", ".ini",
                           ".yaml", ".yml", ".sh", ".rst", ".csv", ".jinja", ".tmpl"})


def _tracked_text_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-z", "--", *CHECKED], cwd=ROOT,
                         capture_output=True, check=True).stdout.decode()
    files = [f for f in out.split("\0") if f]
    return sorted(f for f in files
                  if Path(f).suffix in TEXT_SUFFIXES or "." not in Path(f).name)


def _hits(pattern: re.Pattern[str], files: list[str]) -> list[str]:
    found = []
    for name in files:
        path = ROOT / name
        if not path.is_file():  # deleted in the work tree, not yet in the index
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if "# pattern-line" in line:  # this test's own patterns
                continue
            if pattern.search(line):
                found.append(f"{name}:{n}: {line.strip()[:120]}")
    return found


@pytest.fixture(scope="module")
def files() -> list[str]:
    try:
        found = _tracked_text_files()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the tracked files cannot be listed")
    assert "README.md" in found and "docs/speed.md" in found and "usdskin/tracking/tracker.py" in found
    return found


def test_no_line_tells_in_which_round_of_work_something_happened(files):
    hits = _hits(HISTORY, files)
    assert not hits, ("history belongs in commit messages, not in the project's text:\n"
                      + "\n".join(hits))


def test_no_line_names_a_folder_of_one_machine(files):
    hits = _hits(MACHINE_PATH, files)
    assert not hits, ("a path of one machine; use a placeholder (OUT/, BENCH/) or a path "
                      "relative to the repository:\n" + "\n".join(hits))


@pytest.mark.parametrize("line", [
    "Session 8, the final code of the session.",  # pattern-line
    "5 px (8 px until session 6): 4 px is a little better",  # pattern-line
    "measured before session 6's fix of a reference cycle",  # pattern-line
    "the memory check (`python benchmarks/farm.py memory --shot /tmp/farm/mem1000`)",  # pattern-line
    "a checkout under /work/main",  # pattern-line
])
def test_the_patterns_catch_what_they_are_for(line):
    assert HISTORY.search(line) or MACHINE_PATH.search(line)


@pytest.mark.parametrize("line", [
    "its Track tasks run by two `openjd run` sessions at once",
    "one tiny generated shot per session, its tracked output",
    "the job environment, once a session",
    "OUT/long200/shot.usda",
])
def test_the_patterns_leave_ordinary_words_alone(line):
    assert not HISTORY.search(line) and not MACHINE_PATH.search(line)
