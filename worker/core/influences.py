"""Skin-influence pruning: keep each vertex's K strongest joints (the seed keeps 4).

The importers keep every source influence (padded with index 0 / weight 0). The fitter, like
the seed tool and most engines, looks only at the K strongest ones per vertex.

Tie rule
--------
Influences are ranked by weight, strongest first; **among equal weights the lower joint
index wins**. Joints are ordered parents-first, so at a tie the joint nearer the root is kept.
The rule depends only on the set of (joint, weight) pairs of a vertex, never on the column
order the importer happened to produce, so the result is the same for FBX, glTF and USD
copies of one rig.

The seed's C++ (``animationModel`` line 256) inserts bones in the file's bone order into four
slots and replaces the current minimum only when the newcomer is *strictly* greater, so among
equal weights the bone that came first in file order is kept. With the bones visited in joint
index order (what :mod:`bench.seed_port` does) this is the same rule, with one exception in
the seed: when several kept slots hold the same minimum weight, the seed evicts the one in the
lowest *slot*, whichever bone sits there (slots get reshuffled by earlier replacements). The
two rules therefore pick the same set whenever the K-th and (K+1)-th strongest weights of a
vertex differ, and can differ only for exact ties at that boundary (a test shows a case).

Renormalization
---------------
After pruning the kept weights are divided by their sum, as ``UsdSkel.ResizeInfluences``
does, so ``min_weight`` thresholds and "dominant" tests see weights that sum to 1.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int32]
FloatArray = NDArray[np.float64]


def merge_duplicate_influences(indices: NDArray[np.integer], weights: NDArray[np.floating]
                               ) -> tuple[IntArray, FloatArray]:
    """Sum the weights of a joint that appears more than once in one vertex's row.

    Linear blend skinning treats ``(j, a), (j, b)`` like ``(j, a + b)``; keeping them apart
    would let one joint take two of the K slots and count a vertex twice. The merged weight
    goes to the first column holding the joint; the later ones become ``(0, 0.0)``. Rows
    without duplicates (nearly all, in real files) are returned unchanged.

    Parameters
    ----------
    indices : (n, k) int
    weights : (n, k) float

    Returns
    -------
    indices : (n, k) int32
    weights : (n, k) float64
        New arrays only when something was merged.
    """
    idx = np.asarray(indices, dtype=np.int32)
    wts = np.asarray(weights, dtype=np.float64)
    k = idx.shape[1] if idx.ndim == 2 else 0
    if k < 2 or len(idx) == 0:
        return idx, wts
    dup_rows = np.zeros(len(idx), dtype=bool)
    live: list[NDArray[np.bool_]] = []
    # k (k-1) / 2 column comparisons: cheap for the usual k <= 8, and no per-row sort. The
    # weights are looked at only when two columns share an index somewhere (padding does).
    for a in range(k - 1):
        for b in range(a + 1, k):
            same = idx[:, a] == idx[:, b]
            if same.any():
                if not live:
                    live = [wts[:, c] != 0 for c in range(k)]
                same &= live[a]
                same &= live[b]
                dup_rows |= same
    if not dup_rows.any():
        return idx, wts
    idx, wts = idx.copy(), wts.copy()
    rows = np.flatnonzero(dup_rows)
    sub_i, sub_w = idx[rows], wts[rows]
    for b in range(1, k):
        for a in range(b):
            same = (sub_i[:, a] == sub_i[:, b]) & (sub_w[:, a] != 0) & (sub_w[:, b] != 0)
            sub_w[same, a] += sub_w[same, b]
            sub_w[same, b] = 0.0
            sub_i[same, b] = 0
    idx[rows], wts[rows] = sub_i, sub_w
    return idx, wts


def strongest_order(indices: NDArray[np.integer], weights: NDArray[np.floating]
                    ) -> NDArray[np.intp]:
    """(n, k) column order per row: weight descending, ties by lower joint index.

    Zero weights sort last whatever their index (they are padding).
    """
    idx = np.asarray(indices)
    wts = np.asarray(weights, dtype=np.float64)
    # lexsort's last key is the primary one; padding gets the largest index so it sorts last.
    tie = np.where(wts > 0, idx.astype(np.int64), np.iinfo(np.int64).max)
    return np.lexsort((tie, -wts), axis=-1)


def keep_strongest(indices: NDArray[np.integer], weights: NDArray[np.floating], k: int,
                   renormalize: bool = True) -> tuple[IntArray, FloatArray]:
    """The K strongest influences per vertex, in no particular column order.

    The fitter's fast path: when the input has ``<= k`` columns nothing is pruned, so the
    columns are neither sorted nor padded (a 1M-vertex rig is not copied). Otherwise the same
    selection as :func:`prune_influences`. Padding keeps its weight 0 but not necessarily
    index 0: callers must test ``weight > 0``.

    Parameters
    ----------
    indices, weights : (n, k_in)
    k : int
    renormalize : bool
        Divide the kept weights by their sum. Only thresholds need it; comparisons within a
        row (the dominant joint) do not.

    Returns
    -------
    indices : (n, min(k_in, k)) int32
    weights : (n, min(k_in, k)) float64
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    idx, wts = merge_duplicate_influences(indices, weights)
    if idx.shape[1] > k:
        order = strongest_order(idx, wts)[:, :k]
        idx = np.take_along_axis(idx, order, axis=1)
        wts = np.take_along_axis(wts, order, axis=1)
    if renormalize:
        sums = wts.sum(axis=1, keepdims=True)
        wts = wts / np.where(sums > 0, sums, 1.0)
    return idx, wts


