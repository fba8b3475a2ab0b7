"""The synthetic shot's USD layer, written to the shot contract (SHOT_FORMAT.md).

Layout (``<Group>`` is ``Finger``, ``Arm``, ``Hand`` or ``Face``)::

    /World                  Xform, kind assembly, defaultPrim
      /<Group>              Xform, kind component, static translate + rotateY (double)
        /Body               Mesh, triangles, time-sampled points and extent
        /Skin               Mesh, the reference skin: default-time points on the body at
                            the first frame (or off it by ``reference_offset``), tris and
                            quads, primvars:st, SkinTrackingAPI
      /Looks/SkinMaterial   UsdPreviewSurface <- UsdUVTexture <- UsdPrimvarReader_float2
      /Looks/BodyMaterial   UsdPreviewSurface, constant colour
      /Camera               perspective, xformOp:transform (time-sampled with camera motion)

With ``skel_body`` the body is a UsdSkel rig (:mod:`.rig`) instead of a point cache:
``<Group>`` is a ``SkelRoot``, ``<Group>/Skeleton`` a joint chain along the tube driven by
``<Group>/Skeleton/Animation`` (time-sampled translations, rotations, scales), and
``Body`` holds the rest points with ``SkelBindingAPI`` (two joints a point, the skinning
method asked for).

The ``SkinTrackingAPI`` request is authored with ``AddAppliedSchema`` and explicitly
typed attributes, so the layer is the same whether or not the schema plugin is
registered in this process. Asset paths are relative to the layer.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

from usdskin.errors import OutputError
from usdskin.synthetic.rig import joint_frames, make_rig, quaternions, rest_points
from usdskin.synthetic.scene_base import SceneBase

#: Colour of the body material and of the body's displayColor (linear RGB).
BODY_RGB = (0.62, 0.42, 0.34)
#: ``reference_offset``'s directions in the group's frame: the translation's, and the axis of the
#: rotation about the skin's centroid. Neither is a body axis, so the offset moves the skin off the
#: body and along it at once, as a scan placed by hand would be.
OFFSET_DIRECTION = (1.0, 2.0, 2.0)
OFFSET_AXIS = (2.0, -1.0, 2.0)


_GROUPS = {"finger": "Finger", "forearm": "Arm", "finger-flexing": "Finger", "hand-grasping": "Hand",
           "eye-region": "Face"}


def group_name(scene: SceneBase) -> str:
    """Name of the prim that holds body and skin."""
    return _GROUPS[scene.params.scene]


def prim_paths(scene: SceneBase) -> dict[str, str]:
    """Paths of the body, skin and camera prims."""
    g = f"/World/{group_name(scene)}"
    paths = dict(body=f"{g}/Body", skin=f"{g}/Skin", camera="/World/Camera", group=g)
    if scene.params.occluder:
        paths["occluder"] = "/World/Occluder"
    return paths


def _occluder(stage: Usd.Stage, scene: SceneBase, path: str) -> None:
    """The occluder sphere as a mesh with time-sampled world points (no transform)."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    faces = scene.occluder.faces
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1).astype(np.int32)))
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateDisplayColorAttr([Gf.Vec3f(0.8, 0.6, 0.5)])
    pts_attr, ext_attr = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
    for k, tc in enumerate(scene.time_codes):
        v, _ = scene.occluder_world(k)
        pts_attr.Set(_points(v), Usd.TimeCode(tc))
        ext_attr.Set(_extent(v), Usd.TimeCode(tc))


def _extent(points: np.ndarray) -> Vt.Vec3fArray:
    p = np.asarray(points, np.float32)
    lo, hi = (tuple(float(x) for x in v) for v in (p.min(axis=0), p.max(axis=0)))
    return Vt.Vec3fArray([Gf.Vec3f(*lo), Gf.Vec3f(*hi)])


def _points(points: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, np.float32))


