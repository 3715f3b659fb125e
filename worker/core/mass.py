"""The mesh's mass shared out over the ragdoll's bodies (``--physics ragdoll``).

Capsules overlap at every joint and stick out of the flesh, so the sum of their volumes is
not the body's volume (1.7x a humanoid's, 5x a dragon's). Here the *mesh* decides the total
and the capsules decide who carries it:

1. The meshes' solid at bind pose is put on a voxel grid (:func:`worker.core.qa.volume.voxelize`,
   at the QA volume figures' resolution: :data:`~worker.core.qa.volume.VOXELS_ALONG_HEIGHT` cells
   along the longest side of the box around the meshes, the grid centred on that box so a
   mirror-symmetric mesh voxelizes symmetrically). Surface voxels count half, as in
   :attr:`~worker.core.qa.volume.VoxelGrid.volume`.
2. Every solid voxel goes to the capsules whose solid contains its centre, shared equally
   when several do; a voxel in no capsule goes to the capsule whose surface is nearest.
3. The total is the mesh volume x density: the exact volume (divergence theorem,
   :func:`worker.core.qa.volume.closed_volume`) when the rig has a single closed mesh (the voxel
   shares are scaled to it: rule ``mesh-exact``), else the voxel solid's volume (open or
   several possibly overlapping meshes: rule ``mesh-voxel``, the figure QA reports).
4. Fallback (rule ``capsules``): no triangles, or a mesh that encloses no volume (a flat
   sheet, a line mesh: fewer than :data:`MIN_INTERIOR_SHARE` of its solid voxels are interior)
   -- each body weighs its own capsule volume x density, as before this rule existed.

A body that ends up lighter than :data:`MIN_CAPSULE_SHARE` of its own capsule's mass (a
capsule far from any flesh) is raised to that, so no body is massless; the total then exceeds
the mesh's by that little.

Pure numpy; no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.core.geometry import capsule_volume, point_segment_distances
from worker.core.qa.volume import closed_volume, grid_pitch, voxelize
from worker.core.rig import Rig, triangles

MassRule = Literal["mesh-exact", "mesh-voxel", "capsules"]

MIN_INTERIOR_SHARE = 0.1
"""A mesh whose interior (non-surface) voxels are fewer than this share of its solid voxels
encloses no volume worth weighing (a sheet): the capsules' volumes are used instead."""
MIN_CAPSULE_SHARE = 0.05
"""No body weighs less than this fraction of its own capsule volume x density."""
_CHUNK = 1 << 16


@dataclass
class MassShares:
    """Each body's share of the mesh's mass (:func:`distribute_mass`).

    Attributes
    ----------
    masses : (parts,) float64
        Mass of each body, in the unit of ``density`` x rig unit^3 (kg).
    volumes : (parts,) float64
        Mesh volume each body carries, rig units^3 (after the scaling to the exact volume).
    rule : str
        ``mesh-exact``, ``mesh-voxel`` or ``capsules`` (see the module docstring).
    mesh_mass : float
        Mesh volume x density (0 for ``capsules`` when no mesh volume is known).
    pitch : float
        Voxel edge, rig units (0 for ``capsules`` without a grid).
    reason : str
        Why the fallback was taken (empty otherwise).
    raised : list of int
        Bodies raised to :data:`MIN_CAPSULE_SHARE` of their capsule's mass.
    """

    masses: NDArray[np.float64]
    volumes: NDArray[np.float64]
    rule: MassRule
    mesh_mass: float
    pitch: float = 0.0
    reason: str = ""
    raised: list[int] | None = None



def centred_box(points: NDArray[np.floating], pitch: float
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A box around ``points`` (n, 3), centred on theirs, a whole number of ``pitch`` from the
    centre to each side: the voxel grid built on it has a cell boundary on each of the
    box's mid-planes, so a mesh mirrored about one of them voxelizes mirrored (without it a
    thigh came out 9 % heavier than its mirror image)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2
    half = (np.ceil((hi - lo) / 2 / pitch) + 1) * pitch
    return centre - half, centre + half


