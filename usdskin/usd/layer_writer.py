"""Writing the skin layer (SHOT_FORMAT.md, "Output"): the one module that authors USD.

For each request a new ``UsdGeomMesh`` (by default ``<reference>_tracked``, a sibling)
gets the reference's topology, ``primvars:st``, orientation, subdivision scheme, material
binding and xform ops, so the atlas still maps; ``points`` and ``extent`` are sampled at
every tracked frame; ``SkinTrackingAPI`` records the parameters used. The layer is built
in memory and exported to a temporary file in the output's folder, then renamed into
place: a run that fails leaves nothing where the output should be.
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt

from usdskin._version import __version__
from usdskin.config import TrackingConfig, settings
from usdskin.errors import OutputError
from usdskin.media.colour import ColourSpace
from usdskin.runs.run_files import WRITTEN, remove_if_empty, temp_path, uninterruptible
from usdskin.usd.clips import (
    FrameSample,
    discard_staged,
    export_layer,
    frame_values,
    move_staged,
    reanchor,
    stitch,
)
from usdskin.usd.shot_reader import API, Asset, usd_diagnostics

log = logging.getLogger("usdskin")

#: The output prim's ``customData`` key under which the registration step's record goes (a
#: reference that was aligned to the body before tracking; :mod:`usdskin.registration.reference_alignment`).
ALIGNMENT_KEY = "usdskin:referenceAlignment"
#: How each setting's value is recorded, by its USD type (:class:`usdskin.config.Setting`).
_RECORD_CASTS = {"token": str, "float": float, "int": int, "bool": bool}

#: Topology and subdivision attributes copied verbatim when the reference authors them.
_COPIED_ATTRS = (
    "faceVertexCounts",
    "faceVertexIndices",
    "holeIndices",
    "cornerIndices",
    "cornerSharpnesses",
    "creaseIndices",
    "creaseLengths",
    "creaseSharpnesses",
    "interpolateBoundary",
    "faceVaryingLinearInterpolation",
    "triangleSubdivisionRule",
    "doubleSided",
    "purpose",
)


def default_output_path(shot: str) -> str:
    """``shot.usda`` -> ``shot.skin.usda`` beside it."""
    stem, _ = os.path.splitext(shot)
    return stem + ".skin.usda"


def check_asset_path(path: str, what: str) -> None:
    """Fail (exit 5) if USD cannot record ``path`` as an asset path in the output layer
    (the shot as its sublayer, plates and clips re-anchored from the output's folder):
    USD refuses control characters such as a newline in a folder's name."""
    try:
        Sdf.AssetPath(path)
    except Tf.ErrorException:
        bad = next((c for c in path if ord(c) < 0x20 or ord(c) == 0x7F), "")
        why = f"the control character {ord(bad):#04x}" if bad else "a character USD refuses in asset paths"
        raise OutputError(f"{what} path {path!r} holds {why}: USD cannot record it in the output layer; "
                          "rename the folder") from None


def check_output_path(out: str, shot: str) -> None:
    """Fail before tracking if ``out`` is the input or cannot be written, or if the output
    layer could not refer to the shot or be referred to (:func:`check_asset_path`)."""
    check_asset_path(os.path.abspath(shot), "shot")
    check_asset_path(os.path.abspath(out), "output")
    if os.path.abspath(out) == os.path.abspath(shot) or (os.path.exists(out) and os.path.samefile(out, shot)):
        raise OutputError(f"output {out} is the input shot itself; choose another path with -o")
    if not Sdf.FileFormat.FindByExtension(os.path.splitext(out)[1].lstrip(".") or "x"):
        raise OutputError(f"output {out} has no USD extension (.usda, .usdc, .usd)")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        what = "is not a folder" if os.path.exists(folder) else "does not exist"
        raise OutputError(f"output folder {what}: {folder}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"output folder is not writable: {folder}")
    if os.path.isdir(out):
        raise OutputError(f"output {out} is a folder")
    if os.path.exists(out) and not os.access(out, os.W_OK):
        raise OutputError(f"output {out} exists and is not writable")


def local_points(to_local: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` into a prim's own space by its ``(4, 4)`` world-to-local
    matrix (column vectors), as the float32 that is authored."""
    m = np.asarray(to_local, np.float64)
    return (np.asarray(points_world, np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)


def relative_asset(path: str, folder: str) -> str:
    """``path`` relative to ``folder`` in USD's anchored form (``./x`` or ``../x``)."""
    rel = os.path.relpath(path, folder).replace(os.sep, "/")
    return rel if rel.startswith("../") else "./" + rel


@dataclass(frozen=True)
class Provenance:
    """What the output's ``SkinTrackingAPI`` records about how a prim was tracked."""

    config: TrackingConfig
    frames: list[int]
    body_path: str
    camera_path: str
    plates: Asset | None
    texture: Asset | None
    texture_source: str
    flow_params: dict[str, object]
    #: the vertices bound to eyelid-margin control points, when a landmarks model was used
    landmark_vertices: np.ndarray | None = None
    #: the plates' and the texture's colour spaces, when the shot or the files named them
    plates_space: ColourSpace | None = None
    texture_space: ColourSpace | None = None
    #: what the registration step did to a reference off the body
    #: (:meth:`usdskin.registration.reference_alignment.ReferenceAlignment.record`), else ``None``
    reference_alignment: dict[str, object] | None = None
    #: the plates' lens distortion as used (:attr:`usdskin.geometry.lens.PlateLens.record`), or None
    lens: dict[str, object] | None = None
    #: the STMap that gave it (``skinTracking:undistortMap``), or None
    undistort_map: Asset | None = None


@dataclass
class TrackedPrim:
    """A handle on one output prim being written."""

    path: str
    points: Usd.Attribute
    extent: Usd.Attribute
    visible: Usd.Attribute
    to_local: dict[int, np.ndarray]
    confidence: Usd.Attribute | None = None


class SkinLayerWriter:
    """Builds the output layer over the input shot and commits it atomically."""

    def __init__(
        self, shot_stage: Usd.Stage, shot_path: str, out_path: str, *, sublayer: bool = True
    ) -> None:
        self.shot = shot_stage
        self.shot_path = os.path.abspath(shot_path)
        self.out_path = os.path.abspath(out_path)
        self.out_dir = os.path.dirname(self.out_path)
        self.sublayer = sublayer
        self.layer = Sdf.Layer.CreateAnonymous("skin.usda")
        # composed over the layer open in ``shot_stage`` (a farm job's crate copy of the shot
        # composes as the shot does), recorded as ``shot_path`` at commit
        self.layer.subLayerPaths.append(shot_stage.GetRootLayer().realPath or self.shot_path)
        with usd_diagnostics(shot_path, report=False):  # the shot's, reported when it was read
            self.stage = Usd.Stage.Open(self.layer)
        self.stage.SetEditTarget(Usd.EditTarget(self.layer))
        self._clipped: list[str] = []  # prims whose samples are in value clips
        self.staged: list[tuple[str, str]] = []  # (staged, final) clip paths, moved at commit
        self.made_folders: list[str] = []  # clip folders this run made: removed on failure if left empty
        self._copy_stage_metadata()

    def _copy_stage_metadata(self) -> None:
        src = self.shot.GetRootLayer()
        lay = self.layer
        if src.HasStartTimeCode():
            lay.startTimeCode = src.startTimeCode
        if src.HasEndTimeCode():
            lay.endTimeCode = src.endTimeCode
        if src.HasTimeCodesPerSecond():
            lay.timeCodesPerSecond = src.timeCodesPerSecond
        if src.HasFramesPerSecond():
            lay.framesPerSecond = src.framesPerSecond
        UsdGeom.SetStageMetersPerUnit(self.stage, UsdGeom.GetStageMetersPerUnit(self.shot))
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.GetStageUpAxis(self.shot))
        if src.defaultPrim:
            lay.defaultPrim = src.defaultPrim
        lay.documentation = (
            f"Sliding skin tracked by usdskin {__version__} from {os.path.basename(self.shot_path)}"
        )

    # ----------------------------------------------------------------- prims
    def define(
        self, reference_path: str, out_prim_path: str, provenance: Provenance, to_local: dict[int, np.ndarray]
    ) -> TrackedPrim:
        self._uninstance(out_prim_path)
        ref = self.stage.GetPrimAtPath(reference_path)
        if self.stage.GetPrimAtPath(out_prim_path):
            raise OutputError(
                f"output prim {out_prim_path} already exists in the shot; remove it or rename the request"
            )
        out = self.stage.DefinePrim(out_prim_path, "Mesh")
        rmesh, omesh = UsdGeom.Mesh(ref), UsdGeom.Mesh(out)
        for name in _COPIED_ATTRS:
            a = ref.GetAttribute(name)
            if a and a.HasAuthoredValue():
                out.CreateAttribute(name, a.GetTypeName(), a.GetVariability() == Sdf.VariabilityVarying).Set(
                    a.Get()
                )
        omesh.CreateOrientationAttr().Set(rmesh.GetOrientationAttr().Get())
        omesh.CreateSubdivisionSchemeAttr().Set(rmesh.GetSubdivisionSchemeAttr().Get())
        self._copy_st(ref, out)
        self._copy_binding(ref, out)
        self._copy_xform(ref, out)
        self._record(out, reference_path, provenance)
        vis = UsdGeom.PrimvarsAPI(out).CreatePrimvar(
            "skinTracking:visible", Sdf.ValueTypeNames.BoolArray, UsdGeom.Tokens.vertex
        )
        vis.GetAttr().SetDocumentation(
            "Per vertex and frame: tracked from the plate (else following the body)."
        )
        # declared here like the other per-frame attributes, whether or not the schema is
        # registered: with the samples in value clips, a layer flattened without the plugin
        # would otherwise drop it
        conf = out.CreateAttribute("skinTracking:confidence", Sdf.ValueTypeNames.Float, False)
        self._hide_reference(ref)
        return TrackedPrim(
            out_prim_path, omesh.CreatePointsAttr(), omesh.CreateExtentAttr(), vis.GetAttr(), to_local,
            conf,
        )

    def _hide_reference(self, ref: Usd.Prim) -> None:
        """The superseded reference skin, invisible in the output layer only (the shot keeps
        it as it is): it lies where the tracked skin starts and would hide it in a viewer.
        Removing this one opinion from the output layer shows it again."""
        UsdGeom.Imageable(ref).CreateVisibilityAttr().Set(UsdGeom.Tokens.invisible)

    def _uninstance(self, path: str) -> None:
        """Make ``path`` authorable when it lies inside an instance (a reference skin in an
        instanceable asset): USD ignores opinions below an instance, so the output layer
        sets ``instanceable = false`` on each enclosing instance, outermost first. The shot
        is untouched; only these instances stop sharing their prototype."""
        parent = Sdf.Path(path).GetParentPath()
        while True:
            roots = [p for p in parent.GetPrefixes() if self.stage.GetPrimAtPath(p).IsInstance()]
            if not roots:
                return
            self.stage.GetPrimAtPath(roots[0]).SetInstanceable(False)
            log.info("%s is inside instance %s: the output layer makes that prim not instanceable, so the "
                     "tracked skin can be authored beside the reference", path, roots[0])

    def _copy_st(self, ref: Usd.Prim, out: Usd.Prim) -> None:
        src = UsdGeom.PrimvarsAPI(ref).GetPrimvar("st")
        dst = UsdGeom.PrimvarsAPI(out).CreatePrimvar(
            "st", src.GetTypeName(), src.GetInterpolation(), src.GetElementSize()
        )
        dst.Set(src.Get())
        if src.IsIndexed():
            dst.SetIndices(src.GetIndices())

    def _copy_binding(self, ref: Usd.Prim, out: Usd.Prim) -> None:
        rels = [r for r in ref.GetRelationships() if r.GetName().startswith("material:binding")]
        if not rels:
            return
        out.AddAppliedSchema("MaterialBindingAPI")
        for r in rels:
            nr = out.CreateRelationship(r.GetName(), False)
            nr.SetTargets(r.GetTargets())
            for key in ("bindMaterialAs",):
                if r.HasMetadata(key):
                    nr.SetMetadata(key, r.GetMetadata(key))

    def _copy_xform(self, ref: Usd.Prim, out: Usd.Prim) -> None:
        src, dst = UsdGeom.Xformable(ref), UsdGeom.Xformable(out)
        for op in src.GetOrderedXformOps():
            name = op.GetName()
            a = op.GetAttr()
            b = out.CreateAttribute(name, a.GetTypeName())
            samples = a.GetTimeSamples()
            if samples:
                for t in samples:
                    b.Set(a.Get(t), t)
            elif a.HasAuthoredValue():
                b.Set(a.Get())
        order = src.GetXformOpOrderAttr()
        if order and order.HasAuthoredValue():
            dst.CreateXformOpOrderAttr().Set(order.Get())

    def _record(self, out: Usd.Prim, reference_path: str, prov: Provenance) -> None:
        out.AddAppliedSchema(API)
        config, frames, plates, texture = prov.config, prov.frames, prov.plates, prov.texture
        t = Sdf.ValueTypeNames

        def attr(name: str, typ: Sdf.ValueTypeName, value: object) -> Usd.Attribute:
            # the schema's own definition (type, uniform variability) when it is registered
            a = out.GetAttribute(f"skinTracking:{name}")
            if not a:
                a = out.CreateAttribute(f"skinTracking:{name}", typ, False, Sdf.VariabilityUniform)
            a.Set(value)
            return a

        out.CreateRelationship("skinTracking:body", False).SetTargets([Sdf.Path(prov.body_path)])
        out.CreateRelationship("skinTracking:camera", False).SetTargets([Sdf.Path(prov.camera_path)])
        out.CreateRelationship("skinTracking:source", False).SetTargets([Sdf.Path(reference_path)])
        if plates is not None:  # plates from a time-sampled back plate stay on the camera
            attr("plates", t.Asset, Sdf.AssetPath(relative_asset(plates.absolute, self.out_dir)))
        if texture is not None:
            attr("texture", t.Asset, Sdf.AssetPath(relative_asset(texture.absolute, self.out_dir)))
        attr("textureSource", t.Token, prov.texture_source)
        if prov.lens is not None:
            # the model, and every value used as a key path customData {usdskin: {lens: {...}}}
            lens = attr("lensDistortion", t.Token, str(prov.lens["model"]))
            values = {k: Vt.IntArray(list(v)) if isinstance(v, list) else _plain(v)
                      for k, v in prov.lens.items()}
            lens.SetCustomDataByKey("usdskin:lens", values)
        if prov.undistort_map is not None:
            stmap = relative_asset(prov.undistort_map.absolute, self.out_dir)
            attr("undistortMap", t.Asset, Sdf.AssetPath(stmap))
        spaces = (("platesColorSpace", prov.plates_space), ("textureColorSpace", prov.texture_space))
        for name, space in spaces:
            if space is not None:
                recorded = attr(name, t.String, space.name)
                for key, value in space.record().items():
                    recorded.SetCustomDataByKey(key, value)
        flow = attr("flow", t.Token, config.flow)
        if prov.flow_params:
            # a key path: customData {usdskin: {params: {...}}}, read back with GetCustomDataByKey
            flow.SetCustomDataByKey("usdskin:params", {k: _plain(v) for k, v in prov.flow_params.items()})
        for f, s in settings():  # the table of settings, in its order (flow first, above)
            if s.recorded and f.name != "flow":
                attr(s.prop, t.Find(s.usd_type), _RECORD_CASTS[s.usd_type](getattr(config, f.name)))
        attr("frameRange", t.Int2, Gf.Vec2i(int(frames[0]), int(frames[-1])))
        if prov.landmark_vertices is not None and config.landmarks_model is not None:
            attr("landmarks:vertexIndices", t.IntArray,
                 Vt.IntArray.FromNumpy(np.asarray(prov.landmark_vertices, np.int32)))
            model = relative_asset(config.landmarks_model, self.out_dir)
            attr("landmarks:model", t.Asset, Sdf.AssetPath(model))
            attr("landmarks:radius", t.Float, float(config.landmarks_radius))
        attr("version", t.String, __version__)
        if prov.reference_alignment is not None:
            out.SetCustomDataByKey(ALIGNMENT_KEY, _alignment_record(prov.reference_alignment))

    # ---------------------------------------------------------------- frames
    def write_frame(
        self, prim: TrackedPrim, frame: int, points_world: np.ndarray, visible: np.ndarray,
        confidence: float | None = None,
    ) -> np.ndarray:
        """Author ``points`` (in the prim's own space), ``extent``, visibility and the
        frame's confidence at ``frame``; returns the authored points, float32 ``(N, 3)``."""
        local = local_points(prim.to_local[frame], points_world)
        self.author_frame(prim, frame, local, visible, confidence)
        return local

    def author_frame(
        self, prim: TrackedPrim, frame: int, local: np.ndarray, visible: np.ndarray,
        confidence: float | None = None,
    ) -> None:
        """Author already-local float32 points ``(N, 3)`` (a checkpoint's) at ``frame``."""
        try:
            values = frame_values(FrameSample(frame, local, visible, confidence))
        except RuntimeError as exc:
            raise RuntimeError(f"{prim.path}: {exc}") from None
        t = Usd.TimeCode(frame)
        if prim.confidence is None:
            values.pop("skinTracking:confidence", None)
        attrs = {"points": prim.points, "extent": prim.extent, "primvars:skinTracking:visible": prim.visible,
                 "skinTracking:confidence": prim.confidence}
        for name, value in values.items():
            attrs[name].Set(value, t)

    def stitch_clips(self, prim: TrackedPrim, clips: list[tuple[str, int]], last: int, manifest: str) -> None:
        """Point ``prim``'s time-varying attributes at value clips (see :mod:`usdskin.usd.clips`)
        instead of authoring samples here: ``clips`` are ``(path, first active frame)``,
        ``last`` the last tracked frame. Clips staged in :attr:`staged` (by a
        :class:`~usdskin.usd.clips.ClipStream`) move to their final paths at :meth:`commit`."""
        stitch(self.stage.GetPrimAtPath(prim.path), clips, last, manifest)
        self._clipped.append(prim.path)

    # ---------------------------------------------------------------- commit
    def commit(self) -> str:
        """Export to a temporary file beside the output and rename it into place."""
        self.stage = None  # stop composing before the sublayer path turns relative
        for path in self._clipped:
            reanchor(self.layer, path, self.out_dir)
        self.layer.subLayerPaths.clear()
        if self.sublayer:
            self.layer.subLayerPaths.append(relative_asset(self.shot_path, self.out_dir))
        tmp = temp_path(self.out_path)
        try:
            export_layer(self.layer, tmp, self.out_path)
            with uninterruptible():
                move_staged(self.staged)
                self.staged = []
                os.replace(tmp, self.out_path)
                WRITTEN.append(self.out_path)
        except OSError as exc:
            raise OutputError(f"cannot write output {self.out_path}: {exc.strerror or exc}") from None
        finally:
            discard_staged(self.staged)
            with contextlib.suppress(FileNotFoundError):
                os.remove(tmp)
        return self.out_path

    def discard(self) -> None:
        """A failed run: remove the clips staged for this output (nothing else was written)."""
        discard_staged(self.staged)
        self.staged = []
        for folder in reversed(self.made_folders):
            remove_if_empty(folder)


def _alignment_record(record: dict[str, object]) -> dict[str, object]:
    """The registration step's record as USD values: the 4x4 transform in USD's row-vector
    convention (``p' = p * M``, as ``xformOp:transform``), vectors as ``double3``."""
    out: dict[str, object] = {}
    for key, value in record.items():
        if isinstance(value, np.ndarray) and value.shape == (4, 4):
            out[key] = Gf.Matrix4d(value.T.tolist())
        elif isinstance(value, np.ndarray):
            out[key] = Gf.Vec3d(*(float(v) for v in value))
        else:
            out[key] = _plain(value)
    return out


def _plain(v: object) -> object:
    if isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, np.generic):
        return v.item()
    return str(v)
