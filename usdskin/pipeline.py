"""The one way through the data: shot in -> camera, body, plates -> flow -> correction ->
reconstruction -> layer out. Only this module connects the stages."""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from usdskin.config import RunOptions, TrackingConfig
from usdskin.errors import ShotError, UsageError, UsdSkinError
from usdskin.flow.cache import CachedFlow, compute_vectors
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.raster import facing_triangles
from usdskin.geometry.refine import RefinedSkin, refine_skin
from usdskin.media.texture import Texture, bake_texture, load_texture
from usdskin.registration.reference_alignment import (
    REACH,
    ReferenceAlignment,
    align_in_plate,
    align_to_body,
    fit_rigid,
    slide_reach_px,
)
from usdskin.runs.checkpoint import (
    DEFAULT_EVERY,
    Checkpoint,
    CheckpointError,
    FrameRecord,
    RequestProgress,
)
from usdskin.runs.run_files import OutputLock, check_own_folder, remove_stale
from usdskin.runs.run_record import (
    DEFAULT_LEAD_IN,
    RequestSummary,
    TrackSummary,
    chunk_frames,
    fingerprint,
    flow_backend,
    output_prim,
    provenance,
    read_requests,
    run_fingerprint,
)
from usdskin.runs.timing import StageTimes
from usdskin.tracking.frame_quality import ForwardBackwardFlow, FrameGuard, GuardedFrame
from usdskin.tracking.tracker import FrameInput, FrameResult, SkinMesh, SkinTracker, body_coordinates
from usdskin.usd.clips import (
    ClipStream,
    ClipWriter,
    FrameSample,
    auto_clip_frames,
    clip_folder,
    clip_name,
    manifest_path,
    read_clip_info,
)
from usdskin.usd.layer_writer import (
    Provenance,
    SkinLayerWriter,
    TrackedPrim,
    check_output_path,
    default_output_path,
    local_points,
)
from usdskin.usd.schema import ensure_schema_registered
from usdskin.usd.shot_reader import Request, ShotReader, find_requests

log = logging.getLogger("usdskin")

#: The reference skin lies on the body at the first frame when no vertex is farther from it
#: than this fraction of the skin's size; a reference farther off is aligned to the body first
#: (:mod:`usdskin.registration.reference_alignment`), and must lie this close once rigidly aligned.
ON_BODY_TOLERANCE = 0.01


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
    clip_frames: int | None = None,
    vectors: str | None = None,
) -> TrackSummary:
    """Track every request in ``shot`` and write the skin layer to ``out``.

    ``overrides`` are :class:`~usdskin.config.TrackingConfig` fields that win over the
    layer's ``skinTracking:*`` values (the command line's flags). Every
    ``checkpoint_every`` frames (0: never) the progress is saved beside the output
    (:mod:`usdskin.runs.checkpoint`); ``resume`` continues from such a checkpoint. ``times``
    collects seconds per stage. ``clip_frames`` > 0 streams the time samples to value clips
    of that many frames (:mod:`usdskin.usd.clips`), 0 writes them all into the output layer,
    None picks by the shot's length (:func:`~usdskin.usd.clips.auto_clip_frames`). ``vectors``
    is a motion-vector cache folder (``usdskin vectors``) that the flow predictor reads.
    """
    ensure_schema_registered()
    RunOptions(checkpoint_every=checkpoint_every, clip_frames=clip_frames, vectors=vectors)
    TrackingConfig().replace(**(overrides or {}))  # a bad setting is a usage error, whatever the shot says
    reader = ShotReader(shot)  # a missing shot is reported as such, not as its missing output folder
    out = out or default_output_path(shot)
    check_output_path(out, shot)
    with OutputLock(out):  # a second run on this output is refused until this one ends
        return _track_locked(reader, shot, out, prims, overrides, sublayer, on_frame, checkpoint_every,
                             resume, times if times is not None else StageTimes(), clip_frames, vectors)


