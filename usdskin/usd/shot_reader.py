"""Reading a shot (SHOT_FORMAT.md): the one module that turns USD into the tracker's arrays.

A request is a ``UsdGeomMesh`` with ``SkinTrackingAPI`` applied. From it and the prims its
relationships name, this module reads the reference skin (topology, ``primvars:st``), the
body (world-space points per frame), the camera (lens and transform per frame), the
plates (``skinTracking:plates`` or the camera's ``UsdGeomBackPlateAPI`` image), the
plates' lens distortion (``skinTracking:undistortMap``, else an OpenCV calibration on the
camera in the ``OmniLensDistortionOpenCv*API`` convention) and the texture (the
attribute, else the bound ``UsdPreviewSurface``'s ``UsdUVTexture``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from pxr import Pcp, Sdf, Tf, Usd, UsdGeom, UsdShade, UsdUtils

from usdskin.config import AUTO_FLOW_SCALE, TrackingConfig, settings
from usdskin.errors import MediaError, ShotError, UsageError
from usdskin.geometry.camera import PinholeCamera
from usdskin.geometry.lens import (
    COEFFICIENTS,
    FISHEYE,
    PINHOLE,
    STMAP,
    Calibration,
    LensMap,
    PlateLens,
    lens_disagreement,
)
from usdskin.geometry.mesh import (
    Triangulation,
    check_points,
    degenerate_triangles,
    st_per_corner,
    triangulate,
)
from usdskin.media.colour import ColourSpace, plate_space, texture_space
from usdskin.media.image_io import data_size, read_data
from usdskin.media.plates import PlateSequence, frame_path, frame_tokens, has_frame_token
from usdskin.runs.checkpoint import sha256_file
from usdskin.usd.schema import SCHEMA_NAME, ensure_schema_registered, schema_properties
from usdskin.usd.skinned_body import SkinnedBody, check_deformers

API = "SkinTrackingAPI"
#: The lens-distortion convention read from the camera (whether or not its schema is registered).
LENS_NAMESPACE = "omni:lensdistortion"
LENS_APIS = {"OmniLensDistortionOpenCvPinholeAPI": PINHOLE, "OmniLensDistortionOpenCvFisheyeAPI": FISHEYE}
ASPECT_TOLERANCE = 1e-3
#: Longest frame range tracked in one run, and widest frame-number padding of a plate path.
MAX_FRAMES = 1_000_000
MAX_FRAME_DIGITS = 16
#: Frames must fit the ``int2`` that ``skinTracking:frameRange`` records them in.
FRAME_LIMITS = (-(2**31), 2**31 - 1)

log = logging.getLogger("usdskin")


def gf_to_np(m: object) -> np.ndarray:
    """``Gf.Matrix4d`` (row vectors) to a numpy 4×4 in the column-vector convention."""
    return np.array(m, dtype=np.float64).reshape(4, 4).T


def open_stage(path: str) -> Usd.Stage:
    """Open a shot layer, turning every failure into one line naming the file.

    A sublayer that cannot be loaded is an error (USD skips it with a warning, and the
    shot is then not what its author composed); USD's other diagnostics while composing,
    a sublayer cycle among them, become one warning line each."""
    if not os.path.exists(path):
        raise ShotError(f"shot not found: {path}")
    if not os.path.isfile(path) or not os.access(path, os.R_OK):
        raise ShotError(f"shot unreadable: {path}")
    ext = os.path.splitext(path)[1].lstrip(".").lower()
    if ext == "usdz":
        raise ShotError(f"shot is a .usdz package, which usdskin does not track (plates are read from files, "
                        f"not from inside a package): {path}; unzip it and track the layer inside")
    if not Sdf.FileFormat.FindByExtension(ext or "x"):
        raise ShotError(f"shot is not a USD layer (.usda, .usdc, .usd): {path}")
    with usd_diagnostics(path) as composed:
        try:
            stage = Usd.Stage.Open(path)
        except Tf.ErrorException as exc:
            raise ShotError(f"shot is not a readable USD layer: {path}: {_tf_message(exc)}") from None
        if stage is None:
            raise ShotError(f"shot is not a readable USD layer: {path}")
        for err in stage.GetCompositionErrors():
            text = " ".join(str(err).split())
            if isinstance(err, Pcp.ErrorInvalidSublayerPath):
                text = text.removesuffix("; skipping.").removesuffix(".")
                raise ShotError(f"{path}: {text[:1].lower()}{text[1:]}")
            composed.append(text)
    return stage


@contextlib.contextmanager
def usd_diagnostics(path: str, *, report: bool = True) -> Iterator[list[str]]:
    """Hold back what USD prints while the block composes a stage (multi-line warnings
    naming C++ files) and log each warning once, as one line naming ``path``.

    The block may put into the yielded list its own one-line wording of diagnostics (a
    composition error's text): those are logged instead of USD's diagnostic that begins
    with the same text. Nothing is logged when ``report`` is false (the stage was reported
    when the shot was read) or when the block raises (its error is the one line)."""
    delegate = UsdUtils.CoalescingDiagnosticDelegate()
    worded: list[str] = []
    yield worded  # an exception from the block propagates and nothing is logged
    texts = [" ".join(str(d.commentary).split()) for d in delegate.TakeUncoalescedDiagnostics()]
    del delegate
    if report:
        lines = worded + [t for t in texts if not any(t.startswith(w) for w in worded)]
        for line in dict.fromkeys(lines):
            log.warning("warning: %s: %s", path, line[:300])


def _tf_message(exc: Exception) -> str:
    """The first diagnostic's own words, without the C++ function, file and line that
    ``Tf`` puts before it (``Error in 'f' at line N in file F : 'text'``)."""
    text = " ".join(str(exc).split())
    quoted = re.findall(r" in file \S+ : '(.*?)'(?= Error in |$)", text)
    if quoted:
        return quoted[0][:300]
    return text.rsplit("--", 1)[-1].strip()[:300] or type(exc).__name__


def has_api(prim: Usd.Prim) -> bool:
    """Whether ``SkinTrackingAPI`` is applied (read from the list op too, so an
    unregistered schema still finds its requests)."""
    return API in prim.GetAppliedSchemas() or API in _listed_api_schemas(prim)


def _listed_api_schemas(prim: Usd.Prim) -> list[str]:
    listop = prim.GetMetadata("apiSchemas")
    return list(listop.ApplyOperations([])) if listop is not None else []


def find_requests(stage: Usd.Stage, shot: str, prim_paths: list[str] | None = None) -> list[Usd.Prim]:
    """The request prims: those named, else every prim with ``SkinTrackingAPI``."""
    if prim_paths:
        prims = []
        for p in prim_paths:
            prim = stage.GetPrimAtPath(p) if Sdf.Path.IsValidPathString(p) else None
            if not prim:
                raise ShotError(f"{shot}: no prim at {p}")
            if not prim.IsA(UsdGeom.Mesh):
                raise ShotError(f"{shot}: {p} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh")
            prims.append(prim)
        return prims
    # into instance proxies too: a reference skin inside an instanceable asset is a request
    prims = [p for p in stage.Traverse(Usd.TraverseInstanceProxies()) if has_api(p)]
    if not prims:
        raise ShotError(
            f"{shot}: no prim has {API} applied; apply it to the reference skin mesh or name one with --prim"
        )
    return prims


def plates_as_tracked(source: str, frames: list[int]) -> PlateSequence:
    """The plates of ``frames`` as ``usdskin track`` sees them, for the commands that read
    plates beside it (``usdskin landmarks``).

    ``source`` is a shot layer: its requests' plates, read with their colour space and lens
    (:meth:`ShotReader.tracked_plates`; every request must read the same plates), or a plate
    path with a frame token: those files, their colour space from the first plate's
    ``oiio:ColorSpace`` else the format rule (as for a request that names none), no lens.
    """
    if Sdf.FileFormat.FindByExtension(source) is None:
        seq = PlateSequence(os.path.abspath(source), frames)
        seq.space = plate_space(None, seq.path(frames[0]), source)
        return seq
    ensure_schema_registered()
    reader = ShotReader(source)
    seqs = [(str(p.GetPath()), reader.request_plates(p, frames)) for p in find_requests(reader.stage, source)]
    (first, seq), rest = seqs[0], seqs[1:]
    for other, s in rest:
        if (s.path(frames[0]), s.space, s.lens and s.lens.record) != (
                seq.path(frames[0]), seq.space, seq.lens and seq.lens.record):
            raise UsageError(f"{source}: requests {first} and {other} read different plates "
                             f"({seq.path(frames[0])}, {s.path(frames[0])}): name a shot whose requests "
                             "share their plates, or the plates themselves")
    return seq


@dataclass(frozen=True)
class Asset:
    """An asset path as authored, and where it points on disk (anchored to its layer)."""

    authored: str
    absolute: str


@dataclass(frozen=True)
class SkinTopology:
    points_local: np.ndarray  # (N, 3) default-time points, the prim's own space
    triangulation: Triangulation
    corner_st: np.ndarray  # (F, 3, 2)


#: How a ``skinTracking:*`` setting's USD value becomes the ``TrackingConfig`` field's.
_CASTS = {"token": str, "float": float, "int": int, "bool": bool}


@dataclass(frozen=True)
class Request:
    """Everything read for one request prim; per-frame data comes from ``ShotReader``."""

    prim_path: str
    config: TrackingConfig
    frames: list[int]
    skin: SkinTopology
    body_path: str
    body_triangles: np.ndarray
    body_point_count: int
    camera_path: str
    plates: PlateSequence
    plates_asset: Asset | None
    texture_asset: Asset | None
    texture_source: str  # "attribute" | "material" | "baked"
    #: skin vertex of each eyelid-margin control point ``(B,)``, or None (not bound)
    landmark_vertices: np.ndarray | None = None
    #: the configuration's flow scale was chosen from the plate size (none was given)
    flow_scale_chosen: bool = False
    #: how the body's points are deformed beyond USD's composition ("" for a point cache)
    body_deformation: str = ""
    #: the texture's colour space when one is named (``sourceColorSpace`` or the file's tag)
    texture_space: ColourSpace | None = None
    #: the STMap authored as ``skinTracking:undistortMap`` (when it gave the lens)
    undistort_map: Asset | None = None
    #: meshes named in ``skinTracking:occluders`` (paths, point counts and their triangles
    #: numbered over all of them in that order); empty when none is named
    occluder_paths: tuple[str, ...] = ()
    occluder_point_counts: tuple[int, ...] = ()
    occluder_triangles: np.ndarray | None = None


class ShotReader:
    """Reads requests and per-frame camera, body and skin transforms from an open stage."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.stage = open_stage(path)
        from usdskin.usd.shot_copy import (
            read_record,  # imports the writer's helpers, which import this module
        )

        #: what a farm job's crate copy of a shot (:mod:`usdskin.usd.shot_copy`) was made from;
        #: None when ``path`` is a shot itself
        self.copy_of = read_record(self.stage.GetRootLayer())
        if self.copy_of is not None:
            self.copy_of.check_fresh(path)
        #: body path -> its UsdSkel evaluation, or None for a point cache (read once)
        self._skinned: dict[str, SkinnedBody | None] = {}

    # --------------------------------------------------------------- requests
    def read_request(self, prim: Usd.Prim, overrides: dict[str, object] | None = None) -> Request:
        where = f"{self.path}: {prim.GetPath()}"
        if not prim.IsA(UsdGeom.Mesh):
            raise ShotError(f"{where} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh")
        self._check_properties(prim, where)
        config = self._config(prim, overrides or {}, where)
        frames = self._frames(config, where)
        body = self._target(prim, "skinTracking:body", UsdGeom.Mesh, "Mesh", where)
        camera = self._target(prim, "skinTracking:camera", UsdGeom.Camera, "Camera", where)
        proj = UsdGeom.Camera(camera).GetProjectionAttr().Get(Usd.TimeCode(frames[0]))
        if proj != UsdGeom.Tokens.perspective:
            raise ShotError(
                f"{self.path}: camera {camera.GetPath()} is {proj}; skin tracking needs a perspective camera"
            )
        skin = self._skin(prim, frames[0], where)
        body_tris, body_n = self._body_topology(body, frames)
        occluders = self._occluders(prim, frames, where)
        plates, plates_asset, stmap = self.tracked_plates(prim, camera, frames, where)
        # an automatic flow scale is chosen, and recorded, from the first plate's header
        chosen = config.flow_scale == AUTO_FLOW_SCALE
        if chosen:
            config = config.at_plate_size(*plates.first_size())
        texture, source, texture_colour = self._texture(prim, where)
        landmarks = self._landmark_vertices(prim, len(skin.points_local), where)
        if config.landmarks_model is not None and landmarks is None:
            raise ShotError(f"{where}: a landmarks model is given but skinTracking:landmarks:vertexIndices "
                            "binds no skin vertex to its control points")
        return Request(
            prim_path=str(prim.GetPath()),
            config=config,
            frames=frames,
            skin=skin,
            body_path=str(body.GetPath()),
            body_triangles=body_tris,
            body_point_count=body_n,
            camera_path=str(camera.GetPath()),
            plates=plates,
            plates_asset=plates_asset,
            texture_asset=texture,
            texture_source=source,
            landmark_vertices=landmarks,
            flow_scale_chosen=chosen,
            texture_space=texture_colour,
            body_deformation=self._skinned[str(body.GetPath())].describe()
            if self._skinned.get(str(body.GetPath())) else "",
            undistort_map=stmap,
            **occluders,
        )

    def _landmark_vertices(self, prim: Usd.Prim, n_points: int, where: str) -> np.ndarray | None:
        attr = prim.GetAttribute("skinTracking:landmarks:vertexIndices")
        value = attr.Get() if attr else None
        if value is None or len(value) == 0:
            return None
        idx = np.asarray(value, np.int64)
        bad = idx[(idx < 0) | (idx >= n_points)]
        if bad.size:
            raise ShotError(f"{where}: skinTracking:landmarks:vertexIndices holds {int(bad[0])}, outside "
                            f"0..{n_points - 1}")
        if len(np.unique(idx)) != idx.size:
            raise ShotError(f"{where}: skinTracking:landmarks:vertexIndices binds a vertex twice")
        return idx

    @staticmethod
    def _check_properties(prim: Usd.Prim, where: str) -> None:
        """Refuse a ``skinTracking:*`` property the schema does not declare.

        A misspelt setting (``skinTracking:smothness``) or one this build does not have would
        otherwise be ignored without a word and the request tracked with the default instead.
        """
        known = schema_properties()
        for prop in prim.GetAuthoredPropertiesInNamespace("skinTracking"):
            name = prop.GetName()
            if name not in known:
                raise ShotError(
                    f"{where}: {name} is not a property of {SCHEMA_NAME} (misspelt, or a setting "
                    "this usdskin does not have: `usdskin track --list-settings` lists them)"
                )

    def _config(self, prim: Usd.Prim, overrides: dict[str, object], where: str) -> TrackingConfig:
        """The request's settings: each ``skinTracking:*`` property of the table of settings
        (:func:`usdskin.config.settings`) authored on ``prim`` (or the schema's fallback), with
        ``overrides`` winning; validated once, by :class:`TrackingConfig`."""
        values: dict[str, object] = {}
        for f, s in settings():
            a = prim.GetAttribute(f"skinTracking:{s.prop}")
            if not a:
                continue
            if s.usd_type == "asset":
                if a.HasAuthoredValue():
                    asset = anchored_asset(a, Usd.TimeCode.Default())
                    if asset is not None:
                        values[f.name] = asset.absolute
                continue
            v = a.Get()
            if v is None:
                continue
            values[f.name] = (int(v[0]), int(v[1])) if s.usd_type == "int2" else _CASTS[s.usd_type](v)
        values.update({k: v for k, v in overrides.items() if v is not None})
        if values.get("landmarks_model"):
            values["landmarks_model"] = os.path.abspath(str(values["landmarks_model"]))
        try:
            return TrackingConfig(**values)  # type: ignore[arg-type]
        except Exception as exc:
            raise ShotError(f"{where}: {exc}") from None

    def _frames(self, config: TrackingConfig, where: str) -> list[int]:
        st = self.stage
        has_range = st.HasAuthoredTimeCodeRange()
        start, end = st.GetStartTimeCode(), st.GetEndTimeCode()
        if config.frame_range is not None:
            a, b = config.frame_range
            if has_range and (a < start or b > end):
                raise ShotError(
                    f"{where}: frame range {a}:{b} lies outside the stage's {int(start)}:{int(end)}"
                )
        elif has_range:
            a, b = int(start), int(end)
        else:
            raise ShotError(f"{self.path}: stage has no startTimeCode/endTimeCode; give --frames A:B")
        if b - a < 1:
            raise ShotError(f"{where}: frame range {a}:{b} needs at least two frames")
        lo, hi = FRAME_LIMITS
        if a < lo or b > hi:
            raise ShotError(f"{where}: frame range {a}:{b} goes past frame {lo if a < lo else hi}, the "
                            "last that skinTracking:frameRange (int2) records")
        if b - a >= MAX_FRAMES:
            raise ShotError(f"{where}: frame range {a}:{b} has {b - a + 1} frames; at most {MAX_FRAMES}")
        return list(range(int(a), int(b) + 1))

    def _target(self, prim: Usd.Prim, rel_name: str, schema: type, type_name: str, where: str) -> Usd.Prim:
        rel = prim.GetRelationship(rel_name)
        targets = rel.GetForwardedTargets() if rel else []
        if not targets:
            raise ShotError(f"{where}: {rel_name} targets nothing")
        if len(targets) > 1:
            listed = ", ".join(str(t) for t in targets[:4]) + (", ..." if len(targets) > 4 else "")
            raise ShotError(f"{where}: {rel_name} targets {len(targets)} prims ({listed}); a request is "
                            f"tracked against one {type_name}")
        target = self.stage.GetPrimAtPath(targets[0])
        if not target:
            raise ShotError(f"{where}: {rel_name} targets {targets[0]}, which does not exist")
        if not target.IsA(schema):
            raise ShotError(
                f"{where}: {rel_name} targets {targets[0]}, "
                f"a {target.GetTypeName() or 'typeless prim'}, not a {type_name}"
            )
        return target

    def _skin(self, prim: Usd.Prim, first: int, where: str) -> SkinTopology:
        mesh = UsdGeom.Mesh(prim)
        pts = mesh.GetPointsAttr().Get(Usd.TimeCode.Default())
        if pts is None:
            pts = mesh.GetPointsAttr().Get(Usd.TimeCode(first))
        if pts is None:
            raise ShotError(f"{where}: reference mesh has no points")
        points = check_points(np.array(pts), where)
        counts = np.array(mesh.GetFaceVertexCountsAttr().Get() or [], np.int64)
        indices = np.array(mesh.GetFaceVertexIndicesAttr().Get() or [], np.int64)
        left = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
        tri = triangulate(counts, indices, len(points), left_handed=left, where=where)
        degenerate = degenerate_triangles(points, tri.triangles)
        if degenerate.any():
            face = int(tri.faces[np.flatnonzero(degenerate)[0]])
            raise ShotError(f"{where}: face {face} is degenerate (zero area)")
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
        if not pv or not pv.HasValue():
            raise ShotError(f"{where}: reference mesh has no primvars:st (texture atlas coordinates)")
        idx = np.array(pv.GetIndices()) if pv.IsIndexed() else None
        values = np.array(pv.Get())
        if values.ndim != 2 or values.shape[1] != 2 or not np.issubdtype(values.dtype, np.number):
            raise ShotError(
                f"{where}: primvars:st is {pv.GetTypeName()}, not an array of 2D texture coordinates"
            )
        st = st_per_corner(values, str(pv.GetInterpolation()), idx, tri, len(points), len(indices), where)
        return SkinTopology(points, tri, st)

    def _occluders(self, prim: Usd.Prim, frames: list[int], where: str) -> dict[str, object]:
        """``skinTracking:occluders``: meshes besides the body that may hide the skin (a prop,
        the other hand), read like the body (time-sampled points or a UsdSkel rig).

        Returns :class:`Request`'s ``occluder_*`` fields; a target that does not exist or is
        not a Mesh is a :class:`ShotError`, as for the body."""
        rel = prim.GetRelationship("skinTracking:occluders")
        targets = rel.GetForwardedTargets() if rel else []
        paths, counts, tris = [], [], []
        offset = 0
        for target in targets:
            occ = self.stage.GetPrimAtPath(target)
            if not occ:
                raise ShotError(f"{where}: skinTracking:occluders targets {target}, which does not exist")
            if not occ.IsA(UsdGeom.Mesh):
                raise ShotError(f"{where}: skinTracking:occluders targets {target}, a "
                                f"{occ.GetTypeName() or 'typeless prim'}, not a Mesh")
            t, n = self._body_topology(occ, frames, role="occluder")
            paths.append(str(target))
            counts.append(n)
            tris.append(t + offset)
            offset += n
        if not paths:
            return {}
        return dict(occluder_paths=tuple(paths), occluder_point_counts=tuple(counts),
                    occluder_triangles=np.concatenate(tris))

    def occluder_points(self, req: Request, frame: int) -> np.ndarray | None:
        """World points ``(P, 3)`` of every occluder at ``frame``, in ``req.occluder_paths``'
        order (``None``: the request names none)."""
        if not req.occluder_paths:
            return None
        meshes = zip(req.occluder_paths, req.occluder_point_counts, strict=True)
        return np.concatenate([self._body_world(path, frame, n, role="occluder") for path, n in meshes])

    def _body_topology(self, body: Usd.Prim, frames: list[int], role: str = "body") -> tuple[np.ndarray, int]:
        where = f"{self.path}: {role} {body.GetPath()}"
        mesh = UsdGeom.Mesh(body)
        pts_attr = mesh.GetPointsAttr()
        samples = pts_attr.GetTimeSamples()
        if samples and (samples[0] > frames[0] or samples[-1] < frames[-1]):
            raise ShotError(
                f"{where}: points are sampled over {samples[0]:g}:{samples[-1]:g}, "
                f"which does not cover frames {frames[0]}:{frames[-1]}"
            )
        first = pts_attr.Get(Usd.TimeCode(frames[0]))
        if first is None or len(first) == 0:
            raise ShotError(f"{where}: {role} mesh has no points at frame {frames[0]}")
        skinned = SkinnedBody(body, frames, where) if check_deformers(body, where) else None
        self._skinned[str(body.GetPath())] = skinned
        counts_attr, idx_attr = mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()
        counts = np.array(counts_attr.Get(Usd.TimeCode(frames[0])) or [], np.int64)
        indices = np.array(idx_attr.Get(Usd.TimeCode(frames[0])) or [], np.int64)
        if counts_attr.GetNumTimeSamples() > 1 or idx_attr.GetNumTimeSamples() > 1:
            for f in frames[1:]:
                c = np.array(counts_attr.Get(Usd.TimeCode(f)) or [], np.int64)
                i = np.array(idx_attr.Get(Usd.TimeCode(f)) or [], np.int64)
                if not (np.array_equal(c, counts) and np.array_equal(i, indices)):
                    raise ShotError(f"{where}: topology changes at frame {f}")
        left = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
        tri = triangulate(counts, indices, len(first), left_handed=left, where=where)
        return tri.triangles, len(first)

    # ---------------------------------------------------------------- assets
    def tracked_plates(self, prim: Usd.Prim, camera: Usd.Prim, frames: list[int], where: str
                       ) -> tuple[PlateSequence, Asset | None, Asset | None]:
        """The plates of ``frames`` as the tracker sees them: their files, colour space and
        lens (what ``track``, ``preview``, ``vectors`` and ``landmarks`` read), with the plates'
        asset and the STMap's (``skinTracking:undistortMap``) when they are authored."""
        plates, asset = self._plates(prim, camera, frames, where)
        lens, stmap = self._lens(prim, str(camera.GetPath()), frames, plates, where)
        return plates.with_lens(lens), asset, stmap

    def request_plates(self, prim: Usd.Prim, frames: list[int]) -> PlateSequence:
        """The plates of request ``prim`` at ``frames`` (any frames, not only its range), as
        :meth:`tracked_plates` reads them."""
        where = f"{self.path}: {prim.GetPath()}"
        camera = self._target(prim, "skinTracking:camera", UsdGeom.Camera, "Camera", where)
        return self.tracked_plates(prim, camera, frames, where)[0]

    def _plates(self, prim: Usd.Prim, camera: Usd.Prim, frames: list[int], where: str):
        seq, asset = self._plate_files(prim, camera, frames, where)
        space = prim.GetAttribute("skinTracking:platesColorSpace")
        authored = str(space.Get() or "") if space and space.HasAuthoredValue() else None
        seq.space = plate_space(authored, seq.path(frames[0]), where)
        return seq, asset

    def _plate_files(self, prim: Usd.Prim, camera: Usd.Prim, frames: list[int], where: str):
        attr = prim.GetAttribute("skinTracking:plates")
        if attr and attr.HasAuthoredValue():
            asset = anchored_asset(attr, Usd.TimeCode.Default())
            if asset is None:
                raise ShotError(f"{where}: skinTracking:plates is empty")
            _check_frame_padding(asset.authored, where)
            return PlateSequence(asset.absolute, frames), asset
        for bp in UsdGeom.BackPlateAPI.GetAll(camera):
            img = bp.GetImageAttr()
            if not img or not img.HasAuthoredValue():
                continue
            if img.GetNumTimeSamples() > 0:
                per_frame = {}
                for f in frames:
                    a = anchored_asset(img, Usd.TimeCode(f))
                    if a is None:
                        raise MediaError(f"{where}: camera back plate has no image at frame {f}")
                    per_frame[f] = a.absolute
                return PlateSequence(None, frames, per_frame=per_frame), None
            asset = anchored_asset(img, Usd.TimeCode.Default())
            if asset is not None:
                _check_frame_padding(asset.authored, where)
                return PlateSequence(asset.absolute, frames), asset
        raise ShotError(
            f"{where}: no plates: author skinTracking:plates or a UsdGeomBackPlateAPI image "
            f"on {camera.GetPath()}"
        )

    def _texture(self, prim: Usd.Prim, where: str) -> tuple[Asset | None, str, ColourSpace | None]:
        """The texture, where it came from, and its colour space: the ``sourceColorSpace`` of
        the bound ``UsdUVTexture`` that reads the file (whichever property named it), else
        the file's own tag (:func:`usdskin.media.colour.texture_space`)."""
        shaders = self._uv_textures(prim)
        attr = prim.GetAttribute("skinTracking:texture")
        asset, source = None, "baked"
        if attr and attr.HasAuthoredValue():
            asset = anchored_asset(attr, Usd.TimeCode.Default())
            source = "attribute" if asset is not None else source
        if asset is None and shaders:
            asset, source = shaders[0][1], "material"
        if asset is None:
            return None, "baked", None
        shader = next((sh for sh, a in shaders if a.absolute == asset.absolute), None)
        token = None
        if shader is not None:
            inp = shader.GetInput("sourceColorSpace")
            token = str(inp.Get() or "") if inp and inp.GetAttr().HasAuthoredValue() else None
        name = f"{self.path}: {shader.GetPath() if shader is not None else prim.GetPath()}"
        return asset, source, texture_space(token, asset.absolute, name)

    def _uv_textures(self, prim: Usd.Prim) -> list[tuple[UsdShade.Shader, Asset]]:
        """The ``UsdUVTexture`` shaders of the material bound to ``prim`` that name a file."""
        mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        found = []
        if mat:
            for p in Usd.PrimRange(mat.GetPrim()):
                sh = UsdShade.Shader(p)
                if sh and sh.GetIdAttr().Get() == "UsdUVTexture":
                    inp = sh.GetInput("file")
                    if inp and inp.GetAttr().HasAuthoredValue():
                        asset = anchored_asset(inp.GetAttr(), Usd.TimeCode.Default())
                        if asset is not None:
                            found.append((sh, asset))
        return found

    # ------------------------------------------------------------------ lens
    def _lens(self, prim: Usd.Prim, camera_path: str, frames: list[int], plates: PlateSequence,
              where: str) -> tuple[PlateLens | None, Asset | None]:
        """The plates' lens: the request's STMap, else the camera's calibration, else none.

        Everything a bad lens can get wrong is checked here, before a frame is tracked:
        the STMap's files and sizes, the calibration's values, its ``imageSize`` against
        the plates (scaled when the aspect matches) and its intrinsics against the
        camera's lens attributes (:data:`usdskin.geometry.lens.LENS_AGREEMENT`).
        """
        attr = prim.GetAttribute("skinTracking:undistortMap")
        cam_prim = self.stage.GetPrimAtPath(camera_path)
        if attr and attr.HasAuthoredValue():
            asset = anchored_asset(attr, Usd.TimeCode.Default())
            if asset is None:
                raise ShotError(f"{where}: skinTracking:undistortMap is empty")
            lens = self._stmap(asset, frames, plates.first_size(), where)
            if self._calibration(cam_prim, frames[0]) is not None:
                log.info("%s: the plates are undistorted by skinTracking:undistortMap; the lens calibration "
                         "on %s is not used", prim.GetPath(), camera_path)
            return lens, asset
        first = self._calibration(cam_prim, frames[0])
        if first is None:  # no lens attributes (whether a lens is authored does not vary in time)
            return None, None
        cals = {frames[0]: first, **{f: self._calibration(cam_prim, f) for f in frames[1:]}}
        size = plates.first_size()
        keys: dict[int, object] = {}
        for f, cal in cals.items():
            at = f"{self.path}: camera {camera_path}: {LENS_NAMESPACE}:{first.model} at frame {f}"
            if cal is None:
                raise ShotError(f"{at}: no lens calibration (it is authored at frame {frames[0]})")
            problem = cal.problem()
            if problem:
                raise ShotError(f"{at}: {problem}")
            iw, ih = cal.image_size
            if (iw, ih) != tuple(size) and abs((size[0] / size[1]) / (iw / ih) - 1.0) > ASPECT_TOLERANCE:
                raise ShotError(f"{at}: imageSize {iw} x {ih} (aspect {iw / ih:.4f}) contradicts the "
                                f"{size[0]} x {size[1]} plates (aspect {size[0] / size[1]:.4f})")
            cam = self.camera(camera_path, f, size)
            scaled = cal.at_size(size)
            disagree = lens_disagreement(scaled, cam)
            if disagree:
                raise ShotError(f"{at}: {disagree}")
            keys[f] = (scaled, cam.focal_length, cam.horizontal_aperture, cam.vertical_aperture,
                       cam.horizontal_aperture_offset, cam.vertical_aperture_offset, cam.width, cam.height)
        if first.image_size != tuple(size):
            log.info("%s: the lens calibration of %s is for %d x %d plates; scaled to the %d x %d plates",
                     prim.GetPath(), camera_path, *first.image_size, *size)
        record = dict(source=f"{camera_path} {LENS_NAMESPACE}:{first.model}", **first.record())
        if len({k for k in keys.values()}) > 1:
            record["animated"] = True

        def build(key: tuple) -> LensMap:
            cal, f, ha, va, oh, ov, w, h = key
            return LensMap.from_calibration(cal, PinholeCamera(np.eye(4), f, ha, va, oh, ov, w, h))

        return PlateLens(keys, build, record), None

    def _calibration(self, camera: Usd.Prim, frame: int) -> Calibration | None:
        """The OpenCV calibration on ``camera`` at ``frame``, or None where none is authored.

        Read by attribute name, so an unregistered ``OmniLensDistortionOpenCv*API`` reads
        the same; the model is ``omni:lensdistortion:model``, else the applied API's."""
        t = Usd.TimeCode(frame)
        where = f"{self.path}: camera {camera.GetPath()}"
        model_attr = camera.GetAttribute(f"{LENS_NAMESPACE}:model")
        model = model_attr.Get(t) if model_attr and model_attr.HasValue() else None
        applied = [LENS_APIS[a] for a in (*camera.GetAppliedSchemas(), *_listed_api_schemas(camera))
                   if a in LENS_APIS]
        if not model:
            if applied:
                model = applied[0]
            elif any(a.GetName().startswith(f"{LENS_NAMESPACE}:") and a.HasAuthoredValue()
                     for a in camera.GetAttributes()):
                raise ShotError(f"{where}: lens distortion attributes but no {LENS_NAMESPACE}:model")
            else:
                return None
        model = str(model)
        if model not in COEFFICIENTS:
            raise ShotError(f"{where}: {LENS_NAMESPACE}:model is {model!r}; usdskin reads "
                            f"{PINHOLE!r} and {FISHEYE!r} (or author skinTracking:undistortMap)")

        def get(name: str, required: bool) -> object:
            a = camera.GetAttribute(f"{LENS_NAMESPACE}:{model}:{name}")
            value = a.Get(t) if a and a.HasValue() else None
            if value is None and required:
                raise ShotError(f"{where}: {model} lens calibration has no {LENS_NAMESPACE}:{model}:{name}")
            return value

        intr = [float(get(n, True)) for n in ("fx", "fy", "cx", "cy")]  # type: ignore[arg-type]
        coeffs = tuple((n, float(get(n, False) or 0.0)) for n in COEFFICIENTS[model])  # type: ignore[arg-type]
        size = get("imageSize", True)
        try:
            iw, ih = (int(v) for v in size)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise ShotError(f"{where}: {LENS_NAMESPACE}:{model}:imageSize is {size!r}, not an int2") from None
        return Calibration(model, *intr, coeffs, (iw, ih))

    def _stmap(self, asset: Asset, frames: list[int], size: tuple[int, int], where: str) -> PlateLens:
        """The STMap lens: one file, or one per frame through a frame token; every file
        exists and has the plates' size (headers read now), a single file is read now."""
        _check_frame_padding(asset.authored, where)
        paths = {f: frame_path(asset.absolute, f) if has_frame_token(asset.absolute) else asset.absolute
                 for f in frames}
        for f in frames if len(set(paths.values())) > 1 else frames[:1]:
            what = f"{where}: skinTracking:undistortMap of frame {f}"
            got = data_size(paths[f], what)
            if got != tuple(size):
                raise MediaError(f"{what} is {got[0]} x {got[1]}, the plates {size[0]} x {size[1]}: "
                                 f"{paths[f]}")
        record: dict[str, object] = dict(source="skinTracking:undistortMap", model=STMAP, map=asset.authored)

        def build(path: str) -> LensMap:
            return LensMap.from_stmap(read_stmap(path, f"{where}: skinTracking:undistortMap"), size,
                                      record)

        lens = PlateLens(paths, build, record)
        if len(set(paths.values())) == 1:
            lens.at(frames[0])  # a bad single map fails before tracking starts
        return lens

    # ------------------------------------------------------------- per frame
    def camera(self, camera_path: str, frame: int, size: tuple[int, int]) -> PinholeCamera:
        """The camera at ``frame`` imaged onto plates of ``size`` (checks the aspect)."""
        cam = UsdGeom.Camera(self.stage.GetPrimAtPath(camera_path))
        t = Usd.TimeCode(frame)
        ha = float(cam.GetHorizontalApertureAttr().Get(t))
        va = float(cam.GetVerticalApertureAttr().Get(t))
        f = float(cam.GetFocalLengthAttr().Get(t))
        if not (0 < ha < np.inf and 0 < va < np.inf and 0 < f < np.inf):
            raise ShotError(
                f"{self.path}: camera {camera_path} has a non-positive or infinite focal length or "
                f"aperture at frame {frame}"
            )
        proj = cam.GetProjectionAttr().Get(t)
        if proj != UsdGeom.Tokens.perspective:
            raise ShotError(
                f"{self.path}: camera {camera_path} is {proj} at frame {frame}; skin tracking needs a "
                "perspective camera"
            )
        oh = float(cam.GetHorizontalApertureOffsetAttr().Get(t) or 0.0)
        ov = float(cam.GetVerticalApertureOffsetAttr().Get(t) or 0.0)
        to_world = gf_to_np(cam.ComputeLocalToWorldTransform(t))
        if not (np.isfinite(oh) and np.isfinite(ov)):
            raise ShotError(f"{self.path}: camera {camera_path} has a NaN or infinite aperture offset "
                            f"at frame {frame}")
        if not _invertible(to_world):
            raise ShotError(f"{self.path}: camera {camera_path} has a singular or non-finite transform "
                            f"at frame {frame}")
        w, h = size
        if w <= 0 or h <= 0:
            raise MediaError(f"{self.path}: plates are {w}x{h} pixels")
        if abs((w / h) / (ha / va) - 1.0) > ASPECT_TOLERANCE:
            raise MediaError(
                f"{self.path}: plates are {w}x{h} (aspect {w / h:.4f}) but camera {camera_path} "
                f"apertures give {ha / va:.4f} at frame {frame}"
            )
        return PinholeCamera(
            camera_to_world=to_world,
            focal_length=f,
            horizontal_aperture=ha,
            vertical_aperture=va,
            horizontal_aperture_offset=oh,
            vertical_aperture_offset=ov,
            width=int(w),
            height=int(h),
        )

    def body_points(self, req: Request, frame: int) -> np.ndarray:
        """World-space body points ``(Nb, 3)`` at ``frame`` (skinned by UsdSkel when bound)."""
        return self._body_world(req.body_path, frame, req.body_point_count)

    def _body_world(self, body_path: str, frame: int, count: int, role: str = "body") -> np.ndarray:
        """World points of the body (or an occluder) at ``frame``: its composed points, or
        UsdSkel's skinning of them (:mod:`.skinned_body`) when it is bound to a skeleton."""
        mesh = UsdGeom.Mesh(self.stage.GetPrimAtPath(body_path))
        t = Usd.TimeCode(frame)
        where = f"{self.path}: {role} {body_path}"
        skinned = self._skinned.get(body_path)
        if skinned is not None:
            p, to_world = skinned.points(frame)
        else:
            pts = mesh.GetPointsAttr().Get(t)
            if pts is None or len(pts) != count:
                n = 0 if pts is None else len(pts)
                raise ShotError(
                    f"{where}: has {n} points at frame {frame}, {count} at the first frame "
                    "(topology changed)"
                )
            p, to_world = np.array(pts, np.float64), mesh.ComputeLocalToWorldTransform(t)
        if not np.all(np.isfinite(p)):
            raise ShotError(f"{where}: NaN or infinite points at frame {frame}")
        m = gf_to_np(to_world)
        return p @ m[:3, :3].T + m[:3, 3]

    def skin_to_world(self, req: Request, frame: int) -> np.ndarray:
        """The reference mesh's local-to-world 4×4 (column vectors) at ``frame``."""
        prim = self.stage.GetPrimAtPath(req.prim_path)
        m = gf_to_np(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(frame)))
        if not _invertible(m):
            raise ShotError(
                f"{self.path}: {req.prim_path} has a singular or non-finite transform at frame {frame}"
            )
        return m

    def skin_world_points(self, req: Request, frame: int) -> np.ndarray:
        """The reference mesh's points in world space at ``frame`` (scene units), ``(V, 3)``."""
        to_world = self.skin_to_world(req, frame)
        return req.skin.points_local @ to_world[:3, :3].T + to_world[:3, 3]

    def world_to_skin(self, req: Request, frame: int) -> np.ndarray:
        """The inverse of :meth:`skin_to_world`: world to the reference mesh's own space."""
        return np.linalg.inv(self.skin_to_world(req, frame))

    @property
    def source(self) -> str:
        """The shot's own layer: what the output sublayers and the fingerprints name (the
        shot a copy was made from, when :attr:`path` is a farm job's copy)."""
        return self.copy_of.source if self.copy_of is not None else os.path.abspath(self.path)

    def layer_hashes(self) -> dict[str, str]:
        """SHA-256 of each of the shot's layer files (a copy's: as recorded when it was made,
        so that the copy's runs and the shot's have the same fingerprint)."""
        if self.copy_of is not None:
            return self.copy_of.hashes()
        return {p: sha256_file(p) for p in self.layer_files()}

    def layer_files(self) -> list[str]:
        """Absolute paths of the layer files the stage is composed of (for fingerprints)."""
        paths = {os.path.abspath(layer.realPath) for layer in self.stage.GetUsedLayers()
                 if not layer.anonymous and layer.realPath and os.path.isfile(layer.realPath)}
        return sorted(paths)


