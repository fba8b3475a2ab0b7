"""The shape of the code that STYLE.md asks for, checked rather than hoped for."""

import os
import re
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "usdskin")
#: The packages that speak USD: the only ones whose modules may import ``pxr``.
USD_PACKAGES = ("usd", "synthetic")
#: The numerical core: plain numpy arrays in and out, never ``pxr``, even indirectly.
NUMERICAL_PACKAGES = ("geometry", "media", "registration", "tracking", "flow")


def _modules(package: str) -> list[str]:
    """Every module of ``usdskin.<package>``, dotted, from the folder itself."""
    names = []
    for folder, _, files in os.walk(os.path.join(PACKAGE, package)):
        for f in sorted(files):
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), ROOT)[:-3].split(os.sep)
                names.append(".".join(rel[:-1] if rel[-1] == "__init__" else rel))
    return names


def test_numerical_core_never_imports_pxr():
    modules = [m for p in NUMERICAL_PACKAGES for m in _modules(p)]
    assert len(modules) > 20, modules
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in modules)
        + "assert 'pxr' not in sys.modules, sorted(m for m in sys.modules if m.startswith('pxr'))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONPATH": ROOT})


def test_import_usdskin_is_cheap_and_its_api_lazy():
    """``import usdskin`` imports neither pxr nor the tracker (PEP 562); each public name
    then resolves to its internal module's object, and only what it needs is imported."""
    code = """
import sys
import usdskin
loaded = sorted(m for m in sys.modules if m.startswith(("usdskin", "pxr", "numpy", "cv2")))
expected = ["usdskin", "usdskin._version", "usdskin.errors", "usdskin.usd", "usdskin.usd.schema"]
assert loaded == expected, loaded
from usdskin import config, errors
from usdskin.usd import schema
assert usdskin.TrackingConfig is config.TrackingConfig and usdskin.PRESETS is config.PRESETS
assert usdskin.ShotError is errors.ShotError and usdskin.schema_properties is schema.schema_properties
assert "pxr" not in sys.modules and "usdskin.pipeline" not in sys.modules
import usdskin.pipeline, usdskin.runs.run_record
assert usdskin.track_shot is usdskin.pipeline.track_shot
assert usdskin.TrackSummary is usdskin.runs.run_record.TrackSummary
assert set(usdskin.__all__) <= set(dir(usdskin))
for name in usdskin.__all__:
    getattr(usdskin, name)
try:
    usdskin.SkinTracker
except AttributeError as exc:
    assert "SkinTracker" in str(exc)
else:
    raise AssertionError("internal names are not the API")
"""
    env = {**os.environ, "PYTHONPATH": ROOT}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


def test_only_the_usd_packages_import_pxr():
    """``usdskin.usd`` reads shots and writes layers (the schema, the reader, the writer and
    its value clips, UsdSkel skinning, a farm job's crate copy); ``usdskin.synthetic`` writes
    its own shots. Nothing else in the package imports ``pxr``: the pipeline connects the
    stages through plain objects."""
    offenders = []
    for folder, _, files in os.walk(PACKAGE):
        top = os.path.relpath(folder, PACKAGE).split(os.sep)[0]
        if top in USD_PACKAGES:
            continue
        for f in files:
            if f.endswith(".py"):
                with open(os.path.join(folder, f), encoding="utf-8") as fh:
                    text = fh.read()
                if re.search(r"^\s*(from pxr\b|import pxr\b)", text, re.MULTILINE):
                    offenders.append(os.path.relpath(os.path.join(folder, f), ROOT))
    assert not offenders


def test_the_package_is_folders_not_a_flat_list():
    """Only the entry points and what every layer shares sit at the top of the package."""
    top = sorted(f for f in os.listdir(PACKAGE) if f.endswith(".py"))
    assert top == ["__init__.py", "_version.py", "cli.py", "config.py", "errors.py", "pipeline.py"], top


@pytest.mark.skipif(shutil.which("ruff") is None and not os.path.exists(
    os.path.join(os.path.dirname(sys.executable), "ruff")), reason="ruff not installed")
def test_ruff_is_clean():
    ruff = shutil.which("ruff", path=os.path.dirname(sys.executable)) or shutil.which("ruff")
    res = subprocess.run([ruff, "check", "--output-format", "concise", ROOT], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-3000:]
