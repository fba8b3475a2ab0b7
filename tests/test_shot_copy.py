"""A farm job's crate copy of a shot (usdskin.usd.shot_copy): tasks that open it track, and
fingerprint, exactly as tasks that open the text shot; the output names the shot.

Run on the bundled finger example (a 0.6 MB text layer with relative plate and texture
paths) and on a shot that sublayers it from another folder (the copy flattens sublayers
and still finds the plates).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import run_script
from pxr import Sdf, Usd

from usdskin.errors import ShotError
from usdskin.farm.assemble import assemble_shot
from usdskin.farm.job import check_shot
from usdskin.pipeline import track_chunk
from usdskin.runs.run_record import read_requests, run_fingerprint
from usdskin.usd.clips import read_clip_info
from usdskin.usd.shot_reader import ShotReader

ROOT = Path(__file__).resolve().parents[1]
SHOT = str(ROOT / "studio_examples" / "finger" / "shot" / "shot.usda")
PRIM = "/World/Finger/Skin_tracked"
CLIP = "World_Finger_Skin_tracked.frames.1007-1010.usdc"


@pytest.fixture(scope="module")
def copy(tmp_path_factory: pytest.TempPathFactory) -> str:
    dest = str(tmp_path_factory.mktemp("job") / "shot" / "shot.shot.usdc")
    assert check_shot(SHOT, copy_to=dest) == (1001, 1016)
    return dest


def test_the_copy_is_one_crate_layer_naming_the_shot(copy: str) -> None:
    layer = Sdf.Layer.FindOrOpen(copy)
    assert layer.GetFileFormat().formatId == "usdc"
    reader = ShotReader(copy)
    assert reader.source == SHOT and reader.layer_files() == [copy]
    shot = ShotReader(SHOT)
    assert reader.layer_hashes() == shot.layer_hashes()  # the shot's layers, as the shot's run hashes them
    # asset paths are relative to the copy and reach the shot's own plates and texture
    a, b = reader.read_request(reader.stage.GetPrimAtPath("/World/Finger/Skin")), \
        shot.read_request(shot.stage.GetPrimAtPath("/World/Finger/Skin"))
    assert a.plates_asset.authored.startswith("../") and a.plates_asset.absolute == b.plates_asset.absolute
    assert a.texture_asset.absolute == b.texture_asset.absolute
    assert a.plates.path(1003) == b.plates.path(1003) and os.path.isfile(a.plates.path(1003))
    assert np.array_equal(reader.body_points(a, 1009), shot.body_points(b, 1009))


def test_a_chunk_from_the_copy_is_the_chunk_from_the_shot(copy: str, tmp_path: Path) -> None:
    track_chunk(SHOT, str(tmp_path / "shot"), (1007, 1010), lead_in=2)
    track_chunk(copy, str(tmp_path / "copy"), (1007, 1010), lead_in=2)
    a, b = read_clip_info(str(tmp_path / "shot" / CLIP)), read_clip_info(str(tmp_path / "copy" / CLIP))
    assert a is not None and b is not None and a.fingerprint == b.fingerprint
    _, ra = read_requests(SHOT)
    assert run_fingerprint(ShotReader(SHOT), ra[0], 2) == a.fingerprint
    la, lb = (Sdf.Layer.FindOrOpen(str(tmp_path / d / CLIP)) for d in ("shot", "copy"))
    for f in range(1005, 1011):
        pa, pb = (np.asarray(x.QueryTimeSample(f"{PRIM}.points", f)) for x in (la, lb))
        assert pa.shape == (len(ra[0].skin.points_local), 3) and np.array_equal(pa, pb), f


def test_assembling_from_the_copy_sublayers_the_shot(copy: str, tmp_path: Path) -> None:
    clips = str(tmp_path / "clips")
    for chunk in ((1001, 1008), (1009, 1016)):
        track_chunk(copy, clips, chunk, lead_in=2)
    out = str(tmp_path / "out" / "shot.skin.usda")
    os.makedirs(os.path.dirname(out))
    assemble_shot(copy, clips, out, lead_in=2)
    layer = Sdf.Layer.FindOrOpen(out)
    assert [layer.ComputeAbsolutePath(p) for p in layer.subLayerPaths] == [SHOT]
    stage = Usd.Stage.Open(out)
    assert SHOT in [x.realPath for x in stage.GetUsedLayers()]
    assert copy not in [x.realPath for x in stage.GetUsedLayers()]
    plates = stage.GetPrimAtPath(PRIM).GetAttribute("skinTracking:plates").Get()
    assert os.path.normpath(layer.ComputeAbsolutePath(plates.path)) == \
        os.path.normpath(os.path.join(os.path.dirname(SHOT), "plates", "finger.####.exr"))
    assert len(stage.GetPrimAtPath(PRIM).GetAttribute("points").GetTimeSamples()) == 16


def test_a_stale_copy_is_refused(tmp_path: Path) -> None:
    shot = tmp_path / "shots" / "over.usda"
    shot.parent.mkdir()
    layer = Sdf.Layer.CreateNew(str(shot))
    layer.subLayerPaths.append(os.path.relpath(SHOT, shot.parent))
    layer.startTimeCode, layer.endTimeCode = 1001, 1016
    layer.framesPerSecond = layer.timeCodesPerSecond = 24
    layer.Save()
    dest = str(tmp_path / "job" / "over" / "over.shot.usdc")
    check_shot(str(shot), copy_to=dest)
    reader = ShotReader(dest)  # the sublayer is flattened in, its plates still found
    assert sorted(reader.copy_of.layers) == sorted([str(shot), SHOT])
    req = reader.read_request(reader.stage.GetPrimAtPath("/World/Finger/Skin"))
    assert os.path.isfile(req.plates.path(1001))
    os.utime(shot, ns=(shot.stat().st_atime_ns, shot.stat().st_mtime_ns + 10**9))
    with pytest.raises(ShotError, match="stale"):
        ShotReader(dest)
    r = run_script("track-chunk", dest, "--chunk", "1001:1002", "--clip-dir", tmp_path / "clips")
    assert r.code == 3 and len(r.err.strip().splitlines()) == 1 and str(shot) in r.err
    assert not (tmp_path / "clips").exists() or not os.listdir(tmp_path / "clips")


def test_farm_writes_a_copy_per_shot_and_its_tasks_open_it(tmp_path: Path) -> None:
    job = tmp_path / "job"
    r = run_script("farm", SHOT, SHOT, "-o", job, "--chunk", 8)
    assert r.code == 0, r.err
    import yaml

    steps = yaml.safe_load((job / "template.yaml").read_text())["steps"]
    shots = steps[0]["parameterSpace"]["taskParameterDefinitions"][0]["range"]
    assert shots == [str(job / w / f"{w}.shot.usdc") for w in ("00_shot", "00_shot", "01_shot", "01_shot")]
    assert all(ShotReader(p).source == SHOT for p in set(shots))
    # a job that cannot be written leaves no copy behind
    r = run_script("farm", SHOT, str(tmp_path / "missing.usda"), "-o", tmp_path / "bad")
    assert r.code == 3 and not (tmp_path / "bad").exists()
