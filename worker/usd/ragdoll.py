"""A dynamic ragdoll from the fitted capsules, in UsdPhysics (``--physics ragdoll``).

Layout
------
The ragdoll lives in its own layer, ``ragdoll.usda``, sublayered by the asset's root layer
over ``colliders.usda``; every prim is under ``<SkelRoot>/Ragdoll``::

    /<Asset>/Ragdoll                     Scope
        <Part>                           Capsule: RigidBodyAPI (dynamic), CollisionAPI,
                                         MassAPI, ArticulationRootAPI on each tree's root
        Joints/<Part>                    SphericalJoint / RevoluteJoint / FixedJoint from the
                                         part's parent body to the part's body
        CollisionGroups/RagdollBodies    the ragdoll's colliders ...
        CollisionGroups/HitBoxes         ... never collide with the kinematic hit boxes

The hit boxes under ``<SkelRoot>/Colliders`` stay what they are (kinematic, skel-bound,
animated): the two sets coexist, kept apart by the collision groups, and an application
switches from one to the other (deactivate ``Colliders`` and activate ``Ragdoll`` when a
character dies, say). The ragdoll bodies are **not** skel-bound (they are dynamic: the engine
moves them), sit at the bind pose, are siblings (RigidBodyAPI bodies must not be nested) and
are left out of UsdSkel entirely.

Bodies, joints, filtering
-------------------------
- **Mass** = capsule volume x ``density`` (default 1000 kg/m3, stage units converted with
  ``metersPerUnit``; ``kilogramsPerUnit`` is 1), authored with the capsule's exact diagonal
  inertia (cylinder + two hemispheres) and centre of mass at the capsule centre.
- **Parent body** of a part: walking up the skeleton from the part's top joint (the shallower
  of head and tail), the first part that owns the joint (its head, a joint between its head and
  tail, or a merged joint), else a part ending there (``tail``). A part with none is a root;
  a secondary root (the Stegosaurus's feet are root bones) hangs from the nearest body within
  5 % of the rig's size, else it is a free body (``USD_RAGDOLL_FREE_BODY``).
- **Joint type** (``PartSpec.joint``): ``auto`` is a revolute joint for hinge parts (name
  contains knee, elbow, forearm, lower arm/leg, calf, shin) and a spherical joint otherwise.
- **Joint frame** at the child's top joint, the same world frame in both bodies' local frames
  (``localPos0/1``, ``localRot0/1``); its X axis is the child capsule's axis (spherical: the
  cone's axis) or the hinge axis (revolute). Hinge axis: perpendicular to the two capsules
  when they are bent at bind (> 10 deg), else the rig's left-right axis (found from the
  skeleton's mirror symmetry), else the up axis. Limits: spherical cones ``cone_limit``
  (default 45 deg); revolute ``hinge_lower/upper``; by default, for a bent hinge, from
  straight (-5 deg) to 140 deg of flexion, in the direction it is bent; for a straight one,
  whose bending direction is unknown, +-140 deg.
- **Filtered pairs** (``FilteredPairsAPI``, one-way): every jointed pair (joints disable
  their pair's collision anyway; the filter says so to every engine) and every pair of
  capsules that overlap at rest.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics

from worker.core import transforms as tf
from worker.core.fitting import CapsuleFit, dominant_chain
from worker.core.rig import Rig, Skeleton
from worker.issues import Issue, issue
from worker.usd.names import NameCache
from worker.usd.skel import RigPrims, matrix_to_gf

RAGDOLL_SCOPE = "Ragdoll"
JOINTS_SCOPE = "Joints"
GROUPS_SCOPE = "CollisionGroups"
DEFAULT_DENSITY = 1000.0
"""kg / m^3 (water; the human body is 985-1050)."""
DEFAULT_CONE_LIMIT = 45.0
DEFAULT_FLEXION = 140.0
HYPEREXTENSION = 5.0
ATTACH_REACH = 0.05
"""A secondary root hangs from a body within this fraction of the rig's size."""

_HINGE = re.compile(r"(?i)knee|elbow|fore_?arm|lower_?arm|low_?arm|lower_?leg|low_?leg|calf|shin")


# --------------------------------------------------------------------------------------------
# Plan (numpy only)
# --------------------------------------------------------------------------------------------


