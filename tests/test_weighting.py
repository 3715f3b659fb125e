"""Area-weighted radius medians (``FitOptions.weighting``, ``--weighting``, the job option).

Known answers: a bone whose vertices crowd one end (a shin's dense ankle loops over a sparse
calf) gets the radius of most of its *surface* with ``area`` and the crowded end's with
``vertex``; equal weights give exactly numpy's median; a neighbour's blend ring counts by its
skin-weight share; the seed's rules never weigh.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from worker.contracts.jobs import JobOptions
from worker.core.fitting import (
    FitOptions,
    PartSpec,
    fit_parts,
    fit_rig,
    surface_weights,
    weighted_quantile,
    weighted_statistic,
)
from worker.core.rig import Mesh, Skeleton, build_skeleton, triangles, vertex_areas
from worker.core.synthetic import make_humanoid
from worker.usd.skel import write_rig

CALF_R, ANKLE_R = 0.06, 0.035


def _tube(radii_and_heights: list[tuple[float, float]], sides: int = 16
          ) -> tuple[np.ndarray, np.ndarray]:
    """Rings (radius, height) around the Z axis joined by quads: (points, quads)."""
    angles = np.linspace(0, 2 * math.pi, sides, endpoint=False)
    pts = np.concatenate([np.stack([r * np.cos(angles), r * np.sin(angles),
                                    np.full(sides, z)], axis=1) for r, z in radii_and_heights])
    quads = []
    for ring in range(len(radii_and_heights) - 1):
        a = ring * sides + np.arange(sides)
        b = ring * sides + (np.arange(sides) + 1) % sides
        quads.append(np.stack([a, b, b + sides, a + sides], axis=1))
    return pts, np.concatenate(quads)


def _shin() -> tuple[Mesh, Skeleton]:
    """Knee at z = 0.45, ankle at z = 0.0: a calf of r 0.06 with 8 rings 0.04 apart, then an
    ankle of r 0.035 with 16 rings 0.005 apart (14x less area per vertex: 3.7x less weight),
    all on the shin bone."""
    calf = [(CALF_R, z) for z in 0.43 - 0.04 * np.arange(8)]
    ankle = [(ANKLE_R, z) for z in 0.08 - 0.005 * np.arange(16)]
    pts, quads = _tube(calf + ankle)
    skeleton, _, _ = build_skeleton(["Leg", "Foot"], [-1, 0], np.stack([
        np.eye(4), np.eye(4)]))
    rest = np.tile(np.eye(4), (2, 1, 1))
    rest[0, :3, 3] = [0, 0, 0.45]
    rest[1, :3, 3] = [0, 0, -0.45]
    skeleton, _, _ = build_skeleton(["Leg", "Foot"], [-1, 0], rest)
    n = len(pts)
    mesh = Mesh("shin", pts, np.full(len(quads), 4, np.int32), quads.reshape(-1).astype(np.int32),
                np.zeros((n, 1), np.int32), np.ones((n, 1)))
    return mesh, skeleton


def test_area_weighting_measures_the_surface_not_the_crowded_end() -> None:
    mesh, skeleton = _shin()
    parts = [PartSpec("Shin", 0, 1)]
    args = (mesh.points, mesh.joint_indices, mesh.joint_weights, skeleton, parts)
    by_area, _ = fit_parts(*args, FitOptions(), vertex_areas(mesh))
    by_vertex, _ = fit_parts(*args, FitOptions(weighting="vertex"), vertex_areas(mesh))
    unweighted, _ = fit_parts(*args, FitOptions())  # no areas given: per vertex
    assert by_area[0].radius == pytest.approx(CALF_R, rel=1e-12)  # 64 % of the weight
    assert by_vertex[0].radius == pytest.approx(ANKLE_R, rel=1e-12)  # 256 of 384 vertices
    assert unweighted[0].radius == by_vertex[0].radius
    # The seed's rules never weigh.
    seed, _ = fit_parts(mesh.points, mesh.joint_indices, mesh.joint_weights, skeleton,
                        [PartSpec("Shin", 0, 1, membership="seed")], FitOptions(),
                        vertex_areas(mesh))
    assert seed[0].radius == pytest.approx(ANKLE_R, rel=1e-12)


def test_vertex_areas_sum_to_the_surface() -> None:
    mesh, _ = _shin()
    areas = vertex_areas(mesh)
    corners = mesh.points[triangles(mesh)]
    total = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                          corners[:, 2] - corners[:, 0]), axis=1).sum()
    assert areas.sum() == pytest.approx(total, rel=1e-12) and (areas > 0).all()


@pytest.mark.parametrize("count", [1, 2, 7, 10])
def test_equal_weights_are_numpys_median(count: int) -> None:
    rng = np.random.default_rng(count)
    d = rng.random(count)
    spec = PartSpec("P", 0, 0)
    assert weighted_statistic(d, np.full(count, 0.3), spec) == float(np.median(d))
    assert weighted_statistic(d, np.zeros(count), spec) == float(np.median(d))


def test_weighted_median_and_percentile_are_lower_weighted_quantiles() -> None:
    d = np.array([3.0, 1.0, 2.0])
    w = np.array([2.0, 1.0, 1.0])  # sorted: 1 (1), 2 (1), 3 (2); half the weight at 2
    assert weighted_statistic(d, w, PartSpec("P", 0, 0)) == 2.0
    p = PartSpec("P", 0, 0, radius_mode="percentile", percentile=75.0)
    assert weighted_statistic(d, w, p) == 3.0
    mean = PartSpec("P", 0, 0, radius_mode="mean")
    assert weighted_statistic(d, w, mean) == pytest.approx(9.0 / 4.0)
    # cover and max stay counts of vertices (cover promises a share of vertices inside).
    cover = PartSpec("P", 0, 0, radius_mode="cover", cover_fraction=2 / 3)
    assert weighted_statistic(d, np.array([5.0, 1.0, 1.0]), cover) == 2.0
    assert weighted_statistic(d, w, PartSpec("P", 0, 0, radius_mode="max")) == 3.0
    # An outlier weighs what its surface weighs: the seed's example stays at 2.
    seed_example = np.array([1, 2, 2, 3, 2, 3, 2, 3, 1000], dtype=float)
    area = np.array([1, 1, 1, 1, 1, 1, 1, 1, 1.5])
    assert weighted_statistic(seed_example, area, PartSpec("P", 0, 0)) == 2.0


@pytest.mark.parametrize("seed", range(6))
def test_the_histogram_quantile_is_the_sorted_one(seed: int) -> None:
    """:func:`weighted_quantile` sorts one bin, not every sample: the same sample as a full
    sort, on spread, clustered, tied and extreme distributions."""
    rng = np.random.default_rng(seed)
    for trial in range(60):
        n = int(rng.integers(1, 4000))
        d = rng.random(n) ** float(rng.choice([1.0, 4.0, 0.1])) * float(rng.choice([1, 1e3]))
        if trial % 3 == 0:
            d = np.round(d, 2)  # ties
        if trial % 11 == 0:
            d[: n // 2] = d[0]  # half the samples on one value
        w = rng.random(n) ** 2 + 1e-3
        q = float(rng.choice([0.5, float(rng.random())]))
        order = np.argsort(d, kind="stable")
        reached = np.cumsum(w[order])
        expected = d[order][min(int(np.searchsorted(reached, q * w.sum())), n - 1)]
        assert weighted_quantile(d, w, q) == expected, (seed, trial)


def test_a_crowded_bin_is_bucketed_again() -> None:
    """Most samples at nearly one distance (a ring of vertices) fill one bin: it is bucketed
    again (not sorted whole), with the same answer as a full sort."""
    rng = np.random.default_rng(7)
    for spread in (0.0, 1e-9, 1e-4):
        d = np.concatenate([0.05 + spread * rng.random(30000), rng.random(3000)])
        w = rng.random(len(d)) + 0.1
        for q in (0.2, 0.5, 0.9):
            order = np.argsort(d, kind="stable")
            reached = np.cumsum(w[order])
            expected = d[order][min(int(np.searchsorted(reached, q * w.sum())), len(d) - 1)]
            assert weighted_quantile(d, w, q, low_bound=0.0) == expected, (spread, q)


def test_surface_weights_count_a_shared_ring_by_its_skin_weight() -> None:
    areas = np.array([1.0, 1.0, 2.0])
    idx = np.array([[0, 1], [0, 1], [2, 0]])
    wts = np.array([[1.0, 0.0], [0.5, 0.5], [0.75, 0.25]])
    areas = np.array([1.0, 1.0, 4.0])
    got = surface_weights(areas, idx, wts, np.array([0, 1, 2]), {0})
    assert got.tolist() == [1.0, 0.5, 0.5]  # sqrt(area) x the share on joint 0


def test_blended_synthetic_humanoid_keeps_its_true_radii() -> None:
    """Half of every segment blends into the next bone: the neck's influence reaches onto the
    chest's rings, whose area would outvote the thin neck without the skin-weight share."""
    synth = make_humanoid(blend=0.5, frames=0)
    skel = synth.rig.skeleton
    neck = PartSpec("Neck", skel.index("mixamorig:Neck"), skel.index("mixamorig:Head"))
    fits, _ = fit_rig(synth.rig, [neck])
    assert fits[0].radius == pytest.approx(synth.radii["mixamorig:Neck"], rel=1e-12)


