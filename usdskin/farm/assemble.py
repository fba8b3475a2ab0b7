"""The farm's assemble step: the chunk clips of one run stitched into the skin layer.

``usdskin assemble`` runs once per shot after every ``usdskin track-chunk`` task of the job,
so its start-up adds to the job's wall time; it reads the shot and the clips and writes the
layer, and imports none of the tracking (docs/farm.md).
"""

from __future__ import annotations

import os
import time

from usdskin.errors import UsageError
from usdskin.runs.run_files import OutputLock, remove_stale
from usdskin.runs.run_record import (
    DEFAULT_LEAD_IN,
    RequestSummary,
    TrackSummary,
    output_prim,
    provenance,
    read_requests,
    run_fingerprint,
)
from usdskin.usd.clips import ClipInfo, blend_chunks, manifest_path, read_clip_info, write_manifest
from usdskin.usd.layer_writer import SkinLayerWriter, check_output_path, default_output_path
from usdskin.usd.shot_reader import Request, ShotReader


def assemble_shot(
    shot: str,
    clip_dir: str,
    out: str | None = None,
    *,
    prims: list[str] | None = None,
    overrides: dict[str, object] | None = None,
    lead_in: int = DEFAULT_LEAD_IN,
    sublayer: bool = True,
) -> TrackSummary:
    """Stitch the chunk clips of :func:`usdskin.pipeline.track_chunk` into the skin layer ``out``.

    The chunks must tile each request's frames exactly and carry this run's fingerprint
    (same shot, settings and plates), else nothing is written. Where chunk ``k`` tracked
    lead-in frames, those frames are the linear blend of chunk ``k-1`` (weight falling to
    0) and chunk ``k`` (rising), written as a blend clip: the points have no step at a
    chunk boundary larger than ``1 / (lead_in + 1)`` of the two chunks' disagreement.
    """
    reader, requests = read_requests(shot, prims, overrides)
    out = out or default_output_path(shot)
    check_output_path(out, shot)
    with OutputLock(out):
        remove_stale(os.path.dirname(os.path.abspath(out)), os.path.splitext(os.path.basename(out))[0])
        return _assemble(reader, requests, shot, os.path.abspath(clip_dir), out, lead_in, sublayer)


def _assemble(reader: ShotReader, requests: list[Request], shot: str, clip_dir: str, out: str, lead_in: int,
              sublayer: bool) -> TrackSummary:
    """:func:`assemble_shot` once it holds the output's lock."""
    writer = SkinLayerWriter(reader.stage, reader.source, out, sublayer=sublayer)
    summaries = []
    for req in requests:
        start = time.perf_counter()
        out_prim = output_prim(req)
        fp = run_fingerprint(reader, req, lead_in)
        chunks = _find_chunks(clip_dir, req, out_prim, fp)
        handle = writer.define(req.prim_path, out_prim, provenance(req), {})
        clips = blend_chunks(chunks, clip_dir, out_prim, fp)
        writer.stitch_clips(handle, clips, req.frames[-1],
                            write_manifest(manifest_path(clip_dir, out_prim), out_prim))
        summaries.append(RequestSummary(req.prim_path, out_prim, len(req.frames), time.perf_counter() - start,
                                        0.0, 0.0, 0.0))
    writer.commit()
    return TrackSummary(out, summaries)


def _find_chunks(clip_dir: str, req: Request, out_prim: str, fp: str) -> list[ClipInfo]:
    """This run's chunk clips of ``out_prim``, in frame order; they must tile its frames
    (of two clips starting at the same frame, the newer is taken)."""
    starting: dict[int, ClipInfo] = {}
    stale = 0
    names = sorted(os.listdir(clip_dir)) if os.path.isdir(clip_dir) else []
    for name in names:
        if not name.endswith(".usdc") or ".frames." not in name:
            continue
        info = read_clip_info(os.path.join(clip_dir, name))
        if info is None or info.prim != out_prim:
            continue
        if info.fingerprint != fp:
            stale += 1
            continue
        old = starting.get(info.first)
        if old is None or os.path.getmtime(info.path) >= os.path.getmtime(old.path):
            starting[info.first] = info
    chunks: list[ClipInfo] = []
    expect = req.frames[0]
    while expect in starting and starting[expect].last <= req.frames[-1]:
        chunks.append(starting[expect])
        if chunks[-1].last == req.frames[-1]:
            return chunks
        expect = chunks[-1].last + 1
    why = f" ({stale} clips there were made by another run: other settings, shot or plates)" if stale else ""
    raise UsageError(f"{clip_dir}: no clip of {out_prim} from frame {expect} on for this run{why}; "
                     f"run its `usdskin track-chunk` task first")
