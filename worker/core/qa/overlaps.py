"""Which colliders are adjacent, and how deep non-adjacent capsules overlap."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.fitting import CapsuleFit
from worker.core.geometry import segment_segment_distance
from worker.core.rig import Rig


def collider_transforms(rig: Rig, fits: Sequence[CapsuleFit], world: NDArray[np.floating]
                        ) -> NDArray[np.float64]:
    """(f, p, 4, 4) capsule-to-rig transforms for joint poses ``world`` (f, j, 4, 4).

    The formula of :func:`worker.usd.colliders.collider_world_transforms` (kept there for the
    USD writer, which imports pxr; this one is for the pure core).
    """
    heads = np.array([f.head for f in fits], dtype=np.int64)
    placements = np.stack([f.bind_transform for f in fits])
    inv_bind = tf.invert_affine(rig.skeleton.bind_world[heads])
    return np.asarray(np.asarray(world)[:, heads] @ (inv_bind @ placements)[None],
                      dtype=np.float64)


def part_chain(parents: NDArray[np.integer], head: int, tail: int) -> list[int]:
    """Head, the joints strictly between head and tail on their ancestor chain, and tail."""
    if head == tail:
        return [head]
    for low, high in ((tail, head), (head, tail)):
        path = [low]
        j = int(parents[low])
        while j >= 0 and j != high:
            path.append(j)
            j = int(parents[j])
        if j == high:
            return [high, *reversed(path)]
    return [head, tail]


def adjacency(fits: Sequence[CapsuleFit], parents: NDArray[np.integer]) -> NDArray[np.bool_]:
    """(p, p) True where two parts are adjacent (see the module docstring); diagonal True."""
    par = np.asarray(parents)
    near: list[set[int]] = []
    chains: list[set[int]] = []
    for f in fits:
        # Bones merged into a part (auto-bones) belong to its chain too.
        chain = set(part_chain(par, f.head, f.tail)) | set(getattr(f.spec, "extra_joints", ()))
        chains.append(chain)
        near.append(chain | {int(par[j]) for j in chain if par[j] >= 0})
    count = len(fits)
    adj = np.eye(count, dtype=bool)
    for i in range(count):
        for k in range(i + 1, count):
            # b is the parent of a (or equal) <=> b in near[a]; a child of b <=> a's parent is b.
            touching = bool(chains[k] & near[i]) or bool(chains[i] & near[k])
            adj[i, k] = adj[k, i] = touching
    return adj


def non_adjacent_pairs(fits: Sequence[CapsuleFit], parents: NDArray[np.integer]
                       ) -> NDArray[np.int64]:
    """(q, 2) index pairs ``i < k`` of non-adjacent parts."""
    adj = adjacency(fits, parents)
    i, k = np.nonzero(~np.triu(adj))
    keep = i < k
    return np.stack([i[keep], k[keep]], axis=1).astype(np.int64)


def overlap_depths(start: NDArray[np.floating], end: NDArray[np.floating],
                   radii: NDArray[np.floating], pairs: NDArray[np.integer]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Overlap depth of capsule pairs (negative: a gap), absolute and relative.

    Parameters
    ----------
    start, end : (..., p, 3) float
        Cap centres.
    radii : (p,) float
    pairs : (q, 2) int

    Returns
    -------
    depth : (..., q) float64
        ``r_i + r_k - distance``; rig units.
    relative : (..., q) float64
        ``depth / min(r_i, r_k)``.
    """
    i, k = pairs[:, 0], pairs[:, 1]
    a, b = np.asarray(start), np.asarray(end)
    dist = segment_segment_distance(a[..., i, :], b[..., i, :], a[..., k, :], b[..., k, :])
    r = np.asarray(radii, dtype=np.float64)
    depth = r[i] + r[k] - dist
    return depth, depth / np.minimum(r[i], r[k])
