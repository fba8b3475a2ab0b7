"""``usdskin eval``: a hand-built result with a known error is scored with that error.

The result layers are real: the session's tracked output (conftest) copied with its shot
and truth, its points then replaced with pxr by the truth itself, by the truth moved
0.5 mm along one direction, or written in other units. Pixels are recomputed here with
the contract's formula from the truth's cameras, not with usdskin's camera.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from conftest import TRACKED
from pxr import Usd, UsdGeom, Vt

from usdskin.errors import EXIT_OK, EXIT_OUTPUT, EXIT_SHOT, EXIT_USAGE
from usdskin.evaluation.report import format_report
from usdskin.evaluation.scoring import (
    TABLE_FRAMES,
    Truth,
    evaluate,
    evaluate_layer,
    frame_errors,
    mm_per_px,
    summary,
    table_rows,
)
from usdskin.geometry.camera import PinholeCamera

OFFSET_CM = 0.05  # 0.5 mm
DIRECTION = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def has_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def contract_project(x: np.ndarray, cam: dict, w: int, h: int) -> np.ndarray:
    """SHOT_FORMAT.md's pixel formula, written out again: world (N, 3) -> (u, v) (N, 2)."""
    m = np.linalg.inv(np.array(cam["cam_to_world"]))
    xc = x @ m[:3, :3].T + m[:3, 3]
    x_ndc = (cam["focalLength"] * xc[:, 0] / -xc[:, 2] - cam["horizontalApertureOffset"]) / (
        cam["horizontalAperture"] / 2)
    y_ndc = (cam["focalLength"] * xc[:, 1] / -xc[:, 2] - cam["verticalApertureOffset"]) / (
        cam["verticalAperture"] / 2)
    return np.stack([(x_ndc + 1) / 2 * w, (1 - y_ndc) / 2 * h], axis=1)


@pytest.fixture(scope="module")
def copied(tracked, tmp_path_factory):
    """The tracked result with its shot and truth, copied so that its points can be rewritten."""
    root = tmp_path_factory.mktemp("eval")
    shutil.copytree(tracked.shot.root, root / "s")
    result = root / "s" / "shot" / os.path.basename(tracked.output)
    return str(result), str(root / "s" / "truth")


def write_points(result: str, out: str, world: np.ndarray, meters_per_unit: float | None = None,
                 scale: float = 1.0) -> str:
    """Copy layer ``result`` to ``out`` (same folder) with the tracked prim's points at every
    frame set to ``world (T, N, 3)`` times ``scale`` (taken to the prim's local space)."""
    stage = Usd.Stage.Open(result)
    layer = stage.GetRootLayer()
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(TRACKED))
    attr = mesh.GetPointsAttr()
    for k, tc in enumerate(attr.GetTimeSamples()):
        t = Usd.TimeCode(tc)
        m = np.linalg.inv(np.array(mesh.ComputeLocalToWorldTransform(t)).T)
        local = (world[k] * scale) @ m[:3, :3].T + m[:3, 3]
        attr.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local, np.float32)), t)
    if meters_per_unit is not None:
        layer.pseudoRoot.SetInfo("metersPerUnit", meters_per_unit)
    layer.Export(out)
    return out


@pytest.fixture(scope="module")
def exact(copied):
    result, truth_dir = copied
    truth = Truth.load(truth_dir)
    return write_points(result, os.path.join(os.path.dirname(result), "exact.usda"), truth.skin)


@pytest.fixture(scope="module")
def offset(copied):
    result, truth_dir = copied
    truth = Truth.load(truth_dir)
    return write_points(result, os.path.join(os.path.dirname(result), "offset.usda"),
                        truth.skin + OFFSET_CM * DIRECTION)


# ------------------------------------------------------------------ known errors
def test_the_truth_itself_scores_zero(copied, exact):
    rows = evaluate_layer(exact, copied[1])
    assert len(rows) == 5
    for r in rows:  # float32 points: ~1e-6 of 5 cm
        assert r.mm.rmse < 2e-4 and r.all_mm.max < 2e-4 and r.px.rmse < 1e-3
        assert r.mm.n == r.px.n > 0


