"""A synthetic humanoid of cylinders with Mixamo-style names and known radii.

Used by the demo (``capfit demo``) and by exact tests. Every bone that has a body segment gets
an open cylinder around the segment from the bone to its main child, with a known radius,
its vertices bound to that bone with weight 1 (``blend=0``) or blended with the child bone
near the joint. Segments higher up a limb get more rings than the segments below them, so in a
part ``head -> tail`` the head bone's vertices are the majority of the members and the median
distance is exactly the head bone's radius even with the seed's head-or-tail membership (for
every part of the Mixamo profile, spine and neck included: ring counts fall from the hips up and
from the shoulders out, fast enough that a bone's rings outnumber its child's plus the rings its
parent blends into it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from worker.core import transforms as tf
from worker.core.rig import Animation, Mesh, Rig, build_skeleton

# (name, parent, bind position in metres (Y up, character faces +Z, its left is +X))
_JOINTS: list[tuple[str, str | None, tuple[float, float, float]]] = [
    ("Hips", None, (0.0, 1.00, 0.0)),
    ("Spine", "Hips", (0.0, 1.10, 0.0)),
    ("Spine1", "Spine", (0.0, 1.22, 0.0)),
    ("Spine2", "Spine1", (0.0, 1.34, 0.0)),
    ("Neck", "Spine2", (0.0, 1.50, 0.0)),
    ("Head", "Neck", (0.0, 1.60, 0.0)),
    ("HeadTop_End", "Head", (0.0, 1.82, 0.0)),
    ("LeftShoulder", "Spine2", (0.05, 1.45, 0.0)),
    ("LeftArm", "LeftShoulder", (0.18, 1.45, 0.0)),
    ("LeftForeArm", "LeftArm", (0.46, 1.45, 0.0)),
    ("LeftHand", "LeftForeArm", (0.72, 1.45, 0.0)),
    ("LeftHandMiddle1", "LeftHand", (0.82, 1.45, 0.0)),
    ("RightShoulder", "Spine2", (-0.05, 1.45, 0.0)),
    ("RightArm", "RightShoulder", (-0.18, 1.45, 0.0)),
    ("RightForeArm", "RightArm", (-0.46, 1.45, 0.0)),
    ("RightHand", "RightForeArm", (-0.72, 1.45, 0.0)),
    ("RightHandMiddle1", "RightHand", (-0.82, 1.45, 0.0)),
    ("LeftUpLeg", "Hips", (0.10, 0.95, 0.0)),
    ("LeftLeg", "LeftUpLeg", (0.10, 0.52, 0.0)),
    ("LeftFoot", "LeftLeg", (0.10, 0.10, 0.0)),
    ("LeftToeBase", "LeftFoot", (0.10, 0.03, 0.12)),
    ("LeftToe_End", "LeftToeBase", (0.10, 0.03, 0.20)),
    ("RightUpLeg", "Hips", (-0.10, 0.95, 0.0)),
    ("RightLeg", "RightUpLeg", (-0.10, 0.52, 0.0)),
    ("RightFoot", "RightLeg", (-0.10, 0.10, 0.0)),
    ("RightToeBase", "RightFoot", (-0.10, 0.03, 0.12)),
    ("RightToe_End", "RightToeBase", (-0.10, 0.03, 0.20)),
]

# bone -> (segment end joint, radius in metres, rings)
_SEGMENTS: dict[str, tuple[str, float, int]] = {
    "Hips": ("Spine", 0.15, 44),
    "Spine": ("Spine1", 0.14, 32),
    "Spine1": ("Spine2", 0.15, 22),
    "Spine2": ("Neck", 0.16, 15),
    "Neck": ("Head", 0.05, 10),
    "Head": ("HeadTop_End", 0.10, 6),
    "LeftShoulder": ("LeftArm", 0.05, 14),
    "LeftArm": ("LeftForeArm", 0.05, 12),
    "LeftForeArm": ("LeftHand", 0.04, 10),
    "LeftHand": ("LeftHandMiddle1", 0.03, 6),
    "RightShoulder": ("RightArm", 0.05, 14),
    "RightArm": ("RightForeArm", 0.05, 12),
    "RightForeArm": ("RightHand", 0.04, 10),
    "RightHand": ("RightHandMiddle1", 0.03, 6),
    "LeftUpLeg": ("LeftLeg", 0.08, 14),
    "LeftLeg": ("LeftFoot", 0.06, 12),
    "LeftFoot": ("LeftToeBase", 0.045, 8),
    "LeftToeBase": ("LeftToe_End", 0.03, 6),
    "RightUpLeg": ("RightLeg", 0.08, 14),
    "RightLeg": ("RightFoot", 0.06, 12),
    "RightFoot": ("RightToeBase", 0.045, 8),
    "RightToeBase": ("RightToe_End", 0.03, 6),
}


@dataclass
class SyntheticRig:
    """A rig from :func:`make_humanoid` and the radii its fit must find."""

    rig: Rig
    radii: dict[str, float] = field(default_factory=dict)
    """Original joint name -> radius of the cylinder around that bone's segment (rig units)."""


