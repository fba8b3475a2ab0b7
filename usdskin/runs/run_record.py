"""What a run is, without the tracking: the requests a shot holds, the prim and provenance the
run writes, and the fingerprints that tie a checkpoint or a farm chunk to its run.

The tracking (:mod:`usdskin.pipeline`) and the farm's assemble step (:mod:`usdskin.farm.assemble`)
both need these. They live apart from the pipeline so that the assemble step, which runs
after every chunk of a job and so adds to its wall time, does not import the tracker, numba
and the rest of the numerical core (~0.5 s of every assemble task's start-up).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field

from usdskin.config import TrackingConfig
from usdskin.flow import FlowBackend, get_backend
from usdskin.flow.reduced import ReducedResolution
from usdskin.runs.checkpoint import file_stat, plain
from usdskin.usd.layer_writer import Provenance
from usdskin.usd.schema import ensure_schema_registered
from usdskin.usd.shot_reader import Request, ShotReader, find_requests

#: Frames tracked before a farm chunk's first frame, from the body, so that the registration
#: against the atlas has converged when the chunk's own frames begin; they are blended with
#: the previous chunk's last frames by :func:`usdskin.farm.assemble.assemble_shot`. Each frame's
#: registration finds only part of a slide accumulated since the first frame: on the finger
#: example the farm result's 2D RMSE is 8.1 px off the single-process run's with no lead-in,
#: 2.2 px with 2, 0.12 px with 4 and 0.002 px with 8 (docs/farm.md).
DEFAULT_LEAD_IN = 8
#: Raised whenever a change makes the same settings track differently (the commit that raises it
#: says which change). It is part of every checkpoint's and farm
#: chunk's fingerprint, so that a resumed run or an assembled job never mixes frames of two.
RESULTS_REVISION = 2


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


def read_requests(shot: str, prims: list[str] | None = None, overrides: dict[str, object] | None = None
                  ) -> tuple[ShotReader, list[Request]]:
    """The shot's reader and its tracking requests (``prims``: only these reference meshes),
    with ``overrides`` of :class:`~usdskin.config.TrackingConfig` fields winning over the
    layer's values. A bad override is a usage error whatever the shot says."""
    ensure_schema_registered()
    TrackingConfig().replace(**(overrides or {}))
    reader = ShotReader(shot)
    return reader, [reader.read_request(p, overrides) for p in find_requests(reader.stage, shot, prims)]


def shot_frame_range(shot: str, *, prims: list[str] | None = None,
                     overrides: dict[str, object] | None = None) -> tuple[int, int]:
    """First and last frame that any request of ``shot`` tracks (what a farm job splits)."""
    _, requests = read_requests(shot, prims, overrides)
    return min(r.frames[0] for r in requests), max(r.frames[-1] for r in requests)


def output_prim(req: Request) -> str:
    """The tracked prim's path: the reference's, with ``_tracked`` appended."""
    parent = req.prim_path.rsplit("/", 1)
    return f"{parent[0]}/{parent[1]}_tracked"


def provenance(req: Request) -> Provenance:
    """What the applied schema records of the run that tracked ``req``."""
    # a landmarks model is used whenever one is given (see pipeline._landmark_constraint)
    bound = req.landmark_vertices if req.config.landmarks_model is not None else None
    lens = req.plates.lens.record if req.plates.lens is not None else None
    return Provenance(req.config, req.frames, req.body_path, req.camera_path, req.plates_asset,
                      req.texture_asset, req.texture_source, get_backend(req.config.flow).params(), bound,
                      plates_space=req.plates.space, texture_space=req.texture_space,
                      lens=lens, undistort_map=req.undistort_map)


def flow_backend(cfg: TrackingConfig) -> FlowBackend:
    """The run's flow backend, at its flow scale (resolved: :meth:`TrackingConfig.at_plate_size`)."""
    assert cfg.flow_scale > 0.0, "resolve the automatic flow scale from the plate size first"
    backend = get_backend(cfg.flow)
    return ReducedResolution(backend, cfg.flow_scale) if cfg.flow_scale < 1.0 else backend


def fingerprint(reader: ShotReader, requests: list[Request], out: str, sublayer: bool) -> dict:
    """What a checkpoint must match to be resumed (see :mod:`usdskin.runs.checkpoint`)."""
    reqs = {}
    for r in requests:
        tex = r.texture_asset.absolute if r.texture_asset is not None else None
        reqs[r.prim_path] = {
            "settings": dataclasses.asdict(r.config),
            "flow parameters": get_backend(r.config.flow).params(),
            "frames": [r.frames[0], r.frames[-1]],
            "points": len(r.skin.points_local),
            "texture": [tex, file_stat(tex) if tex else None],
            "lens": r.plates.lens.record if r.plates.lens is not None else None,
            "undistort map": [file_stat(p) for p in sorted(set(r.plates.lens.lenses.values()))]
            if r.undistort_map is not None and r.plates.lens is not None else None,
        }
        named = (("plates", r.plates.space), ("texture", r.texture_space))
        spaces = {k: dataclasses.asdict(s) for k, s in named if s is not None}
        if spaces:  # a changed $OCIO changes the pixels the tracker reads
            reqs[r.prim_path]["colour spaces"] = spaces
    return {
        "shot": reader.source,
        "shot layers": reader.layer_hashes(),
        "output": os.path.abspath(out),
        "sublayer": bool(sublayer),
        "results revision": RESULTS_REVISION,
        "requests": reqs,
    }


def run_fingerprint(reader: ShotReader, req: Request, lead_in: int) -> str:
    """A digest of everything a farm chunk's samples depend on, but not the chunk itself:
    every chunk and the assemble step of one run compute the same one."""
    fp = fingerprint(reader, [req], "", True)
    fp.pop("output")
    fp.pop("sublayer")
    fp["lead in"] = int(lead_in)
    fp["plates"] = [file_stat(req.plates.path(f)) for f in req.frames]
    return hashlib.sha256(json.dumps(plain(fp), sort_keys=True).encode()).hexdigest()


def chunk_frames(req: Request, chunk: tuple[int, int]) -> list[int]:
    """The frames of ``req`` in ``chunk`` (first and last, inclusive)."""
    a, b = chunk
    return [f for f in req.frames if a <= f <= b]
