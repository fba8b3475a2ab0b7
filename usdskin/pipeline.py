"""The one way through the data: shot in -> camera, body, plates -> flow -> correction ->
reconstruction -> layer out. Only this module connects the stages."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .body_surface import BodySurface
from .config import TrackingConfig
from .errors import ShotError
from .flow import get_backend
from .layer_writer import SkinLayerWriter, check_output_path, default_output_path
from .schema import ensure_schema_registered
from .shot_reader import Request, ShotReader, find_requests
from .texture import Texture, bake_texture, load_texture
from .timing import StageTimes
from .tracker import FrameInput, FrameResult, SkinMesh, SkinTracker, body_coordinates

log = logging.getLogger("usdskin")

#: The reference skin must lie on the body at the first frame (contract); farther than
#: this fraction of the skin's size and the shot is probably misregistered.
ON_BODY_TOLERANCE = 0.01


@dataclass
class RequestSummary:
    prim: str
    output_prim: str
    frames: int
    seconds: float
    mean_correction_px: float
    max_correction_px: float
    visible_fraction: float
    corrections: list[float] = field(default_factory=list)


@dataclass
class TrackSummary:
    output: str
    requests: list[RequestSummary]

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.requests)

    @property
    def seconds(self) -> float:
        return sum(r.seconds for r in self.requests)


FrameCallback = Callable[[str, int, int, FrameResult], None]


def track_shot(
    shot: str,
    out: str | None = None,
    *,
    prims: list[str] | None = None,
    overrides: dict[str, object] | None = None,
    sublayer: bool = True,
    on_frame: FrameCallback | None = None,
    times: StageTimes | None = None,
    eq5_solver: str = "gauss-newton",
) -> TrackSummary:
    """Track every request in ``shot`` and write the skin layer to ``out``.

    ``overrides`` are :class:`~usdskin.config.TrackingConfig` fields that win over the
    layer's ``skinTracking:*`` values (the command line's flags). ``times`` collects
    seconds per stage (the speed benchmark); ``eq5_solver`` picks the batched
    Gauss-Newton (default) or the paper's per-vertex quasi-Newton (``"bfgs"``).
    """
    times = times if times is not None else StageTimes()
    ensure_schema_registered()
    TrackingConfig().replace(**(overrides or {}))  # a bad flag is a usage error, whatever the shot says
    reader = ShotReader(shot)  # a missing shot is reported as such, not as its missing output folder
    out = out or default_output_path(shot)
    check_output_path(out, shot)
    requests = [reader.read_request(p, overrides) for p in find_requests(reader.stage, shot, prims)]
    writer = SkinLayerWriter(reader.stage, shot, out, sublayer=sublayer)
    summaries = [_track_request(reader, writer, req, on_frame, times, eq5_solver) for req in requests]
    writer.commit()
    return TrackSummary(out, summaries)


def _track_request(
    reader: ShotReader,
    writer: SkinLayerWriter,
    req: Request,
    on_frame: FrameCallback | None,
    times: StageTimes,
    eq5_solver: str,
) -> RequestSummary:
    cfg = req.config
    size = req.plates.check()
    cameras = {f: reader.camera(req.camera_path, f, size) for f in req.frames}
    first = req.frames[0]
    to_world = reader.skin_to_world(req, first)
    rest = req.skin.points_local @ to_world[:3, :3].T + to_world[:3, 3]
    body0 = BodySurface(reader.body_points(req, first), req.body_triangles)
    _check_on_body(reader, req, body0, rest)
    texture = _texture(req, cameras[first], rest, req.plates.read(first))
    skin = SkinMesh(rest, req.skin.triangulation.triangles, texture.st_to_texel(req.skin.corner_st))
    backend = get_backend(cfg.flow)
    tracker = SkinTracker(cfg, skin, texture.image, backend, times=times)
    tracker.eq5_solver = eq5_solver
    parent = req.prim_path.rsplit("/", 1)
    out_prim = f"{parent[0]}/{parent[1]}_tracked"
    to_local = {f: np.linalg.inv(reader.skin_to_world(req, f)) for f in req.frames}
    handle = writer.define(
        req.prim_path,
        out_prim,
        config=cfg,
        frames=req.frames,
        body_path=req.body_path,
        camera_path=req.camera_path,
        plates=req.plates_asset,
        texture=req.texture_asset,
        texture_source=req.texture_source,
        flow_params=backend.params(),
        to_local=to_local,
    )
    start = time.perf_counter()
    corrections: list[float] = []
    max_corr = 0.0
    vis_total = 0.0
    for k, (f, plate) in enumerate(req.plates.iter_read_ahead(times=times)):
        if k == 0:
            body = body0
        else:
            with times("body map"):
                body = BodySurface(reader.body_points(req, f), req.body_triangles)
        fin = FrameInput(f, cameras[f], body, plate)
        res = tracker.start(fin) if k == 0 else tracker.step(fin)
        with times("usd write"):
            writer.write_frame(handle, f, res.points, res.visible)
        if k > 0:
            corrections.append(res.mean_correction)
            max_corr = max(max_corr, res.max_correction)
        vis_total += float(res.visible.mean())
        if on_frame is not None:
            on_frame(req.prim_path, k + 1, len(req.frames), res)
    seconds = time.perf_counter() - start
    return RequestSummary(
        prim=req.prim_path,
        output_prim=out_prim,
        frames=len(req.frames),
        seconds=seconds,
        mean_correction_px=float(np.mean(corrections)) if corrections else 0.0,
        max_correction_px=max_corr,
        visible_fraction=vis_total / len(req.frames),
        corrections=corrections,
    )


def _check_on_body(reader: ShotReader, req: Request, body: BodySurface, rest: np.ndarray) -> None:
    _, _, dist = body_coordinates(body, rest)
    scale = float(np.ptp(rest, axis=0).max()) or 1.0
    worst = float(dist.max())
    if worst > ON_BODY_TOLERANCE * scale:
        raise ShotError(
            f"{reader.path}: {req.prim_path}: reference points lie up to {worst:.4g} scene units "
            f"off the body "
            f"{req.body_path} at frame {req.frames[0]} (the contract puts them on it)"
        )


def _texture(req: Request, camera, rest: np.ndarray, first_plate: np.ndarray) -> Texture:
    if req.texture_asset is not None:
        return load_texture(req.texture_asset.absolute)
    tris = req.skin.triangulation.triangles
    uv, depth = camera.project(rest)
    corner_uv = uv[tris]
    a, b, c = corner_uv[:, 0], corner_uv[:, 1], corner_uv[:, 2]
    signed = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    side = min(4096, max(camera.width, camera.height))
    log.info("%s: no texture given; baking a %dx%d atlas from the first plate", req.prim_path, side, side)
    return bake_texture(
        req.skin.corner_st, corner_uv, depth[tris], first_plate, (side, side), enabled=signed < 0
    )