@dataclass
class RagdollJoint:
    """One joint from ``parent``'s body to ``child``'s body (indices into the fits)."""

    parent: int
    child: int
    kind: str
    """``spherical``, ``revolute`` or ``fixed``."""
    anchor: NDArray[np.float64]
    """(3,) rig-space position at bind pose."""
    frame: NDArray[np.float64]
    """(3, 3) rig-space rotation of the joint frame (columns X, Y, Z); X is the cone / hinge axis."""
    cone: float = DEFAULT_CONE_LIMIT
    lower: float = -DEFAULT_FLEXION
    upper: float = DEFAULT_FLEXION


@dataclass
class RagdollPlan:
    masses: NDArray[np.float64]
    """(parts,) kg."""
    inertia: NDArray[np.float64]
    """(parts, 3) diagonal inertia, kg * stage unit^2, capsule frame (axis Z)."""
    joints: list[RagdollJoint] = field(default_factory=list)
    roots: list[int] = field(default_factory=list)
    """One body per articulation tree (ArticulationRootAPI)."""
    filtered: list[tuple[int, int]] = field(default_factory=list)
    """Pairs (i < j) whose collisions are filtered."""
    free: list[int] = field(default_factory=list)
    """Secondary roots that found no body to hang from."""


def capsule_mass(radius: float, height: float, density: float) -> tuple[float, NDArray[np.float64]]:
    """Mass and diagonal inertia (about the centre; axis Z) of a solid capsule.

    ``height`` is the shaft (caps excluded); units are consistent (``density`` per unit^3).
    """
    r, h = float(radius), float(height)
    m_cyl = density * math.pi * r * r * h
    m_caps = density * 4.0 / 3.0 * math.pi * r ** 3
    axial = m_cyl * r * r / 2 + m_caps * 2 * r * r / 5
    # Each hemisphere: 83/320 m r^2 about its own centre of mass, which sits 3r/8 from the
    # flat face; the two are h/2 + 3r/8 from the capsule's centre (parallel axis theorem).
    off = h / 2 + 3 * r / 8
    transverse = (m_cyl * (h * h / 12 + r * r / 4)
                  + m_caps * (83.0 / 320.0 * r * r + off * off))
    return m_cyl + m_caps, np.array([transverse, transverse, axial])


def segment_distance(p0: NDArray[np.float64], p1: NDArray[np.float64], q0: NDArray[np.float64],
                     q1: NDArray[np.float64]) -> float:
    """Shortest distance between segments ``p0 -> p1`` and ``q0 -> q1`` (points allowed)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    tiny = 1e-300
    if a <= tiny and e <= tiny:
        return float(np.linalg.norm(r))
    if a <= tiny:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    else:
        c = float(d1 @ r)
        if e <= tiny:
            s, t = min(max(-c / a, 0.0), 1.0), 0.0
        else:
            b = float(d1 @ d2)
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-12 * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = min(max(-c / a, 0.0), 1.0), 0.0
            elif t > 1.0:
                s, t = min(max((b - c) / a, 0.0), 1.0), 1.0
    return float(np.linalg.norm(p0 + d1 * s - (q0 + d2 * t)))


def capsule_segment(fit: CapsuleFit) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The two cap centres of a fitted capsule at bind pose, rig space."""
    centre = fit.bind_transform[:3, 3]
    half = fit.bind_transform[:3, 2] * (fit.spine_length / 2)
    return centre - half, centre + half


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / max(float(np.linalg.norm(v)), 1e-300)