def read_stmap(path: str, what: str) -> np.ndarray:
    """An STMap's first two channels ``(H, W, 2)``, every value finite."""
    st = read_data(path, what, 2)
    if not np.all(np.isfinite(st)):
        raise MediaError(f"{what} holds NaN or infinite values: {path}")
    return st


def _invertible(m: np.ndarray) -> bool:
    """A finite 4×4 whose linear part can be inverted (no zero scale)."""
    if not np.all(np.isfinite(m)):
        return False
    lin = m[:3, :3]
    scale = float(np.abs(lin).max())
    return scale > 0 and abs(float(np.linalg.det(lin / scale))) > 1e-12


def _check_frame_padding(pattern: str, where: str) -> None:
    """Refuse frame tokens padded beyond :data:`MAX_FRAME_DIGITS` digits (``%0999d``)."""
    for m in frame_tokens(pattern):
        tok = m.group(0)
        width = len(tok) if tok.startswith("#") else int(m.group(1) or m.group(2) or 0)
        if width > MAX_FRAME_DIGITS:
            raise ShotError(
                f"{where}: plate path {pattern} pads frame numbers to {width} digits "
                f"(at most {MAX_FRAME_DIGITS})"
            )


def anchored_asset(attr: Usd.Attribute, time: Usd.TimeCode) -> Asset | None:
    """An asset value and its absolute path, anchored to the layer that authored it.

    Frame-token and ``<UDIM>`` paths do not resolve as files, so they are anchored by
    hand against the authoring layer, as USD anchors relative asset paths.
    """
    value = attr.Get(time)
    if value is None:
        return None
    authored = value.path if hasattr(value, "path") else str(value)
    if not authored:
        return None
    resolved = getattr(value, "resolvedPath", "")
    if resolved:
        return Asset(authored, os.path.normpath(resolved))
    stack = attr.GetPropertyStack(time)
    layer = stack[0].layer if stack else None
    if layer is not None and not layer.anonymous:
        return Asset(authored, os.path.normpath(layer.ComputeAbsolutePath(authored)))
    return Asset(authored, os.path.abspath(authored))


