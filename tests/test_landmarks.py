"""Eyelid margins (issue 7) on real crops of a small rendered eye scene with eyelashes.

One module-scoped shot: the ``eye-long`` preset shrunk to 224 x 140 plates, 36 frames
(two blinks), one ray per pixel and a 1500-vertex skin; every test reads its plates,
truth and shot layer as a user's run would. The regressor is trained with fewer
iterations and PCA dimensions than the defaults, to keep the module to seconds.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Gf, Sdf, Usd, Vt

from usdskin.errors import MediaError, ShotError, UsageError
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.lens import PINHOLE, pinhole_matrix
from usdskin.landmarks import annotations as ann_mod
from usdskin.landmarks.commands import parse_range, train
from usdskin.landmarks.constraint import MarginConstraint, graph_falloff
from usdskin.landmarks.features import crop_features
from usdskin.landmarks.model import LandmarkModel, TrainSettings
from usdskin.media.colour import interop_id
from usdskin.media.image_io import read_grey
from usdskin.media.plates import frame_path
from usdskin.pipeline import track_shot
from usdskin.synthetic import make_shot
from usdskin.synthetic.eyelid_margins import LASH_HALF_BAND, margin_y
from usdskin.tracking.tracker import FrameInput, body_coordinates
from usdskin.usd.shot_reader import ShotReader, find_requests

EYE = dict(preset="eye-long", width=224, height=140, frames=36, motion_cycles=2, supersample=1,
           skin_vertices=1500, texture_source="procedural", seed=3)
FAST = TrainSettings(pca_dims=15, hidden=5, feature_width=24, iterations=400, restarts=1, folds=4)
#: CV RMSE per marker (px) that the small, fast model must reach on these 224 x 140 plates:
#: the paper's 1.2 px (docs/landmarks.md has the full-size figures).
CV_TOLERANCE_PX = 1.2
SKIN = "/World/Face/Skin"


@pytest.fixture(scope="module")
def eye(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("eye"), **EYE)


@pytest.fixture(scope="module")
def plates(eye) -> str:
    return os.path.join(os.path.dirname(eye.shot), "plates", "eye-long.####.exr")


@pytest.fixture(scope="module")
def annotated(eye, tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("ann") / "annotations.json")
    ann_mod.from_truth(eye.truth, count=24).save(path)
    return path


@pytest.fixture(scope="module")
def model(annotated, plates, tmp_path_factory) -> tuple[str, list[str]]:
    out = str(tmp_path_factory.mktemp("model") / "margins.npz")
    lines: list[str] = []
    train(annotated, plates, out, FAST, echo=lines.append)
    return out, lines


def truth_margins(eye) -> tuple[dict, np.ndarray]:
    with open(os.path.join(eye.truth, "margins.json")) as fh:
        meta = json.load(fh)
    return meta, np.load(os.path.join(eye.truth, "margins_uv_px.npy"))


# ------------------------------------------------------------------ the scene's truth
def test_truth_control_points_are_bound_skin_vertices_that_move_in_a_blink(eye):
    meta, uv = truth_margins(eye)
    idx = np.asarray(meta["vertex_indices"])
    assert uv.shape == (36, 20, 2) and len(np.unique(idx)) == 20
    assert [m["name"] for m in meta["margins"]] == ["upper", "lower"]
    np.testing.assert_array_equal(uv, np.load(os.path.join(eye.truth, "uv_px.npy"))[:, idx])
    stage = Usd.Stage.Open(eye.shot)
    bound = stage.GetPrimAtPath(SKIN).GetAttribute("skinTracking:landmarks:vertexIndices").Get()
    assert list(bound) == list(idx)
    # the upper margin comes down during a blink and the lower goes up, by pixels
    drop = uv[:, :10, 1].mean(axis=1) - uv[0, :10, 1].mean()
    rise = uv[0, 10:, 1].mean() - uv[:, 10:, 1].mean(axis=1)
    assert drop.max() > 2.0 and rise.max() > 0.5
    assert abs(drop[0]) < 1e-9 and abs(drop[-1]) < 0.05  # open at the start and the end


def test_lashes_change_every_frame_only_around_the_margins(eye):
    """Frames 1001 and 1002 are both before the first blink (the skin has not moved): the
    plates differ by sensor noise, except in the lash band, re-drawn every frame."""
    a = read_grey(frame_path(eye.plates[0].replace("1001", "####"), 1001))
    b = read_grey(frame_path(eye.plates[0].replace("1001", "####"), 1002))
    meta, uv = truth_margins(eye)
    diff = np.abs(a - b)
    x0, y0 = np.floor(uv[0].min(axis=0)).astype(int)
    x1, y1 = np.ceil(uv[0].max(axis=0)).astype(int)
    band = diff[y0:y1, x0:x1].mean()
    away = diff[5:25, 5:60].mean()  # a corner of skin far from the eye
    assert band > 4 * away
    assert LASH_HALF_BAND > 0 and margin_y("upper", np.zeros(1))[0] > margin_y("lower", np.zeros(1))[0]


# ------------------------------------------------------------------ annotations
def test_annotations_from_truth_round_trip_and_hold_every_frame_in_the_crop(eye, annotated):
    ann = ann_mod.load(annotated)
    _, uv = truth_margins(eye)
    assert len(ann.frames) == 24 and ann.frames[0] == 1001 and ann.frames[-1] == 1036
    x, y, w, h = ann.eyes[0].crop
    assert np.all(uv >= [x, y]) and np.all(uv <= [x + w, y + h])
    rows = [f - 1001 for f in ann.frames]
    np.testing.assert_allclose(ann.points["eye"], uv[rows], atol=1e-4)
    again = ann_mod.load(annotated)
    np.testing.assert_array_equal(again.points["eye"], ann.points["eye"])
    assert again.eyes == ann.eyes


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["frames"][3]["points"]["eye"].pop(), r"frame 10\d\d: eye 'eye' needs 20"),
    (lambda d: d.update(format="other"), "format is 'other'"),
    (lambda d: d["eyes"][0].update(crop=[200, 0, 64, 64]), "crop .* inside the 224 x 140 plate"),
    (lambda d: d["frames"].append(dict(d["frames"][0])), "a frame is listed twice"),
])
def test_malformed_annotations_are_one_line_usage_errors(annotated, tmp_path, edit, message):
    with open(annotated) as fh:
        data = json.load(fh)
    edit(data)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(UsageError, match=message) as exc:
        ann_mod.load(str(bad))
    assert str(bad) in str(exc.value) and "\n" not in str(exc.value)


# ------------------------------------------------------------------ the regressor
def test_cross_validated_error_per_marker_is_within_tolerance(model):
    _, lines = model
    per_marker = [float(line.split()[1]) for line in lines if line.strip()[:5] in ("upper", "lower")]
    assert len(per_marker) == 20
    assert max(per_marker) < CV_TOLERANCE_PX, lines
    assert any("4-fold cross-validated RMSE per marker (px)" in line for line in lines)


def test_model_round_trips_through_its_file_without_pickle(model, eye, plates):
    path, _ = model
    m = LandmarkModel.load(path)
    with np.load(path, allow_pickle=False) as z:  # every array is plain data
        assert all(z[k].dtype != object for k in z.files)
    plate = read_grey(frame_path(plates, 1015))
    first = m.predict(plate)["eye"]
    m.save(path + ".copy.npz")
    np.testing.assert_array_equal(LandmarkModel.load(path + ".copy.npz").predict(plate)["eye"], first)
    _, uv = truth_margins(eye)
    assert np.sqrt(np.mean(np.sum((first - uv[14]) ** 2, axis=1))) < 1.5
    assert m.info["hidden"] == 5 and m.eyes[0].vertex_indices is not None


def test_features_are_standardised_crops(eye, annotated, plates):
    ann = ann_mod.load(annotated)
    plate = read_grey(frame_path(plates, 1001))
    v = crop_features(plate, ann.eyes[0].crop, 24)
    assert v.dtype == np.float32 and abs(float(v.mean())) < 1e-4 and abs(float(v.std()) - 1) < 1e-3
    brighter = crop_features(np.clip(plate * 0.8 + 0.1, 0, 1), ann.eyes[0].crop, 24)
    np.testing.assert_allclose(brighter, v, atol=1e-3)  # exposure does not move the features
    with pytest.raises(MediaError, match="does not fit the 224 x 140 plate"):
        crop_features(plate, (200, 100, 64, 64), 24)


# ------------------------------------------------------------------ the command line
def test_predict_command_writes_every_frame_near_the_truth(cli, model, plates, eye, tmp_path):
    out = tmp_path / "pred.json"
    run = cli.inproc("landmarks", "predict", model[0], "--plates", plates, "--frames", "1010-1020",
                     "-o", out)
    assert run.code == 0, run.err
    pred = ann_mod.load(str(out))
    assert pred.frames == tuple(range(1010, 1021))
    _, uv = truth_margins(eye)
    err = np.linalg.norm(pred.points["eye"] - uv[9:20], axis=2)
    assert np.sqrt(np.mean(err**2)) < CV_TOLERANCE_PX


def test_train_command_prints_cross_validation_and_writes_the_model(cli, annotated, plates, tmp_path):
    out = tmp_path / "m.npz"
    run = cli.inproc("landmarks", "train", annotated, "--plates", plates, "-o", out, "--pca-dims", 10,
                     "--feature-width", 16, "--iterations", 100, "--restarts", 1, "--folds", 3)
    assert run.code == 0, run.err
    assert "3-fold cross-validated RMSE per marker (px)" in run.out and "lower9" in run.out
    assert LandmarkModel.load(str(out)).info["pca_dims"] == 10


def test_bad_input_to_the_landmarks_commands(cli, model, annotated, plates, tmp_path):
    missing = cli.inproc("landmarks", "train", tmp_path / "none.json", "--plates", plates,
                         "-o", tmp_path / "m")
    assert missing.code == 2 and "annotations not found" in missing.message
    gone = str(tmp_path / "p" / "eye.####.exr")
    os.makedirs(tmp_path / "p")
    for f in range(1001, 1012):
        shutil.copy(frame_path(plates, f), frame_path(gone, f))
    lost = cli.inproc("landmarks", "predict", model[0], "--plates", gone, "--frames", "1001-1013", "-o",
                      tmp_path / "o.json")
    assert lost.code == 4 and "frame 1012" in lost.message
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a model")
    bad_model = cli.inproc("landmarks", "predict", junk, "--plates", plates, "--frames", "1001-1002",
                           "-o", tmp_path / "o.json")
    assert bad_model.code == 2 and str(junk) in bad_model.message
    assert cli.inproc("landmarks", "predict", model[0], "--plates", plates, "--frames", "x", "-o",
                      tmp_path / "o.json").code == 2
    script = cli.run_script("landmarks", "train", annotated, "--plates", plates, "-o", tmp_path / "m",
                            "--folds", 30)
    assert script.code == 2 and "fewer than 30 folds" in script.message
    with pytest.raises(UsageError):
        parse_range("1010-1001")


def _retag(path: str, space: str) -> None:
    """Rewrite plate ``path`` with its ``oiio:ColorSpace`` tag naming ``space`` (an EXR holds
    the space's interop ID there)."""
    buf = oiio.ImageBuf(path)
    assert buf.read(force=True), buf.geterror()
    for name in ("oiio:ColorSpace", "colorInteropID"):  # the header OIIO writes the tag as
        buf.specmod().attribute(name, space)
    tmp = path + ".tmp.exr"
    assert buf.write(tmp), buf.geterror()
    os.replace(tmp, path)


def _author_lens(shot: str, k1: float) -> None:
    """A barrel calibration on the shot's camera that agrees with its lens attributes."""
    reader = ShotReader(shot)
    req = reader.read_request(find_requests(reader.stage, shot)[0])
    k = pinhole_matrix(reader.camera(req.camera_path, req.frames[0], req.plates.first_size()))
    layer = Sdf.Layer.FindOrOpen(shot)
    stage = Usd.Stage.Open(layer)
    cam = stage.GetPrimAtPath(req.camera_path)
    ns = "omni:lensdistortion"
    cam.CreateAttribute(f"{ns}:model", Sdf.ValueTypeNames.Token).Set(PINHOLE)
    for name, value in (("fx", k[0, 0]), ("fy", k[1, 1]), ("cx", k[0, 2]), ("cy", k[1, 2]), ("k1", k1)):
        cam.CreateAttribute(f"{ns}:{PINHOLE}:{name}", Sdf.ValueTypeNames.Float).Set(float(value))
    cam.CreateAttribute(f"{ns}:{PINHOLE}:imageSize", Sdf.ValueTypeNames.Int2).Set(
        Gf.Vec2i(*req.plates.first_size()))
    assert layer.Save()


def test_the_commands_read_plates_as_the_tracker_does(cli, eye, annotated, model, tmp_path):
    """``--plates`` reads what ``usdskin track`` reads: a plate pattern in its first plate's
    tagged colour space, a shot layer through its camera's lens as well; the model is
    trained and predicts on those plates, not on the files' raw pixels."""
    copy = tmp_path / "shot"
    shutil.copytree(os.path.dirname(eye.shot), copy)
    shot = str(copy / "shot.usda")
    pattern = str(copy / "plates" / "eye-long.####.exr")
    for f in range(1001, 1001 + EYE["frames"]):
        _retag(frame_path(pattern, f), interop_id("ACEScct"))
    _author_lens(shot, -1.0)
    reader = ShotReader(shot)
    req = reader.read_request(find_requests(reader.stage, shot)[0])
    assert req.plates.space.name == "ACEScct" and req.plates.lens is not None
    m = LandmarkModel.load(model[0])
    todo = range(1010, 1014)

    def predicted(plates: str) -> np.ndarray:
        out = tmp_path / "pred.json"
        run = cli.inproc("landmarks", "predict", model[0], "--plates", plates, "--frames", "1010-1013",
                         "-o", out)
        assert run.code == 0, run.err
        return ann_mod.load(str(out)).points["eye"]

    tracked = np.stack([m.predict(req.plates.read(f))["eye"] for f in todo])
    graded = np.stack([m.predict(req.plates.read_original(f))["eye"] for f in todo])
    raw = np.stack([m.predict(read_grey(frame_path(pattern, f)))["eye"] for f in todo])
    # both change what the model sees, by far more than the JSON rounding (1e-4 px)
    assert np.abs(tracked - graded).max() > 0.02 and np.abs(graded - raw).max() > 0.02
    np.testing.assert_allclose(predicted(shot), tracked, atol=1e-3)
    np.testing.assert_allclose(predicted(pattern), graded, atol=1e-3)  # a pattern has no lens
    out = tmp_path / "m.npz"
    run = cli.inproc("landmarks", "train", annotated, "--plates", shot, "-o", out, "--pca-dims", 5,
                     "--feature-width", 16, "--iterations", 50, "--restarts", 1, "--folds", 3)
    assert run.code == 0, run.err
    ann = ann_mod.load(annotated)
    mean = np.mean([crop_features(req.plates.read(f), ann.eyes[0].crop, 16) for f in ann.frames], axis=0)
    np.testing.assert_allclose(LandmarkModel.load(str(out)).regressors[0].mean, mean, atol=1e-5)


def test_a_shot_the_tracker_refuses_is_refused_by_the_commands(cli, eye, model, tmp_path):
    """The commands read the shot as ``usdskin track`` does, refusals included: a NaN
    lens coefficient is the tracker's one line, exit 3, and no prediction is written."""
    copy = tmp_path / "shot"
    shutil.copytree(os.path.dirname(eye.shot), copy)
    shot = str(copy / "shot.usda")
    _author_lens(shot, float("nan"))
    out = tmp_path / "pred.json"
    runs = [cli.inproc("landmarks", "predict", model[0], "--plates", shot, "--frames", "1010-1011",
                       "-o", out), cli.inproc("track", shot, "-o", tmp_path / "t.usda")]
    assert [r.code for r in runs] == [ShotError.exit_code] * 2, runs[0].err
    for run, frame in zip(runs, (1010, 1001), strict=True):  # each at its first frame
        assert len(run.err_lines) == 1 and "Traceback" not in run.err
        assert f"camera /World/Camera: omni:lensdistortion:opencvPinhole at frame {frame}: k1 not finite" \
            in run.message, run.message
    assert not out.exists()


# ------------------------------------------------------------------ track-time constraint
def test_falloff_is_one_at_bound_vertices_and_zero_beyond_the_radius():
    # a strip of unit squares along x, two triangles each; bound vertex 0 (at x = 0)
    xs = np.arange(12, dtype=float)
    rest = np.concatenate([np.stack([xs, np.zeros(12)], 1), np.stack([xs, np.ones(12)], 1)])
    tris = np.array([t for i in range(11) for t in ([i, i + 1, i + 13], [i, i + 13, i + 12])])
    f = graph_falloff(rest, tris, np.array([0]), radius=5.0)
    w = dict(zip(f.rows.tolist(), f.weights[:, 0].tolist(), strict=True))
    assert w[0] == pytest.approx(1.0) and 5 not in w and 6 not in w
    assert w[1] > w[2] > w[3] > w[4] > 0  # smooth, decreasing with distance along the edges


def test_constraint_puts_bound_vertices_on_the_margins_and_slides_their_neighbours(model, plates, eye):
    m = LandmarkModel.load(model[0])
    meta, _ = truth_margins(eye)
    uv_true = np.load(os.path.join(eye.truth, "uv_px.npy"))
    rest_uv = uv_true[0]
    reader = ShotReader(eye.shot)
    req = reader.read_request(reader.stage.GetPrimAtPath(SKIN))
    body = BodySurface(reader.body_points(req, 1001), req.body_triangles)
    rest = np.load(os.path.join(eye.truth, "skin_world.npy"))[0]
    tri, bary, _ = body_coordinates(body, rest)
    con = MarginConstraint(m, np.asarray(meta["vertex_indices"]), rest_uv, req.skin.triangulation.triangles,
                           12.0, tri, bary)
    k = int(np.argmax(np.load(os.path.join(eye.truth, "margins_uv_px.npy"))[:, :10, 1].mean(axis=1)))
    frame = 1001 + k  # the lid at its lowest
    fin = FrameInput(frame, reader.camera(req.camera_path, frame, (224, 140)), body,
                     read_grey(frame_path(plates, frame)))
    visible = np.ones(len(rest_uv), bool)
    moved = con.apply(fin, rest_uv, visible)  # from where the body alone carries the skin
    bound = con.bound
    np.testing.assert_allclose(moved[bound], con.last_prediction, atol=1e-12)
    far = np.setdiff1d(np.arange(len(rest_uv)), con.falloff.rows)
    np.testing.assert_array_equal(moved[far], rest_uv[far])
    # neighbours where the blend weight s is >= 0.75 take the margins' slide, and err far less
    strong = con.falloff.rows[con.falloff.weights.sum(axis=1) >= 0.75]
    near = np.setdiff1d(strong, bound)
    before = np.linalg.norm(rest_uv[near] - uv_true[k, near], axis=1)
    after = np.linalg.norm(moved[near] - uv_true[k, near], axis=1)
    assert near.size > 20 and before.mean() > 1.0 and after.mean() < 0.5 * before.mean()
    weak = np.setdiff1d(con.falloff.rows, strong)
    shift = np.linalg.norm(moved[weak] - rest_uv[weak], axis=1)
    assert shift.max() < np.linalg.norm(moved[near] - rest_uv[near], axis=1).max()  # fading out
    hidden = visible.copy()
    hidden[bound] = False
    np.testing.assert_array_equal(con.apply(fin, rest_uv, hidden), rest_uv)  # no pull from hidden ones


def test_track_with_the_model_moves_bound_vertices_to_the_margin_and_records_it(eye, model, tmp_path):
    frames = (1001, 1014)  # into the first blink
    out_lm = str(tmp_path / "lm.usda")
    track_shot(eye.shot, out_lm, overrides=dict(frame_range=frames, landmarks_model=model[0]),
               checkpoint_every=0)
    out_plain = str(tmp_path / "plain.usda")
    track_shot(eye.shot, out_plain, overrides=dict(frame_range=frames), checkpoint_every=0)
    meta, uv = truth_margins(eye)
    bound = np.asarray(meta["vertex_indices"])
    m = LandmarkModel.load(model[0])
    from usdskin.evaluation.scoring import Truth, evaluate

    truth = Truth.load(eye.truth)
    with_lm, plain = evaluate(out_lm, eye.truth, truth=truth), evaluate(out_plain, eye.truth, truth=truth)
    for j, k in enumerate(with_lm.indices[1:], start=1):
        proj, _ = truth.cameras[k].project(with_lm.points[j][bound])
        predicted = m.predict(read_grey(eye.plates[k]))["eye"]
        assert np.abs(proj - predicted).max() < 0.05  # lifted onto the body where the model put them
    err_lm = np.linalg.norm(truth.cameras[13].project(with_lm.points[13][bound])[0] - uv[13], axis=1)
    err_plain = np.linalg.norm(truth.cameras[13].project(plain.points[13][bound])[0] - uv[13], axis=1)
    assert np.sqrt(np.mean(err_lm**2)) < np.sqrt(np.mean(err_plain**2))
    stage_lm, stage_plain = Usd.Stage.Open(out_lm), Usd.Stage.Open(out_plain)
    prim = stage_lm.GetPrimAtPath(SKIN + "_tracked")
    assert list(prim.GetAttribute("skinTracking:landmarks:vertexIndices").Get()) == list(bound)
    assert prim.GetAttribute("skinTracking:landmarks:radius").Get() == pytest.approx(12.0)
    model_path = prim.GetAttribute("skinTracking:landmarks:model").Get()
    assert os.path.samefile(os.path.join(str(tmp_path), model_path.path), model[0])
    plain_prim = stage_plain.GetPrimAtPath(SKIN + "_tracked")
    assert not plain_prim.GetAttribute("skinTracking:landmarks:model").HasAuthoredValue()


def test_bad_bindings_are_shot_errors(eye, model, tmp_path):
    copy = tmp_path / "shot"
    shutil.copytree(os.path.dirname(eye.shot), copy)
    path = str(copy / "shot.usda")
    stage = Usd.Stage.Open(path)
    attr = stage.GetPrimAtPath(SKIN).GetAttribute("skinTracking:landmarks:vertexIndices")
    attr.Set(Vt.IntArray([5] * 19 + [10**6]))
    stage.Save()
    with pytest.raises(ShotError, match="holds 1000000, outside"):
        track_shot(path, str(tmp_path / "o.usda"), overrides=dict(landmarks_model=model[0]),
                   checkpoint_every=0)
    attr.Clear()
    stage.Save()
    with pytest.raises(ShotError, match="binds no skin vertex"):
        track_shot(path, str(tmp_path / "o.usda"), overrides=dict(landmarks_model=model[0]),
                   checkpoint_every=0)
    with pytest.raises(UsageError, match="landmarks model not found"):
        track_shot(eye.shot, str(tmp_path / "o.usda"),
                   overrides=dict(landmarks_model=str(tmp_path / "none.npz")), checkpoint_every=0)
