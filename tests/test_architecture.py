"""The shape of the code that STYLE.md asks for, checked rather than hoped for."""

import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NUMERICAL_CORE = [
    "usdskin.camera", "usdskin.mesh", "usdskin.raster", "usdskin.reconstruct", "usdskin.body_surface",
    "usdskin.body_view", "usdskin.banded", "usdskin.control_grid",
    "usdskin.body_map", "usdskin.drift_correction", "usdskin.mesh_registration", "usdskin.tracker",
    "usdskin.flow", "usdskin.plates", "usdskin.texture", "usdskin.image_io", "usdskin.config",
    "usdskin.frame_quality", "usdskin.checkpoint", "usdskin.timing", "usdskin.colour",
    "usdskin.reference_alignment", "usdskin.lens",
]


def test_numerical_core_never_imports_pxr():
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in NUMERICAL_CORE)
        + "assert 'pxr' not in sys.modules, sorted(m for m in sys.modules if m.startswith('pxr'))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_import_usdskin_is_cheap_and_its_api_lazy():
    """``import usdskin`` imports neither pxr nor the tracker (PEP 562); each public name
    then resolves to its internal module's object, and only what it needs is imported."""
    code = """
import sys
import usdskin
loaded = sorted(m for m in sys.modules if m.startswith(("usdskin", "pxr", "numpy", "cv2")))
assert loaded == ["usdskin", "usdskin._version", "usdskin.errors", "usdskin.schema"], loaded
from usdskin import config, errors, schema
assert usdskin.TrackingConfig is config.TrackingConfig and usdskin.PRESETS is config.PRESETS
assert usdskin.ShotError is errors.ShotError and usdskin.schema_properties is schema.schema_properties
assert "pxr" not in sys.modules and "usdskin.pipeline" not in sys.modules
import usdskin.pipeline, usdskin.run_record
assert usdskin.track_shot is usdskin.pipeline.track_shot
assert usdskin.TrackSummary is usdskin.run_record.TrackSummary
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


def test_only_the_reader_and_writer_author_or_read_usd():
    """One module reads USD, one writes it; the pipeline connects them (and the generator
    of synthetic shots writes its own shots). The writer's time samples may go to value
    clips, written by clips.py: the write path's second half, allowed deliberately; and a
    body bound to a skeleton is skinned by skinned_body.py with UsdSkel's own queries: the
    read path's second half, allowed deliberately too; a farm job's crate copy of a shot is
    one flattened layer that shot_copy.py writes and the reader reads, both sides allowed."""
    allowed = {"shot_reader.py", "layer_writer.py", "clips.py", "schema.py", "shot_writer.py",
               "skinned_body.py", "shot_copy.py"}
    offenders = []
    for folder, _, files in os.walk(os.path.join(ROOT, "usdskin")):
        for f in files:
            if f.endswith(".py") and f not in allowed:
                with open(os.path.join(folder, f), encoding="utf-8") as fh:
                    text = fh.read()
                if "from pxr import" in text or "import pxr" in text:
                    offenders.append(f)
    assert not offenders


@pytest.mark.skipif(shutil.which("ruff") is None and not os.path.exists(
    os.path.join(os.path.dirname(sys.executable), "ruff")), reason="ruff not installed")
def test_ruff_is_clean():
    ruff = shutil.which("ruff", path=os.path.dirname(sys.executable)) or shutil.which("ruff")
    res = subprocess.run([ruff, "check", "--output-format", "concise", ROOT], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-3000:]