def _track_locked(reader: ShotReader, shot: str, out: str, prims: list[str] | None,
                  overrides: dict[str, object] | None, sublayer: bool, on_frame: FrameCallback | None,
                  checkpoint_every: int, resume: bool, times: StageTimes,
                  clip_frames: int | None, vectors: str | None) -> TrackSummary:
    """:func:`track_shot` once it holds the output's lock."""
    clips = clip_folder(out)
    if check_own_folder(clips, "clip folder"):
        remove_stale(clips)  # staging folders and clip temporaries of killed runs
    remove_stale(os.path.dirname(os.path.abspath(out)), os.path.splitext(os.path.basename(out))[0])
    requests = [reader.read_request(p, overrides) for p in find_requests(reader.stage, shot, prims)]
    # the fingerprint hashes every layer file: only when a checkpoint may be written or read
    needed = resume or checkpoint_every > 0
    ckpt = Checkpoint(out, fingerprint(reader, requests, out, sublayer) if needed else {},
                      checkpoint_every)
    ckpt.check()
    progress = [RequestProgress(r.prim_path, r.frames, [r.plates.path(f) for f in r.frames],
                                len(r.skin.points_local), len(r.body_triangles)) for r in requests]
    restored: list[Iterator[FrameRecord]] | None = None
    if resume:
        restored = ckpt.load(progress)
        if restored is None:
            log.info("no checkpoint in %s; starting from the first frame", ckpt.folder)
    elif ckpt.exists():
        log.info("an earlier run left a checkpoint in %s; starting over (--resume continues it)", ckpt.folder)
    writer = SkinLayerWriter(reader.stage, reader.source, out, sublayer=sublayer)
    try:
        summaries = [
            _track_request(reader, writer, req, i, progress, restored[i] if restored else [], ckpt, on_frame,
                           times, clip_frames, vectors)
            for i, req in enumerate(requests)
        ]
        writer.commit()
    except CheckpointError:  # the checkpoint itself is at fault: nothing of it to resume
        writer.discard()
        raise
    except UsdSkinError as exc:
        writer.discard()
        if ckpt.saved_at is not None:
            exc.args = (f"{exc}; {ckpt.hint()}",)
        raise
    except BaseException:
        writer.discard()
        if ckpt.saved_at is not None:
            log.info("%s", ckpt.hint())
        raise
    ckpt.remove()
    return TrackSummary(out, summaries)


@dataclass
class _Run:
    """One request set up for tracking: everything the frame loop needs."""

    req: Request
    tracker: SkinTracker
    guard: FrameGuard
    cameras: dict
    body0: BodySurface
    out_prim: str
    provenance: Provenance
    #: the reference's vertex count: the first rows of the (refined) tracked skin
    original: int
    vectors: CachedFlow | None = None


def _setup(reader: ShotReader, req: Request, frames: list[int], times: StageTimes,
           vectors: str | None = None) -> _Run:
    """Camera of each of ``frames``, texture, tracker and guard of ``req`` (the request's
    first frame is always set up: the tracker starts from the rest pose there).
    ``vectors``: a motion-vector cache folder for the flow predictor (:mod:`usdskin.flow.cache`)."""
    cfg = req.config
    size = req.plates.check()
    if req.flow_scale_chosen and cfg.flow_scale < 1.0:
        log.info("%s: %dx%d plates: registering at flow scale %g, chosen from the plate size "
                 "(--set flow_scale=1: full resolution)", req.prim_path, size[0], size[1], cfg.flow_scale)
    first = req.frames[0]
    cameras = {f: reader.camera(req.camera_path, f, size) for f in sorted({first, *frames})}
    rest = reader.skin_world_points(req, first)
    if req.body_deformation:
        log.info("%s: body %s: %s", req.prim_path, req.body_path, req.body_deformation)
    body0 = BodySurface(reader.body_points(req, first), req.body_triangles)
    reference, aligned = rest, _align_to_body(reader, req, body0, rest)
    if aligned is not None:
        rest = aligned.points
    plate0 = req.plates.read(first)
    texture = _texture(req, cameras[first], rest, plate0)
    fine = refine_skin(rest, req.skin.triangulation.triangles, texture.st_to_texel(req.skin.corner_st),
                       cameras[first].project(rest)[0], body0, cfg.refine_edge)
    alignment = None
    if aligned is not None:
        fine, alignment = _align_in_plate(reader, req, reference, aligned, fine, texture.image,
                                          FrameInput(first, cameras[first], body0, plate0))
    if fine.levels:
        log.debug("%s: tracking %d vertices (%d split levels) for the %d of the reference",
                 req.prim_path, len(fine.points), fine.levels, fine.original)
    skin = SkinMesh(fine.points, fine.triangles, fine.corner_texel, cameras[first].project(fine.points)[0])
    backend = flow_backend(cfg)
    cache = None
    if vectors is not None and cfg.prediction == "flow" and backend.dense:
        cache = backend = CachedFlow(backend, vectors, req.frames, req.plates.identity,
                                     req.plates.lens)
    elif vectors is not None:
        log.info("%s: the motion-vector cache serves only the flow predictor of a dense backend; "
                 "not used (prediction %s, flow %s)", req.prim_path, cfg.prediction, cfg.flow)
    uses_flow = cfg.prediction == "flow" or (cfg.drift_correction and cfg.correction == "flow")
    checked = ForwardBackwardFlow(backend) if uses_flow else None
    tracker = SkinTracker(cfg, skin, texture.image, checked or backend, times=times)
    tracker.eq5_solver = cfg.eq5_solver
    # on the skin the tracker works on: the reference's vertices first, so the binding holds
    tracker.constraint = _landmark_constraint(reader, req, cameras[first], fine.points, fine.triangles, size,
                                              body0)
    guard = FrameGuard(tracker, uses_plate=cfg.drift_correction or cfg.prediction == "flow", flow=checked)
    prov = provenance(req)
    if alignment is not None:
        prov = dataclasses.replace(prov, reference_alignment=alignment.record())
    return _Run(req, tracker, guard, cameras, body0, output_prim(req), prov, fine.original, cache)