def offset_reference(local: np.ndarray, mm: float, degrees: float) -> np.ndarray:
    """The reference skin's points ``local (N, 3)`` (the group's frame, cm) moved rigidly:
    rotated by ``degrees`` about :data:`OFFSET_AXIS` through their centroid, then translated
    by ``mm`` along :data:`OFFSET_DIRECTION`."""
    axis = np.asarray(OFFSET_AXIS) / np.linalg.norm(OFFSET_AXIS)
    a = np.radians(degrees)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + np.sin(a) * k + (1.0 - np.cos(a)) * (k @ k)  # Rodrigues
    centre = local.mean(axis=0)
    step = np.asarray(OFFSET_DIRECTION) / np.linalg.norm(OFFSET_DIRECTION) * (mm / 10.0)
    return (local - centre) @ rot.T + centre + step


def _materials(stage: Usd.Stage, texture: str) -> tuple[UsdShade.Material, UsdShade.Material]:
    UsdGeom.Scope.Define(stage, "/World/Looks")
    skin = UsdShade.Material.Define(stage, "/World/Looks/SkinMaterial")
    surf = UsdShade.Shader.Define(stage, "/World/Looks/SkinMaterial/PreviewSurface")
    surf.CreateIdAttr("UsdPreviewSurface")
    surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.5)
    surf.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    reader = UsdShade.Shader.Define(stage, "/World/Looks/SkinMaterial/StReader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    st_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    tex = UsdShade.Shader.Define(stage, "/World/Looks/SkinMaterial/AlbedoTexture")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(texture))
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
    tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
    rgb = tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    skin.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    body = UsdShade.Material.Define(stage, "/World/Looks/BodyMaterial")
    bsurf = UsdShade.Shader.Define(stage, "/World/Looks/BodyMaterial/PreviewSurface")
    bsurf.CreateIdAttr("UsdPreviewSurface")
    bsurf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*BODY_RGB))
    bsurf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.6)
    body.CreateSurfaceOutput().ConnectToSource(bsurf.ConnectableAPI(), "surface")
    return skin, body


def _request(prim: Usd.Prim, paths: dict[str, str], plates: str, texture: str, space: str | None,
             undistort_map: str | None = None) -> None:
    """Author the SkinTrackingAPI request with explicit types (the schema may be unknown)."""
    prim.AddAppliedSchema("SkinTrackingAPI")
    prim.CreateRelationship("skinTracking:body", custom=False).SetTargets([paths["body"]])
    prim.CreateRelationship("skinTracking:camera", custom=False).SetTargets([paths["camera"]])
    if "occluder" in paths:
        prim.CreateRelationship("skinTracking:occluders", custom=False).SetTargets([paths["occluder"]])
    uniform = Sdf.VariabilityUniform
    names = Sdf.ValueTypeNames
    for name, type_, value in (
        ("plates", names.Asset, Sdf.AssetPath(plates)),
        ("texture", names.Asset, Sdf.AssetPath(texture)),
        ("flow", names.Token, "dis"),
        ("lambda", names.Float, 0.1),
        ("driftCorrection", names.Bool, True),
        ("bodyMap", names.Token, "raycast"),
    ):
        prim.CreateAttribute(f"skinTracking:{name}", type_, False, uniform).Set(value)
    if space is not None:
        prim.CreateAttribute("skinTracking:platesColorSpace", names.String, False, uniform).Set(space)
    if undistort_map is not None:
        prim.CreateAttribute("skinTracking:undistortMap", names.Asset, False, uniform).Set(
            Sdf.AssetPath(undistort_map))


