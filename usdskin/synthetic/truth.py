"""Ground truth of a synthetic shot, in the benchmark's truth-folder format.

``truth/`` holds, for ``T`` frames and the ``N`` reference skin vertices (world space,
scene units; pixels per SHOT_FORMAT.md, ``(u, v)`` from the top-left corner):

- ``skin_world.npy`` ``(T, N, 3)`` float64: where each skin vertex truly is;
- ``body_attached_world.npy`` ``(T, N, 3)``: the baseline that glues each vertex to the
  body at its first-frame body parameters and follows the body's motion;
- ``uv_px.npy`` ``(T, N, 2)``: the contract projection of ``skin_world`` by the shot camera;
- ``visibility.npy`` ``(T, N)`` bool: see :data:`VISIBILITY_RULE`;
- ``skin_chart.npy`` ``(T, N, 2)``: the body parameters ``(a [rad], s [cm])`` under each
  skin vertex at each frame;
- ``frames.json``: time codes, plate size, units, prim paths, the camera of every frame
  and a description of how it all was made.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from usdskin._version import __version__
from usdskin.synthetic.params import LATER_FIELDS, SceneParams
from usdskin.synthetic.scene_base import SceneBase
from usdskin.synthetic.tube import face_normals

#: How ``visibility.npy`` is decided, recorded in ``frames.json``.
VISIBILITY_RULE = (
    "in front of the camera, projects inside the plate, body face normal toward the camera, "
    "and the first hit of the ray from the camera centre is the vertex itself (within 0.04 mm)"
)
_OCCLUSION_TOLERANCE_CM = 0.004


@dataclass(frozen=True)
class Truth:
    """The truth arrays; shapes as in the module docstring."""

    skin_world: np.ndarray
    body_attached_world: np.ndarray
    uv_px: np.ndarray
    visibility: np.ndarray
    skin_chart: np.ndarray


def visible(scene: SceneBase, k: int, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Visibility ``(N,)`` of world ``points (N, 3)`` on body ``faces (N,)`` at frame ``k``."""
    cam = scene.camera(k)
    uv, depth = cam.project(points)
    verts = scene.body_world(k)
    tris = scene.shape.faces()
    toward = cam.center - points
    dist = np.linalg.norm(toward, axis=1)
    facing = np.einsum("nd,nd->n", face_normals(verts, tris)[faces], toward) > 0
    occluder = scene.occluder_world(k)
    if occluder is not None:  # the occluder hides skin as the body does
        verts = np.concatenate([verts, occluder[0]])
        tris = np.concatenate([tris, occluder[1] + len(verts) - len(occluder[0])])
    caster = RayMeshIntersector(trimesh.Trimesh(verts, tris, process=False))
    d = -toward / dist[:, None]
    o = np.broadcast_to(cam.center, points.shape).copy()
    first = caster.intersects_first(o, d)
    t_hit = np.full(len(points), np.inf)
    ok = first >= 0
    if ok.any():
        tri = verts[tris[first[ok]]]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        p = np.cross(d[ok], e2)
        q = np.cross(o[ok] - tri[:, 0], e1)
        t_hit[ok] = np.einsum("nd,nd->n", e2, q) / np.einsum("nd,nd->n", e1, p)
    unoccluded = t_hit >= dist - _OCCLUSION_TOLERANCE_CM
    return (depth > 0) & cam.in_frame(uv) & facing & unoccluded


def compute_truth(scene: SceneBase) -> Truth:
    """Every truth array of ``scene``."""
    xs, gs, uvs, vis, chart = [], [], [], [], []
    for k in range(scene.params.frames):
        x, faces = scene.skin_world(k)
        g, _ = scene.body_attached_world(k)
        uv, _ = scene.camera(k).project(x)
        xs.append(x)
        gs.append(g)
        uvs.append(uv)
        vis.append(visible(scene, k, x, faces))
        chart.append(scene.skin_params(k))
    return Truth(np.stack(xs), np.stack(gs), np.stack(uvs), np.stack(vis), np.stack(chart))


def camera_record(scene: SceneBase, k: int) -> dict:
    """frames.json camera entry of frame ``k`` (cam_to_world column-vector 4 x 4, lens, pixels)."""
    cam = scene.camera(k)
    w, h = cam.width, cam.height
    return dict(
        cam_to_world=cam.camera_to_world.tolist(),
        focalLength=cam.focal_length,
        horizontalAperture=cam.horizontal_aperture,
        verticalAperture=cam.vertical_aperture,
        horizontalApertureOffset=cam.horizontal_aperture_offset,
        verticalApertureOffset=cam.vertical_aperture_offset,
        fx_px=cam.focal_length * w / cam.horizontal_aperture,
        fy_px=cam.focal_length * h / cam.vertical_aperture,
        cx_px=(1.0 - cam.horizontal_aperture_offset / (cam.horizontal_aperture / 2)) * w / 2,
        cy_px=(1.0 + cam.vertical_aperture_offset / (cam.vertical_aperture / 2)) * h / 2,
    )


