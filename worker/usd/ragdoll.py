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
- **Mass**: the mesh's mass, mesh volume x ``density`` (default 1000 kg/m3, stage units
  converted with ``metersPerUnit``; ``kilogramsPerUnit`` is 1), shared over the bodies by the
  mesh volume each capsule covers (:mod:`worker.core.mass`: voxels of the mesh solid go to
  the capsules containing them, equally, or to the nearest capsule). The rule used --
  ``mesh-exact`` (one closed mesh), ``mesh-voxel`` (open or several meshes) or the fallback
  ``capsules`` (no mesh, or one enclosing no volume: each body weighs its capsule's volume) --
  is the scope's ``capfit:massRule``, with the mesh's mass in ``capfit:meshMass`` (kg) and the
  ``USD_RAGDOLL_MASS`` note. Inertia: the capsule's exact diagonal inertia (cylinder + two
  hemispheres) scaled by the body's mass over its capsule's mass (a uniform capsule of that
  mass), centre of mass at the capsule centre.
- **Parent body** of a part: walking up the skeleton from the part's top joint (the shallower
  of head and tail), the first part that owns the joint (its head, a joint between its head and
  tail, or a merged joint), else a part ending there (``tail``). A part with none is a root;
  a secondary root (the Stegosaurus's feet are root bones) hangs from the nearest body within
  5 % of the rig's size, else it is a free body (``USD_RAGDOLL_FREE_BODY``).
- **Joint type** (``PartSpec.joint``): ``auto`` is a revolute joint for hinge parts (name
  contains knee, elbow, forearm, lower arm/leg, calf, shin) and a spherical joint otherwise.
- **Joint frame** at the child's top joint, the same world frame in both bodies' local frames
  (``localPos0/1``, ``localRot0/1``); its X axis is the child capsule's axis (spherical: the
  cone's axis) or the hinge axis (revolute). Limits: spherical cones ``cone_limit`` (default
  45 deg); revolute ``hinge_lower/upper``, by default one-sided: from 5 deg of
  hyperextension past straight to 140 deg of flexion, the positive angle being flexion.
- **Flexion direction** of a hinge (``capfit:hingeRule`` on the joint): bent at bind
  (> 10 deg) -- it flexes the way it is bent (``bind-bend``); straight -- knees flex toward
  the character's back, elbows toward its front (``forward``; a hinge is a leg or an arm by
  its bones' names, then its part's: knee, calf, shin, leg / elbow, arm, front, fore -- a
  quadruped's front leg is an arm; else by lying in the lower or upper half of the
  skeleton). The forward side (``capfit:forward`` on the scope, rig space) is
  perpendicular to the up axis and to the left-right axis (found from the skeleton's mirror
  symmetry); its sign is where the feet point (the vertices whose strongest bone is beyond a
  knee hinge -- below its ankle, or in a foot body hanging from the shin -- lie forward of
  the ankle; without a mesh, the joints beyond it), else where the bent knees point (or,
  opposite, the bent elbows). A straight hinge with no forward side
  found keeps +-140 deg about the left-right axis (``unknown``,
  ``USD_RAGDOLL_HINGE_GUESSED``). The hinge axis of a flexion direction ``d`` is
  ``child axis x d``, so a positive rotation about it moves the child toward ``d``.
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
from worker.core.geometry import segment_segment_distance
from worker.core.mass import MassRule, rig_mass_shares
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
_LEG = re.compile(r"(?i)knee|calf|shin|leg|thigh|shank")
_ARM = re.compile(r"(?i)elbow|arm|ulna")
_FORELIMB = re.compile(r"(?i)front|fore")
"""A quadruped's front leg is an arm: its elbow flexes forward."""
BENT = 10.0
"""A hinge bent more than this at bind (degrees) flexes the way it is bent."""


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
    hinge_rule: str = ""
    """Revolute: where the flexion direction came from (``bind-bend``, ``forward``,
    ``unknown``)."""
    limb: str = ""
    """Revolute: ``leg`` or ``arm``."""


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
    mass_rule: MassRule = "capsules"
    mesh_mass: float = 0.0
    """Mesh volume x density, kg (0 when unknown)."""
    mass_reason: str = ""
    """Why the ``capsules`` fallback was taken."""
    forward: NDArray[np.float64] | None = None
    """(3,) the character's forward side, rig space, when found."""
    forward_source: str = ""
    """``feet``, ``toe joints``, ``bent knees``, ``bent elbows`` or empty."""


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


