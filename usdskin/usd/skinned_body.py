"""A body mesh deformed by a UsdSkel skeleton, evaluated with OpenUSD's own skinning.

The shot reader's second half for the body (SHOT_FORMAT.md, ``skinTracking:body``;
docs/studio-shots.md, "UsdSkel bodies"): a body mesh
bound to a skeleton (``SkelBindingAPI`` under a ``SkelRoot``) is skinned at every frame
by ``UsdSkel`` itself (``UsdSkel.Cache`` -> ``SkeletonQuery`` for the skinning
transforms, ``SkinningQuery.ComputeSkinnedPoints`` for linear or dual-quaternion
skinning, ``BlendShapeQuery`` for blend shapes first), and placed in the world under the
skeleton's local-to-world transform, as UsdSkel renders skinned geometry (the mesh's own
transform has no effect). What UsdSkel would skin wrongly, skip or only warn about is
refused here with a :class:`~usdskin.errors.ShotError` naming the prim: an unknown
skinning method, joint indices out of range, weights that do not sum to one, a binding
outside a ``SkelRoot``, a deformer usdskin does not evaluate. A body is never read as its
rest pose by accident.

The binding's primvars are checked before UsdSkel reads them, so that UsdSkel's own
warnings (printed straight to the process's stderr) do not appear beside the one error
line.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdSkel

from usdskin.errors import ShotError

#: ``primvars:skel:skinningMethod`` values evaluated (UsdSkel's own two).
SKINNING_METHODS = ("classicLinear", "dualQuaternion")
#: Largest distance of a point's weight sum from 1 (UsdSkel does not normalise weights).
WEIGHT_SUM_TOLERANCE = 1e-3
#: Applied schemas on a body that usdskin reads past: none of them moves its points.
_INERT_SCHEMAS = {"MaterialBindingAPI", "CollectionAPI", "GeomModelAPI", "MotionAPI",
                  "PrimvarsAPI", "VisibilityAPI", "XformCommonAPI", "SkelBindingAPI",
                  "CoordSysAPI", "NodeDefAPI", "ShadowAPI", "LightListAPI", "SkinTrackingAPI"}
#: Words that name a deformation in an applied schema's name (case ignored).
_DEFORMER_WORDS = ("deform", "skin", "skel", "blendshape", "cloth", "muscle", "simulat",
                   "softbody")


def _binding_properties(prim: Usd.Prim) -> list[str]:
    """Names of the prim's authored UsdSkel binding properties (``skel:*``, ``primvars:skel:*``)."""
    return [p.GetName() for p in prim.GetAuthoredProperties()
            if p.GetName().startswith(("skel:", "primvars:skel:"))]


def check_deformers(prim: Usd.Prim, where: str) -> bool:
    """Whether UsdSkel skins the body; refuse a deformer usdskin does not evaluate.

    A body carries a UsdSkel binding when ``SkelBindingAPI`` is applied or any ``skel:``
    binding property is authored on it. UsdSkel skins it only under a ``SkelRoot``; a
    binding outside one has no meaning (UsdSkel ignores it, and ``UsdSkel.BakeSkinning``
    leaves it so on the point cache it bakes), so such a body is read as its time-sampled
    points, and refused when its points are not time-sampled (it would be its rest pose at
    every frame: a SkelRoot is missing). An applied schema whose name says it deforms (a
    physics deformable body, a cloth or muscle solver, another skinning system) is refused:
    its points at a frame are not what USD composes.
    """
    schemas = [str(s).split(":")[0] for s in prim.GetAppliedSchemas()]
    listop = prim.GetMetadata("apiSchemas")
    if listop is not None:
        schemas += [str(s).split(":")[0] for s in listop.ApplyOperations([])]
    for name in schemas:
        if name not in _INERT_SCHEMAS and any(w in name.lower() for w in _DEFORMER_WORDS):
            raise ShotError(f"{where}: applies {name}, a deformer usdskin does not evaluate; "
                            "bake the body to a point cache (time-sampled points)")
    bound = "SkelBindingAPI" in schemas or bool(_binding_properties(prim))
    if not bound:
        return False
    if UsdSkel.Root.Find(prim):
        return True
    if UsdGeom.Mesh(prim).GetPointsAttr().GetNumTimeSamples() > 1:
        return False
    raise ShotError(f"{where}: carries a UsdSkel binding but is not under a SkelRoot, so UsdSkel "
                    "does not deform it and its points are its rest pose at every frame; put the "
                    "skeleton and the body under a SkelRoot, or bake it to a point cache")