def distribute_mass(corners: NDArray[np.floating], starts: NDArray[np.floating],
                    ends: NDArray[np.floating], radii: NDArray[np.floating], density: float,
                    exact_volume: float | None = None, pitch: float | None = None) -> MassShares:
    """Share the mass of a triangle soup's solid over capsules (see the module docstring).

    Parameters
    ----------
    corners : (t, 3, 3) float
        Triangle corners of every mesh at bind pose, rig space.
    starts, ends : (parts, 3) float
        Cap centres of each capsule, rig space.
    radii : (parts,) float
    density : float
        Mass per rig unit^3.
    exact_volume : float, optional
        The mesh's exact volume (a single closed mesh), rig units^3: the total is scaled to it.
    pitch : float, optional
        Voxel edge; default :func:`~worker.core.qa.volume.grid_pitch` of the corners (the QA
        grid's rule; the capsules play no part: the mesh's mass does not depend on the fit).

    Returns
    -------
    MassShares
    """
    a = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    count = len(r)
    own = capsule_volume(r, np.linalg.norm(b - a, axis=1))
    tri = np.asarray(corners, dtype=np.float64).reshape(-1, 3, 3)

    def fallback(reason: str, mesh_mass: float = 0.0, step: float = 0.0) -> MassShares:
        return MassShares(own * density, own.copy(), "capsules", mesh_mass, step, reason, [])

    if count == 0:
        return MassShares(np.zeros(0), np.zeros(0), "capsules", 0.0, 0.0, "no bodies", [])
    if len(tri) == 0:
        return fallback("no mesh triangles")
    step = pitch if pitch is not None else grid_pitch(tri.reshape(-1, 3))
    grid = voxelize(tri, step, centred_box(tri.reshape(-1, 3), step))
    solid = np.argwhere(grid.solid)
    surface = grid.surface[tuple(solid.T)]
    interior = int(np.count_nonzero(~surface))
    voxel_volume = grid.volume
    if len(solid) == 0 or voxel_volume <= 0 or interior < MIN_INTERIOR_SHARE * len(solid):
        return fallback(f"the mesh encloses no volume ({interior} of {len(solid)} solid voxels "
                        "are interior)", voxel_volume * density, step)
    weight = np.where(surface, 0.5, 1.0)
    centres = grid.origin + (solid + 0.5) * step
    volumes = np.zeros(count)
    for lo in range(0, len(centres), _CHUNK):
        block = centres[lo:lo + _CHUNK]
        gap = np.stack([point_segment_distances(block, a[i], b[i]) for i in range(count)],
                       axis=1) - r[None, :]
        inside = gap <= 0.0
        holders = inside.sum(axis=1)
        share = np.where(inside, 1.0 / np.maximum(holders, 1)[:, None], 0.0)
        nobody = holders == 0
        share[np.flatnonzero(nobody), np.argmin(gap[nobody], axis=1)] = 1.0
        volumes += (weight[lo:lo + _CHUNK, None] * share).sum(axis=0)
    volumes *= step ** 3
    rule: MassRule = "mesh-voxel"
    if exact_volume is not None and exact_volume > 0:
        volumes *= exact_volume / volumes.sum()
        rule = "mesh-exact"
    mesh_mass = float(volumes.sum()) * density
    floor = MIN_CAPSULE_SHARE * own
    raised = [int(i) for i in np.flatnonzero(volumes < floor)]
    volumes = np.maximum(volumes, floor)
    return MassShares(volumes * density, volumes, rule, mesh_mass, step, "", raised)


def rig_corners(rig: Rig) -> tuple[NDArray[np.float64], float | None]:
    """Every mesh's triangle corners at bind pose (t, 3, 3), rig space, and the exact volume
    when the rig has a single closed mesh (else ``None``)."""
    bind = [(m.bind_points(), triangles(m)) for m in rig.meshes]
    parts = [pts[tris] for pts, tris in bind if len(tris)]
    corners = np.concatenate(parts) if parts else np.zeros((0, 3, 3))
    exact = closed_volume(*bind[0]) if len(bind) == 1 else None
    return corners, exact


def rig_mass_shares(rig: Rig, starts: NDArray[np.floating], ends: NDArray[np.floating],
                    radii: Sequence[float] | NDArray[np.floating], density: float) -> MassShares:
    """:func:`distribute_mass` of the rig's meshes (``density`` per rig unit^3)."""
    corners, exact = rig_corners(rig)
    return distribute_mass(corners, starts, ends, np.asarray(radii, dtype=np.float64), density,
                           exact_volume=exact)
