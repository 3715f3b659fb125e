"""Synthetic creatures with known anatomy for auto-bones and fit-quality tests.

Each builder returns a :class:`Creature`: a bind-pose :class:`~worker.core.rig.Rig` (Y up,
metres, facing +Z, its left on +X, no animation) whose mesh is made of closed tubes and
ellipsoids, every vertex bound with weight 1 to one bone, plus what a test needs to know about
it (the leg chains, which bones are fingers, the ground height).

- :func:`make_spider`: a body and an abdomen, 8 legs of a short coxa plus 3 segments and a
  claw; the leg roots are separate root bones or children of a non-deforming root; bone names
  with or without a side; the right claws a little smaller than the left (real meshes are
  never exactly mirrored: a size threshold must not split a mirrored pair).
- :func:`make_robot`: a humanoid with chunky 5-finger hands whose bone names say nothing of
  fingers (``HandL_03_02``) nor of sides in a form names can be mirrored by (``UpperArmL``).
- :func:`make_quadruped`: a dog-like body with 4 legs, a neck, a head and a tail of 4 bones.
- :func:`make_dragon`: a 2.6 m tall dragon with wings whose fingers (``WingFinger1.L``) are
  as long as the arm and carry flat membranes, and 3-toed feet.
- :func:`make_bird`: a 1.5 m bird with flat feathered wings, a flat tail fan and 4-toed feet.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from worker.core.rig import Mesh, Rig, build_skeleton

Vec = tuple[float, float, float]


@dataclass
class Creature:
    rig: Rig
    chains: dict[str, list[str]] = field(default_factory=dict)
    """Chain name -> its deforming bones, root first (legs, arms, fingers)."""
    mirrors: dict[str, str] = field(default_factory=dict)
    """Bone -> its mirror bone, both directions (what a left/right check compares)."""
    digits: dict[str, list[str]] = field(default_factory=dict)
    """Hand / paw bone -> the finger bones under it."""


@dataclass
class _Builder:
    joints: list[tuple[str, str | None, NDArray[np.float64]]] = field(default_factory=list)
    points: list[NDArray[np.float64]] = field(default_factory=list)
    owners: list[str] = field(default_factory=list)
    faces: list[NDArray[np.int64]] = field(default_factory=list)
    count: int = 0

    def joint(self, name: str, parent: str | None, position: Vec | NDArray[np.float64]) -> str:
        self.joints.append((name, parent, np.asarray(position, dtype=np.float64)))
        return name

    def position(self, name: str) -> NDArray[np.float64]:
        return next(p for n, _, p in self.joints if n == name)

    def _add(self, bone: str, grid: NDArray[np.float64]) -> None:
        """A closed surface from a (rings, sides, 3) grid whose first and last rings are the
        poles (all their points equal): quads between rings, the poles welded by reuse."""
        rings, sides = grid.shape[:2]
        body = grid[1:-1].reshape(-1, 3)
        pts = np.concatenate([grid[0, :1], body, grid[-1, :1]])
        base = self.count
        south, north = base, base + 1 + len(body)
        ring = np.arange(sides)
        faces = []
        first = base + 1
        faces.append(np.stack([np.full(sides, south), first + (ring + 1) % sides, first + ring,
                               np.full(sides, south)], axis=1))
        for k in range(rings - 3):
            a = first + k * sides + ring
            b = first + k * sides + (ring + 1) % sides
            faces.append(np.stack([a, b, b + sides, a + sides], axis=1))
        last = first + (rings - 3) * sides
        faces.append(np.stack([last + ring, last + (ring + 1) % sides, np.full(sides, north),
                               np.full(sides, north)], axis=1))
        self.points.append(pts)
        self.owners += [bone] * len(pts)
        self.faces += faces
        self.count += len(pts)

    def tube(self, bone: str, start: Vec | NDArray[np.float64], stop: Vec | NDArray[np.float64],
             radius: float, rings: int = 8, sides: int = 10) -> None:
        """A capsule-like closed tube from ``start`` to ``stop`` (hemispherical ends)."""
        a, b = np.asarray(start, dtype=np.float64), np.asarray(stop, dtype=np.float64)
        axis = b - a
        length = float(np.linalg.norm(axis))
        axis /= length
        u, v = _frame_for(axis)
        theta = 2 * np.pi * np.arange(sides) / sides
        circle = np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v
        cap = 3
        rows = []
        for k in range(cap + 1):  # the start cap, pole first
            phi = np.pi / 2 * (1 - k / cap)
            rows.append(a - radius * np.sin(phi) * axis + radius * np.cos(phi) * circle)
        for t in np.linspace(0, 1, rings)[1:-1]:
            rows.append(a + t * (b - a) + radius * circle)
        for k in range(cap + 1):
            phi = np.pi / 2 * k / cap
            rows.append(b + radius * np.sin(phi) * axis + radius * np.cos(phi) * circle)
        self._add(bone, np.stack(rows))

    def ellipsoid(self, bone: str, centre: Vec | NDArray[np.float64], radii: Vec, rings: int = 12,
                  sides: int = 16, axes: NDArray[np.float64] | None = None) -> None:
        """An ellipsoid with semi-axes ``radii`` along the columns of ``axes`` (3, 3)
        (default: the rig axes X, Y, Z)."""
        c, r = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)
        frame = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64)
        theta = 2 * np.pi * np.arange(sides) / sides
        rows = []
        for phi in np.linspace(-np.pi / 2, np.pi / 2, rings):
            unit = np.stack([np.cos(phi) * np.cos(theta), np.full(sides, np.sin(phi)),
                             np.cos(phi) * np.sin(theta)], axis=1)
            rows.append(c + (unit * r) @ frame.T)
        self._add(bone, np.stack(rows))

    def membrane(self, bone: str, start: Vec | NDArray[np.float64],
                 stop: Vec | NDArray[np.float64], chord: float, thickness: float,
                 back: Vec = (0.0, 0.0, -1.0)) -> None:
        """A flat sheet (a thin ellipsoid) along the bone from ``start`` to ``stop``, reaching
        ``chord`` behind it (towards ``back``, made perpendicular to the bone), ``thickness``
        thick: a wing's membrane or feathers."""
        a, b = np.asarray(start, dtype=np.float64), np.asarray(stop, dtype=np.float64)
        along = (b - a) / np.linalg.norm(b - a)
        behind = np.asarray(back, dtype=np.float64)
        behind = behind - (behind @ along) * along
        behind /= np.linalg.norm(behind)
        normal = np.cross(along, behind)
        centre = (a + b) / 2 + behind * chord / 2
        length = float(np.linalg.norm(b - a))
        self.ellipsoid(bone, centre, (length / 2, thickness / 2, chord / 2), rings=10, sides=20,
                       axes=np.stack([along, normal, behind], axis=1))

    def rig(self, source: str) -> Rig:
        names = [n for n, _, _ in self.joints]
        index = {n: i for i, n in enumerate(names)}
        parents = [index[p] if p else -1 for _, p, _ in self.joints]
        positions = np.stack([p for _, _, p in self.joints])
        bind = np.tile(np.eye(4), (len(names), 1, 1))
        bind[:, :3, 3] = positions
        rest = np.tile(np.eye(4), (len(names), 1, 1))
        for j, p in enumerate(parents):
            rest[j, :3, 3] = positions[j] - (positions[p] if p >= 0 else 0.0)
        skeleton, new_index, _ = build_skeleton(names, parents, rest, bind)
        owner = np.array([new_index[index[o]] for o in self.owners], dtype=np.int32)
        mesh = Mesh(
            name="Body",
            points=np.concatenate(self.points),
            face_vertex_counts=np.full(sum(len(f) for f in self.faces), 4, dtype=np.int32),
            face_vertex_indices=np.concatenate(self.faces).reshape(-1).astype(np.int32),
            joint_indices=np.stack([owner, owner], axis=1),
            joint_weights=np.stack([np.ones(len(owner)), np.zeros(len(owner))], axis=1),
        )
        return Rig(skeleton=skeleton, meshes=[mesh], animations=[], up_axis="Y",
                   meters_per_unit=1.0, source_path=f"<synthetic {source}>",
                   source_format="synthetic", source_app=f"capfit synthetic {source}")