def _frame_with_x(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """A right-handed rotation whose first column is ``x`` (unit)."""
    helper = np.eye(3)[int(np.argmin(np.abs(x)))]
    y = _unit(np.cross(x, helper))
    return np.stack([x, y, np.cross(x, y)], axis=1)


def lateral_axis(points: NDArray[np.float64], up: int) -> NDArray[np.float64]:
    """The world axis normal to the plane the ``points`` (m, 3) are most mirror-symmetric about
    (a character's left-right axis), among the two axes other than ``up``.

    The mirror error is taken relative to the points' spread along the axis: a flat skeleton
    is trivially symmetric about its own plane, but its left and right are apart."""
    best, best_err = np.eye(3)[(up + 1) % 3], math.inf
    extent = float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0
    for axis in range(3):
        if axis == up or float(points[:, axis].std()) <= 1e-6 * extent:
            continue
        mirrored = points.copy()
        mirrored[:, axis] = 2 * points[:, axis].mean() - points[:, axis]
        gaps = np.linalg.norm(mirrored[:, None, :] - points[None, :, :], axis=2).min(axis=1)
        err = float(gaps.mean()) / max(float(points[:, axis].std()), 1e-300)
        if err < best_err:
            best, best_err = np.eye(3)[axis], err
    return best


def _owned(fit: CapsuleFit, parents: NDArray[np.integer]) -> set[int]:
    spec = fit.spec
    chain = dominant_chain(parents, spec.head, spec.tail) if spec.tail_point is None else [spec.head]
    return {*chain, *spec.extra_joints}


def _top(fit: CapsuleFit, depth: NDArray[np.int64]) -> int:
    if fit.spec.tail_point is not None or depth[fit.tail] >= depth[fit.head]:
        return fit.head
    return fit.tail


def plan_ragdoll(skeleton: Skeleton, fits: Sequence[CapsuleFit], meters_per_unit: float = 1.0,
                 up_axis: str = "Y", density: float = DEFAULT_DENSITY) -> RagdollPlan:
    """Bodies' masses, the joint tree and the filtered pairs (see the module docstring)."""
    count = len(fits)
    parents = np.asarray(skeleton.parents)
    depth = tf.joint_depths(parents)
    pos = skeleton.bind_world[:, :3, 3]
    up = {"X": 0, "Y": 1, "Z": 2}.get(up_axis, 1)
    density_units = density * meters_per_unit ** 3  # kg per stage unit^3
    masses = np.zeros(count)
    inertia = np.zeros((count, 3))
    for i, fit in enumerate(fits):
        masses[i], inertia[i] = capsule_mass(fit.radius, fit.spine_length, density_units)
    plan = RagdollPlan(masses, inertia)
    if count == 0:
        return plan
    owned = [_owned(f, parents) for f in fits]
    tops = [_top(f, depth) for f in fits]
    segments = [capsule_segment(f) for f in fits]

    parent_of = [-1] * count
    for i in range(count):
        j = tops[i]
        while j >= 0 and parent_of[i] < 0:
            for rule in ("owns", "ends"):
                hits = [k for k in range(count) if k != i
                        and (j in owned[k] if rule == "owns" else fits[k].tail == j)
                        # same top joint: only an earlier part may be the parent (no cycles)
                        and (tops[k] != tops[i] or k < i)]
                if hits:
                    parent_of[i] = hits[0]
                    break
            j = int(parents[j])

    # Secondary roots hang from the nearest body of another tree, if one is close enough.
    def root_of(i: int) -> int:
        while parent_of[i] >= 0:
            i = parent_of[i]
        return i

    size = float(np.linalg.norm(np.ptp(np.concatenate([np.stack(s) for s in segments]), axis=0)))
    size = max(size, max(f.radius for f in fits) * 2)
    roots = [i for i in range(count) if parent_of[i] < 0]
    tree_mass = dict.fromkeys(roots, 0.0)
    for i in range(count):
        tree_mass[root_of(i)] += masses[i]
    main = max(roots, key=lambda r: (tree_mass[r], -r))
    for r in sorted(roots, key=lambda r: -tree_mass[r]):
        if r == main:
            continue
        anchor = pos[tops[r]]
        best, best_gap = -1, math.inf
        for k in range(count):
            if root_of(k) == root_of(r):
                continue
            gap = max(segment_distance(anchor, anchor, *segments[k]) - fits[k].radius, 0.0)
            if gap < best_gap:
                best, best_gap = k, gap
        if best >= 0 and best_gap <= ATTACH_REACH * size:
            parent_of[r] = best
        else:
            plan.free.append(r)
    plan.roots = [i for i in range(count) if parent_of[i] < 0]

    lateral = lateral_axis(pos[list(tops)], up) if count > 1 else np.eye(3)[0]
    up_vec = np.eye(3)[up]
    for i, p in enumerate(parent_of):
        if p < 0:
            continue
        spec = fits[i].spec
        kind = spec.joint
        if kind == "none":
            continue
        if kind == "auto":
            names = f"{fits[i].part} {skeleton.names[fits[i].head]}"
            kind = "revolute" if _HINGE.search(names) else "spherical"
        child_axis = _unit(fits[i].bind_transform[:3, 2])
        parent_axis = _unit(fits[p].bind_transform[:3, 2])
        joint = RagdollJoint(p, i, kind, pos[tops[i]].copy(), _frame_with_x(child_axis))
        if kind == "spherical":
            joint.cone = DEFAULT_CONE_LIMIT if spec.cone_limit is None else float(spec.cone_limit)
        elif kind == "revolute":
            normal = np.cross(parent_axis, child_axis)
            bend = math.degrees(math.atan2(float(np.linalg.norm(normal)),
                                           float(parent_axis @ child_axis)))
            if bend > 10.0 and bend < 170.0:
                hinge = _unit(normal)
                lower, upper = -bend - HYPEREXTENSION, DEFAULT_FLEXION - bend
            else:
                side = lateral if abs(float(lateral @ child_axis)) < 0.7 else up_vec
                hinge = side - float(side @ child_axis) * child_axis
                if float(np.linalg.norm(hinge)) < 1e-6:
                    hinge = _frame_with_x(child_axis)[:, 1]
                hinge = _unit(hinge)
                lower, upper = -DEFAULT_FLEXION, DEFAULT_FLEXION
            joint.frame = _frame_with_x(hinge)
            joint.lower = lower if spec.hinge_lower is None else float(spec.hinge_lower)
            joint.upper = upper if spec.hinge_upper is None else float(spec.hinge_upper)
        plan.joints.append(joint)

    pairs = {(min(j.parent, j.child), max(j.parent, j.child)) for j in plan.joints}
    for a in range(count):
        for b in range(a + 1, count):
            gap = segment_distance(*segments[a], *segments[b])
            if gap < fits[a].radius + fits[b].radius:
                pairs.add((a, b))
    plan.filtered = sorted(pairs)
    return plan


# --------------------------------------------------------------------------------------------
# USD
# --------------------------------------------------------------------------------------------


@dataclass
class RagdollPrims:
    bodies: list[Sdf.Path]
    joints: list[Sdf.Path]
    plan: RagdollPlan
    issues: list[Issue] = field(default_factory=list)


def _gf_quat(rotation: NDArray[np.float64]) -> Gf.Quatf:
    x, y, z, w = tf.matrix3_to_quat(rotation)
    return Gf.Quatf(float(w), float(x), float(y), float(z))


def author_ragdoll(stage: Usd.Stage, rig: Rig, prims: RigPrims, fits: Sequence[CapsuleFit],
                   hit_boxes: Sdf.Path | None = None, density: float = DEFAULT_DENSITY
                   ) -> RagdollPrims:
    """Author the ragdoll of ``fits`` into the stage's edit target (see the module docstring).

    ``hit_boxes`` is the kinematic colliders' scope, put in a collision group that the ragdoll
    does not collide with.
    """
    plan = plan_ragdoll(rig.skeleton, fits, rig.meters_per_unit, rig.up_axis, density)
    scope = prims.skel_root.AppendChild(RAGDOLL_SCOPE)
    UsdGeom.Scope.Define(stage, scope)
    names = NameCache()
    names.claim(JOINTS_SCOPE)
    names.claim(GROUPS_SCOPE)
    bodies: list[Sdf.Path] = []
    frames: list[NDArray[np.float64]] = []
    for i, fit in enumerate(fits):
        path = scope.AppendChild(names.claim(fit.part, "Part"))
        capsule = UsdGeom.Capsule.Define(stage, path)
        capsule.CreateRadiusAttr(float(fit.radius))
        capsule.CreateHeightAttr(float(fit.spine_length))
        capsule.CreateAxisAttr(UsdGeom.Tokens.z)
        half = fit.spine_length / 2 + fit.radius
        capsule.CreateExtentAttr([Gf.Vec3f(-fit.radius, -fit.radius, -half),
                                  Gf.Vec3f(fit.radius, fit.radius, half)])
        capsule.AddTransformOp().Set(matrix_to_gf(fit.bind_transform))
        prim = capsule.GetPrim()
        UsdPhysics.CollisionAPI.Apply(prim)
        body = UsdPhysics.RigidBodyAPI.Apply(prim)
        body.CreateKinematicEnabledAttr(False)
        mass = UsdPhysics.MassAPI.Apply(prim)
        mass.CreateMassAttr(float(plan.masses[i]))
        mass.CreateDiagonalInertiaAttr(Gf.Vec3f(*(float(v) for v in plan.inertia[i])))
        mass.CreatePrincipalAxesAttr(Gf.Quatf(1.0, 0.0, 0.0, 0.0))
        mass.CreateCenterOfMassAttr(Gf.Vec3f(0.0, 0.0, 0.0))
        attr = prim.CreateAttribute("capfit:part", Sdf.ValueTypeNames.String, custom=True)
        attr.SetVariability(Sdf.VariabilityUniform)
        attr.Set(fit.part)
        bodies.append(path)
        frames.append(fit.bind_transform)
    for r in plan.roots:
        UsdPhysics.ArticulationRootAPI.Apply(stage.GetPrimAtPath(bodies[r]))

    joints_scope = scope.AppendChild(JOINTS_SCOPE)
    UsdGeom.Scope.Define(stage, joints_scope)
    joint_names = NameCache()
    joint_paths: list[Sdf.Path] = []
    for joint in plan.joints:
        path = joints_scope.AppendChild(joint_names.claim(fits[joint.child].part, "Joint"))
        if joint.kind == "revolute":
            revolute = UsdPhysics.RevoluteJoint.Define(stage, path)
            revolute.CreateAxisAttr(UsdPhysics.Tokens.x)
            revolute.CreateLowerLimitAttr(float(joint.lower))
            revolute.CreateUpperLimitAttr(float(joint.upper))
            usd_joint: UsdPhysics.Joint = revolute
        elif joint.kind == "fixed":
            usd_joint = UsdPhysics.FixedJoint.Define(stage, path)
        else:
            spherical = UsdPhysics.SphericalJoint.Define(stage, path)
            spherical.CreateAxisAttr(UsdPhysics.Tokens.x)
            spherical.CreateConeAngle0LimitAttr(float(joint.cone))
            spherical.CreateConeAngle1LimitAttr(float(joint.cone))
            usd_joint = spherical
        usd_joint.CreateBody0Rel().SetTargets([bodies[joint.parent]])
        usd_joint.CreateBody1Rel().SetTargets([bodies[joint.child]])
        for side, body_index in ((0, joint.parent), (1, joint.child)):
            body_from_world = tf.invert_affine(frames[body_index])
            local_pos = tf.transform_points(body_from_world, joint.anchor[None])[0]
            local_rot = body_from_world[:3, :3] @ joint.frame
            (usd_joint.CreateLocalPos0Attr if side == 0 else usd_joint.CreateLocalPos1Attr)(
                Gf.Vec3f(*(float(v) for v in local_pos)))
            (usd_joint.CreateLocalRot0Attr if side == 0 else usd_joint.CreateLocalRot1Attr)(
                _gf_quat(local_rot))
        joint_paths.append(path)

    partners: dict[int, list[Sdf.Path]] = {}
    for a, b in plan.filtered:
        partners.setdefault(a, []).append(bodies[b])
    for a, targets in partners.items():
        api = UsdPhysics.FilteredPairsAPI.Apply(stage.GetPrimAtPath(bodies[a]))
        api.CreateFilteredPairsRel().SetTargets(targets)

    if hit_boxes is not None:
        groups = scope.AppendChild(GROUPS_SCOPE)
        UsdGeom.Scope.Define(stage, groups)
        ragdoll_group = UsdPhysics.CollisionGroup.Define(stage, groups.AppendChild("RagdollBodies"))
        hit_group = UsdPhysics.CollisionGroup.Define(stage, groups.AppendChild("HitBoxes"))
        ragdoll_group.GetCollidersCollectionAPI().CreateIncludesRel().SetTargets(bodies)
        hit_group.GetCollidersCollectionAPI().CreateIncludesRel().SetTargets([hit_boxes])
        ragdoll_group.CreateFilteredGroupsRel().SetTargets([hit_group.GetPath()])

    found = [issue("USD_RAGDOLL_FREE_BODY", str(bodies[r]), part=fits[r].part)
             for r in plan.free]
    kinds = {k: sum(1 for j in plan.joints if j.kind == k)
             for k in ("spherical", "revolute", "fixed")}
    found.append(issue(
        "USD_RAGDOLL", str(scope), bodies=len(bodies), joints=len(plan.joints),
        detail=", ".join(f"{n} {k}" for k, n in kinds.items() if n) or "none",
        filtered=len(plan.filtered), mass=f"{float(plan.masses.sum()):.4g}"))
    return RagdollPrims(bodies, joint_paths, plan, found)
