"""Flow backends, their registry and the conformance test, on real OpenCV and real files.

Tolerances were measured on the conformance pairs (256², seeds 0-5) and are about twice
the worst RMSE seen; zero motion is exact for the methods where OpenCV gives exactly 0.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import usdskin
from usdskin import flow
from usdskin.errors import EXIT_USAGE, UsageError
from usdskin.flow import FlowBackend, PointFlow, get_backend, inside, registry, sample_bilinear
from usdskin.flow.base import check_pair, to_uint8
from usdskin.flow.conformance import check_backend, main, synthetic_pair

BUILTINS = ["deepflow", "dis", "farneback", "klt", "rlof", "tvl1"]

#: name -> (RMSE tolerance px, zero-motion tolerance px); measured worst RMSE in comments
TOLERANCES = {
    "dis": (0.08, 0.0),  # translation 0.036, similarity 0.040
    "deepflow": (0.04, 0.0),  # 0.011, 0.021
    "tvl1": (0.10, 0.0),  # 0.055, 0.036
    "farneback": (0.08, 1e-4),  # 0.011, 0.046; zero motion 1.0e-5
    "rlof": (0.07, 1e-4),  # 0.012, 0.036; zero motion 2.5e-6
    "klt": (0.10, 1e-3),  # 0.013, 0.052; zero motion 1.7e-4
}
#: the slow solvers run the conformance pairs at 160² (same tolerances, measured there)
SIZES = {"tvl1": (160, 160), "deepflow": (160, 160), "rlof": (160, 160)}


def _subprocess_env(*extra_paths: Path, **env: str) -> dict[str, str]:
    """Environment for a child Python that imports the same usdskin as this test run."""
    root = Path(usdskin.__file__).resolve().parent.parent
    paths = [str(p) for p in extra_paths] + [str(root)]
    base = {k: v for k, v in os.environ.items() if k != flow.ENV_VAR}
    return {**base, "PYTHONPATH": os.pathsep.join(paths), **env}


def _run_python(code: str, env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *(args or ("-c", textwrap.dedent(code)))],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


# --- conformance of the built-ins -------------------------------------------------------


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_conformance(name: str) -> None:
    tolerance, zero = TOLERANCES[name]
    size = SIZES.get(name, (256, 256))
    report = check_backend(
        get_backend(name), size=size, tolerance_px=tolerance, zero_tolerance_px=zero
    )
    assert report.passed
    assert report.valid_fraction >= 0.99


def test_available_lists_every_builtin() -> None:
    assert set(BUILTINS) <= set(flow.available())
    assert sorted(TOLERANCES) == BUILTINS


@pytest.mark.parametrize("name", BUILTINS)
def test_params_are_plain_and_round_trip(name: str) -> None:
    backend = get_backend(name)
    params = backend.params()
    assert all(isinstance(v, (bool, int, float, str)) for v in params.values())
    assert get_backend(name, **params).params() == params
    assert backend.name == name


# --- the sign convention ----------------------------------------------------------------


def test_synthetic_pair_moves_content_by_the_translation() -> None:
    # an integer translation moves pixels exactly: moving(x + w) == reference(x)
    ref, mov, truth = synthetic_pair((64, 80), translation=(3.0, -2.0), seed=3)
    np.testing.assert_array_equal(mov[0:-2, 3:], ref[2:, :-3])
    np.testing.assert_allclose(truth, np.broadcast_to([3.0, -2.0], truth.shape), atol=1e-12)


def test_synthetic_pair_rotation_moves_content_clockwise() -> None:
    # 90° about the centre maps pixel centres to pixel centres: +u turns towards +v
    ref, mov, truth = synthetic_pair((48, 48), rotation_deg=90.0, seed=2)
    np.testing.assert_allclose(mov, np.rot90(ref, k=-1), atol=1e-5)
    centres = np.stack(np.meshgrid(np.arange(48) + 0.5, np.arange(48) + 0.5), -1)
    moved = centres + truth
    np.testing.assert_allclose(moved[..., 0], 48.0 - centres[..., 1], atol=1e-9)
    np.testing.assert_allclose(moved[..., 1], centres[..., 0], atol=1e-9)


def test_flow_points_from_reference_to_moving() -> None:
    ref, mov, _ = synthetic_pair((128, 128), translation=(1.3, -0.7), seed=1)
    field = get_backend("dis").compute(ref, mov)
    assert field.shape == (128, 128, 2) and field.dtype == np.float32
    np.testing.assert_allclose(field[16:-16, 16:-16].mean(axis=(0, 1)), [1.3, -0.7], atol=0.02)
    # reference(x) ≈ moving(x + w(x)), and not moving(x - w(x))
    grid = np.stack(np.meshgrid(np.arange(128) + 0.5, np.arange(128) + 0.5), -1)[16:-16, 16:-16]
    x = grid.reshape(-1, 2)
    w = field[16:-16, 16:-16].reshape(-1, 2)
    ref_x = ref[16:-16, 16:-16].ravel()
    forward = np.abs(sample_bilinear(mov, x + w) - ref_x).mean()
    backward = np.abs(sample_bilinear(mov, x - w) - ref_x).mean()
    assert forward < 0.1 * backward


class _Reversed(FlowBackend):
    """DIS with the wrong sign, or with du and dv swapped: what conformance must catch."""

    name = "reversed"

    def __init__(self, swap: bool = False) -> None:
        super().__init__()
        self._params = {"swap": swap}
        self._dis = get_backend("dis")

    def compute(self, reference, moving, initial=None):
        field = self._dis.compute(reference, moving)
        return np.ascontiguousarray(field[..., ::-1]) if self._params["swap"] else -field


def test_conformance_names_a_reversed_sign() -> None:
    with pytest.raises(AssertionError, match="sign is reversed"):
        check_backend(_Reversed())


def test_conformance_names_swapped_axes() -> None:
    with pytest.raises(AssertionError, match="du and dv are swapped"):
        check_backend(_Reversed(swap=True))


# --- sampling ---------------------------------------------------------------------------


def test_sample_bilinear_is_exact_on_a_linear_field() -> None:
    h, w = 7, 11
    rows, cols = np.mgrid[0:h, 0:w]
    u, v = cols + 0.5, rows + 0.5  # pixel centres
    field = np.stack([2.0 + 0.25 * u - 1.5 * v, -3.0 * u + 0.125 * v], axis=-1)
    rng = np.random.default_rng(0)
    pts = rng.uniform([0.5, 0.5], [w - 0.5, h - 0.5], (5000, 2))
    expected = np.stack(
        [2.0 + 0.25 * pts[:, 0] - 1.5 * pts[:, 1], -3.0 * pts[:, 0] + 0.125 * pts[:, 1]], 1
    )
    np.testing.assert_allclose(sample_bilinear(field, pts), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        sample_bilinear(field[..., 0], pts), expected[:, 0], rtol=0, atol=1e-12
    )
    assert sample_bilinear(field[..., 0].astype(np.float32), pts).dtype == np.float64


def test_sample_bilinear_pixel_centres_and_clamping() -> None:
    field = np.arange(12, dtype=np.float32).reshape(3, 4)
    centres = np.array([[0.5, 0.5], [3.5, 0.5], [1.5, 2.5], [2.0, 1.5]])
    np.testing.assert_array_equal(sample_bilinear(field, centres), [0.0, 3.0, 9.0, 5.5])
    # beyond the outer pixel centres the border value is kept
    outside = np.array([[0.0, 0.0], [-10.0, 1.5], [4.0, 3.0], [100.0, -5.0], [1.5, 3.0]])
    np.testing.assert_array_equal(sample_bilinear(field, outside), [0.0, 4.0, 11.0, 3.0, 9.0])
    out = sample_bilinear(field, np.array([[np.nan, 1.0], [1.0, np.inf]]))
    assert np.isnan(out).all()
    np.testing.assert_array_equal(
        sample_bilinear(np.full((1, 1, 2), 7.0), [[0.2, 9.0]]), [[7.0, 7.0]]
    )


def test_inside() -> None:
    pts = np.array([[0.0, 0.0], [10.0, 5.0], [10.01, 1.0], [-0.01, 1.0], [5.0, np.nan], [2.0, 2.0]])
    np.testing.assert_array_equal(inside(pts, (5, 10)), [True, True, False, False, False, True])
    np.testing.assert_array_equal(inside(pts, (5, 10), margin=2.0), [False] * 5 + [True])


def test_sampling_rejects_bad_shapes() -> None:
    with pytest.raises(UsageError, match=r"\(N, 2\)"):
        sample_bilinear(np.zeros((4, 4)), np.zeros((3, 3)))
    with pytest.raises(UsageError, match="field"):
        sample_bilinear(np.zeros(4), np.zeros((3, 2)))


# --- backend behaviour ------------------------------------------------------------------


def test_dense_flow_at_marks_points_off_the_image() -> None:
    ref, mov, _ = synthetic_pair((64, 64), translation=(1.0, 0.5))
    pts = np.array([[32.0, 32.0], [-1.0, 10.0], [10.0, 64.5], [np.nan, 3.0]])
    result = get_backend("farneback").flow_at(ref, mov, pts)
    assert isinstance(result, PointFlow)
    np.testing.assert_array_equal(result.valid, [True, False, False, False])
    assert np.isfinite(result.displacement).all()
    np.testing.assert_array_equal(result.displacement[1:], 0.0)


def test_klt_is_sparse_and_reports_lost_points() -> None:
    klt = get_backend("klt")
    assert not klt.dense
    ref, mov, _ = synthetic_pair((96, 96), translation=(1.3, -0.7))
    with pytest.raises(UsageError, match="sparse"):
        klt.compute(ref, mov)
    flat_ref, flat_mov = ref.copy(), mov.copy()
    flat_ref[:, :48] = 0.5  # no texture on the left half: nothing to track there
    flat_mov[:, :48] = 0.5
    pts = np.array([[20.0, 48.0], [72.0, 48.0], [200.0, 5.0]])
    disp, valid = klt.flow_at(flat_ref, flat_mov, pts)
    np.testing.assert_array_equal(valid, [False, True, False])
    np.testing.assert_allclose(disp[1], [1.3, -0.7], atol=0.05)
    np.testing.assert_array_equal(disp[[0, 2]], 0.0)
    assert klt.flow_at(ref, mov, np.zeros((0, 2))).displacement.shape == (0, 2)


def test_warm_start_recovers_a_large_motion() -> None:
    ref, mov, truth = synthetic_pair((128, 128), translation=(40.3, -30.7))
    pts = np.random.default_rng(1).uniform(48, 80, (200, 2))
    for name in ("farneback", "klt"):
        backend = get_backend(name)
        assert backend.uses_initial
        disp, valid = backend.flow_at(ref, mov, pts, truth.astype(np.float32))
        assert valid.mean() > 0.95
        np.testing.assert_allclose(
            disp[valid], np.broadcast_to([40.3, -30.7], disp[valid].shape), atol=0.1
        )


def test_uint8_conversion_rounds_and_clips() -> None:
    values = np.array([-0.1, 0.0, 0.49 / 255, 0.51 / 255, 0.5, 1.0, 1.2], dtype=np.float32)
    np.testing.assert_array_equal(to_uint8(values), [0, 0, 0, 1, 128, 255, 255])


def test_check_pair_rejects_bad_input() -> None:
    ok = np.zeros((8, 8), np.float32)
    with pytest.raises(UsageError, match="differ in shape"):
        check_pair(ok, np.zeros((8, 9), np.float32))
    with pytest.raises(UsageError, match="grey"):
        check_pair(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))
    with pytest.raises(UsageError, match="NaN"):
        check_pair(ok, np.full((8, 8), np.nan))
    with pytest.raises(UsageError, match="initial flow"):
        check_pair(ok, ok, np.zeros((8, 8)))


@pytest.mark.parametrize(
    ("name", "params", "match"),
    [
        ("dis", {"preset": "fine"}, "preset"),
        ("dis", {"patch_stride": 20}, "patch_stride"),
        ("tvl1", {"nscales": 0}, "nscales"),
        ("farneback", {"bogus": 1}, "bogus"),
        ("rlof", {"interpolation": "nearest"}, "interpolation"),
        ("klt", {"win_size": 2.5}, "win_size"),
        ("deepflow", {"alpha": 1.0}, "does not take"),
    ],
)
def test_bad_parameters_are_usage_errors(name: str, params: dict, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        get_backend(name, **params)


# --- registry ---------------------------------------------------------------------------


def test_unknown_backend_lists_the_available_ones() -> None:
    with pytest.raises(UsageError, match="unknown flow backend 'raft'; available: deepflow, dis, "):
        get_backend("raft")


@pytest.fixture
def clean_registry():
    saved = dict(registry._entries), dict(registry._sources)
    yield
    for live, old in zip((registry._entries, registry._sources), saved, strict=True):
        live.clear()
        live.update(old)


def test_register_in_process(clean_registry) -> None:
    class FineDIS(type(get_backend("dis"))):
        name = "fine_dis"

    flow.register("fine_dis", lambda **kw: FineDIS(**{"finest_scale": 0, **kw}))
    backend = get_backend("fine_dis", patch_stride=4)
    assert backend.params()["finest_scale"] == 0 and backend.params()["patch_stride"] == 4
    assert check_backend(backend, tolerance_px=0.05).translation_rmse_px < 0.03
    with pytest.raises(UsageError, match="already exists"):
        flow.register("dis", FineDIS)
    with pytest.raises(UsageError, match="neither a FlowBackend"):
        flow.register("nothing", 42)
    flow.register("made_wrong", lambda: "not a backend")
    with pytest.raises(UsageError, match="not a FlowBackend"):
        get_backend("made_wrong")


def test_builtins_are_imported_lazily() -> None:
    code = """
        import json, sys
        import usdskin.flow as flow
        watched = ("cv2", "usdskin.flow.opencv_backends")
        names = flow.available()
        before = [m for m in watched if m in sys.modules]
        flow.get_backend("dis")
        after = [m for m in watched if m in sys.modules]
        print(json.dumps([names, before, after, "pxr" in sys.modules]))
    """
    result = _run_python(code, _subprocess_env())
    assert result.returncode == 0, result.stderr
    names, before, after, pxr = json.loads(result.stdout)
    assert set(BUILTINS) <= set(names)
    assert before == [], f"imported by import usdskin.flow / available(): {before}"
    assert after == ["cv2", "usdskin.flow.opencv_backends"]
    assert not pxr, "the flow package must not import pxr"


STUDIO_MODULE = '''
"""A studio's flow plug-in: DIS at full resolution, shipped outside usdskin."""
from usdskin.flow.opencv_backends import DISBackend