def hinge_limb(names: Sequence[str], anchor_height: float, middle_height: float) -> str:
    """``leg`` or ``arm``: by the first of ``names`` (the bones, then the part) that says
    which alone (a front leg, a forearm: an arm), else by the anchor's height against the
    middle of the skeleton's height range (up-axis coordinates)."""
    for name in names:
        if _FORELIMB.search(name):
            return "arm"
        leg, arm = bool(_LEG.search(name)), bool(_ARM.search(name))
        if leg != arm:
            return "leg" if leg else "arm"
    return "leg" if anchor_height < middle_height else "arm"


def _bend(parent_axis: NDArray[np.float64], child_axis: NDArray[np.float64]) -> float:
    """Unsigned angle between two unit axes, degrees."""
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(parent_axis, child_axis))),
                                   float(parent_axis @ child_axis)))


def _subtree(parents: NDArray[np.integer], joint: int) -> NDArray[np.bool_]:
    """(j,) mask of ``joint`` and its descendants (parents-first order)."""
    inside = np.zeros(len(parents), dtype=bool)
    inside[joint] = True
    for j in range(joint + 1, len(parents)):
        if parents[j] >= 0 and inside[parents[j]]:
            inside[j] = True
    return inside


def _pointing(fit: CapsuleFit, anchor: NDArray[np.float64], toward: bool) -> NDArray[np.float64]:
    """The capsule's unit axis, signed to point toward ``anchor`` (a parent's axis, down the
    limb) or away from it (a child's)."""
    axis = _unit(fit.bind_transform[:3, 2])
    ahead = float((anchor - fit.bind_transform[:3, 3]) @ axis)
    return axis if (ahead >= 0) == toward else -axis


@dataclass
class _Hinge:
    child: int
    parent: int
    limb: str
    anchor: NDArray[np.float64]
    distal: int
    """The child part's far joint (an ankle, a wrist), -1 for an end part."""
    parent_axis: NDArray[np.float64]
    child_axis: NDArray[np.float64]
    below: NDArray[np.bool_] | None = None
    """(j,) the joints beyond the hinge: ``distal`` and its descendants, and those of the
    bodies hanging from the child (feet that are root bones of their own); default the
    first."""
    tip: NDArray[np.float64] | None = None
    """(3,) where the beyond starts: the ``distal`` joint, or the child capsule's far cap
    centre for an end part; default the ``distal`` joint."""


def forward_side(skeleton: Skeleton, hinges: Sequence[_Hinge], lateral: NDArray[np.float64],
                 up: NDArray[np.float64], dominant: NDArray[np.int64] | None = None,
                 points: NDArray[np.float64] | None = None,
                 legs: Sequence[_Hinge] | None = None
                 ) -> tuple[NDArray[np.float64] | None, str]:
    """The character's forward direction (unit, rig space) and what showed it, or ``None``.

    Forward is ``+-(lateral x up)``; the sign comes from, in order: the feet (vertices whose
    strongest joint is beyond a leg hinge -- its far joint and below, or a body hanging from
    it -- lie forward of its far joint on average; ``dominant`` (n,) and ``points`` (n, 3) are
    every vertex's strongest joint and bind position), the joints beyond the legs' far
    joints (toes), the legs bent at bind (the knee lies forward of the hip-ankle line), the
    arms bent at bind (the elbow lies behind).
    A source counts when its mean offset along the axis is at least a fifth of the mean
    offset's length across the up axis (feet, toes) or when a hinge is bent more than
    :data:`BENT` (knees, elbows). ``legs``: the leg segments whose feet count (default the
    leg hinges; a leg on a spherical joint shows its feet too).
    """
    axis = np.cross(lateral, up)
    if float(np.linalg.norm(axis)) < 1e-9:
        return None, ""
    axis = _unit(axis)
    parents = np.asarray(skeleton.parents)
    pos = skeleton.bind_world[:, :3, 3]
    legs = [h for h in (hinges if legs is None else legs)
            if h.limb == "leg" and (h.distal >= 0 or h.below is not None)]

    def vote(offsets: list[NDArray[np.float64]]) -> float | None:
        if not offsets:
            return None
        mean = np.mean(offsets, axis=0)
        across = mean - float(mean @ up) * up
        along = float(mean @ axis)
        return along if abs(along) >= 0.2 * float(np.linalg.norm(across)) and along else None

    def beyond(h: _Hinge) -> NDArray[np.bool_]:
        return (h.below if h.below is not None else _subtree(parents, h.distal)).copy()

    def tip(h: _Hinge) -> NDArray[np.float64]:
        return h.tip if h.tip is not None else pos[h.distal]

    if dominant is not None and points is not None and legs:
        feet = []
        for h in legs:
            below = beyond(h)[dominant]
            if below.any():
                feet.append(points[below].mean(axis=0) - tip(h))
        found = vote(feet)
        if found is not None:
            return axis * math.copysign(1.0, found), "feet"
    toes = []
    for h in legs:
        below = beyond(h)
        if h.distal >= 0:
            below[h.distal] = False
        if below.any():
            toes.append(pos[below].mean(axis=0) - tip(h))
    found = vote(toes)
    if found is not None:
        return axis * math.copysign(1.0, found), "toe joints"
    for limb, sign, source in (("leg", 1.0, "bent knees"), ("arm", -1.0, "bent elbows")):
        total = 0.0
        for h in hinges:
            if h.limb == limb and BENT < _bend(h.parent_axis, h.child_axis) < 180.0 - BENT:
                # A bent knee's shin turns toward the back, a bent elbow's forearm toward
                # the front.
                towards = h.child_axis - float(h.child_axis @ h.parent_axis) * h.parent_axis
                total -= sign * float(_unit(towards) @ axis)
        if abs(total) > 1e-6:
            return axis * math.copysign(1.0, total), source
    return None, ""


