"""SkinTrackingAPI: the committed schema files, what the package ships, and registration.

Most tests run against the *installed* package (``importlib.resources``), the way a
pipeline gets it; the generation test runs the checkout's ``schemas/generate.py`` on the
checkout's ``schema.usda``. Registration is checked in fresh interpreters because
OpenUSD builds its schema registry once per process.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from pxr import Sdf, Usd, UsdGeom

import usdskin
from usdskin.errors import UsageError
from usdskin.usd.schema import (
    SCHEMA_NAME,
    SHELLS,
    ensure_schema_registered,
    plugin_dir,
    plugin_path_setting,
    schema_properties,
)

REPO = Path(__file__).resolve().parents[1]
SCHEMAS = REPO / "schemas"
GENERATED = ("generatedSchema.usda", "plugInfo.json")

#: The contract of schemas/schema.usda (SHOT_FORMAT.md plus the project's additions).
FALLBACKS = {
    "skinTracking:flow": "dis",
    "skinTracking:lambda": pytest.approx(0.1, abs=1e-7),  # a float32 fallback
    "skinTracking:driftCorrection": True,
    "skinTracking:bodyMap": "raycast",
    "skinTracking:correctionIterations": 2,
    "skinTracking:prediction": "body",
    "skinTracking:correction": "mesh",
    "skinTracking:smoothness": 15.0,
    "skinTracking:significance": 1.0,
    "skinTracking:gridSpacing": 10.0,
    "skinTracking:refineEdge": 4.0,
    "skinTracking:flowScale": 0.0,
    "skinTracking:eq5Solver": "gauss-newton",
    "skinTracking:referenceAlignment": "register",
    "skinTracking:textureSource": "attribute",
    "skinTracking:frameRange": None,
    "skinTracking:plates": None,
    "skinTracking:platesColorSpace": None,
    "skinTracking:textureColorSpace": None,
    "skinTracking:texture": None,
    "skinTracking:undistortMap": None,
    "skinTracking:lensDistortion": None,
    "skinTracking:version": None,
    "skinTracking:confidence": None,
    "skinTracking:landmarks:vertexIndices": None,
    "skinTracking:landmarks:model": None,
    "skinTracking:landmarks:radius": 12.0,
}
#: Time-sampled record properties (every other attribute is uniform).
VARYING = ("skinTracking:confidence",)
RELATIONSHIPS = ("skinTracking:body", "skinTracking:camera", "skinTracking:occluders", "skinTracking:source")
ALLOWED_TOKENS = {
    "skinTracking:flow": ["dis", "deepflow", "tvl1", "farneback", "rlof", "klt"],
    "skinTracking:bodyMap": ["raycast", "linear", "natural"],
    "skinTracking:textureSource": ["attribute", "material", "baked"],
    "skinTracking:prediction": ["body", "flow"],
    "skinTracking:correction": ["mesh", "flow"],
    "skinTracking:eq5Solver": ["gauss-newton", "bfgs"],
    "skinTracking:referenceAlignment": ["register", "strict"],
    "skinTracking:lensDistortion": ["opencvPinhole", "opencvFisheye", "stmap"],
}


def _load_generate():
    spec = importlib.util.spec_from_file_location("_usdskin_generate", SCHEMAS / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _python(code: str, tmp_path: Path, **env_vars: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter, importing the same usdskin as this process."""
    env = {k: v for k, v in os.environ.items() if k not in ("PXR_PLUGINPATH_NAME", "PYTHONPATH")}
    env["PYTHONPATH"] = str(Path(usdskin.__file__).resolve().parents[1])
    env.update(env_vars)
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


# --- the committed files ----------------------------------------------------------------