def test_a_half_millimetre_offset_scores_half_a_millimetre(copied, offset):
    truth_dir = copied[1]
    with open(os.path.join(truth_dir, "frames.json")) as fh:
        meta = json.load(fh)
    w, h = meta["image_size"]
    skin = np.load(os.path.join(truth_dir, "skin_world.npy"))
    uv = np.load(os.path.join(truth_dir, "uv_px.npy"))
    vis = np.load(os.path.join(truth_dir, "visibility.npy"))
    base = np.load(os.path.join(truth_dir, "body_attached_world.npy"))
    rows = evaluate_layer(offset, truth_dir)
    for k, r in enumerate(rows):
        for s in (r.mm, r.all_mm):
            assert s.rmse == pytest.approx(0.5, abs=2e-4)
            assert s.max == pytest.approx(0.5, abs=2e-4) and s.std < 2e-4
        px = np.linalg.norm(contract_project(skin[k] + OFFSET_CM * DIRECTION, meta["cameras"][k], w, h)
                            - uv[k], axis=1)
        assert r.px.rmse == pytest.approx(np.sqrt(np.mean(px[vis[k]] ** 2)), abs=2e-3)
        assert r.px.max == pytest.approx(px[vis[k]].max(), abs=2e-3)
        assert r.all_px.rmse == pytest.approx(np.sqrt(np.mean(px**2)), abs=2e-3)
        assert r.px.rmse > 0.05  # the offset is visible in the image
        b_mm = np.linalg.norm(base[k] - skin[k], axis=1)[vis[k]] * 10.0
        assert r.baseline_mm.rmse == pytest.approx(np.sqrt(np.mean(b_mm**2)), abs=1e-9)
        b_px = np.linalg.norm(contract_project(base[k], meta["cameras"][k], w, h) - uv[k], axis=1)
        assert r.baseline_px.rmse == pytest.approx(np.sqrt(np.mean(b_px[vis[k]] ** 2)), abs=1e-6)


def test_millimetres_follow_meters_per_unit(copied):
    """The same positions written in decimetres (points / 10, metersPerUnit 0.1) score zero."""
    result, truth_dir = copied
    truth = Truth.load(truth_dir)
    out = write_points(result, os.path.join(os.path.dirname(result), "dm.usda"), truth.skin,
                       meters_per_unit=0.1, scale=0.1)
    assert max(r.mm.rmse for r in evaluate_layer(out, truth_dir)) < 2e-4
    assert truth.mm_per_unit == pytest.approx(10.0)


def test_table_one_frames_and_summary():
    """Frames 5, 15, 25 and the last; a shot shorter than 25 frames ends with its last."""
    rng = np.random.default_rng(0)
    cam = PinholeCamera(np.eye(4), 50.0, 36.0, 24.0, 0.0, 0.0, 120, 80)
    for t, want in ((30, [5, 15, 25, 30]), (25, [5, 15, 25]), (12, [5, 12]), (3, [3])):
        skin = rng.uniform([-1, -1, -12], [1, 1, -10], (t, 40, 3))
        uv = np.stack([cam.project(s)[0] for s in skin])
        truth = Truth(list(range(1001, 1001 + t)), skin, skin + 0.01, uv, np.ones((t, 40), bool), 10.0,
                      [cam] * t, {})
        rows = frame_errors(truth, skin + np.array([0.02, 0, 0]))
        assert [r.number for r in table_rows(rows)] == want
        s = summary(rows)
        assert s["mm_rmse_mean"] == pytest.approx(0.2)
        assert s["baseline_mm_rmse_mean"] == pytest.approx(np.sqrt(3) * 0.1)
        assert (s["last_over_frame25_px"] is None) == (t <= 25)
    assert TABLE_FRAMES == (5, 15, 25)