def _same_split(a: CapsuleFit, b: CapsuleFit) -> bool:
    """Whether two capsules are pieces of one flat part split across its width (shaping)."""
    group_a = a.spec.split_of or a.part
    group_b = b.spec.split_of or b.part
    return (a.spec.split_of is not None or b.spec.split_of is not None) and group_a == group_b


def plan_ragdoll(skeleton: Skeleton, fits: Sequence[CapsuleFit], meters_per_unit: float = 1.0,
                 up_axis: str = "Y", density: float = DEFAULT_DENSITY, rig: Rig | None = None
                 ) -> RagdollPlan:
    """Bodies' masses, the joint tree and the filtered pairs (see the module docstring).

    ``rig``: its meshes weigh the bodies and show the forward side; without it every body
    weighs its capsule's volume and the forward side comes from the joints alone.
    """
    count = len(fits)
    parents = np.asarray(skeleton.parents)
    depth = tf.joint_depths(parents)
    pos = skeleton.bind_world[:, :3, 3]
    up = {"X": 0, "Y": 1, "Z": 2}.get(up_axis, 1)
    density_units = density * meters_per_unit ** 3  # kg per stage unit^3
    own_mass = np.zeros(count)
    inertia = np.zeros((count, 3))
    for i, fit in enumerate(fits):
        own_mass[i], inertia[i] = capsule_mass(fit.radius, fit.spine_length, density_units)
    plan = RagdollPlan(own_mass.copy(), inertia)
    if count == 0:
        return plan
    segments = [capsule_segment(f) for f in fits]
    if rig is not None:
        shares = rig_mass_shares(rig, np.stack([s[0] for s in segments]),
                                 np.stack([s[1] for s in segments]),
                                 [f.radius for f in fits], density_units)
        plan.masses = shares.masses
        plan.mass_rule, plan.mesh_mass, plan.mass_reason = (shares.rule, shares.mesh_mass,
                                                            shares.reason)
    else:
        plan.mass_reason = "no mesh given"
    # A uniform capsule of the body's mass: the capsule's inertia scaled by the mass ratio.
    plan.inertia = inertia * (plan.masses / np.maximum(own_mass, 1e-300))[:, None]
    masses = plan.masses
    owned = [_owned(f, parents) for f in fits]
    tops = [_top(f, depth) for f in fits]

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

    starts = np.stack([s[0] for s in segments])
    ends = np.stack([s[1] for s in segments])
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
        reach = segment_segment_distance(anchor, anchor, starts, ends)  # (count,)
        for k in range(count):
            if root_of(k) == root_of(r):
                continue
            gap = max(float(reach[k]) - fits[k].radius, 0.0)
            if gap < best_gap:
                best, best_gap = k, gap
        if best >= 0 and best_gap <= ATTACH_REACH * size:
            parent_of[r] = best
        else:
            plan.free.append(r)
    plan.roots = [i for i in range(count) if parent_of[i] < 0]

    lateral = lateral_axis(pos[list(tops)], up) if count > 1 else np.eye(3)[0]
    up_vec = np.eye(3)[up]
    middle = float(pos[:, up].min() + pos[:, up].max()) / 2
    kinds: list[str] = []
    tiny = 1e-6 * max(size, 1e-300)

    def limb(i: int, p: int) -> _Hinge:
        """Part ``i`` below part ``p`` as a limb segment (its bones' directions, what lies
        beyond it)."""
        limb_names = [f"{skeleton.names[fits[i].head]} {skeleton.names[fits[i].tail]}",
                      fits[i].part]
        far = fits[i].tail if tops[i] == fits[i].head else fits[i].head
        distal = -1 if fits[i].spec.tail_point is not None or far == tops[i] else far
        anchor = pos[tops[i]].copy()
        # The limb's bones say how it is bent (a capsule's axis follows its vertices and may
        # not: an auto-bones upper arm merged with its shoulder lies across the limb).
        above = int(parents[tops[i]])
        upper_bone = anchor - pos[above] if above >= 0 else np.zeros(3)
        # An end part's far joint still gives its bone's direction (a forearm with the paw
        # merged into it points at the paw's joint).
        lower_bone = pos[far] - anchor if far != tops[i] else np.zeros(3)
        h = _Hinge(i, p, hinge_limb(limb_names, float(anchor[up]), middle), anchor, distal,
                   _unit(upper_bone) if float(np.linalg.norm(upper_bone)) > tiny
                   else _pointing(fits[p], anchor, toward=True),
                   _unit(lower_bone) if float(np.linalg.norm(lower_bone)) > tiny
                   else _pointing(fits[i], anchor, toward=False))
        # An end part (its tip estimated from its vertices) has no far joint: what hangs from
        # its body, from its far cap on, is beyond it.
        below = _subtree(parents, distal) if distal >= 0 else np.zeros(len(parents), bool)
        if distal < 0:
            h.tip = max(segments[i], key=lambda c: float(np.linalg.norm(c - anchor)))
        for k in range(count):
            if parent_of[k] == i:
                below |= _subtree(parents, fits[k].head) | _subtree(parents, fits[k].tail)
        h.below = below if below.any() else None
        return h

    hinges: list[_Hinge] = []
    legs: list[_Hinge] = []
    for i, p in enumerate(parent_of):
        kind: str = fits[i].spec.joint
        if p >= 0 and kind == "auto" and _same_split(fits[i], fits[p]):
            # The capsules of one split flat part are one rigid piece of the body.
            kind = "fixed"
        elif p >= 0 and kind == "auto":
            names = f"{fits[i].part} {skeleton.names[fits[i].head]}"
            kind = "revolute" if _HINGE.search(names) else "spherical"
        kinds.append(kind)
        if p >= 0 and kind == "revolute":
            hinges.append(limb(i, p))
        elif p >= 0 and any(_LEG.search(n) and not _FORELIMB.search(n) for n in (
                fits[i].part, skeleton.names[fits[i].head])):
            legs.append(limb(i, p))  # a leg part on a spherical joint still shows the feet
    dominant = points = None
    skinned = [m for m in rig.meshes if m.vertex_count and m.joint_indices.shape[1]] \
        if rig is not None else []
    if skinned:
        points = np.concatenate([m.bind_points() for m in skinned])
        dominant = np.concatenate([
            m.joint_indices[np.arange(m.vertex_count), np.argmax(m.fitting_weights(), axis=1)]
            for m in skinned]).astype(np.int64)
    # The feet are beyond the last leg segment of each chain (beyond a thigh lies the shin,
    # which leans back from the knee).
    leg_parts = [h for h in hinges + legs if h.limb == "leg"]

    def above_another(h: _Hinge) -> bool:
        for other in leg_parts:
            k = parent_of[other.child]
            while k >= 0:
                if k == h.child:
                    return True
                k = parent_of[k]
        return False

    plan.forward, plan.forward_source = forward_side(
        skeleton, hinges, lateral, up_vec, dominant, points,
        legs=[h for h in leg_parts if not above_another(h)]) if hinges else (None, "")
    by_child = {h.child: h for h in hinges}
    for i, p in enumerate(parent_of):
        if p < 0 or kinds[i] == "none":
            continue
        spec = fits[i].spec
        kind = kinds[i]
        joint = RagdollJoint(p, i, kind, pos[tops[i]].copy(),
                             _frame_with_x(_unit(fits[i].bind_transform[:3, 2])))
        if kind == "spherical":
            joint.cone = DEFAULT_CONE_LIMIT if spec.cone_limit is None else float(spec.cone_limit)
        elif kind == "revolute":
            hinge_info = by_child[i]
            parent_axis, child_axis = hinge_info.parent_axis, hinge_info.child_axis
            joint.limb = hinge_info.limb
            normal = np.cross(parent_axis, child_axis)
            flexion = None
            if plan.forward is not None:
                flexion = plan.forward if hinge_info.limb == "arm" else -plan.forward
                flexion = flexion - float(flexion @ child_axis) * child_axis
                if float(np.linalg.norm(flexion)) < 0.3:  # the limb points forward
                    flexion = None
            if BENT < _bend(parent_axis, child_axis) < 180.0 - BENT:
                hinge, joint.hinge_rule = _unit(normal), "bind-bend"
            elif flexion is not None:
                # A positive turn about child x flexion moves the child toward the flexion side.
                hinge, joint.hinge_rule = _unit(np.cross(child_axis, _unit(flexion))), "forward"
            else:
                side = lateral if abs(float(lateral @ child_axis)) < 0.7 else up_vec
                hinge = side - float(side @ child_axis) * child_axis
                if float(np.linalg.norm(hinge)) < 1e-6:
                    hinge = _frame_with_x(child_axis)[:, 1]
                hinge, joint.hinge_rule = _unit(hinge), "unknown"
            if joint.hinge_rule == "unknown":
                lower, upper = -DEFAULT_FLEXION, DEFAULT_FLEXION
            else:
                # The bind pose's flexion about the hinge (0 for a straight limb): the limits
                # count from straight.
                bind = math.degrees(math.atan2(float(normal @ hinge),
                                               float(parent_axis @ child_axis)))
                lower, upper = -bind - HYPEREXTENSION, DEFAULT_FLEXION - bind
            joint.frame = _frame_with_x(hinge)
            joint.lower = lower if spec.hinge_lower is None else float(spec.hinge_lower)
            joint.upper = upper if spec.hinge_upper is None else float(spec.hinge_upper)
        plan.joints.append(joint)

    pairs = {(min(j.parent, j.child), max(j.parent, j.child)) for j in plan.joints}
    # Every pair's distance at once (count, count).
    between = segment_segment_distance(starts[:, None], ends[:, None], starts[None], ends[None])
    for a in range(count):
        for b in range(a + 1, count):
            if float(between[a, b]) < fits[a].radius + fits[b].radius:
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