def _lens(cam: UsdGeom.Camera, scene: SceneBase) -> None:
    """The plates' lens calibration, in the ``OmniLensDistortionOpenCvPinholeAPI`` convention."""
    from usdskin.synthetic.render import lens_calibration

    cal = lens_calibration(scene)
    if cal is None:
        return
    prim = cam.GetPrim()
    prim.AddAppliedSchema("OmniLensDistortionOpenCvPinholeAPI")
    ns = "omni:lensdistortion"
    prim.CreateAttribute(f"{ns}:model", Sdf.ValueTypeNames.Token, False, Sdf.VariabilityUniform).Set(
        cal.model)
    for name, value in (("fx", cal.fx), ("fy", cal.fy), ("cx", cal.cx), ("cy", cal.cy), *cal.coefficients):
        prim.CreateAttribute(f"{ns}:{cal.model}:{name}", Sdf.ValueTypeNames.Float).Set(float(value))
    size = prim.CreateAttribute(f"{ns}:{cal.model}:imageSize", Sdf.ValueTypeNames.Int2)
    size.Set(Gf.Vec2i(*cal.image_size))


def _landmark_binding(prim: Usd.Prim, scene: SceneBase) -> None:
    """The eye's margin control points -> reference skin vertices (``eye-region`` only)."""
    vertices = getattr(scene, "margin_vertices", None)
    if vertices is None:
        return
    attr = prim.CreateAttribute("skinTracking:landmarks:vertexIndices", Sdf.ValueTypeNames.IntArray,
                                False, Sdf.VariabilityUniform)
    attr.Set(Vt.IntArray.FromNumpy(np.asarray(vertices, np.int32)))


def _camera(stage: Usd.Stage, scene: SceneBase, path: str) -> None:
    cam = UsdGeom.Camera.Define(stage, path)
    c0 = scene.camera(0)
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateFocalLengthAttr(c0.focal_length)
    cam.CreateHorizontalApertureAttr(c0.horizontal_aperture)
    cam.CreateVerticalApertureAttr(c0.vertical_aperture)
    cam.CreateHorizontalApertureOffsetAttr(c0.horizontal_aperture_offset)
    cam.CreateVerticalApertureOffsetAttr(c0.vertical_aperture_offset)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.5, 1000.0))
    target = scene.body_world(0).mean(axis=0)
    cam.CreateFocusDistanceAttr(float(np.linalg.norm(c0.center - target)))
    op = cam.AddTransformOp()
    if scene.params.camera_motion:
        for k, tc in enumerate(scene.time_codes):
            op.Set(Gf.Matrix4d(scene.camera_to_world(k).T.tolist()), Usd.TimeCode(tc))
    else:
        op.Set(Gf.Matrix4d(c0.camera_to_world.T.tolist()))
    _lens(cam, scene)