def test_job_option_and_command_line(tmp_path: Path) -> None:
    assert JobOptions().weighting == "area" and JobOptions(weighting="vertex").weighting == "vertex"
    with pytest.raises(ValueError):
        JobOptions(weighting="volume")  # type: ignore[arg-type]
    rig_path = tmp_path / "synth.usda"
    write_rig(make_humanoid(frames=2).rig, rig_path)
    reports = {}
    for rule in ("area", "vertex"):
        done = subprocess.run([sys.executable, "-m", "worker", "fit", str(rig_path), "-o",
                               str(tmp_path / rule), "-q", "--weighting", rule],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        reports[rule] = json.loads((tmp_path / rule / "synth" / "report.json").read_text())
        assert reports[rule]["options"]["weighting"] == rule
    # Each run's radii are those of an in-process fit with that weighting.
    from worker.pipeline.fit import FitRequest, fit_asset

    for rule, report in reports.items():
        direct = fit_asset(FitRequest(input_path=rig_path, output_dir=tmp_path / f"x{rule}",
                                      options=FitOptions(weighting=rule),  # type: ignore[arg-type]
                                      previews=False))
        assert {c["part"]: c["radius"] for c in report["colliders"]} == {
            c.part: c.radius for c in direct.report.colliders}
    assert reports["area"]["colliders"] != reports["vertex"]["colliders"]
    bad = subprocess.run([sys.executable, "-m", "worker", "fit", str(rig_path), "-o",
                          str(tmp_path / "bad"), "--weighting", "volume"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("JOB_BAD_REQUEST:"), bad.stderr
    assert "Traceback" not in bad.stderr and not (tmp_path / "bad").exists()