def _uniform(prim: Usd.Prim, name: str, kind: Sdf.ValueTypeName, value: object) -> None:
    attr = prim.CreateAttribute(name, kind, custom=True)
    attr.SetVariability(Sdf.VariabilityUniform)
    attr.Set(value)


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
    plan = plan_ragdoll(rig.skeleton, fits, rig.meters_per_unit, rig.up_axis, density, rig=rig)
    scope = prims.skel_root.AppendChild(RAGDOLL_SCOPE)
    scope_prim = UsdGeom.Scope.Define(stage, scope).GetPrim()
    _uniform(scope_prim, "capfit:massRule", Sdf.ValueTypeNames.Token, plan.mass_rule)
    _uniform(scope_prim, "capfit:meshMass", Sdf.ValueTypeNames.Double, float(plan.mesh_mass))
    if plan.forward is not None:
        _uniform(scope_prim, "capfit:forward", Sdf.ValueTypeNames.Vector3f,
                 Gf.Vec3f(*(float(v) for v in plan.forward)))
        _uniform(scope_prim, "capfit:forwardSource", Sdf.ValueTypeNames.String,
                 plan.forward_source)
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
            _uniform(revolute.GetPrim(), "capfit:hingeRule", Sdf.ValueTypeNames.Token,
                     joint.hinge_rule)
            _uniform(revolute.GetPrim(), "capfit:limb", Sdf.ValueTypeNames.Token, joint.limb)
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
    found += [issue("USD_RAGDOLL_HINGE_GUESSED", str(joint_paths[n]), part=fits[j.child].part,
                    lower=f"{j.lower:g}", upper=f"{j.upper:g}")
              for n, j in enumerate(plan.joints) if j.hinge_rule == "unknown"]
    found.append(issue(
        "USD_RAGDOLL_MASS", str(scope), mass=f"{float(plan.masses.sum()):.4g}",
        rule=plan.mass_rule, density=f"{density:g}", mesh_mass=f"{plan.mesh_mass:.4g}",
        detail=f" ({plan.mass_reason})" if plan.mass_reason else ""))
    kinds = {k: sum(1 for j in plan.joints if j.kind == k)
             for k in ("spherical", "revolute", "fixed")}
    found.append(issue(
        "USD_RAGDOLL", str(scope), bodies=len(bodies), joints=len(plan.joints),
        detail=", ".join(f"{n} {k}" for k, n in kinds.items() if n) or "none",
        filtered=len(plan.filtered), mass=f"{float(plan.masses.sum()):.4g}"))
    return RagdollPrims(bodies, joint_paths, plan, found)