def _track_frames(reader: ShotReader, run: _Run, frames: list[int], times: StageTimes, *,
                  start: bool) -> Iterator[tuple[int, GuardedFrame]]:
    """Track ``frames`` in order, reading plates ahead; ``start``: the first of them is the
    request's first frame (the rest pose), else the tracker continues from its state."""
    req = run.req
    plates = req.plates.subset(frames)
    stream = plates.iter_read_ahead(times=times)  # decode time on the read-ahead thread
    for k in range(len(frames)):
        f, plate = next(stream)
        if run.vectors is not None:
            run.vectors.bind(f, plate)
        with times("body map"):
            body = run.body0 if f == req.frames[0] else run.body0.moved(reader.body_points(req, f))
            occ = reader.occluder_points(req, f)
            occluders = None if occ is None else BodySurface(occ, req.occluder_triangles, name="occluders")
        fin = FrameInput(f, run.cameras[f], body, plate, occluders)
        g = run.guard.start(fin) if start and k == 0 else run.guard.step(fin)
        # the tracker works on the refined skin; the reference's vertices come first
        yield f, dataclasses.replace(g, result=g.result.head(run.original))


def _warn(prim: str, f: int, g: GuardedFrame) -> None:
    if g.flagged:
        action = "fell back to following the body" if g.fell_back else "kept the tracked result"
        log.warning("warning: %s frame %d: confidence %.2f, %s; %s",
                    prim, f, g.confidence, "; ".join(g.problems), action)


def _track_request(
    reader: ShotReader, writer: SkinLayerWriter, req: Request, index: int,
    progress: list[RequestProgress], restored: Iterable[FrameRecord], ckpt: Checkpoint,
    on_frame: FrameCallback | None, times: StageTimes, clip_frames: int | None,
    vectors: str | None,
) -> RequestSummary:
    prog = progress[index]
    run = _setup(reader, req, req.frames, times, vectors)
    tracker, guard, out_prim = run.tracker, run.guard, run.out_prim
    to_local = {f: reader.world_to_skin(req, f) for f in req.frames}
    handle = writer.define(req.prim_path, out_prim, run.provenance, to_local)
    block = auto_clip_frames(len(req.frames)) if clip_frames is None else clip_frames
    sink: _Sink = (_ClipSink(writer, handle, req.frames, block) if block > 0 else _LayerSink(writer, handle))
    for rec in restored:  # frames tracked before the checkpoint, authored as they were
        sink.add(FrameSample(rec.frame, rec.points, rec.visible, rec.confidence))
    done = prog.done
    if 0 < done < len(req.frames):
        assert prog.state is not None and prog.prev_plate_frame is not None
        prev_plate = req.plates.read(prog.prev_plate_frame)
        if run.vectors is not None:
            run.vectors.bind(prog.prev_plate_frame, prev_plate)
        try:
            tracker.import_state(prog.state, prev_plate)
        except ValueError as exc:
            ckpt.damaged(f"its tracker state does not fit {req.prim_path}: {exc}")
        guard.reference = prog.reference
        log.info("%s: resuming after frame %d (%d of %d frames from the checkpoint)",
                 req.prim_path, req.frames[done - 1], done, len(req.frames))
    start = time.perf_counter()
    total = len(req.frames)
    frames = _track_frames(reader, run, req.frames[done:], times, start=done == 0) if done < total else ()
    for k, (f, g) in enumerate(frames, start=done):
        res = g.result
        with times("usd write"):
            local = local_points(to_local[f], res.points)
            sink.add(FrameSample(f, local, np.asarray(res.visible, bool), g.confidence))
        stats = (res.mean_correction, res.max_correction, float(res.visible.mean()))
        flag = 2 if g.fell_back else int(g.flagged)
        # without checkpoints nothing reads the records back: keep only the per-frame figures
        prog.add(FrameRecord(f, local, np.asarray(res.visible, bool), g.confidence, stats, flag),
                 pending=ckpt.every > 0)
        _warn(req.prim_path, f, g)
        if on_frame is not None:
            on_frame(req.prim_path, k + 1, total, res)
        if ckpt.due(k + 1, total):
            prog.state, prog.prev_plate_frame, prog.reference = tracker.export_state(), f, guard.reference
            ckpt.save(progress)
    sink.close()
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