def test_regenerating_reproduces_the_committed_files(tmp_path):
    pytest.importorskip("jinja2")
    generate = _load_generate()
    written = generate.generate(tmp_path, SCHEMAS / "schema.usda")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(GENERATED)
    assert [p.name for p in written] == list(GENERATED)
    assert generate.differences(tmp_path, SCHEMAS) == []
    text = (tmp_path / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in text and str(REPO) not in text  # no placeholders, no machine paths


def test_a_changed_fallback_is_a_difference(tmp_path):
    pytest.importorskip("jinja2")
    generate = _load_generate()
    source = (SCHEMAS / "schema.usda").read_text()
    assert "float skinTracking:lambda = 0.1 (" in source
    changed = tmp_path / "schema.usda"
    changed.write_text(source.replace("lambda = 0.1 (", "lambda = 0.2 ("))
    generate.generate(tmp_path / "out", changed)
    diffs = generate.differences(tmp_path / "out", SCHEMAS)
    assert len(diffs) == 1 and "skinTracking:lambda" in diffs[0]


def test_plug_info_is_a_relative_resource_plugin():
    info = _load_generate().read_plug_info(SCHEMAS / "plugInfo.json")
    (plugin,) = info["Plugins"]
    assert plugin["Type"] == "resource" and plugin["Root"] == "." and plugin["ResourcePath"] == "."
    assert "LibraryPath" not in plugin
    (entry,) = plugin["Info"]["Types"].values()
    assert entry["schemaIdentifier"] == SCHEMA_NAME and entry["schemaKind"] == "singleApplyAPI"
    assert entry["apiSchemaCanOnlyApplyTo"] == ["Mesh"]


# --- what the package ships -------------------------------------------------------------


def test_installed_package_carries_the_schema_files():
    if importlib.util.find_spec("usdskin.schemas") is None:
        pytest.fail(
            f"usdskin was imported from {Path(usdskin.__file__).parent}, a source tree "
            "without usdskin.schemas: install the package (pip install .) and run pytest "
            "so that the repository root is not on sys.path"
        )
    folder = importlib.resources.files("usdskin.schemas")
    for name in GENERATED:
        assert folder.joinpath(name).is_file(), name
    assert plugin_dir() == Path(str(folder))
    if (SCHEMAS / "generate.py").is_file():  # the checkout is there: the install is not stale
        assert _load_generate().differences(plugin_dir(), SCHEMAS) == []


@pytest.mark.slow
def test_wheel_contains_the_schema_files(tmp_path):
    # Build from a clean copy, so a stale build/ in the checkout cannot leak into the wheel.
    src = tmp_path / "src"
    src.mkdir()
    for path in REPO.iterdir():
        if path.is_file():
            shutil.copy2(path, src / path.name)
    for folder in ("usdskin", "schemas"):
        shutil.copytree(REPO / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INDEX="1")
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
    proc = subprocess.run(
        [*cmd, "-w", str(tmp_path / "dist"), str(src)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = (tmp_path / "dist").glob("usdskin-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        for name in GENERATED:
            assert f"usdskin/schemas/{name}" in names
        shipped = archive.read("usdskin/schemas/generatedSchema.usda").decode()
    assert shipped == (SCHEMAS / "generatedSchema.usda").read_text()


# --- registration, each in a fresh interpreter ------------------------------------------

_KNOWN = """
    from pxr import Usd
    assert Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("SkinTrackingAPI") is not None
    from usdskin.usd.schema import ensure_schema_registered
    ensure_schema_registered()
    print("known")
"""


def test_import_usdskin_then_pxr_knows_the_schema(tmp_path):
    code = "import sys, usdskin\nassert 'pxr' not in sys.modules\n" + textwrap.dedent(_KNOWN)
    assert _python(code, tmp_path).stdout.split() == ["known"]


def test_import_pxr_then_usdskin_knows_the_schema(tmp_path):
    code = "from pxr import Usd, UsdGeom\nimport usdskin\n" + textwrap.dedent(_KNOWN)
    assert _python(code, tmp_path).stdout.split() == ["known"]


_REGISTRY_USED_FIRST = """
    from pxr import Usd
    Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("GeomModelAPI")
    import usdskin
    from usdskin.errors import UsageError
    from usdskin.usd.schema import ensure_schema_registered
    try:
        ensure_schema_registered()
    except UsageError as error:
        print("UsageError:", error)
    else:
        print("known")
"""


def test_registry_used_before_import_gives_a_clear_error(tmp_path):
    out = _python(_REGISTRY_USED_FIRST, tmp_path).stdout
    assert out.startswith("UsageError:") and out.count("\n") == 1, out
    assert "PXR_PLUGINPATH_NAME=" in out and str(plugin_dir()) in out


def test_registry_used_before_import_works_with_the_plugin_path_set(tmp_path):
    proc = _python(_REGISTRY_USED_FIRST, tmp_path, PXR_PLUGINPATH_NAME=plugin_path_setting("plain"))
    assert proc.stdout.split() == ["known"]


# --- the schema itself ------------------------------------------------------------------


@pytest.fixture
def stage() -> Usd.Stage:
    ensure_schema_registered()
    return Usd.Stage.CreateInMemory()


def test_applied_api_has_every_property_with_its_fallback(stage):
    prim = UsdGeom.Mesh.Define(stage, "/skin").GetPrim()
    assert prim.CanApplyAPI(SCHEMA_NAME)
    assert prim.ApplyAPI(SCHEMA_NAME)
    assert SCHEMA_NAME in prim.GetAppliedSchemas()
    assert set(prim.GetPropertyNames()) >= set(FALLBACKS) | set(RELATIONSHIPS)
    names = {n for n in prim.GetPropertyNames() if n.startswith("skinTracking:")}
    assert names == set(FALLBACKS) | set(RELATIONSHIPS)
    for name, fallback in FALLBACKS.items():
        attr = prim.GetAttribute(name)
        assert attr.IsValid() and not attr.HasAuthoredValue(), name
        assert attr.Get() == fallback, name
        want = Sdf.VariabilityVarying if name in VARYING else Sdf.VariabilityUniform
        assert attr.GetVariability() == want, name
        assert list(attr.GetMetadata("allowedTokens") or []) == ALLOWED_TOKENS.get(name, []), name
    for name in RELATIONSHIPS:
        rel = prim.GetRelationship(name)
        assert rel.IsValid() and rel.GetTargets() == [], name
    assert not stage.GetRootLayer().GetPrimAtPath("/skin").properties  # nothing was authored


def test_every_property_and_the_class_have_a_doc(stage):
    prim = UsdGeom.Mesh.Define(stage, "/skin").GetPrim()
    prim.ApplyAPI(SCHEMA_NAME)
    assert (
        len(Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(SCHEMA_NAME).GetDocumentation()) > 40
    )
    # The registry carries usdGenSchema's brief doc (the first sentence of the doc in
    # schema.usda); a short one means that sentence broke early, as at "Eq. 5".
    composed = prim.GetPrimDefinition()  # Mesh with SkinTrackingAPI, as a DCC sees it
    for name in (*FALLBACKS, *RELATIONSHIPS):
        assert len(composed.GetPropertyDefinition(name).GetDocumentation()) > 40, name
    docs = {name: p.doc for name, p in schema_properties().items()}
    assert ">= 0" in docs["skinTracking:lambda"] and "pixels" in docs["skinTracking:lambda"]
    assert ">= 1" in docs["skinTracking:correctionIterations"]
    assert "usdskin.flow_backends" in docs["skinTracking:flow"]
    assert "[0, 1]" in docs["skinTracking:confidence"]


def test_schema_can_only_apply_to_meshes(stage):
    xform = UsdGeom.Xform.Define(stage, "/rig").GetPrim()
    assert not xform.CanApplyAPI(SCHEMA_NAME)


def test_schema_properties_match_the_prim_definition(stage):
    props = schema_properties()
    assert set(props) == set(FALLBACKS) | set(RELATIONSHIPS)
    for name, fallback in FALLBACKS.items():
        assert props[name].fallback == fallback, name
        assert list(props[name].allowed_tokens) == ALLOWED_TOKENS.get(name, []), name
    assert {n for n, p in props.items() if p.type_name == "rel"} == set(RELATIONSHIPS)
    assert props["skinTracking:frameRange"].type_name == "int2"


# --- the plugin path, without pxr -------------------------------------------------------


def test_plugin_path_setting_does_not_import_pxr(tmp_path):
    code = """
        import os, sys
        from usdskin.usd.schema import SHELLS, plugin_path_setting, register_schema_plugin
        for shell in SHELLS:
            plugin_path_setting(shell)
        before = os.environ["PXR_PLUGINPATH_NAME"]
        register_schema_plugin()
        assert os.environ["PXR_PLUGINPATH_NAME"] == before, "registered twice"
        assert "pxr" not in sys.modules, "pxr was imported"
        print(before)
    """
    out = _python(code, tmp_path, PXR_PLUGINPATH_NAME="/studio/plugins").stdout.strip()
    assert out == os.pathsep.join([str(plugin_dir()), "/studio/plugins"])


def _shell_value(shell: str, line: str, existing: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "PXR_PLUGINPATH_NAME"}
    if existing is not None:
        env["PXR_PLUGINPATH_NAME"] = existing
    script = f"{line}; printenv PXR_PLUGINPATH_NAME"
    args = [shell, "-f", "-c", script] if "csh" in shell else [shell, "-c", script]
    proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=10, check=True)
    return proc.stdout.strip()


@pytest.mark.parametrize("shell", ["sh", "csh"])
def test_plugin_path_setting_prepends_in_a_real_shell(shell):
    if shutil.which(shell) is None:
        pytest.skip(f"no {shell} on this machine")
    folder = str(plugin_dir())
    line = plugin_path_setting(shell)
    assert _shell_value(shell, line, "/a:/b") == f"{folder}:/a:/b"
    # csh leaves a trailing separator when the variable was unset; OpenUSD skips it.
    assert _shell_value(shell, line, None).rstrip(":") == folder


def test_plugin_path_setting_forms():
    folder = str(plugin_dir())
    assert plugin_path_setting("plain") == folder
    assert plugin_path_setting("bash") == plugin_path_setting("sh")
    assert plugin_path_setting("sh").startswith("export PXR_PLUGINPATH_NAME=")
    assert plugin_path_setting("csh").count("setenv PXR_PLUGINPATH_NAME") == 2
    assert plugin_path_setting("powershell").startswith("$env:PXR_PLUGINPATH_NAME = ")
    assert all(folder in plugin_path_setting(shell) for shell in SHELLS)
    with pytest.raises(UsageError, match="unknown shell 'fish'"):
        plugin_path_setting("fish")


def test_schema_declares_every_setting_of_the_table():
    """Each setting of the table (:func:`usdskin.config.settings`) is a uniform property of
    the schema of the table's type, its fallback the default (none for a setting without
    one) and its allowed tokens the choices, or a request without attributes would track
    differently from one that authors the fallbacks."""
    from usdskin.config import TrackingConfig, settings
    from usdskin.flow.registry import BUILTINS

    props = schema_properties()
    cfg = TrackingConfig()
    table = list(settings())
    assert len(table) == len({s.prop for _, s in table}) == 17
    for f, s in table:
        prop = props[f"skinTracking:{s.prop}"]
        assert (prop.type_name, prop.variability) == (s.usd_type, "uniform"), s.name
        default = getattr(cfg, f.name)
        assert prop.fallback == (pytest.approx(default) if isinstance(default, float) else default), s.name
        assert list(prop.allowed_tokens) == list(s.choices or (BUILTINS if s.name == "flow" else ())), s.name