@dataclass(frozen=True)
class TrackedResult:
    """A tracked prim read back from an output layer (for previews and evaluation)."""

    prim_path: str
    frames: list[int]
    triangles: np.ndarray  # (F, 3)
    edges: np.ndarray  # (E, 2) unique polygon edges of the authored topology
    plates: PlateSequence
    camera_path: str
    body_path: str
    body_triangles: np.ndarray  # (Fb, 3)


class ResultReader(ShotReader):
    """Reads what ``usdskin track`` wrote: tracked prims, their points and visibility."""

    def tracked(self) -> list[TrackedResult]:
        out = []
        for prim in self.stage.Traverse():
            rel = prim.GetRelationship("skinTracking:source")
            if not (prim.IsA(UsdGeom.Mesh) and rel and rel.GetTargets()):
                continue
            where = f"{self.path}: {prim.GetPath()}"
            mesh = UsdGeom.Mesh(prim)
            frames = [int(t) for t in mesh.GetPointsAttr().GetTimeSamples()]
            if not frames:
                raise ShotError(f"{where}: tracked prim has no time-sampled points")
            counts = np.array(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
            indices = np.array(mesh.GetFaceVertexIndicesAttr().Get(), np.int64)
            n = len(mesh.GetPointsAttr().Get(Usd.TimeCode(frames[0])))
            tri = triangulate(counts, indices, n, where=where)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            nxt = np.arange(indices.size) + 1
            ends = starts + counts
            nxt[ends - 1] = starts
            edges = np.sort(np.stack([indices, indices[nxt]], axis=1), axis=1)
            camera = self._target(prim, "skinTracking:camera", UsdGeom.Camera, "Camera", where)
            body = self._target(prim, "skinTracking:body", UsdGeom.Mesh, "Mesh", where)
            plates, _, _ = self.tracked_plates(prim, camera, frames, where)
            body_tris, _ = self._body_topology(body, frames)
            out.append(
                TrackedResult(
                    str(prim.GetPath()),
                    frames,
                    tri.triangles,
                    np.unique(edges, axis=0),
                    plates,
                    str(camera.GetPath()),
                    str(body.GetPath()),
                    body_tris,
                )
            )
        if not out:
            raise ShotError(
                f"{self.path}: no tracked skin prim (a Mesh with skinTracking:source) in this layer"
            )
        return out

    def body_world(self, body_path: str, frame: int) -> np.ndarray:
        """World-space points ``(Nb, 3)`` of the body mesh at ``frame`` (skinned when bound;
        :meth:`tracked` reads the body first)."""
        pts = UsdGeom.Mesh(self.stage.GetPrimAtPath(body_path)).GetPointsAttr().Get(Usd.TimeCode(frame))
        return self._body_world(body_path, frame, 0 if pts is None else len(pts))

    def points_world(self, prim_path: str, frame: int) -> tuple[np.ndarray, np.ndarray | None]:
        """World points ``(N, 3)`` and per-vertex visibility ``(N,)`` (or None) at ``frame``."""
        prim = self.stage.GetPrimAtPath(prim_path)
        t = Usd.TimeCode(frame)
        p = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(t), np.float64)
        m = gf_to_np(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t))
        vis_pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("skinTracking:visible")
        vis = np.array(vis_pv.Get(t), bool) if vis_pv and vis_pv.HasValue() else None
        return p @ m[:3, :3].T + m[:3, 3], vis
