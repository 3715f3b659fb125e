"""One radius for a mirrored pair of parts (pure numpy).

A left and a right part of a mirror-symmetric character measure the same anatomy; their two
fitted radii are two estimates of one quantity, apart by the noise of the skin weights
(Michelle's knees: 256 and 260 member vertices, radii 5.8 % apart on a mesh symmetric to
0.23 % of the height). An artist expects mirrored capsules to match, so after the fit (and
the shaping) each mirrored pair whose radii agree within :attr:`MirrorOptions.max_difference`
gets their member-count weighted mean, ``(n_l r_l + n_r r_r) / (n_l + n_r)``, on both sides.
A larger difference is taken as the character's own (armour on one arm, a prop in one hand)
and left alone, and so are the parts an artist placed (``fixed_radius``, ``offset``) and the
parts fitted with the seed's rule (whose numbers must stay the seed's). ``radius_scale``
applies on top of the pooled radius, per side. Only the radius changes: the capsules' axes
and lengths stay each side's own, and the coverage metrics are measured again.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from worker.core.fitting import CapsuleFit, FitOptions, _outside_metrics, member_distances
from worker.core.qa.sides import is_left, mirror_name
from worker.issues import Issue, issue


@dataclass(frozen=True)
class MirrorOptions:
    enabled: bool = True
    max_difference: float = 0.10
    """Largest relative difference of the two fitted radii, ``|r_l - r_r| / max(r_l, r_r)``,
    that is still taken for noise (QA_ASYMMETRIC warns at 15 %)."""


def _pooled_away(fit: CapsuleFit) -> bool:
    spec = fit.spec
    return (spec.membership in ("seed", "any") or spec.fixed_radius is not None
            or any(spec.offset))


def _segment(fit: CapsuleFit) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    centre = fit.bind_transform[:3, 3]
    half = 0.5 * fit.spine_length * fit.bind_transform[:3, 2]
    return centre - half, centre + half


def pool_mirrored(points: NDArray[np.floating], fits: Sequence[CapsuleFit],
                  fitting: FitOptions | None = None, options: MirrorOptions | None = None
                  ) -> tuple[list[CapsuleFit], list[Issue]]:
    """Give each mirrored pair of fits one radius (see the module docstring).

    Parameters
    ----------
    points : (n, 3) float
        Bind-pose points, rig space, as given to the fitter.
    fits : sequence of CapsuleFit
        Fitted with ``FitOptions.keep_members`` (a fit without members is left alone).
    fitting : FitOptions, optional
        The fit's options (the inside tolerance of the metrics).
    options : MirrorOptions, optional

    Returns
    -------
    fits : list of CapsuleFit
        In the input order; a pooled pair's fits are new objects.
    issues : list of Issue
        One ``FIT_MIRROR_POOLED`` (info) when any pair was pooled: how many, and the pair
        whose radii differed most (pointer ``part <left>``).
    """
    opts = options or MirrorOptions()
    fit_opts = fitting or FitOptions()
    out = list(fits)
    issues: list[Issue] = []
    pooled_pairs: list[tuple[float, str, str]] = []
    if not opts.enabled:
        return out, issues
    pts = np.asarray(points, dtype=np.float64)
    index = {f.part: i for i, f in enumerate(out)}
    for i, left in enumerate(fits):
        other = mirror_name(left.part)
        if other is None or other == left.part or not is_left(left.part):
            continue
        k = index.get(other)
        if k is None:
            continue
        right = fits[k]
        if _pooled_away(left) or _pooled_away(right):
            continue
        if left.member_vertices is None or right.member_vertices is None:
            continue
        if left.surface is not None or right.surface is not None:
            continue  # a sheet's strips: measured over their faces, not their members
        if (left.spec.radius_mode, left.spec.percentile, left.spec.cover_fraction) != (
                right.spec.radius_mode, right.spec.percentile, right.spec.cover_fraction):
            continue
        r_left = left.radius / left.spec.radius_scale if left.spec.radius_scale else 0.0
        r_right = right.radius / right.spec.radius_scale if right.spec.radius_scale else 0.0
        larger = max(r_left, r_right)
        if larger <= 0 or abs(r_left - r_right) > opts.max_difference * larger:
            continue
        n_left, n_right = max(left.vertex_count, 1), max(right.vertex_count, 1)
        # Written as a step from the left radius, so that equal radii stay bit for bit.
        pooled = r_left + (r_right - r_left) * (n_right / (n_left + n_right))
        for j, fit in ((i, left), (k, right)):
            radius = pooled * float(fit.spec.radius_scale)
            dist = member_distances(pts, [np.asarray(fit.member_vertices)], *_segment(fit))
            dist.sort()
            metrics = _outside_metrics(dist, radius, fit_opts.inside_tolerance)
            out[j] = replace(fit, radius=radius, inside_fraction=metrics.inside_fraction,
                             outside_p50=metrics.p50, outside_p90=metrics.p90,
                             outside_max=metrics.max, issues=list(fit.issues))
        pooled_pairs.append((abs(r_left - r_right) / larger, left.part, right.part))
    if pooled_pairs:
        difference, part, mirror = max(pooled_pairs)
        issues.append(issue("FIT_MIRROR_POOLED", f"part {part}", count=len(pooled_pairs),
                            part=part, mirror=mirror, difference=f"{100 * difference:.1f}%"))
    return out, issues