def test_mm_per_px_of_a_fronto_parallel_grid():
    """A grid 10 cm in front of a 50 mm lens on a 36 mm, 360 px wide sensor: f = 500 px, so
    1 px is 10 cm / 500 = 0.2 mm."""
    cam = PinholeCamera(np.eye(4), 50.0, 36.0, 36.0, 0.0, 0.0, 360, 360)
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 6), np.linspace(-1, 1, 6)), -1).reshape(-1, 2)
    world = np.c_[g, np.full(len(g), -10.0)][None]
    uv = cam.project(world[0])[0][None]
    edges = np.array([[i, i + 1] for i in range(35) if (i + 1) % 6] + [[i, i + 6] for i in range(30)])
    assert mm_per_px(world, uv, np.ones((1, 36), bool), edges, 10.0)[0] == pytest.approx(0.2, rel=1e-9)


# ------------------------------------------------------------------ the command
def test_eval_command_prints_table_one_and_writes_json(cli, copied, offset, exact, tmp_path):
    truth_dir = copied[1]
    out_json = tmp_path / "r.json"
    runs = cli.both("eval", offset, truth_dir, "--json", out_json, "--compare", exact)
    for r in runs:
        assert r.code == EXIT_OK, r.err
        assert "Table I form" in r.out and "5 (last)" in r.out and "mm per px" in r.out
        assert "body-attached baseline" in r.out and "compared with" in r.out
    with open(out_json) as fh:
        data = json.load(fh)
    assert {"result", "truth", "prim", "mm_per_px", "frames", "table", "summary", "compare",
            "last_frame_px_reduction_vs_compare"} <= set(data)
    assert data["prim"] == TRACKED and data["table"] == [5] and len(data["frames"]) == 5
    row = data["frames"][-1]
    for key in ("mm", "px", "all_mm", "all_px", "baseline_mm", "baseline_px", "baseline_all_mm",
                "baseline_all_px"):
        assert set(row[key]) == {"n", "rmse", "mean", "std", "max"}
    assert row["mm"]["rmse"] == pytest.approx(0.5, abs=2e-4)
    assert data["summary"]["mm_rmse_mean"] == pytest.approx(0.5, abs=2e-4)
    assert data["compare"]["frames"][-1]["mm"]["rmse"] < 2e-4


def test_eval_command_draws_the_plots(cli, copied, offset, exact, tmp_path):
    pytest.importorskip("matplotlib")
    plots = tmp_path / "plots"
    r = cli.inproc("eval", offset, copied[1], "--plots", plots, "--compare", exact)
    assert r.code == EXIT_OK and "wrote 3 plots" in r.out, r.err
    for name in ("error_px.png", "error_mm.png", "heatmap_mm.png"):
        with open(plots / name, "rb") as fh:
            head = fh.read(8)
        assert head == b"\x89PNG\r\n\x1a\n" and os.path.getsize(plots / name) > 5000


def test_eval_report_per_frame_rows(copied, offset):
    text = format_report(evaluate(offset, copied[1]), per_frame=True)
    assert all(f"\n          {n} " in text for n in (1, 2, 3, 4)) and "5 (last)" in text


def test_eval_command_exit_codes(cli, copied, offset, tmp_path):
    result, truth_dir = copied
    cases = [
        (("eval", offset, tmp_path / "nothing"), EXIT_USAGE, "not a truth folder"),
        (("eval", tmp_path / "missing.usda", truth_dir), EXIT_SHOT, "missing.usda"),
        (("eval", offset, truth_dir, "--prim", "/World/Nope"), EXIT_USAGE, "/World/Nope"),
        (("eval", offset, truth_dir, "--json", tmp_path / "no" / "r.json"), EXIT_OUTPUT, "r.json"),
        (("eval", offset), EXIT_USAGE, "truth"),
    ]
    (tmp_path / "file").write_text("x")
    if has_matplotlib():
        cases.append((("eval", offset, truth_dir, "--plots", tmp_path / "file"), EXIT_OUTPUT, "file"))
    for argv, code, fragment in cases:
        for r in cli.both(*argv):
            assert r.code == code, (argv, r.how, r.err)
            assert fragment in r.message and "Traceback" not in r.err, (argv, r.err)