def prune_influences(indices: NDArray[np.integer], weights: NDArray[np.floating], k: int = 4
                     ) -> tuple[IntArray, FloatArray]:
    """Keep each vertex's ``k`` strongest influences and renormalize (``ResizeInfluences``).

    Duplicate joints in one row are merged first (:func:`merge_duplicate_influences`). Ties
    are broken by the lower joint index (see the module docstring for how this relates to
    the seed's first-come rule).

    Parameters
    ----------
    indices : (n, k_in) int
        Joint index per influence; entries with weight 0 are padding.
    weights : (n, k_in) float
    k : int
        Influences to keep per vertex.

    Returns
    -------
    indices : (n, k) int32
        Sorted strongest first; padded with index 0 when a vertex has fewer than ``k``.
    weights : (n, k) float64
        Rows sum to 1 (rows that were all zero stay zero).
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    idx, wts = merge_duplicate_influences(indices, weights)
    n, k_in = idx.shape if idx.ndim == 2 else (len(idx), 0)
    order = strongest_order(idx, wts)[:, :k] if k_in else np.zeros((n, 0), dtype=np.intp)
    out_i = np.zeros((n, k), dtype=np.int32)
    out_w = np.zeros((n, k), dtype=np.float64)
    kept = order.shape[1]
    out_i[:, :kept] = np.take_along_axis(idx, order, axis=1)
    out_w[:, :kept] = np.take_along_axis(wts, order, axis=1)
    sums = out_w.sum(axis=1, keepdims=True)
    out_w /= np.where(sums > 0, sums, 1.0)
    out_i[out_w == 0] = 0
    return out_i, out_w


def concatenate_influences(blocks: list[tuple[NDArray[np.integer], NDArray[np.floating]]]
                           ) -> tuple[IntArray, FloatArray]:
    """Stack per-mesh ``(indices (n_i, k_i), weights (n_i, k_i))``, padding to the largest k.

    Returns
    -------
    indices : (sum n_i, max k_i) int32
    weights : (sum n_i, max k_i) float64
    """
    if not blocks:
        return np.zeros((0, 1), dtype=np.int32), np.zeros((0, 1), dtype=np.float64)
    width = max(max(int(np.shape(i)[1]) for i, _ in blocks), 1)
    total = sum(len(i) for i, _ in blocks)
    out_i = np.zeros((total, width), dtype=np.int32)
    out_w = np.zeros((total, width), dtype=np.float64)
    row = 0
    for idx, wts in blocks:
        n, k = np.shape(idx)
        out_i[row:row + n, :k] = idx
        out_w[row:row + n, :k] = wts
        row += n
    return out_i, out_w