class SkinnedBody:
    """World-space points per frame of a body mesh that a UsdSkel skeleton deforms.

    Parameters
    ----------
    prim : Usd.Prim
        The body mesh, bound to a skeleton (:func:`check_deformers` returned True).
    frames : list of int
        The frames to be tracked: influences and blend shapes are checked at the first,
        the animation's samples against all of them.
    where : str
        ``"<shot>: body <path>"``, the start of every error message.
    """

    def __init__(self, prim: Usd.Prim, frames: list[int], where: str) -> None:
        self.prim = prim
        self.where = where
        root = UsdSkel.Root.Find(prim)
        self._check_binding_primvars(prim)  # before UsdSkel reads them (and warns)
        cache = UsdSkel.Cache()
        cache.Populate(root, Usd.TraverseInstanceProxies())
        binding = UsdSkel.BindingAPI(prim)
        skel = binding.GetInheritedSkeleton()
        if not skel:
            raise ShotError(f"{where}: carries a UsdSkel binding but no skel:skeleton is bound to it or "
                            f"to an ancestor under {root.GetPath()}")
        self.skeleton_path = str(skel.GetPath())
        self.skel_query = cache.GetSkelQuery(skel)
        if not self.skel_query:
            raise ShotError(f"{where}: skeleton {skel.GetPath()} is invalid (its joints, bind or "
                            "rest transforms do not agree)")
        self._check_animation(skel, frames)
        self.query = cache.GetSkinningQuery(prim)
        if not self.query or not (self.query.HasJointInfluences() or self.query.HasBlendShapes()):
            raise ShotError(f"{where}: is bound to skeleton {skel.GetPath()} but has no joint "
                            "influences (primvars:skel:jointIndices and jointWeights) or blend shapes; "
                            "UsdSkel leaves it undeformed")
        self.method = str(self.query.GetSkinningMethod())
        if self.query.HasJointInfluences() and self.method not in SKINNING_METHODS:
            raise ShotError(f"{where}: primvars:skel:skinningMethod is {self.method!r}; usdskin evaluates "
                            f"{' and '.join(SKINNING_METHODS)}")
        self.n_joints = self._joint_count(skel)
        self.n_points = len(UsdGeom.Mesh(prim).GetPointsAttr().Get(Usd.TimeCode(frames[0])) or [])
        self._influences_vary = any(
            pv.ValueMightBeTimeVarying() for pv in (self.query.GetJointIndicesPrimvar(),
                                                    self.query.GetJointWeightsPrimvar()) if pv)
        if self.query.HasJointInfluences():
            self._check_influences(frames[0])
        self.blend_shapes = self._blend_shapes() if self.query.HasBlendShapes() else None

    # ---------------------------------------------------------------- checks
    def _check_binding_primvars(self, prim: Usd.Prim) -> None:
        """Element sizes and interpolations of the influences, as UsdSkel wants them."""
        binding = UsdSkel.BindingAPI(prim)
        idx, wts = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
        has_i = bool(idx) and idx.HasAuthoredValue()
        has_w = bool(wts) and wts.HasAuthoredValue()
        if has_i != has_w:
            missing = "jointWeights" if has_i else "jointIndices"
            raise ShotError(f"{self.where}: has primvars:skel:{'jointIndices' if has_i else 'jointWeights'} "
                            f"but no primvars:skel:{missing}")
        if not has_i:
            return
        if idx.GetElementSize() != wts.GetElementSize() or idx.GetElementSize() < 1:
            raise ShotError(f"{self.where}: primvars:skel:jointIndices has elementSize "
                            f"{idx.GetElementSize()}, jointWeights {wts.GetElementSize()}; they must agree")
        for pv in (idx, wts):
            if pv.GetInterpolation() not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.constant):
                raise ShotError(f"{self.where}: {pv.GetName()} has {pv.GetInterpolation()} "
                                "interpolation; UsdSkel takes vertex or constant")
        if idx.GetInterpolation() != wts.GetInterpolation():
            raise ShotError(f"{self.where}: jointIndices and jointWeights interpolations differ "
                            f"({idx.GetInterpolation()}, {wts.GetInterpolation()})")

    def _check_animation(self, skel: UsdSkel.Skeleton, frames: list[int]) -> None:
        """The skeleton's animation source exists, is a SkelAnimation, and covers the frames."""
        rel = UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel()
        targets = rel.GetForwardedTargets() if rel else []
        self.animation_path = None
        if targets:
            anim = self.prim.GetStage().GetPrimAtPath(targets[0])
            if not anim or not UsdSkel.IsSkelAnimationPrim(anim):
                kind = f"a {anim.GetTypeName() or 'typeless prim'}" if anim else "which does not exist"
                raise ShotError(f"{self.where}: skeleton {skel.GetPath()}'s skel:animationSource targets "
                                f"{targets[0]}, {kind}, not a SkelAnimation")
            self.animation_path = str(anim.GetPath())
        anim_query = self.skel_query.GetAnimQuery()
        if not anim_query:
            return
        self.animation_path = str(anim_query.GetPrim().GetPath())
        for name, samples in (("joint transforms", anim_query.GetJointTransformTimeSamples()),
                              ("blend shape weights", anim_query.GetBlendShapeWeightTimeSamples())):
            if samples and (samples[0] > frames[0] or samples[-1] < frames[-1]):
                raise ShotError(f"{self.where}: animation {anim_query.GetPrim().GetPath()} samples its "
                                f"{name} over {samples[0]:g}:{samples[-1]:g}, which does not cover "
                                f"frames {frames[0]}:{frames[-1]}")
        for f in frames:
            self._check_joint_transforms(f)

    def _check_joint_transforms(self, frame: int) -> None:
        """The animation gives joint transforms at ``frame`` (where it cannot, UsdSkel falls
        back to the rest pose without a word)."""
        anim = self.skel_query.GetAnimQuery()
        if anim and len(anim.GetJointOrder()) and not len(anim.ComputeJointLocalTransforms(
                Usd.TimeCode(frame))):
            raise ShotError(f"{self.where}: animation {anim.GetPrim().GetPath()} gives no joint transforms "
                            f"at frame {frame} (translations, rotations and scales must all hold one "
                            "value per joint)")

    def _joint_count(self, skel: UsdSkel.Skeleton) -> int:
        """Joints the influences index: the binding's ``skel:joints`` order, else the skeleton's."""
        skel_joints = list(self.skel_query.GetJointOrder())
        order = self.query.GetJointOrder()
        if order is None:
            return len(skel_joints)
        unknown = [str(j) for j in order if j not in set(skel_joints)]
        if unknown:
            raise ShotError(f"{self.where}: skel:joints names {unknown[0]}, which skeleton "
                            f"{skel.GetPath()} does not have")
        return len(order)

    def _check_influences(self, frame: int) -> None:
        got = self.query.ComputeJointInfluences(Usd.TimeCode(frame))
        n = self.query.GetNumInfluencesPerComponent()
        if got is None:
            raise ShotError(f"{self.where}: primvars:skel:jointIndices and jointWeights cannot be read "
                            f"at frame {frame} (their sizes differ or are not a multiple of {n})")
        idx = np.asarray(got[0], np.int64)
        wts = np.asarray(got[1], np.float64)
        per = 1 if self.query.IsRigidlyDeformed() else self.n_points
        if idx.size != per * n:
            raise ShotError(f"{self.where}: primvars:skel:jointIndices holds {idx.size // n} sets of {n} "
                            f"influences at frame {frame}, for {self.n_points} points")
        bad = np.flatnonzero((idx < 0) | (idx >= self.n_joints))
        if bad.size:
            raise ShotError(f"{self.where}: primvars:skel:jointIndices holds {int(idx[bad[0]])} (point "
                            f"{int(bad[0]) // n}), out of range for {self.n_joints} joints")
        if not np.all(np.isfinite(wts)):
            raise ShotError(f"{self.where}: primvars:skel:jointWeights holds NaN or infinite weights")
        sums = wts.reshape(-1, n).sum(axis=1)
        zero = np.flatnonzero(np.abs(sums) <= 1e-6)
        if zero.size:
            raise ShotError(f"{self.where}: the joint weights of point {int(zero[0])} sum to zero "
                            f"({zero.size} points like it)")
        off = np.flatnonzero(np.abs(sums - 1.0) > WEIGHT_SUM_TOLERANCE)
        if off.size:
            raise ShotError(f"{self.where}: the joint weights of point {int(off[0])} sum to "
                            f"{sums[off[0]]:.4g}, not 1 ({off.size} points like it); UsdSkel does not "
                            "normalise them: normalise them with UsdSkel.NormalizeWeights")

    def _blend_shapes(self) -> tuple:
        """The blend shape query and its point indices and offsets, checked against the mesh."""
        query = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(self.prim))
        for i in range(query.GetNumBlendShapes()):
            shape = query.GetBlendShape(i)
            offsets = shape.GetOffsetsAttr().Get() or []
            indices = shape.GetPointIndicesAttr().Get()
            n = self.n_points if indices is None or len(indices) == 0 else len(indices)
            if len(offsets) != n:
                raise ShotError(f"{self.where}: blend shape {shape.GetPath()} has {len(offsets)} offsets "
                                f"for {n} points")
            if indices is not None and len(indices):
                idx = np.asarray(indices, np.int64)
                if idx.min() < 0 or idx.max() >= self.n_points:
                    raise ShotError(f"{self.where}: blend shape {shape.GetPath()} indexes point "
                                    f"{int(idx.max() if idx.max() >= self.n_points else idx.min())}, "
                                    f"outside 0..{self.n_points - 1}")
        return (query, query.ComputeBlendShapePointIndices(), query.ComputeSubShapePointOffsets())

    # ---------------------------------------------------------------- per frame
    def describe(self) -> str:
        """One phrase for the log: skeleton, animation, method, influences, blend shapes."""
        parts = [f"skinned by UsdSkel skeleton {self.skeleton_path}"]
        parts.append(f"animation {self.animation_path}" if self.animation_path
                     else "rest pose (no animation)")
        if self.query.HasJointInfluences():
            parts.append(f"{self.method}, {self.query.GetNumInfluencesPerComponent()} influences a point")
        if self.blend_shapes is not None:
            parts.append(f"{self.blend_shapes[0].GetNumBlendShapes()} blend shapes")
        return ", ".join(parts)

    def points(self, frame: int) -> tuple[np.ndarray, object]:
        """Deformed points ``(N, 3)`` at ``frame`` and the ``Gf.Matrix4d`` that takes them to world.

        Blend shapes first, then skinning: the points are then in skeleton space and the
        matrix is the skeleton's local-to-world (the mesh's own transform has no effect on
        skinned geometry); a mesh with blend shapes only keeps its own space and transform.
        """
        t = Usd.TimeCode(frame)
        pts = UsdGeom.Mesh(self.prim).GetPointsAttr().Get(t)
        if pts is None or len(pts) != self.n_points:
            n = 0 if pts is None else len(pts)
            raise ShotError(f"{self.where}: has {n} points at frame {frame}, {self.n_points} at the first "
                            "frame (topology changed)")
        if self.blend_shapes is not None:
            self._apply_blend_shapes(pts, t)
        if not self.query.HasJointInfluences():
            return np.asarray(pts, np.float64), UsdGeom.Xformable(self.prim).ComputeLocalToWorldTransform(t)
        if self._influences_vary:
            self._check_influences(frame)
        self._check_joint_transforms(frame)
        xforms = self.skel_query.ComputeSkinningTransforms(t)
        if xforms is None or len(xforms) != len(self.skel_query.GetJointOrder()):
            raise ShotError(f"{self.where}: skeleton {self.skeleton_path} has no skinning transforms at "
                            f"frame {frame}")
        if not self.query.ComputeSkinnedPoints(xforms, pts, t):
            raise ShotError(f"{self.where}: UsdSkel could not skin it at frame {frame}")
        skel = self.skel_query.GetSkeleton().GetPrim()
        return np.asarray(pts, np.float64), UsdGeom.Xformable(skel).ComputeLocalToWorldTransform(t)

    def _apply_blend_shapes(self, pts, t: Usd.TimeCode) -> None:
        anim = self.skel_query.GetAnimQuery()
        if not anim:
            return
        weights = anim.ComputeBlendShapeWeights(t)
        if weights is None or len(weights) == 0:
            return
        mapped = self.query.GetBlendShapeMapper().Remap(weights)
        query, point_indices, offsets = self.blend_shapes
        sub_weights, shape_idx, sub_idx = query.ComputeSubShapeWeights(mapped)
        if not query.ComputeDeformedPoints(sub_weights, shape_idx, sub_idx, point_indices, offsets, pts):
            raise ShotError(f"{self.where}: UsdSkel could not apply its blend shapes at frame "
                            f"{t.GetValue():g}")

