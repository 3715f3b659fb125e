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

    def ellipsoid(self, bone: str, centre: Vec, radii: Vec, rings: int = 12,
                  sides: int = 16) -> None:
        c, r = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)
        theta = 2 * np.pi * np.arange(sides) / sides
        rows = []
        for phi in np.linspace(-np.pi / 2, np.pi / 2, rings):
            unit = np.stack([np.cos(phi) * np.cos(theta), np.full(sides, np.sin(phi)),
                             np.cos(phi) * np.sin(theta)], axis=1)
            rows.append(c + unit * r)
        self._add(bone, np.stack(rows))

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
        ``under_root``: the body and the 8 coxae are children of a non-deforming ``Armature``
        bone at the origin; ``body``: the coxae are children of the body bone.
    sided_names : bool
        ``Leg1_L_Coxa`` / ``Leg1_R_Coxa`` when true; ``leg_a_coxa`` ... ``leg_h_coxa`` (no side
        in the name: mirrors must be found from the geometry) when false.
    right_claw_scale : float
        The right claws' size relative to the left ones (1: an exactly mirrored mesh).
    """
    b = _Builder()
    root = b.joint("Armature", None, (0, 0, 0)) if leg_roots == "under_root" else None
    body = b.joint("Body", root, (0.0, 0.55, 0.25))
    abdomen = b.joint("Abdomen", body, (0.0, 0.6, -0.1))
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