class FineDIS(DISBackend):
    name = "studio_fine_dis"

    def __init__(self, finest_scale=0, **settings):
        super().__init__(finest_scale=finest_scale, **settings)


def make_backend(**params):
    return FineDIS(**params)


NOT_A_BACKEND = 42
'''

ENTRY_POINTS = """
[usdskin.flow_backends]
studio_fine_dis = fake_studio_flow:FineDIS
studio_factory = fake_studio_flow:make_backend
studio_broken = fake_studio_broken:Backend
studio_number = fake_studio_flow:NOT_A_BACKEND
dis = fake_studio_flow:FineDIS
"""


@pytest.fixture
def studio_dir(tmp_path: Path) -> Path:
    """A directory holding an installed-looking distribution with flow plug-ins."""
    dist = tmp_path / "fake_studio-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-studio\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(ENTRY_POINTS)
    (tmp_path / "fake_studio_flow.py").write_text(STUDIO_MODULE)
    (tmp_path / "fake_studio_broken.py").write_text(
        'raise RuntimeError("licence server unreachable")\n'
    )
    return tmp_path


def test_studio_entry_points_are_discovered_and_broken_ones_skipped(studio_dir: Path) -> None:
    code = """
        import json, logging
        import usdskin.flow as flow
        from usdskin.flow.conformance import check_backend
        logging.basicConfig(format="%(levelname)s %(message)s")
        names = flow.available()
        fine = flow.get_backend("studio_fine_dis")
        report = check_backend(fine, tolerance_px=0.05)
        made = flow.get_backend("studio_factory", patch_stride=4).params()
        builtin = type(flow.get_backend("dis")).__module__
        print(json.dumps([names, report.translation_rmse_px, made, builtin]))
    """
    env = _subprocess_env(
        studio_dir, **{flow.ENV_VAR: "env_fine=fake_studio_flow:make_backend, oops"}
    )
    result = _run_python(code, env)
    assert result.returncode == 0, result.stderr
    names, rmse, made, builtin = json.loads(result.stdout)
    assert {"studio_fine_dis", "studio_factory", "env_fine", *BUILTINS} == set(names)
    assert rmse < 0.03
    assert made["finest_scale"] == 0 and made["patch_stride"] == 4
    assert (
        builtin == "usdskin.flow.opencv_backends"
    )  # the entry point named "dis" did not shadow it
    warnings = [line for line in result.stderr.splitlines() if line.startswith("WARNING")]
    assert len(warnings) == 4, result.stderr
    broken = next(line for line in warnings if "studio_broken" in line)
    assert "fake-studio" in broken and "RuntimeError: licence server unreachable" in broken
    assert any("studio_number" in line and "neither a FlowBackend" in line for line in warnings)
    assert any("'dis'" in line and "built-in" in line for line in warnings)
    assert any("oops" in line and flow.ENV_VAR in line for line in warnings)


def test_conformance_command_runs_a_studio_backend(studio_dir: Path) -> None:
    env = _subprocess_env(studio_dir)
    result = _run_python("", env, "-m", "usdskin.flow.conformance", "studio_fine_dis")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "PASSED" in result.stdout and "studio_fine_dis" in result.stdout


def test_conformance_main(capsys) -> None:
    assert main(["dis", "--size", "128", "128"]) == 0
    assert "PASSED" in capsys.readouterr().out
    assert main(["dis", "--param", "preset=ultrafast", "--tolerance", "0.001"]) == 1
    assert "translation (1.3, -0.7) px: RMSE" in capsys.readouterr().out
    assert main(["no_such_backend"]) == EXIT_USAGE
    assert "unknown flow backend" in capsys.readouterr().err


def test_reduced_resolution_flow_brings_a_known_shift_back_in_full_pixels():
    """Any backend at half size: a 3 px shift is still 3 px, in full-resolution pixels."""
    from test_drift_correction import shifted, textured

    from usdskin.flow import get_backend
    from usdskin.flow.reduced import ReducedResolution

    tex = textured(160, 2)
    plate = shifted(tex, (3.0, -2.0))
    flow = ReducedResolution(get_backend("dis"), 0.5)
    field = flow.compute(tex, plate)
    assert field.shape == (160, 160, 2)
    inner = field[40:120, 40:120].reshape(-1, 2)
    np.testing.assert_allclose(np.median(inner, axis=0), [3.0, -2.0], atol=0.15)
    with pytest.raises(ValueError, match="flow scale"):
        ReducedResolution(get_backend("dis"), 0.0)