def baseline_px(truth: Truth, scene: SceneBase) -> list[float]:
    """Per-frame RMSE (px) over visible vertices of the body-attached baseline against truth."""
    out = []
    for k in range(scene.params.frames):
        uv_g, _ = scene.camera(k).project(truth.body_attached_world[k])
        err = np.linalg.norm(uv_g - truth.uv_px[k], axis=1)[truth.visibility[k]]
        out.append(float(np.sqrt(np.mean(err**2))) if err.size else 0.0)
    return out


def frames_record(scene: SceneBase, truth: Truth, paths: dict[str, str], description: str,
                  render: dict, prims: dict[str, str]) -> dict:
    """Everything frames.json holds; ``paths`` are relative to the truth folder."""
    p = scene.params
    slide_mm = np.linalg.norm(truth.skin_world - truth.body_attached_world, axis=2) * 10.0
    sizes = sorted({int(c) for c in scene.skin_face_counts})
    original = is_original(p)
    defaults = SceneParams()
    params = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(p).items()
              if not (k in LATER_FIELDS and getattr(defaults, k) == v)}
    record = dict(
        scene=p.name,
        description=description,
        generator=dict(
            tool="usdskin.synthetic", version=__version__, params=params,
            **scene.generator_extras(),
        ),
        time_codes=scene.time_codes,
        frame_numbering="frame k (1-based) = time code startTimeCode + k - 1",
        image_size=[p.width, p.height],
        metersPerUnit=0.01,
        upAxis="Y",
        timeCodesPerSecond=p.fps,
        framesPerSecond=p.fps,
        shot_layer=paths["shot_layer"],
        plates=paths["plates"],
        texture=paths["texture"],
        texture_size=[scene.texture_width, scene.texture_height],
        skin_prim=prims["skin"],
        body_prim=prims["body"],
        camera_prim=prims["camera"],
        n_vertices=int(truth.skin_world.shape[1]),
        n_faces=int(scene.skin_face_counts.size),
        face_sizes=sizes,
        cameras=[camera_record(scene, k) for k in range(p.frames)],
        slide_max_mm=slide_mm.max(axis=1).tolist(),
        slide_rms_mm=np.sqrt(np.mean(slide_mm**2, axis=1)).tolist(),
        baseline_rmse_px=baseline_px(truth, scene),
        visible_fraction=truth.visibility.mean(axis=1).tolist(),
        skin_chart=scene.chart_description,
        render=render,
        visibility_rule=VISIBILITY_RULE,
    )
    if not original:
        per_frame = skin_mm_per_px(scene, truth)
        record["mm_per_px"] = float(np.nanmedian(per_frame))
        record["mm_per_px_per_frame"] = [None if not np.isfinite(v) else float(v) for v in per_frame]
    return record


def is_original(p: SceneParams) -> bool:
    """Whether ``p`` uses only what the first release had (its frames.json is written as
    that release wrote it, without the later keys)."""
    defaults = SceneParams()
    return p.scene in ("finger", "forearm") and all(
        getattr(p, k) == getattr(defaults, k) for k in LATER_FIELDS)


def skin_edges(scene: SceneBase) -> np.ndarray:
    """Unique polygon edges ``(E, 2)`` of the reference skin mesh."""
    counts, idx = scene.skin_face_counts.astype(np.int64), scene.skin_face_indices.astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    nxt = np.arange(idx.size) + 1
    nxt[starts + counts - 1] = starts
    return np.unique(np.sort(np.stack([idx, idx[nxt]], axis=1), axis=1), axis=0)


def skin_mm_per_px(scene: SceneBase, truth: Truth) -> np.ndarray:
    """Per-frame median mm per pixel on the skin, ``(T,)``, over edges with both ends visible."""
    from usdskin.evaluation.scoring import mm_per_px

    return mm_per_px(truth.skin_world, truth.uv_px, truth.visibility, skin_edges(scene), 10.0)


def write_truth(folder: str, truth: Truth, record: dict) -> None:
    """Write the truth arrays and ``frames.json`` into ``folder``."""
    os.makedirs(folder, exist_ok=True)
    for name in ("skin_world", "body_attached_world", "uv_px", "visibility", "skin_chart"):
        np.save(os.path.join(folder, f"{name}.npy"), getattr(truth, name))
    with open(os.path.join(folder, "frames.json"), "w") as fh:
        json.dump(record, fh, indent=1)
        fh.write("\n")
