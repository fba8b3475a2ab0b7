"""A tube scene's body as a skeleton rig: a joint chain along the tube, two influences a point.

The analytic body (:func:`.tube.deform`) moves each cross-section of the tube rigidly:
cross-section ``s`` is carried by the frame ``T_k(s)`` (origin on the bent axis, axes
twisted, bent and yawed with it). The rig samples those frames at joints along the rest
axis, with a joint at each end of every bend's span (where the bend starts and stops
curving, so no joint interval straddles a kink) and the rest spread evenly at most
``step`` apart, and binds every body vertex to the two joints either side of its rest
``s`` with weights linear in ``s``. Skinned, the rig reproduces the rendered body to a
few micrometres (docs/studio-shots.md gives the measured distance per scene and method).

Joints form one chain (``j00``, ``j00/j01``, ...): each joint's local transform is its
frame relative to its parent's. Numpy only; the shot writer authors it as UsdSkel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdskin.synthetic.tube import deform

#: Joints per bend half-width: joints sit at most ``half_width / JOINTS_PER_HALF_WIDTH`` apart.
JOINTS_PER_HALF_WIDTH = 8


@dataclass(frozen=True)
class TubeRig:
    """Joint chain and binding of a tube scene's body.

    joint_s: rest axis position of each joint ``(J,)`` (cm). names: UsdSkel joint paths.
    indices, weights: the two joints of every body vertex and their weights ``(V, 2)``.
    """

    joint_s: np.ndarray
    names: list[str]
    indices: np.ndarray
    weights: np.ndarray

    @property
    def bind(self) -> np.ndarray:
        """Skeleton-space bind transforms ``(J, 4, 4)``: a translation along the rest axis."""
        m = np.tile(np.eye(4), (len(self.joint_s), 1, 1))
        m[:, 0, 3] = self.joint_s
        return m

    def local(self, world: np.ndarray) -> np.ndarray:
        """Joint-local transforms ``(J, 4, 4)`` of skeleton-space joint transforms ``world``."""
        out = world.copy()
        out[1:] = np.linalg.inv(world[:-1]) @ world[1:]
        return out


def joint_positions(scene) -> np.ndarray:
    """Rest axis positions of the joints of a tube ``scene`` (cm), ascending, ends included."""
    shape = scene.shape
    bends = [(scene.joint, scene.bend_half_width)] + [(j, hw) for j, _, _, hw in scene.extra_joints]
    step = min(hw for _, hw in bends) / JOINTS_PER_HALF_WIDTH
    breaks = sorted({0.0, shape.length} | {min(max(j + d, 0.0), shape.length)
                                           for j, hw in bends for d in (-hw, hw)})
    s = [0.0]
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        n = max(1, int(np.ceil((b - a) / step - 1e-9)))
        s.extend(a + (b - a) * np.arange(1, n + 1) / n)
    return np.asarray(s)


def make_rig(scene) -> TubeRig:
    """The rig of a tube ``scene``: joints, names and the binding of its body vertices."""
    s = joint_positions(scene)
    names, path = [], ""
    for i in range(len(s)):
        path = f"{path}/j{i:02d}" if path else f"j{i:02d}"
        names.append(path)
    rest_s = scene.shape.vertex_params()[:, 1]
    j = np.clip(np.searchsorted(s, rest_s, side="right") - 1, 0, len(s) - 2)
    t = np.clip((rest_s - s[j]) / (s[j + 1] - s[j]), 0.0, 1.0)
    indices = np.stack([j, j + 1], axis=1).astype(np.int32)
    weights = np.stack([1.0 - t, t], axis=1).astype(np.float32)
    return TubeRig(s, names, indices, weights)


def joint_frames(scene, rig: TubeRig, k: int) -> np.ndarray:
    """Skeleton-space (body-local) frames ``(J, 4, 4)`` of the rig's joints at frame ``k``.

    Each is the analytic deformation's rigid frame of the cross-section at the joint: its
    origin is the deformed axis point, its Y and Z axes the deformed cross-section's
    (orthonormalised, so the frame is a rotation exactly).
    """
    s = rig.joint_s
    zero = np.zeros_like(s)
    pose = scene.pose(k)
    o = deform(scene.shape, pose, np.stack([s, zero, zero], 1))
    ey = deform(scene.shape, pose, np.stack([s, zero + 1.0, zero], 1)) - o
    ez = deform(scene.shape, pose, np.stack([s, zero, zero + 1.0], 1)) - o
    rot = np.stack([np.cross(ey, ez), ey, ez], axis=2)
    u, _, vt = np.linalg.svd(rot)
    m = np.tile(np.eye(4), (len(s), 1, 1))
    m[:, :3, :3] = u @ vt
    m[:, :3, 3] = o
    return m


def rest_points(scene) -> np.ndarray:
    """The body's bind-pose points ``(V, 3)`` (the straight rest tube), float32 values."""
    p = scene.shape.vertex_params()
    pts = scene.shape.rest_points(p[:, 0], p[:, 1])
    return np.round(pts, 4).astype(np.float32).astype(np.float64)


def quaternions(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(J, 4)`` as ``(w, x, y, z)`` of rotation matrices ``(J, 3, 3)``."""
    out = np.zeros((len(rot), 4))
    for i, r in enumerate(rot):
        t = np.trace(r)
        if t > 0:
            w = 0.5 * np.sqrt(1.0 + t)
            out[i] = (w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                      (r[1, 0] - r[0, 1]) / (4 * w))
        else:
            a = int(np.argmax(np.diag(r)))
            b, c = (a + 1) % 3, (a + 2) % 3
            q = np.zeros(4)
            q[1 + a] = 0.5 * np.sqrt(max(1.0 + r[a, a] - r[b, b] - r[c, c], 0.0))
            q[0] = (r[c, b] - r[b, c]) / (4 * q[1 + a])
            q[1 + b] = (r[b, a] + r[a, b]) / (4 * q[1 + a])
            q[1 + c] = (r[c, a] + r[a, c]) / (4 * q[1 + a])
            out[i] = q
    return out / np.linalg.norm(out, axis=1, keepdims=True)
