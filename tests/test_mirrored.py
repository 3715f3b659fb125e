"""One radius for mirrored parts (worker/core/mirrored.py) on tubes with known radii."""

from __future__ import annotations

import numpy as np
import pytest

from worker.core.fitting import FitOptions, Membership, PartSpec, fit_parts
from worker.core.mirrored import MirrorOptions, pool_mirrored
from worker.core.rig import build_skeleton


def _tube(start: np.ndarray, end: np.ndarray, radius: float, rings: int, sides: int = 24
          ) -> np.ndarray:
    t = np.linspace(0.0, 1.0, rings)[:, None, None]
    angle = 2 * np.pi * np.arange(sides) / sides
    circle = radius * np.stack([np.zeros(sides), np.cos(angle), np.sin(angle)], axis=1)
    return (start + t * (end - start) + circle[None]).reshape(-1, 3)


def _legs(left_radius: float, right_radius: float, right_rings: int = 20,
          membership: Membership = "segment"):
    """Two horizontal 'legs' along x from a root, mirrored in x: LeftLeg (+x), RightLeg (-x)."""
    names = ["Root", "LeftLeg", "LeftFoot", "RightLeg", "RightFoot"]
    parents = [-1, 0, 1, 0, 3]
    positions = np.array([[0, 0, 0], [0.1, 0, 0], [0.6, 0, 0], [-0.1, 0, 0], [-0.6, 0, 0]], float)
    rest = np.repeat(np.eye(4)[None], 5, axis=0)
    for j, p in enumerate(parents):
        rest[j, :3, 3] = positions[j] - (positions[p] if p >= 0 else 0)
    skeleton, _, _ = build_skeleton(names, parents, rest)
    index = {n: i for i, n in enumerate(skeleton.names)}
    left = _tube(positions[1], positions[2], left_radius, 20)
    right = _tube(positions[3], positions[4], right_radius, right_rings)
    points = np.concatenate([left, right])
    joints = np.concatenate([np.full(len(left), index["LeftLeg"]),
                             np.full(len(right), index["RightLeg"])])[:, None]
    weights = np.ones((len(points), 1))
    parts = [PartSpec("LeftLeg", index["LeftLeg"], index["LeftFoot"], membership=membership),
             PartSpec("RightLeg", index["RightLeg"], index["RightFoot"], membership=membership)]
    fits, issues = fit_parts(points, joints, weights, skeleton, parts,
                             FitOptions(keep_members=True))
    assert not issues
    return points, fits


def test_pair_within_noise_gets_one_radius() -> None:
    points, fits = _legs(0.100, 0.104, right_rings=26)
    assert fits[0].radius == pytest.approx(0.100) and fits[1].radius == pytest.approx(0.104)
    pooled, issues = pool_mirrored(points, fits)
    n_left, n_right = fits[0].vertex_count, fits[1].vertex_count
    expected = (n_left * 0.100 + n_right * 0.104) / (n_left + n_right)
    assert pooled[0].radius == pytest.approx(expected) == pooled[1].radius
    assert [i.code for i in issues] == ["FIT_MIRROR_POOLED"]
    assert issues[0].args["count"] == 1
    # The metrics follow the new radius: the thinner leg's vertices are now all inside, the
    # thicker one's all just outside.
    assert pooled[0].inside_fraction == 1.0 and pooled[1].inside_fraction == 0.0
    assert pooled[1].outside_max == pytest.approx(0.104 - expected)
    # The inputs are not modified.
    assert fits[0].radius == pytest.approx(0.100)


def test_real_asymmetry_and_seed_parts_are_left_alone() -> None:
    points, fits = _legs(0.100, 0.130)  # 23 % apart: the character's own
    pooled, issues = pool_mirrored(points, fits)
    assert [f.radius for f in pooled] == [f.radius for f in fits] and not issues
    points, fits = _legs(0.100, 0.104, membership="seed")
    pooled, issues = pool_mirrored(points, fits)
    assert [f.radius for f in pooled] == [f.radius for f in fits] and not issues
    points, fits = _legs(0.100, 0.104)
    pooled, issues = pool_mirrored(points, fits, options=MirrorOptions(enabled=False))
    assert [f.radius for f in pooled] == [f.radius for f in fits] and not issues