def _frame_for(axis: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def make_spider(leg_roots: str = "separate", sided_names: bool = True,
                right_claw_scale: float = 0.85) -> Creature:
    """A 0.95 m tall, 3 m wide spider.

    Parameters
    ----------
    leg_roots : {"separate", "under_root", "body"}
        ``separate``: every leg's coxa is a root bone (no parent), as is the body;
        ``under_root``: the body, the abdomen and the 8 coxae are children of a non-deforming
        ``Armature`` bone at the origin; ``body``: the coxae are children of the body bone.
    sided_names : bool
        ``Leg1_L_Coxa`` / ``Leg1_R_Coxa`` when true; ``leg_a_coxa`` ... ``leg_h_coxa`` (no side
        in the name: mirrors must be found from the geometry) when false.
    right_claw_scale : float
        The right claws' size relative to the left ones (1: an exactly mirrored mesh).
    """
    b = _Builder()
    root = b.joint("Armature", None, (0, 0, 0)) if leg_roots == "under_root" else None
    body = b.joint("Body", root, (0.0, 0.55, 0.25))
    # Under a non-deforming root the abdomen is a sibling of the body, as in many spider rigs.
    abdomen = b.joint("Abdomen", root if root else body, (0.0, 0.6, -0.1))
    b.joint("Abdomen_end", abdomen, (0.0, 0.6, -1.0))
    b.ellipsoid(body, (0.0, 0.55, 0.3), (0.25, 0.16, 0.3))
    b.ellipsoid(abdomen, (0.0, 0.62, -0.5), (0.32, 0.26, 0.42))
    creature = Creature(rig=None)  # type: ignore[arg-type]
    letters = "abcdefgh"
    for i, z in enumerate((0.5, 0.37, 0.23, 0.1)):
        spread = 0.6 * (i - 1.5)  # legs fan out forwards and backwards
        for side, sign in (("L", 1.0), ("R", -1.0)):
            if sided_names:
                names = [f"Leg{i + 1}_{side}_{s}" for s in ("Coxa", "Femur", "Tibia", "Tarsus",
                                                            "Pretarsus", "End")]
            else:
                letter = letters[2 * i + (sign < 0)]
                names = [f"leg_{letter}_{s}" for s in ("coxa", "femur", "tibia", "tarsus", "pretarsus",
                                                       "end")]
            out = np.array([sign * np.cos(spread * 0.5), 0.0, -np.sin(spread * 0.5)])
            start = np.array([sign * 0.2, 0.55, z])
            knee = start + 0.02 * out
            path = [start, knee,
                    knee + 0.55 * out + np.array([0, 0.35, 0]),
                    knee + 1.0 * out + np.array([0, 0.05, 0]),
                    knee + 1.2 * out + np.array([0, -0.5, 0]),
                    knee + 1.21 * out + np.array([0, -0.54, 0])]
            parent = body if leg_roots == "body" else root
            # The coxa is a small joint piece inside the femur's cap: few vertices, below the
            # size threshold, as in real rigs whose leg roots hold only the joint's ring.
            radii = (0.01, 0.04, 0.032, 0.022, 0.008 * (1 if sign > 0 else right_claw_scale))
            for k, name in enumerate(names):
                b.joint(name, parent if k == 0 else names[k - 1], path[k])
            for k in range(5):
                stop = path[k + 1]
                if k == 4 and sign < 0:  # the smaller right claw: shorter too
                    stop = path[4] + right_claw_scale * (path[5] - path[4])
                b.tube(names[k], path[k], stop, radii[k], rings=6 if k else 3,
                       sides=10 if k else 6)
            chain = f"leg{i + 1}_{side}"
            creature.chains[chain] = names[:5]
    for i in range(4):
        left, right = creature.chains[f"leg{i + 1}_L"], creature.chains[f"leg{i + 1}_R"]
        for a, c in zip(left, right, strict=True):
            creature.mirrors[a], creature.mirrors[c] = c, a
    creature.rig = b.rig("spider")
    return creature


def make_robot() -> Creature:
    """A 1.8 m robot humanoid with chunky 5-finger hands named ``HandL_01_01`` ...
    ``HandL_05_03`` (finger, then phalanx; the 01 finger is the thumb)."""
    b = _Builder()
    pelvis = b.joint("Pelvis", None, (0, 1.0, 0))
    torso = b.joint("Torso", pelvis, (0, 1.12, 0))
    chest = b.joint("Chest", torso, (0, 1.28, 0))
    neck = b.joint("Neck", chest, (0, 1.5, 0))
    head = b.joint("Head", neck, (0, 1.58, 0))
    b.joint("HeadEnd", head, (0, 1.8, 0))
    b.tube(pelvis, (0, 0.95, 0), (0, 1.1, 0), 0.16)
    b.tube(torso, (0, 1.12, 0), (0, 1.26, 0), 0.15)
    b.tube(chest, (0, 1.28, 0), (0, 1.46, 0), 0.17)
    b.tube(neck, (0, 1.5, 0), (0, 1.58, 0), 0.05)
    b.ellipsoid(head, (0, 1.69, 0.01), (0.1, 0.11, 0.11))
    creature = Creature(rig=None)  # type: ignore[arg-type]
    for side, sign in (("L", 1.0), ("R", -1.0)):
        x = sign
        shoulder = b.joint(f"Shoulder{side}", chest, (0.06 * x, 1.44, 0))
        upper = b.joint(f"UpperArm{side}", shoulder, (0.2 * x, 1.44, 0))
        lower = b.joint(f"LowerArm{side}", upper, (0.47 * x, 1.44, 0))
        hand = b.joint(f"Hand{side}", lower, (0.72 * x, 1.44, 0))
        b.tube(shoulder, (0.06 * x, 1.44, 0), (0.19 * x, 1.44, 0), 0.06)
        b.tube(upper, (0.2 * x, 1.44, 0), (0.46 * x, 1.44, 0), 0.055)
        b.tube(lower, (0.47 * x, 1.44, 0), (0.71 * x, 1.44, 0), 0.045)
        b.ellipsoid(hand, (0.78 * x, 1.44, 0), (0.06, 0.025, 0.05))
        fingers = []
        for f, z in enumerate((0.055, 0.036, 0.012, -0.012, -0.036)):
            thumb = f == 0
            base = np.array([(0.76 if thumb else 0.84) * x, 1.44, z])
            step = (np.array([0.03 * x, 0, 0.012]) if thumb else np.array([0.035 * x, 0, 0]))
            names = [f"Hand{side}_{f + 1:02d}_{k + 1:02d}" for k in range(3)]
            for k, name in enumerate(names):
                b.joint(name, hand if k == 0 else names[k - 1], base + k * step)
                b.tube(name, base + k * step, base + (k + 0.9) * step, 0.011, rings=5, sides=8)
            b.joint(f"Hand{side}_{f + 1:02d}_end", names[-1], base + 3 * step)
            fingers += names
        creature.digits[hand] = fingers
        thigh = b.joint(f"Thigh{side}", pelvis, (0.1 * x, 0.95, 0))
        shin = b.joint(f"Shin{side}", thigh, (0.1 * x, 0.52, 0))
        foot = b.joint(f"Foot{side}", shin, (0.1 * x, 0.1, 0))
        b.joint(f"FootEnd{side}", foot, (0.1 * x, 0.04, 0.2))
        b.tube(thigh, (0.1 * x, 0.95, 0), (0.1 * x, 0.54, 0), 0.08)
        b.tube(shin, (0.1 * x, 0.52, 0), (0.1 * x, 0.12, 0), 0.06)
        b.tube(foot, (0.1 * x, 0.05, -0.03), (0.1 * x, 0.05, 0.17), 0.05)
        creature.chains[f"arm{side}"] = [shoulder, upper, lower, hand]
        creature.chains[f"leg{side}"] = [thigh, shin, foot]
    for left, right in (("L", "R"), ("R", "L")):
        for a, c in zip(creature.chains[f"arm{left}"] + creature.chains[f"leg{left}"]
                        + creature.digits[f"Hand{left}"],
                        creature.chains[f"arm{right}"] + creature.chains[f"leg{right}"]
                        + creature.digits[f"Hand{right}"], strict=True):
            creature.mirrors[a] = c
    creature.rig = b.rig("robot")
    return creature


def make_quadruped() -> Creature:
    """A 0.9 m tall, 1.5 m long dog-like quadruped (``Hips`` root, a spine to the chest, a neck
    and head forwards, a 4-bone tail backwards, legs named ``FrontLeg.L`` ...)."""
    b = _Builder()
    hips = b.joint("Hips", None, (0, 0.65, -0.35))
    spine = b.joint("Spine", hips, (0, 0.66, -0.05))
    chest = b.joint("Chest", spine, (0, 0.66, 0.25))
    neck = b.joint("Neck", chest, (0, 0.72, 0.42))
    head = b.joint("Head", neck, (0, 0.85, 0.55))
    b.joint("Head_end", head, (0, 0.82, 0.78))
    b.tube(hips, (0, 0.65, -0.4), (0, 0.66, -0.06), 0.14)
    b.tube(spine, (0, 0.66, -0.05), (0, 0.66, 0.24), 0.15)
    b.tube(chest, (0, 0.66, 0.25), (0, 0.7, 0.4), 0.16)
    b.tube(neck, (0, 0.72, 0.42), (0, 0.84, 0.54), 0.07)
    b.ellipsoid(head, (0, 0.84, 0.63), (0.08, 0.08, 0.13))
    tail_parent = hips
    for k in range(4):
        start = (0, 0.66 + 0.03 * k, -0.45 - 0.12 * k)
        stop = (0, 0.66 + 0.03 * (k + 1), -0.45 - 0.12 * (k + 1))
        tail_parent = b.joint(f"Tail{k + 1}", tail_parent, start)
        b.tube(tail_parent, start, stop, 0.04 - 0.006 * k, rings=5)
    b.joint("Tail_end", tail_parent, (0, 0.78, -0.93))
    creature = Creature(rig=None)  # type: ignore[arg-type]
    for end, parent, z in (("Front", chest, 0.3), ("Back", hips, -0.38)):
        for side, sign in (("L", 1.0), ("R", -1.0)):
            x = 0.12 * sign
            upper = b.joint(f"{end}UpLeg.{side}", parent, (x, 0.6, z))
            leg = b.joint(f"{end}Leg.{side}", upper, (x, 0.32, z + 0.03))
            paw = b.joint(f"{end}Paw.{side}", leg, (x, 0.06, z))
            b.joint(f"{end}Paw_end.{side}", paw, (x, 0.03, z + 0.1))
            b.tube(upper, (x, 0.6, z), (x, 0.33, z + 0.03), 0.06)
            b.tube(leg, (x, 0.32, z + 0.03), (x, 0.07, z), 0.045)
            b.tube(paw, (x, 0.035, z - 0.01), (x, 0.035, z + 0.08), 0.035, rings=4)
            creature.chains[f"{end.lower()}_{side}"] = [upper, leg, paw]
    for end in ("front", "back"):
        for a, c in zip(creature.chains[f"{end}_L"], creature.chains[f"{end}_R"], strict=True):
            creature.mirrors[a], creature.mirrors[c] = c, a
    creature.rig = b.rig("quadruped")
    return creature


def _leg(b: _Builder, creature: Creature, prefix: str, parent: str, side: str, hip: Vec,
         knee: Vec, ankle: Vec, radii: tuple[float, float, float], toes: list[Vec],
         toe_radius: float) -> None:
    """A 3-bone leg (``<prefix>UpLeg.L``, ``Leg``, ``Foot``) with toes of 2 bones each
    (``<prefix>Toe1.L``, ``<prefix>Toe1_2.L``) towards the points ``toes``."""
    upper = b.joint(f"{prefix}UpLeg.{side}", parent, hip)
    leg = b.joint(f"{prefix}Leg.{side}", upper, knee)
    foot = b.joint(f"{prefix}Foot.{side}", leg, ankle)
    b.tube(upper, hip, knee, radii[0])
    b.tube(leg, knee, ankle, radii[1])
    b.ellipsoid(foot, ankle, (radii[2], radii[2] * 0.7, radii[2]), rings=8, sides=12)
    creature.chains[f"{prefix.lower()}leg_{side}"] = [upper, leg, foot]
    fingers = []
    for t, tip in enumerate(toes):
        a = np.asarray(ankle, dtype=np.float64)
        end = np.asarray(tip, dtype=np.float64)
        mid = a + 0.5 * (end - a)
        first = b.joint(f"{prefix}Toe{t + 1}.{side}", foot, a)
        second = b.joint(f"{prefix}Toe{t + 1}_2.{side}", first, mid)
        b.joint(f"{prefix}Toe{t + 1}_end.{side}", second, end)
        b.tube(first, a, mid, toe_radius, rings=4, sides=8)
        b.tube(second, mid, end, toe_radius * 0.8, rings=4, sides=8)
        fingers += [first, second]
    creature.digits[foot] = fingers


def _mirror_sides(creature: Creature, skeleton_names: list[str]) -> None:
    """Fill :attr:`Creature.mirrors` from ``.L`` / ``.R`` names."""
    names = set(skeleton_names)
    for n in skeleton_names:
        if n.endswith(".L") and n[:-2] + ".R" in names:
            creature.mirrors[n], creature.mirrors[n[:-2] + ".R"] = n[:-2] + ".R", n


def make_dragon() -> Creature:
    """A 2.6 m tall, 7 m wide dragon: a body on 4 legs with 3-toed feet, a 5-bone tail, a neck
    of 2 bones, and wings of an arm, a forearm, a hand and 3 fingers of 2 bones each; the
    forearm and every finger carry a flat membrane (4 cm thick, 0.5-0.9 m wide).
    :attr:`Creature.chains` names ``wing_L`` (arm to hand) and ``wing_L_finger1`` ..."""
    b = _Builder()
    creature = Creature(rig=None)  # type: ignore[arg-type]
    hips = b.joint("Hips", None, (0, 1.4, -0.6))
    spine = b.joint("Spine", hips, (0, 1.45, 0.0))
    chest = b.joint("Chest", spine, (0, 1.5, 0.6))
    neck1 = b.joint("Neck1", chest, (0, 1.7, 1.05))
    neck2 = b.joint("Neck2", neck1, (0, 2.0, 1.35))
    head = b.joint("Head", neck2, (0, 2.25, 1.55))
    b.joint("Head_end", head, (0, 2.25, 2.1))
    b.tube(hips, (0, 1.4, -0.7), (0, 1.45, -0.05), 0.45)
    b.tube(spine, (0, 1.45, 0.0), (0, 1.5, 0.55), 0.5)
    b.tube(chest, (0, 1.5, 0.6), (0, 1.65, 1.0), 0.42)
    b.tube(neck1, (0, 1.7, 1.05), (0, 1.98, 1.33), 0.2)
    b.tube(neck2, (0, 2.0, 1.35), (0, 2.23, 1.53), 0.17)
    b.ellipsoid(head, (0, 2.3, 1.8), (0.18, 0.2, 0.35))
    parent, z, y = hips, -1.1, 1.35
    for k in range(5):
        tail = b.joint(f"Tail{k + 1}", parent, (0, y, z))
        b.tube(tail, (0, y, z), (0, y - 0.12, z - 0.55), 0.3 * (1 - 0.17 * k), rings=6)
        parent, z, y = tail, z - 0.55, y - 0.12
    b.joint("Tail_end", parent, (0, y, z))
    creature.chains["tail"] = [f"Tail{k + 1}" for k in range(5)]
    for side, sign in (("L", 1.0), ("R", -1.0)):
        for prefix, parent_bone, z0 in (("Front", chest, 0.7), ("Back", hips, -0.6)):
            x = 0.38 * sign
            _leg(b, creature, prefix, parent_bone, side, (x, 1.25, z0), (x, 0.7, z0 + 0.12),
                 (x, 0.16, z0), (0.17, 0.13, 0.16),
                 [(x + 0.12 * sign, 0.04, z0 + 0.35), (x, 0.04, z0 + 0.4),
                  (x - 0.12 * sign, 0.04, z0 + 0.35)], 0.045)
        arm = b.joint(f"WingArm.{side}", chest, (0.4 * sign, 1.85, 0.7))
        fore = b.joint(f"WingForeArm.{side}", arm, (1.4 * sign, 2.15, 0.6))
        hand = b.joint(f"WingHand.{side}", fore, (2.6 * sign, 2.1, 0.4))
        b.tube(arm, (0.4 * sign, 1.85, 0.7), (1.38 * sign, 2.14, 0.6), 0.12)
        b.tube(fore, (1.4 * sign, 2.15, 0.6), (2.58 * sign, 2.1, 0.4), 0.09)
        b.membrane(fore, (1.4 * sign, 2.12, 0.55), (2.58 * sign, 2.08, 0.35), 0.9, 0.04)
        b.ellipsoid(hand, (2.7 * sign, 2.1, 0.38), (0.12, 0.07, 0.08))
        creature.chains[f"wing_{side}"] = [arm, fore, hand]
        tips = [(3.5 * sign, 2.0, -0.4), (3.0 * sign, 1.95, -1.3), (2.1 * sign, 1.9, -1.7)]
        for f, tip in enumerate(tips):
            h = np.array([2.6 * sign, 2.1, 0.4])
            mid = h + 0.5 * (np.asarray(tip) - h)
            first = b.joint(f"WingFinger{f + 1}.{side}", hand, h)
            second = b.joint(f"WingFinger{f + 1}_2.{side}", first, mid)
            b.joint(f"WingFinger{f + 1}_end.{side}", second, tip)
            for bone, start, stop in ((first, h, mid), (second, mid, np.asarray(tip))):
                b.tube(bone, start, stop, 0.04, rings=6, sides=8)
                b.membrane(bone, start, stop, 0.5, 0.04, back=(-sign, 0.0, -1.0))
            creature.chains[f"wing_{side}_finger{f + 1}"] = [first, second]
    creature.rig = b.rig("dragon")
    _mirror_sides(creature, creature.rig.skeleton.names)
    return creature


def make_bird() -> Creature:
    """A 1.5 m tall bird: a body, a 2-bone neck, a head with a beak, legs with long tarsi and
    4 toes of 2 bones (3 forwards, 1 back), wings of an arm, a forearm and a hand each carrying
    flat feathers (3 cm thick), a flat tail fan."""
    b = _Builder()
    creature = Creature(rig=None)  # type: ignore[arg-type]
    hips = b.joint("Hips", None, (0, 0.8, -0.1))
    chest = b.joint("Chest", hips, (0, 0.9, 0.15))
    neck1 = b.joint("Neck1", chest, (0, 1.05, 0.3))
    neck2 = b.joint("Neck2", neck1, (0, 1.25, 0.35))
    head = b.joint("Head", neck2, (0, 1.38, 0.38))
    b.joint("Head_end", head, (0, 1.4, 0.62))
    b.ellipsoid(hips, (0, 0.82, -0.08), (0.2, 0.2, 0.26))
    b.ellipsoid(chest, (0, 0.93, 0.16), (0.2, 0.2, 0.2))
    b.tube(neck1, (0, 1.05, 0.3), (0, 1.23, 0.35), 0.07)
    b.tube(neck2, (0, 1.25, 0.35), (0, 1.37, 0.38), 0.06)
    b.ellipsoid(head, (0, 1.41, 0.42), (0.07, 0.07, 0.09))
    b.tube(head, (0, 1.4, 0.5), (0, 1.38, 0.6), 0.02, rings=4, sides=8)  # the beak
    tail = b.joint("TailFeathers", hips, (0, 0.78, -0.35))
    b.joint("TailFeathers_end", tail, (0, 0.7, -0.75))
    b.membrane(tail, (0, 0.78, -0.35), (0, 0.7, -0.75), 0.3, 0.03, back=(1.0, 0.0, 0.0))
    for side, sign in (("L", 1.0), ("R", -1.0)):
        x = 0.1 * sign
        _leg(b, creature, "", hips, side, (x, 0.72, 0.0), (x, 0.45, 0.08), (x, 0.06, 0.02),
             (0.07, 0.04, 0.03),
             [(x + 0.06 * sign, 0.015, 0.14), (x, 0.015, 0.16), (x - 0.06 * sign, 0.015, 0.14),
              (x, 0.015, -0.08)], 0.012)
        arm = b.joint(f"Wing1.{side}", chest, (0.18 * sign, 1.0, 0.15))
        fore = b.joint(f"Wing2.{side}", arm, (0.45 * sign, 1.02, 0.1))
        hand = b.joint(f"Wing3.{side}", fore, (0.75 * sign, 1.0, 0.05))
        b.joint(f"Wing3_end.{side}", hand, (1.0 * sign, 0.98, 0.0))
        for bone, start, stop, chord in ((arm, 0.18, 0.45, 0.25), (fore, 0.45, 0.75, 0.3),
                                         (hand, 0.75, 1.0, 0.28)):
            a = (start * sign, 1.0, 0.15 - (start - 0.18) / 6)
            c = (stop * sign, 1.0, 0.15 - (stop - 0.18) / 6)
            b.tube(bone, a, c, 0.03, rings=5, sides=8)
            b.membrane(bone, a, c, chord, 0.03)
        creature.chains[f"wing_{side}"] = [arm, fore, hand]
    creature.rig = b.rig("bird")
    _mirror_sides(creature, creature.rig.skeleton.names)
    return creature
