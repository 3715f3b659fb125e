"""Coverage figures of a capsule: inside share and outside-distance percentiles of the
vertices (or surface points) it should cover."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from worker.core.fitting import CapsuleFit
from worker.core.geometry import capsule_endpoints, point_segment_distances
from worker.core.qa.results import Outside


def outside_rows(dist: NDArray[np.floating], radius: float, tolerance: float,
                  slack: float | NDArray[np.floating] = 0.0) -> tuple[NDArray[np.float64], ...]:
    """Per row of (f, m) distances: inside fraction, outside p50, p90, max (rig units).

    A distance counts as inside up to ``radius * (1 + tolerance) + slack`` (``slack``: the
    rounding of the skinning, so vertices exactly on the surface stay inside; one value or
    one per row)."""
    m = dist.shape[1]
    # Only five order statistics are read: a partial sort (linear) instead of a full one.
    ranks = sorted({math.floor((m - 1) * 0.5), min(math.floor((m - 1) * 0.5) + 1, m - 1),
                    math.floor((m - 1) * 0.9), min(math.floor((m - 1) * 0.9) + 1, m - 1), m - 1})
    d = np.partition(dist, ranks, axis=1)
    limit = radius * (1.0 + tolerance) + np.asarray(slack, dtype=np.float64).reshape(-1, 1)
    inside = (d <= limit).sum(axis=1) / m  # (float32 distances compare exactly as float64)
    # Only the order statistics in float64 (the values the whole converted array held).
    column = {r: n for n, r in enumerate(ranks)}
    out = np.maximum(d[:, ranks].astype(np.float64) - radius, 0.0)

    def pct(q: float) -> NDArray[np.float64]:
        h = (m - 1) * q
        lo = math.floor(h)
        hi = min(lo + 1, m - 1)
        a, b = out[:, column[lo]], out[:, column[hi]]
        return np.asarray(a + (h - lo) * (b - a), dtype=np.float64)

    return inside, pct(0.5), pct(0.9), out[:, column[m - 1]]


def outside_rows_with(per_frame: NDArray[np.floating] | None, still: NDArray[np.floating],
                       frames: int, radius: float, tolerance: float,
                       slack: float | NDArray[np.floating]) -> tuple[NDArray[np.float64], ...]:
    """:func:`outside_rows` of ``frames`` rows of distances: ``per_frame`` (frames, m)
    (``None``: none) and ``still``, (frames, s) or (s,) when the same on every row. Without
    ``per_frame``, with a one-dimensional ``still`` and one slack, one row is measured for
    all."""
    fixed = np.asarray(still, dtype=np.float64)
    dist: NDArray[np.floating]
    if per_frame is None:
        if fixed.ndim == 1 and (np.ndim(slack) == 0 or np.ptp(np.asarray(slack)) == 0):
            one = float(np.max(slack))
            return tuple(np.repeat(row, frames) for row in outside_rows(
                fixed[None], radius, tolerance, one))
        dist = np.zeros((frames, 0))
    else:
        dist = per_frame
    if fixed.shape[-1]:
        dist = np.concatenate([np.broadcast_to(fixed.astype(dist.dtype), (frames, fixed.shape[-1])),
                               dist], axis=1)
    return outside_rows(dist, radius, tolerance, slack)


def worst_key(o: Outside) -> tuple[int, int, float]:
    """Rank of a frame's figures, worst largest: p90, then max outside distance, then the
    smallest inside share, distances equal within 1e-9 radii counting as ties (rounding,
    ~1e-16 of the coordinates, must not choose among frames that tie, such as a rigid
    part's)."""
    quantum = 1e-9 * o.radius if o.radius > 0 else 1e-300
    return round(o.p90 / quantum), round(o.max / quantum), -o.inside_fraction


def surface_outside(fit: CapsuleFit, points: NDArray[np.floating],
                    tolerance: float = 1e-9) -> Outside:
    """Bind-pose coverage of a capsule measured over the points of :attr:`CapsuleFit.surface`
    (which must be set) on the mesh's faces, not over its member vertices.

    Parameters
    ----------
    fit : CapsuleFit
    points : (n, 3) float
        The rig's bind points, concatenated (what the corners index).
    tolerance : float
        As :attr:`FitOptions.inside_tolerance`.
    """
    assert fit.surface is not None
    start, end = capsule_endpoints(fit.bind_transform[None], np.array([fit.spine_length]))
    where = fit.surface.points(points)
    dist = point_segment_distances(where[None], start, end, exact=False)
    inside, p50, p90, mx = (float(v[0]) for v in outside_rows(
        np.asarray(dist, dtype=np.float64), fit.radius, tolerance))
    return Outside(inside, p50, p90, mx, fit.radius)