def _skel_body(stage: Usd.Stage, scene: SceneBase, paths: dict[str, str], body: UsdGeom.Mesh) -> None:
    """Author the body as a UsdSkel rig: skeleton, animation and the body's binding."""
    rig = make_rig(scene)
    skel = UsdSkel.Skeleton.Define(stage, f"{paths['group']}/Skeleton")
    joints = Vt.TokenArray(rig.names)
    skel.CreateJointsAttr(joints)
    bind = rig.bind
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(m.T.tolist()) for m in bind]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(m.T.tolist()) for m in rig.local(bind)]))
    anim = UsdSkel.Animation.Define(stage, f"{paths['group']}/Skeleton/Animation")
    anim.CreateJointsAttr(joints)
    t_attr, r_attr, s_attr = (anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(),
                              anim.CreateScalesAttr())
    s_attr.Set(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * len(rig.names)))
    for k, tc in enumerate(scene.time_codes):
        local = rig.local(joint_frames(scene, rig, k))
        t_attr.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local[:, :3, 3], np.float32)),
                   Usd.TimeCode(tc))
        q = quaternions(local[:, :3, :3])
        r_attr.Set(Vt.QuatfArray([Gf.Quatf(float(w), float(x), float(y), float(z)) for w, x, y, z in q]),
                   Usd.TimeCode(tc))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    rest = rest_points(scene)
    body.CreatePointsAttr(_points(rest))
    body.CreateExtentAttr(_extent(rest))
    binding = UsdSkel.BindingAPI.Apply(body.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    n = rig.indices.shape[1]
    binding.CreateJointIndicesPrimvar(False, n).Set(Vt.IntArray.FromNumpy(rig.indices.reshape(-1)))
    binding.CreateJointWeightsPrimvar(False, n).Set(Vt.FloatArray.FromNumpy(rig.weights.reshape(-1)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateSkinningMethodAttr(scene.params.skel_body)


def write_shot(path: str, scene: SceneBase, plates: str, texture: str,
               undistort_map: str | None = None) -> dict[str, str]:
    """Write the shot layer to ``path``; ``plates``, ``texture`` (and the STMap
    ``undistort_map``) relative to it; prim paths."""
    p = scene.params
    paths = prim_paths(scene)
    stage = Usd.Stage.CreateInMemory()
    stage.SetMetadata("metersPerUnit", 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(scene.time_codes[0])
    stage.SetEndTimeCode(scene.time_codes[-1])
    stage.SetTimeCodesPerSecond(p.fps)
    stage.SetFramesPerSecond(p.fps)
    world = UsdGeom.Xform.Define(stage, "/World")
    Usd.ModelAPI(world.GetPrim()).SetKind(Kind.Tokens.assembly)
    stage.SetDefaultPrim(world.GetPrim())
    group_schema = UsdSkel.Root if p.skel_body else UsdGeom.Xform
    group = group_schema.Define(stage, paths["group"])
    Usd.ModelAPI(group.GetPrim()).SetKind(Kind.Tokens.component)
    group.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*scene.parent_translate))
    group.AddRotateYOp(UsdGeom.XformOp.PrecisionDouble).Set(scene.parent_rotate_y_deg)
    skin_mat, body_mat = _materials(stage, texture)

    body = UsdGeom.Mesh.Define(stage, paths["body"])
    faces = scene.shape.faces()
    body.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    body.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
    body.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    body.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    body.CreateDisplayColorAttr([Gf.Vec3f(*BODY_RGB)])
    if p.skel_body:
        _skel_body(stage, scene, paths, body)
    else:
        pts_attr, ext_attr = body.CreatePointsAttr(), body.CreateExtentAttr()
        for k, tc in enumerate(scene.time_codes):
            v = scene.body_local(k)
            pts_attr.Set(_points(v), Usd.TimeCode(tc))
            ext_attr.Set(_extent(v), Usd.TimeCode(tc))
    UsdShade.MaterialBindingAPI.Apply(body.GetPrim()).Bind(body_mat)

    skin = UsdGeom.Mesh.Define(stage, paths["skin"])
    x0, _ = scene.skin_world(0)
    mp_inv = np.linalg.inv(scene.parent_matrix)
    local = x0 @ mp_inv[:3, :3].T + mp_inv[:3, 3]
    if p.reference_offset is not None:
        local = offset_reference(local, *p.reference_offset)
    skin.CreatePointsAttr(_points(local))
    skin.CreateExtentAttr(_extent(local))
    skin.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(scene.skin_face_counts))
    skin.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(scene.skin_face_indices))
    skin.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    skin.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    st = np.ascontiguousarray(scene.skin_st, np.float32)
    pv_api = UsdGeom.PrimvarsAPI(skin.GetPrim())
    if p.st_interpolation == "vertex":
        pv = pv_api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        pv.Set(Vt.Vec2fArray.FromNumpy(st))
    else:
        pv = pv_api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                  UsdGeom.Tokens.faceVarying)
        pv.Set(Vt.Vec2fArray.FromNumpy(st))
        pv.SetIndices(Vt.IntArray.FromNumpy(scene.skin_face_indices))
    UsdShade.MaterialBindingAPI.Apply(skin.GetPrim()).Bind(skin_mat)
    _request(skin.GetPrim(), paths, plates, texture, p.plates_color_space, undistort_map)
    _landmark_binding(skin.GetPrim(), scene)
    _camera(stage, scene, paths["camera"])
    if "occluder" in paths:
        _occluder(stage, scene, paths["occluder"])
    if not stage.GetRootLayer().Export(path):
        raise OutputError(f"cannot write shot layer {path}")
    return paths
