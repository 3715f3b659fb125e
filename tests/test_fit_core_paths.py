"""The fitting core's and the shaping step's fast paths give numpy's own results, bit for bit:
row maxima and the dominant joint by column passes, row norms and column means without
numpy's slow small-axis reductions, unions by merging sorted runs, the rig's height by
column, and the pipeline's fit stage (influences read once for fit and shaping) the same as
fitting and shaping each on their own."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from worker.core import fitting, shaping
from worker.core.fitting import fit_rig
from worker.core.rig import validate_rig
from worker.core.shaping import shape_rig_fits
from worker.core.synthetic import make_humanoid
from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts


def _weights(rng: np.random.Generator, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, k) influences with exact ties, near ties (1e-5 relative), zeros and padding."""
    idx = rng.integers(0, 40, (n, k)).astype(np.int32)
    wts = rng.choice([0.0, 0.25, 0.5, 0.125, 1 / 3], (n, k))
    wts[: n // 3] = rng.random((n // 3, k))
    near = slice(n // 3, n // 2)
    wts[near, -1] = wts[near, 0] * (1 - 1e-5)
    wts[rng.random(n) < 0.05] = 0.0
    return idx, wts


@pytest.mark.parametrize("k", [1, 2, 3, 4, 6])
def test_dominant_joint_and_tie_mask_equal_numpy_reductions(k: int) -> None:
    idx, wts = _weights(np.random.default_rng(k), 5000, k)
    best = wts.max(axis=1)
    big = np.iinfo(np.int32).max
    joint = np.where(wts == best[:, None], idx, big).min(axis=1)
    joint = np.where(best > 0, joint, -1).astype(np.int32)
    got_joint, got_best = fitting.dominant_joints(idx, wts)
    assert np.array_equal(got_joint, joint) and got_joint.dtype == np.int32
    assert np.array_equal(got_best, best)
    # segment membership's tie rule, as the weights it kept (the weight where counted, else 0)
    tied = wts >= (wts.max(axis=1, initial=0.0) * (1 - fitting.SEGMENT_TIE_TOLERANCE))[:, None]
    reference = np.where(tied, wts, 0.0) > 0
    assert np.array_equal(fitting._strongest_within_tolerance(wts), reference)
    if k > 1:  # the near ties (1e-5 apart) are two strongest items of one vertex
        assert (reference[5000 // 3:5000 // 2].sum(axis=1) >= 2).any()


def test_no_influence_columns() -> None:
    empty = np.zeros((3, 0))
    assert np.array_equal(fitting._row_max(empty, initial=0.0), empty.max(axis=1, initial=0.0))
    assert not fitting._strongest_within_tolerance(empty).any()
    joint, _ = fitting.dominant_joints(np.zeros((3, 0), dtype=np.int32), empty)
    assert joint.tolist() == [-1, -1, -1]


def test_row_norms_and_column_means_equal_numpy() -> None:
    rng = np.random.default_rng(7)
    for m in (1, 2, 7, 1000, 50_001):
        v = rng.standard_normal((m, 3)) * 10.0 ** rng.integers(-6, 6, (m, 3))
        assert np.array_equal(shaping._row_norms(v.copy()), np.linalg.norm(v, axis=1))
        assert np.array_equal(shaping._column_means(v), v.mean(axis=0))
        mean, values, axes = shaping.principal_axes(v)
        centred = v - v.mean(axis=0)
        ref_values, ref_axes = np.linalg.eigh(centred.T @ centred / m)
        assert np.array_equal(mean, v.mean(axis=0))
        assert np.array_equal(values, np.maximum(ref_values, 0.0))
        assert np.array_equal(axes, ref_axes)


def test_sorted_distinct_equals_unique() -> None:
    rng = np.random.default_rng(3)
    for sizes in ((0,), (5,), (100, 40), (1000, 0, 300, 300)):
        chunks = [np.sort(rng.choice(2000, s, replace=False)) for s in sizes]
        chunks.append(chunks[-1][: len(chunks[-1]) // 2])  # repeats across chunks
        assert np.array_equal(shaping._sorted_distinct(chunks), np.unique(np.concatenate(chunks)))
    shuffled = rng.integers(0, 50, 300)  # not ascending: still np.unique
    assert np.array_equal(shaping._sorted_distinct([shuffled]), np.unique(shuffled))


@pytest.mark.parametrize("up", ["X", "Y", "Z"])
def test_rig_height_per_column(up: str) -> None:
    rig = replace(make_humanoid(frames=0).rig, up_axis=up)
    pts = rig.bind_points()
    extent = float(np.ptp(pts[:, "XYZ".index(up)]))
    diagonal = float(np.linalg.norm(np.ptp(pts, axis=0)))
    assert rig.height() == (extent if extent > 1e-3 * diagonal else diagonal)


def test_fit_stage_equals_fit_then_shape() -> None:
    """One read of the influences for fit, shaping and mirrored radii changes nothing (blend
    zones, an end part's orphan toes, the auto profile's parts)."""
    rig = validate_rig(make_humanoid(blend=0.3, frames=0).rig)
    request = FitRequest(input_path=Path("synthetic.glb"), output_dir=Path("unused"))
    parts, _, _ = resolve_parts(rig, request)
    keep = replace(request.options, keep_members=True)
    fits, issues = fit_parts_of(rig, parts, keep)
    alone, fit_issues = fit_rig(rig, parts, keep)
    shaped, shape_issues = shape_rig_fits(rig, alone, keep)
    # The stage ends by giving mirrored pairs one radius.
    from worker.core.fitting import rig_influences
    from worker.core.mirrored import pool_mirrored

    shaped, mirror_issues = pool_mirrored(rig_influences(rig, fitting=True)[0], shaped, keep)
    shape_issues = [*shape_issues, *mirror_issues]
    assert [f.part for f in fits] == [f.part for f in shaped]
    assert any(i.code == "FIT_END_PART" for i in shape_issues)
    for a, b in zip(fits, shaped, strict=True):
        assert a.radius == b.radius and a.spine_length == b.spine_length
        assert np.array_equal(a.bind_transform, b.bind_transform)
        assert a.member_vertices is not None and b.member_vertices is not None
        assert np.array_equal(a.member_vertices, b.member_vertices)
    expected = [*fit_issues, *(i for f in shaped for i in f.issues), *shape_issues]
    assert [i.code for i in issues] == [i.code for i in expected]
