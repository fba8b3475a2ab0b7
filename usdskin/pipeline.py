"""The one way through the data: shot in -> camera, body, plates -> flow -> correction ->
reconstruction -> layer out. Only this module connects the stages."""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .body_surface import BodySurface
from .checkpoint import DEFAULT_EVERY, Checkpoint, FrameRecord, RequestProgress, file_stat, sha256_file
from .config import TrackingConfig
from .errors import ShotError, UsageError, UsdSkinError
from .flow import get_backend
from .frame_quality import ForwardBackwardFlow, FrameGuard
from .layer_writer import Provenance, SkinLayerWriter, check_output_path, default_output_path
from .plates import PlateSequence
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
    #: per-frame confidence in [0, 1] (``skinTracking:confidence``)
    confidence: list[float] = field(default_factory=list)
    #: frames reported with a warning, and those of them that fell back to the body
    flagged: list[int] = field(default_factory=list)
    fell_back: list[int] = field(default_factory=list)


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
    checkpoint_every: int = DEFAULT_EVERY,
    resume: bool = False,
    times: StageTimes | None = None,
    eq5_solver: str = "gauss-newton",
) -> TrackSummary:
    """Track every request in ``shot`` and write the skin layer to ``out``.

    ``overrides`` are :class:`~usdskin.config.TrackingConfig` fields that win over the
    layer's ``skinTracking:*`` values (the command line's flags). Every
    ``checkpoint_every`` frames (0: never) the progress is saved beside the output
    (:mod:`usdskin.checkpoint`); ``resume`` continues from such a checkpoint. ``times``
    collects seconds per stage; ``eq5_solver`` picks the Eq. 5 solver (``gauss-newton``
    or the paper's ``bfgs``).
    """
    ensure_schema_registered()
    TrackingConfig().replace(**(overrides or {}))  # a bad flag is a usage error, whatever the shot says
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every < 0:
        raise UsageError(f"--checkpoint-every must be an integer >= 0 (0: none), got {checkpoint_every}")
    reader = ShotReader(shot)  # a missing shot is reported as such, not as its missing output folder
    out = out or default_output_path(shot)
    check_output_path(out, shot)
    requests = [reader.read_request(p, overrides) for p in find_requests(reader.stage, shot, prims)]
    # the fingerprint hashes every layer file: only when a checkpoint may be written or read
    needed = resume or checkpoint_every > 0
    ckpt = Checkpoint(out, _fingerprint(reader, requests, out, sublayer, eq5_solver) if needed else {},
                      checkpoint_every)
    progress = [RequestProgress(r.prim_path, r.frames, [r.plates.path(f) for f in r.frames])
                for r in requests]
    restored: list[list[FrameRecord]] | None = None
    if resume:
        restored = ckpt.load(progress)
        if restored is None:
            log.info("no checkpoint in %s; starting from the first frame", ckpt.folder)
    elif ckpt.exists():
        log.info("an earlier run left a checkpoint in %s; starting over (--resume continues it)", ckpt.folder)
    writer = SkinLayerWriter(reader.stage, shot, out, sublayer=sublayer)
    try:
        summaries = [
            _track_request(reader, writer, req, i, progress, restored[i] if restored else [], ckpt, on_frame,
                           times if times is not None else StageTimes(), eq5_solver)
            for i, req in enumerate(requests)
        ]
        writer.commit()
    except UsdSkinError as exc:
        if ckpt.saved_at is not None:
            exc.args = (f"{exc}; {ckpt.hint()}",)
        raise
    except BaseException:
        if ckpt.saved_at is not None:
            log.info("%s", ckpt.hint())
        raise
    ckpt.remove()
    return TrackSummary(out, summaries)


def _fingerprint(reader: ShotReader, requests: list[Request], out: str, sublayer: bool, eq5: str) -> dict:
    """What a checkpoint must match to be resumed (see :mod:`usdskin.checkpoint`)."""
    reqs = {}
    for r in requests:
        tex = r.texture_asset.absolute if r.texture_asset is not None else None
        reqs[r.prim_path] = {
            "settings": dataclasses.asdict(r.config),
            "flow parameters": get_backend(r.config.flow).params(),
            "frames": [r.frames[0], r.frames[-1]],
            "points": len(r.skin.points_local),
            "texture": [tex, file_stat(tex) if tex else None],
        }
    return {
        "shot": os.path.abspath(reader.path),
        "shot layers": {p: sha256_file(p) for p in reader.layer_files()},
        "output": os.path.abspath(out),
        "sublayer": bool(sublayer),
        "eq5 solver": eq5,
        "requests": reqs,
    }


