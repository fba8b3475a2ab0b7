"""The camera against the contract's pixel formula and against USD's own Gf.Camera."""

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

from usdskin.errors import MediaError
from usdskin.geometry.camera import PinholeCamera
from usdskin.usd.shot_reader import ShotReader


def contract_formula(cam_to_world, f, ah, av, oh, ov, w, h, xw):
    """SHOT_FORMAT.md, literally."""
    x = np.linalg.inv(cam_to_world) @ np.append(xw, 1.0)
    X, Y, Z = x[:3]
    x_ndc = (f * X / -Z - oh) / (ah / 2)
    y_ndc = (f * Y / -Z - ov) / (av / 2)
    return np.array([(x_ndc + 1) / 2 * w, (1 - y_ndc) / 2 * h])


def look_at(eye, target, up=(0, 1, 0)):
    eye, target, up = map(np.asarray, (eye, target, up))
    z = eye - target
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


@pytest.mark.parametrize("offsets", [(0.0, 0.0), (1.5, -0.8)])
def test_projection_matches_contract_formula(offsets):
    rng = np.random.default_rng(1)
    m = look_at((3, 2, 10), (0.2, -0.1, 0))
    cam = PinholeCamera(m, 35.0, 36.0, 20.25, offsets[0], offsets[1], 1920, 1080)
    pts = rng.normal(size=(50, 3))
    uv, depth = cam.project(pts)
    ref = np.array([contract_formula(m, 35.0, 36.0, 20.25, *offsets, 1920, 1080, p) for p in pts])
    np.testing.assert_allclose(uv, ref, atol=1e-9)
    assert np.all(depth > 0)


def test_rays_invert_projection_and_jacobian_is_derivative():
    rng = np.random.default_rng(2)
    cam = PinholeCamera(look_at((0, 0, 5), (0, 0, 0)), 50.0, 36.0, 24.0, 0.3, 0.2, 600, 400)
    pts = rng.normal(scale=0.5, size=(20, 3))
    uv, depth = cam.project(pts)
    o, d = cam.rays(uv)
    t = np.einsum("ij,ij->i", pts - o, d)
    np.testing.assert_allclose(o + t[:, None] * d, pts, atol=1e-9)
    eps = 1e-6
    jac = cam.jacobian(pts)
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = eps
        num = (cam.project(pts + dp)[0] - cam.project(pts - dp)[0]) / (2 * eps)
        np.testing.assert_allclose(jac[:, :, k], num, rtol=1e-5, atol=1e-4)


def test_projection_matches_gf_camera(tmp_path):
    """USD's own frustum maps the same points to the same NDC (independent check)."""
    m = look_at((1, 3, 8), (0, 0, 0))
    gf_cam = Gf.Camera(Gf.Matrix4d(*m.T.ravel()), Gf.Camera.Perspective, 36.0, 24.0, 2.0, -1.0, 40.0)
    cam = PinholeCamera(m, 40.0, 36.0, 24.0, 2.0, -1.0, 900, 600)
    pts = np.random.default_rng(3).normal(size=(10, 3))
    vp = gf_cam.frustum.ComputeViewMatrix() * gf_cam.frustum.ComputeProjectionMatrix()
    for p, uv in zip(pts, cam.project(pts)[0], strict=True):
        ndc = vp.Transform(Gf.Vec3d(*p))
        np.testing.assert_allclose(uv, [(ndc[0] + 1) / 2 * 900, (1 - ndc[1]) / 2 * 600], atol=1e-6)


def _camera_stage(path, ortho=False):
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    cam = UsdGeom.Camera.Define(stage, "/Cam")
    if ortho:
        cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(24.0)
    fl = cam.CreateFocalLengthAttr()
    op = cam.AddTranslateOp()
    for t in (1, 2, 3):
        op.Set(Gf.Vec3d(0.5 * t, 0, 10), t)
        fl.Set(30.0 + 5 * t, t)
    stage.GetRootLayer().Save()
    return stage


def test_time_sampled_camera_read_from_usd(tmp_path):
    _camera_stage(tmp_path / "cam.usda")
    reader = ShotReader(str(tmp_path / "cam.usda"))
    for t in (1, 2, 3):
        cam = reader.camera("/Cam", t, (300, 200))
        assert cam.focal_length == 30.0 + 5 * t
        np.testing.assert_allclose(cam.center, [0.5 * t, 0, 10])
        uv, _ = cam.project(np.array([[0.5 * t, 0, 0]]))
        np.testing.assert_allclose(uv, [[150, 100]], atol=1e-9)