class _Sink:
    """Where a request's frames go: the output layer itself, or value clips."""

    def add(self, sample: FrameSample) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Called after the last frame."""


class _LayerSink(_Sink):
    def __init__(self, writer: SkinLayerWriter, handle: TrackedPrim) -> None:
        self.writer, self.handle = writer, handle

    def add(self, sample: FrameSample) -> None:
        self.writer.author_frame(self.handle, sample.frame, sample.points, sample.visible, sample.confidence)


class _ClipSink(_Sink):
    def __init__(self, writer: SkinLayerWriter, handle: TrackedPrim, frames: list[int], block: int) -> None:
        self.writer, self.handle = writer, handle
        self.folder = clip_folder(writer.out_path)
        self.stream = ClipStream(self.folder, handle.path, frames, block, staged=writer.staged,
                                 made=writer.made_folders)

    def add(self, sample: FrameSample) -> None:
        self.stream.add(sample)

    def close(self) -> None:
        clips = self.stream.close()
        self.writer.stitch_clips(self.handle, clips, self.stream.blocks[-1][-1],
                                 manifest_path(self.folder, self.handle.path))


def _landmark_constraint(reader: ShotReader, req: Request, camera, rest: np.ndarray, triangles: np.ndarray,
                         size: tuple[int, int], body0: BodySurface):
    """The eyelid-margin constraint of ``req`` (:mod:`usdskin.landmarks`), or ``None`` without a model."""
    cfg = req.config
    if cfg.landmarks_model is None:
        return None
    from usdskin.landmarks.constraint import MarginConstraint
    from usdskin.landmarks.model import LandmarkModel

    model = LandmarkModel.load(cfg.landmarks_model)
    if tuple(model.image_size) != tuple(size):
        raise UsageError(f"{cfg.landmarks_model}: trained on {model.image_size[0]} x {model.image_size[1]} "
                         f"plates, the plates of {req.prim_path} are {size[0]} x {size[1]}")
    uv0, _ = camera.project(rest)
    tri, bary, _ = body_coordinates(body0, rest)
    try:
        return MarginConstraint(model, req.landmark_vertices, uv0, triangles, cfg.landmarks_radius, tri, bary)
    except ValueError as exc:
        raise ShotError(f"{reader.path}: {req.prim_path}: skinTracking:landmarks:vertexIndices: "
                        f"{exc}") from None


def _align_to_body(reader: ShotReader, req: Request, body: BodySurface, rest: np.ndarray) -> _Aligned | None:
    """``None`` when the reference lies on the body at the first frame (the contract's case);
    else its rigid 3D alignment to the body (:func:`~usdskin.registration.reference_alignment.align_to_body`).

    Raises ``ShotError`` naming the distance when the settings ask for the strict contract
    (``reference_alignment`` ``strict``), when the reference is too far off to align
    (:data:`~usdskin.registration.reference_alignment.REACH`) or, once aligned, still off the body by more
    than :data:`ON_BODY_TOLERANCE` of its size (it does not have this body's shape)."""
    _, _, dist = body_coordinates(body, rest)
    scale = float(np.ptp(rest, axis=0).max()) or 1.0
    worst = float(dist.max())
    if worst <= ON_BODY_TOLERANCE * scale:
        return None
    where = (f"{reader.path}: {req.prim_path}: reference points lie up to {worst:.4g} scene units off the "
             f"body {req.body_path} at frame {req.frames[0]}")
    if req.config.reference_alignment == "strict":
        raise ShotError(f"{where} (skinTracking:referenceAlignment is strict: the reference must lie on "
                        f"the body, within {ON_BODY_TOLERANCE * scale:.4g}, {ON_BODY_TOLERANCE:.0%} of the "
                        "skin's size)")
    if worst > REACH * scale:
        raise ShotError(f"{where}: too far to align (at most {REACH * scale:.4g}, {REACH:.0%} of the skin's "
                        f"size); place the reference on the body, or check the frame range and its transform")
    fit = align_to_body(rest, body)
    if fit.residual > ON_BODY_TOLERANCE * scale:
        raise ShotError(f"{where}: aligned rigidly to the body they still lie up to {fit.residual:.4g} "
                        f"off it (at most {ON_BODY_TOLERANCE * scale:.4g}, {ON_BODY_TOLERANCE:.0%} of the "
                        f"skin's size): the reference does not fit the body's shape")
    return _Aligned(worst, fit.points, fit.residual, ON_BODY_TOLERANCE * scale, scale)


@dataclass(frozen=True)
class _Aligned:
    """A reference aligned to the body in 3D: how far off it was, where it went, how well it fits."""

    off_body: float
    points: np.ndarray
    residual: float
    tolerance: float
    #: the reference's size (scene units), which :data:`ON_BODY_TOLERANCE` is a fraction of
    size: float


def _align_in_plate(reader: ShotReader, req: Request, reference: np.ndarray, aligned: _Aligned,
                    fine: RefinedSkin, texture: np.ndarray, first: FrameInput
                    ) -> tuple[RefinedSkin, ReferenceAlignment]:
    """The plate stage of the registration step on the skin the tracker works on (a texture
    baked from the first plate cannot place the skin along the body: the 3D fit is kept), and
    the info line that says what the step did."""
    plate = None
    if req.texture_source != "baked":
        uv = first.camera.project(fine.points)[0]
        skin = SkinMesh(fine.points, fine.triangles, fine.corner_texel, uv)
        backend = flow_backend(req.config.at_plate_size(first.camera.width, first.camera.height))
        plate = align_in_plate(req.config, skin, texture, first, backend,
                               slide_reach_px(aligned.off_body, aligned.size, uv))
        if not plate.seen.any():
            raise ShotError(f"{reader.path}: {req.prim_path}: the reference, aligned to the body "
                            f"{req.body_path}, has no vertex the camera sees at frame {first.frame}: "
                            f"nothing in the plate to align it along the body with")
        fine = dataclasses.replace(fine, points=plate.points)
    done = fine.points[:fine.original]
    motion = fit_rigid(reference, done)
    out = ReferenceAlignment(aligned.off_body, motion, done.mean(axis=0) - reference.mean(axis=0),
                             aligned.residual, aligned.tolerance, plate)
    if plate is None:
        along = "no texture given, so its slide along the body is the 3D fit's"
    elif plate.kept:
        along = (f"the first plate slid it {plate.slide_px:.2f} px along the body (atlas agreement "
                 f"{plate.start_agreement:.3f} -> {plate.agreement:.3f})")
    else:
        along = (f"the first plate left it where the 3D fit put it (atlas agreement "
                 f"{plate.start_agreement:.3f} there, {plate.agreement:.3f} where the registration would "
                 f"move it)")
    shift = out.centroid_shift
    log.info("%s: reference up to %.4g scene units off the body at frame %d; aligned: rotated %.2f deg, "
             "centroid moved %.4g scene units (%.4g, %.4g, %.4g); residual off the body after the rigid fit "
             "%.4g (at most %.4g); %s", req.prim_path, aligned.off_body, first.frame, motion.angle_deg,
             float(np.linalg.norm(shift)), *shift, aligned.residual, aligned.tolerance, along)
    return fine, out


def _texture(req: Request, camera, rest: np.ndarray, first_plate: np.ndarray) -> Texture:
    if req.texture_asset is not None:
        return load_texture(req.texture_asset.absolute, req.texture_space)
    tris = req.skin.triangulation.triangles
    uv, depth = camera.project(rest)
    front = facing_triangles(uv, tris, np.ones(len(uv), bool))  # the tracker's own paint test
    side = min(4096, max(camera.width, camera.height))
    log.info("%s: no texture given; baking a %dx%d atlas from the first plate", req.prim_path, side, side)
    return bake_texture(
        req.skin.corner_st, uv[tris], depth[tris], first_plate, (side, side), enabled=front
    )


# ------------------------------------------------------------------ farm tasks
@dataclass
class ChunkSummary:
    prim: str
    clip: str
    frames: int
    seconds: float
    reused: bool


def shot_vectors(
    shot: str, folder: str, chunk: tuple[int, int] | None = None, *,
    prims: list[str] | None = None, overrides: dict[str, object] | None = None,
) -> tuple[int, int]:
    """Fill the motion-vector cache ``folder`` for frames ``chunk`` (default: all) of every
    request's flow backend; returns ``(computed, reused)`` entries. A farm task."""
    _, requests = read_requests(shot, prims, overrides)
    done = reused = 0
    seen: set[tuple[str, str, float]] = set()
    for req in requests:
        backend = flow_backend(req.config)  # what the tracker will ask for, at its flow scale
        key = (req.plates.path(req.frames[0]), req.config.flow, req.config.flow_scale)
        if key in seen or not backend.dense:
            continue
        seen.add(key)
        req.plates.check()
        wanted = req.frames if chunk is None else chunk_frames(req, chunk)
        d, r = compute_vectors(backend, req.frames, req.plates.read,
                               req.plates.identity, folder, wanted,
                               req.plates.lens)
        done, reused = done + d, reused + r
    return done, reused


def track_chunk(
    shot: str,
    clip_dir: str,
    chunk: tuple[int, int],
    *,
    prims: list[str] | None = None,
    overrides: dict[str, object] | None = None,
    lead_in: int = DEFAULT_LEAD_IN,
    times: StageTimes | None = None,
    vectors: str | None = None,
) -> list[ChunkSummary]:
    """Track frames ``chunk`` (inclusive) of every request into one clip layer each in
    ``clip_dir``, for :func:`usdskin.farm.assemble.assemble_shot` to stitch; a farm task.

    A chunk that starts after the request's first frame starts from the rest pose carried
    by the body (the default tracker's state between frames is only each vertex's
    body-surface point) ``lead_in`` frames early: the registration against the atlas
    finds the slide again in those frames, which the clip also holds for blending. A clip
    already in ``clip_dir`` for the same chunk and run fingerprint is reused, so a retried
    task costs nothing; a killed task leaves no clip (it is written by rename).
    """
    if isinstance(lead_in, bool) or not isinstance(lead_in, int) or lead_in < 0:
        raise UsageError(f"--lead-in must be an integer >= 0, got {lead_in}")
    reader, requests = read_requests(shot, prims, overrides)
    if not os.path.isdir(clip_dir):
        os.makedirs(clip_dir, exist_ok=True)
    remove_stale(clip_dir)  # what killed tasks of this host left (tasks of other hosts share it)
    times = times if times is not None else StageTimes()
    out: list[ChunkSummary] = []
    if not any(chunk_frames(r, chunk) for r in requests):
        raise UsageError(f"--chunk {chunk[0]}:{chunk[1]} holds none of the frames of {shot}")
    for req in requests:
        own = chunk_frames(req, chunk)
        if not own:  # a request with a shorter range than the shot's
            continue
        out_prim = output_prim(req)
        fp = run_fingerprint(reader, req, lead_in)
        path = os.path.join(os.path.abspath(clip_dir), clip_name(out_prim, own[0], own[-1]))
        info = read_clip_info(path)
        if info is not None and (info.fingerprint, info.first, info.last) == (fp, own[0], own[-1]):
            log.info("%s: frames %d-%d already tracked in %s; reused", req.prim_path, own[0], own[-1], path)
            out.append(ChunkSummary(req.prim_path, path, len(own), 0.0, True))
            continue
        i0 = req.frames.index(own[0])
        begin = max(0, i0 - lead_in)
        frames = req.frames[begin:i0 + len(own)]
        run = _setup(reader, req, frames, times, vectors)
        clip = ClipWriter(path, out_prim, own[0], own[-1], lead_in=i0 - begin, fingerprint=fp)
        start = time.perf_counter()
        if begin > 0:  # the rest pose at the first frame, then straight to the lead-in
            next(_track_frames(reader, run, req.frames[:1], times, start=True))
        for f, g in _track_frames(reader, run, frames, times, start=begin == 0):
            _warn(req.prim_path, f, g)
            local = local_points(reader.world_to_skin(req, f), g.result.points)
            clip.add(FrameSample(f, local, np.asarray(g.result.visible, bool), g.confidence))
        clip.save()
        out.append(ChunkSummary(req.prim_path, path, len(own), time.perf_counter() - start, False))
    return out