def _track_request(
    reader: ShotReader, writer: SkinLayerWriter, req: Request, index: int,
    progress: list[RequestProgress], restored: list[FrameRecord], ckpt: Checkpoint,
    on_frame: FrameCallback | None, times: StageTimes, eq5_solver: str,
) -> RequestSummary:
    cfg = req.config
    prog = progress[index]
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
    uses_flow = cfg.prediction == "flow" or (cfg.drift_correction and cfg.correction == "flow")
    checked = ForwardBackwardFlow(backend) if uses_flow else None
    tracker = SkinTracker(cfg, skin, texture.image, checked or backend, times=times)
    tracker.eq5_solver = eq5_solver
    tracker.constraint = _landmark_constraint(reader, req, cameras[first], rest, size, body0)
    guard = FrameGuard(tracker, uses_plate=cfg.drift_correction or cfg.prediction == "flow", flow=checked)
    parent = req.prim_path.rsplit("/", 1)
    out_prim = f"{parent[0]}/{parent[1]}_tracked"
    to_local = {f: reader.world_to_skin(req, f) for f in req.frames}
    provenance = Provenance(cfg, req.frames, req.body_path, req.camera_path, req.plates_asset,
                            req.texture_asset, req.texture_source, backend.params(),
                            req.landmark_vertices if tracker.constraint is not None else None)
    handle = writer.define(req.prim_path, out_prim, provenance, to_local)
    for rec in restored:  # frames tracked before the checkpoint, authored as they were
        writer.author_frame(handle, rec.frame, rec.points, rec.visible, rec.confidence)
    done = prog.done
    if 0 < done < len(req.frames):
        assert prog.state is not None and prog.prev_plate_frame is not None
        try:
            tracker.import_state(prog.state, req.plates.read(prog.prev_plate_frame))
        except ValueError as exc:
            raise UsageError(f"checkpoint {ckpt.folder} does not fit {req.prim_path}: {exc}") from None
        guard.reference = prog.reference
        log.info("%s: resuming after frame %d (%d of %d frames from the checkpoint)",
                 req.prim_path, req.frames[done - 1], done, len(req.frames))
    start = time.perf_counter()
    remaining = PlateSequence(req.plates.pattern, req.frames[done:], per_frame=req.plates.per_frame)
    total = len(req.frames)
    # decode time is recorded on the read-ahead thread, the wait for it on this one
    plates = remaining.iter_read_ahead(times=times) if done < total else iter(())
    for k in range(done, total):
        f, plate = next(plates)
        with times("body map"):
            body = body0 if k == 0 else BodySurface(reader.body_points(req, f), req.body_triangles)
        fin = FrameInput(f, cameras[f], body, plate)
        g = guard.start(fin) if k == 0 else guard.step(fin)
        res = g.result
        with times("usd write"):
            local = writer.write_frame(handle, f, res.points, res.visible, g.confidence)
        stats = (res.mean_correction, res.max_correction, float(res.visible.mean()))
        flag = 2 if g.fell_back else int(g.flagged)
        prog.add(FrameRecord(f, local, np.asarray(res.visible, bool), g.confidence, stats, flag))
        if g.flagged:
            action = "fell back to following the body" if g.fell_back else "kept the tracked result"
            log.warning("warning: %s frame %d: confidence %.2f, %s; %s",
                        req.prim_path, f, g.confidence, "; ".join(g.problems), action)
        if on_frame is not None:
            on_frame(req.prim_path, k + 1, total, res)
        if ckpt.due(k + 1, total):
            prog.state, prog.prev_plate_frame, prog.reference = tracker.export_state(), f, guard.reference
            ckpt.save(progress)
    if ckpt.every > 0 and index + 1 < len(progress) and prog.pending:
        prog.state = None  # finished: later requests may take long, keep this one's frames
        ckpt.save(progress)
    seconds = time.perf_counter() - start
    corrections = [s[0] for s in prog.stats[1:]]
    return RequestSummary(
        prim=req.prim_path,
        output_prim=out_prim,
        frames=total,
        seconds=seconds,
        mean_correction_px=float(np.mean(corrections)) if corrections else 0.0,
        max_correction_px=max((s[1] for s in prog.stats[1:]), default=0.0),
        visible_fraction=sum(s[2] for s in prog.stats) / total,
        corrections=corrections,
        confidence=list(prog.confidence),
        flagged=prog.flagged,
        fell_back=prog.fell_back,
    )


def _landmark_constraint(reader: ShotReader, req: Request, camera, rest: np.ndarray, size: tuple[int, int],
                         body0: BodySurface):
    """The eyelid-margin constraint of ``req`` (:mod:`usdskin.landmarks`), or ``None`` without a model."""
    cfg = req.config
    if cfg.landmarks_model is None:
        return None
    from .landmarks.constraint import MarginConstraint
    from .landmarks.model import LandmarkModel

    model = LandmarkModel.load(cfg.landmarks_model)
    if tuple(model.image_size) != tuple(size):
        raise UsageError(f"{cfg.landmarks_model}: trained on {model.image_size[0]} x {model.image_size[1]} "
                         f"plates, the plates of {req.prim_path} are {size[0]} x {size[1]}")
    uv0, _ = camera.project(rest)
    tri, bary, _ = body_coordinates(body0, rest)
    try:
        return MarginConstraint(model, req.landmark_vertices, uv0, req.skin.triangulation.triangles,
                                cfg.landmarks_radius, tri, bary)
    except ValueError as exc:
        raise ShotError(f"{reader.path}: {req.prim_path}: skinTracking:landmarks:vertexIndices: "
                        f"{exc}") from None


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