def test_plate_aspect_mismatch_is_an_error(tmp_path):
    _camera_stage(tmp_path / "cam.usda")
    reader = ShotReader(str(tmp_path / "cam.usda"))
    with pytest.raises(MediaError, match=r"plates are 300x300 .* /Cam"):
        reader.camera("/Cam", 1, (300, 300))
    reader.camera("/Cam", 1, (3000, 2001))  # 0.05 % off: within tolerance



def test_compiled_jacobians_match_the_camera():
    """The compiled per-point Jacobian (Eq. 5's Gauss-Newton, the tangent Jacobians of the
    registration) is ``PinholeCamera.jacobian``, and the tangent Jacobian is it times the
    tangent frame ``e1`` = the axis projected on the tangent plane, ``e2 = n × e1``."""
    from usdskin.geometry.camera import world_jacobian
    from usdskin.tracking.tracker import _tangent_jacobian

    rng = np.random.default_rng(1)
    c2w = look_at((0.3, 0.4, 3.0), (0.0, 0.0, 0.0))
    cam = PinholeCamera(c2w, 50.0, 36.0, 24.0, 0.5, -0.3, 1024, 768)
    pts = rng.normal(scale=0.3, size=(60, 3))
    w2c = np.ascontiguousarray(cam.world_to_camera)
    su, sv, cu, cv = cam.pixel_scale()
    want = cam.jacobian(pts)
    uv, depth = cam.project(pts)
    jac = np.empty((2, 3))
    for i, p in enumerate(pts):
        px, py, z = world_jacobian(w2c, su, sv, p[0], p[1], p[2], jac)
        np.testing.assert_allclose(jac, want[i], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose([su * px / z + cu, sv * py / z + cv, z], [*uv[i], depth[i]], rtol=1e-12)
    axis = np.array([0.6, 0.0, 0.8])
    n = rng.normal(size=(60, 3))
    n[0] = axis  # parallel to the axis: the fallback frame n × x̂
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e1 = axis - (n @ axis)[:, None] * n
    e1[0] = np.cross(n[0], [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    frames = np.stack([e1, np.cross(n, e1)], axis=2)
    out = np.empty((60, 2, 2))
    _tangent_jacobian(w2c, su, sv, pts, n, axis, out)
    np.testing.assert_allclose(out, want @ frames, rtol=1e-12, atol=1e-9)


def test_tangent_frames_turn_smoothly_over_the_skin():
    """Neighbouring normals get nearly the same tangent frame (the lattice shares slides
    between them): along a path of normals that crosses |n_x| = 0.9, where the frame used
    before switched from n × x̂ to n × ŷ (a 90° turn between neighbours), and over a cap of
    normals around the view, the frame turns by about as much as the normal does."""
    from usdskin.tracking.tracker import _tangent_jacobian, tangent_axis

    cam = PinholeCamera(look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0)), 50.0, 36.0, 36.0, 0.0, 0.0, 512, 512)
    w2c = np.ascontiguousarray(cam.world_to_camera)
    su, sv = cam.pixel_scale()[:2]
    angle = np.linspace(0.3, 1.3, 400)  # normals turning from facing the camera towards +x
    n = np.stack([np.sin(angle), 0.2 * np.ones_like(angle), np.cos(angle)], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    cap = np.random.default_rng(3).normal(size=(300, 3)) * [0.5, 0.5, 0.0] + [0.0, 0.0, 1.0]
    normals = np.concatenate([n, cap / np.linalg.norm(cap, axis=1, keepdims=True)])
    pts = np.zeros((len(normals), 3))
    out = np.empty((len(normals), 2, 2))
    _tangent_jacobian(w2c, su, sv, pts, normals, tangent_axis(normals), out)
    # at the origin, seen head-on, d(u, v)/d(world) is diag(su, -sv) / depth on x and y: the
    # frames' image is their x, y components up to that scale
    e1 = out[: len(n), :, 0] * [1.0, -1.0]
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    step = np.degrees(np.arccos(np.clip(np.sum(e1[1:] * e1[:-1], axis=1), -1.0, 1.0)))
    assert step.max() < 1.0  # the normals turn by 0.15° a step
    # the axis is the direction least aligned with the normals
    axis = tangent_axis(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(np.abs(axis), [1.0, 0.0, 0.0], atol=1e-12)