def _frame_for(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``axis`` and each other."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def _axis_angle_quats(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions (x, y, z, w) rotating by ``angles`` about unit ``axis``."""
    half = np.asarray(angles)[:, None] / 2
    return np.concatenate([np.sin(half) * axis[None, :], np.cos(half)], axis=1)


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def make_humanoid(
    prefix: str = "mixamorig:",
    scale: float = 1.0,
    meters_per_unit: float = 1.0,
    sides: int = 16,
    ring_factor: int = 1,
    blend: float = 0.0,
    frames: int = 60,
    fps: float = 30.0,
    bind_differs_from_rest: bool = False,
) -> SyntheticRig:
    """Build the synthetic humanoid.

    Parameters
    ----------
    prefix : str
        Joint-name prefix (``"mixamorig:"``, ``""``, ``"Model:"``).
    scale : float
        Uniform size factor (1.0 -> 1.82 m tall when ``meters_per_unit`` is 1).
    meters_per_unit : float
        Stage unit of the result; positions are divided by it, so the body is the same size.
    sides : int
        Vertices around each ring.
    ring_factor : int
        Multiplies every segment's ring count (vertex count grows linearly; for benchmarks).
    blend : float
        Fraction (0..0.5) of each segment's rings, at its far end, that blend linearly into the
        child bone. 0 keeps every vertex rigidly on its bone (exact radii).
    frames, fps : int, float
        Length of the one clip (``Wave``): arms and legs swing, the spine twists.
    bind_differs_from_rest : bool
        Offset the rest pose from the bind pose (the arms raised), as many real files are.

    Returns
    -------
    SyntheticRig
    """
    unit = scale / meters_per_unit
    names = [prefix + n for n, _, _ in _JOINTS]
    index = {n: i for i, (n, _, _) in enumerate(_JOINTS)}
    parents = [index[p] if p else -1 for _, p, _ in _JOINTS]
    positions = np.array([pos for _, _, pos in _JOINTS]) * unit
    bind_world = np.tile(np.eye(4), (len(names), 1, 1))
    bind_world[:, :3, 3] = positions
    rest_local = np.tile(np.eye(4), (len(names), 1, 1))
    for j, p in enumerate(parents):
        rest_local[j, :3, 3] = positions[j] - (positions[p] if p >= 0 else 0.0)
    rest_quats = np.tile([0.0, 0.0, 0.0, 1.0], (len(names), 1))
    if bind_differs_from_rest:
        for side, sign in (("LeftArm", 1.0), ("RightArm", -1.0)):
            q = _axis_angle_quats(np.array([0.0, 0.0, 1.0]), np.array([sign * 0.6]))[0]
            rest_quats[index[side]] = q
            rest_local[index[side], :3, :3] = tf.quat_to_matrix3(q)

    skeleton, new_index, _ = build_skeleton(names, parents, rest_local, bind_world)

    points, weights_idx, weights, faces = [], [], [], []
    radii: dict[str, float] = {}
    offset = 0
    for bone, (end, radius, rings) in _SEGMENTS.items():
        j_bone, j_end = int(new_index[index[bone]]), int(new_index[index[end]])
        start, stop = positions[index[bone]], positions[index[end]]
        axis = stop - start
        length = float(np.linalg.norm(axis))
        axis /= length
        u, v = _frame_for(axis)
        ring_count = rings * ring_factor
        # Rings strictly inside the segment: every vertex projects onto it (distance == r).
        along = (np.arange(ring_count) + 0.5) / ring_count
        theta = 2 * np.pi * np.arange(sides) / sides
        r = radius * unit
        circle = r * (np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v)
        ring_pts = start + along[:, None, None] * (stop - start) + circle[None, :, :]
        points.append(ring_pts.reshape(-1, 3))
        w_child = np.clip((along - (1 - blend)) / blend, 0, 0.5) if blend > 0 else 0 * along
        w = np.repeat(w_child, sides)
        weights_idx.append(np.stack([np.full(len(w), j_bone), np.full(len(w), j_end)], axis=1))
        weights.append(np.stack([1 - w, w], axis=1))
        radii[prefix + bone] = r
        # Quads between consecutive rings.
        ring = np.arange(sides)
        for k in range(ring_count - 1):
            a = offset + k * sides + ring
            b = offset + k * sides + (ring + 1) % sides
            faces.append(np.stack([a, b, b + sides, a + sides], axis=1))
        offset += ring_count * sides

    mesh = Mesh(
        name="Body",
        points=np.concatenate(points),
        face_vertex_counts=np.full(sum(len(f) for f in faces), 4, dtype=np.int32),
        face_vertex_indices=np.concatenate(faces).reshape(-1).astype(np.int32),
        joint_indices=np.concatenate(weights_idx).astype(np.int32),
        joint_weights=np.concatenate(weights).astype(np.float64),
    )
    anim = _wave(skeleton.names, skeleton.rest_local, prefix, frames, fps, rest_quats[
        np.argsort(new_index)])
    rig = Rig(
        skeleton=skeleton,
        meshes=[mesh],
        animations=[anim] if frames > 0 else [],
        up_axis="Y",
        meters_per_unit=meters_per_unit,
        source_path="<synthetic humanoid>",
        source_format="synthetic",
        source_app="capfit synthetic humanoid",
    )
    return SyntheticRig(rig=rig, radii=radii)


def _wave(names: list[str], rest_local: np.ndarray, prefix: str, frames: int, fps: float,
          rest_quats: np.ndarray) -> Animation:
    count = len(names)
    t = np.arange(max(frames, 1)) / fps
    translations = np.repeat(rest_local[None, :, :3, 3], len(t), axis=0)
    rotations = np.repeat(rest_quats[None], len(t), axis=0)
    scales = np.ones((len(t), count, 3))
    swing = {
        "LeftArm": ((0.0, 0.0, 1.0), 0.8), "RightArm": ((0.0, 0.0, 1.0), -0.8),
        "LeftForeArm": ((0.0, 1.0, 0.0), 0.9), "RightForeArm": ((0.0, 1.0, 0.0), -0.9),
        "LeftUpLeg": ((1.0, 0.0, 0.0), 0.5), "RightUpLeg": ((1.0, 0.0, 0.0), -0.5),
        "LeftLeg": ((1.0, 0.0, 0.0), 0.6), "RightLeg": ((1.0, 0.0, 0.0), 0.6),
        "Spine1": ((0.0, 1.0, 0.0), 0.3), "Head": ((0.0, 1.0, 0.0), 0.4),
    }
    phase = 2 * np.pi * t / max(t[-1], 1e-9) if len(t) > 1 else t
    for bone, (axis, amplitude) in swing.items():
        j = names.index(prefix + bone)
        q = _axis_angle_quats(np.array(axis), amplitude * np.sin(phase))
        rotations[:, j] = _quat_multiply(rotations[:, j], q)
    # The hips bob so root motion is exercised too.
    hips = names.index(prefix + "Hips")
    translations[:, hips, 1] += 0.03 * np.sin(2 * phase) * np.linalg.norm(rest_local[hips, :3, 3])
    return Animation(name="Wave", fps=fps, start_frame=0.0, translations=translations,
                     rotations=rotations, scales=scales)
