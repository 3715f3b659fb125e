"""The fit-quality benchmark's measurements (bench/bench_fit_quality.py) on the synthetic
humanoid, with capsules placed by hand so every answer is known: the mirror plane, the mesh's
own asymmetry, each capsule's share outside the mesh, end parts' reach past their vertices,
capsules below the floor, the whole-character figures."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_fit_quality as fq  # noqa: E402

from worker.core.fitting import CapsuleFit, PartSpec  # noqa: E402
from worker.core.qa.evaluate import evaluate  # noqa: E402
from worker.core.rig import Mesh, Rig  # noqa: E402
from worker.core.synthetic import make_humanoid  # noqa: E402

PREFIX = "mixamorig:"


@pytest.fixture(scope="module")
def humanoid():
    return make_humanoid(frames=0)


def _joint(rig: Rig, name: str) -> int:
    return rig.skeleton.names.index(PREFIX + name)


def _members(rig: Rig, *bones: str) -> np.ndarray:
    """Vertices bound (weight 1) to the given bones of the synthetic humanoid."""
    mesh = rig.meshes[0]
    wanted = [_joint(rig, b) for b in bones]
    strongest = mesh.joint_indices[np.arange(mesh.vertex_count), np.argmax(mesh.joint_weights, axis=1)]
    return np.flatnonzero(np.isin(strongest, wanted)).astype(np.int64)


def capsule(part: str, head: int, tail: int, start: Sequence[float] | np.ndarray,
            end: Sequence[float] | np.ndarray, radius: float, members: np.ndarray | None = None,
            tail_point: tuple[float, float, float] | None = None) -> CapsuleFit:
    """A capsule from ``start`` to ``end`` (rig space), placed as the fitter places one:
    local Z along the axis, origin at the centre."""
    a, b = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    axis = b - a
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, (a + b) / 2
    spec = PartSpec(part, head, tail, tail_point=tail_point)
    count = 0 if members is None else len(members)
    return CapsuleFit(part, head, tail, radius, length, m, count, 1.0, 0.0, 0.0, 0.0, spec,
                      sample_count=count, fitted_radius=radius, member_vertices=members)


def _pos(rig: Rig, name: str) -> np.ndarray:
    return rig.skeleton.bind_positions()[_joint(rig, name)]


# --------------------------------------------------------------------------------------------
# Mirror plane and the mesh's own asymmetry
# --------------------------------------------------------------------------------------------


def test_joint_pairs_ignore_trailing_serial_numbers():
    names = ["b_Hip_01", "b_LeftLeg01_015", "b_RightLeg01_019", "b_LeftUpperArm_09",
             "b_RightUpperArm_06", "thigh.l", "thigh.r", "Tail"]
    assert fq.mirrored_joint_pairs(names) == [(1, 2), (3, 4), (5, 6)]


def test_sagittal_plane_of_the_humanoid_is_x_zero(humanoid):
    plane = fq.sagittal_plane(humanoid.rig)
    assert plane is not None and plane.source == "joints"
    assert np.allclose(plane.normal, [1.0, 0.0, 0.0], atol=1e-12)  # left is +X
    assert abs(plane.point[0]) < 1e-12
    pts = np.array([[0.3, 1.0, 0.2], [-0.1, 0.5, -0.4]])
    assert np.allclose(plane.mirror(pts), [[-0.3, 1.0, 0.2], [0.1, 0.5, -0.4]])


def test_sagittal_plane_without_side_names_is_guessed_from_the_mesh(humanoid):
    rig = humanoid.rig
    skeleton = replace(rig.skeleton, names=[f"joint_{i}" for i in range(rig.skeleton.joint_count)])
    plane = fq.sagittal_plane(replace(rig, skeleton=skeleton))
    assert plane is not None and plane.source == "axis X"


def test_mesh_asymmetry_is_zero_for_a_mirror_symmetric_mesh(humanoid):
    plane = fq.sagittal_plane(humanoid.rig)
    assert plane is not None
    assert fq.mesh_asymmetry(humanoid.rig, plane) == pytest.approx(0.0, abs=1e-7)


def test_mesh_asymmetry_measures_a_thicker_left_arm(humanoid):
    """The left upper-arm cylinder 1 cm thicker: each of its mirrored vertices lies 1 cm
    outside the right arm's surface (the ring vertex straight inwards is the nearest
    surface point), and the right arm's mirrored vertices 1 cm inside the left one's."""
    rig = humanoid.rig
    mesh = rig.meshes[0]
    left = _members(rig, "LeftArm")
    a, b = _pos(rig, "LeftArm"), _pos(rig, "LeftForeArm")
    axis = (b - a) / np.linalg.norm(b - a)
    points = mesh.points.astype(np.float64).copy()
    rel = points[left] - a
    radial = rel - np.outer(rel @ axis, axis)
    r = humanoid.radii[PREFIX + "LeftArm"]
    delta = 0.01
    points[left] += radial / r * delta
    thick = replace(rig, meshes=[replace(mesh, points=points)])
    plane = fq.sagittal_plane(thick)
    assert plane is not None
    height = fq.height_of(thick)
    both = np.concatenate([left, _members(rig, "RightArm")])
    # 2 x 192 of 4688 vertices move (8 %): the whole-mesh p95 sees them too.
    assert len(both) / mesh.vertex_count > 0.05
    mirrored = fq.MirrorDistances(thick, plane)
    assert mirrored.p95(both) == pytest.approx(delta / height, rel=1e-6)
    assert mirrored.p95() == pytest.approx(delta / height, rel=1e-6)
    assert mirrored.p95(_members(rig, "LeftUpLeg", "RightUpLeg")) == pytest.approx(0.0, abs=1e-7)


def test_nearest_distances_match_brute_force():
    rng = np.random.default_rng(7)
    points = rng.normal(size=(500, 3)) * 50 + 1000  # far from the origin: cancellation
    queries = rng.normal(size=(40, 3)) * 50 + 1000
    want = np.sqrt(((queries[:, None] - points[None]) ** 2).sum(axis=2)).min(axis=1)
    assert np.allclose(fq.nearest_distances(queries, points), want, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Capsules against the mesh solid
# --------------------------------------------------------------------------------------------


def test_outside_share_inside_outside_and_half(humanoid):
    """A thin capsule on the torso's axis is inside the mesh, one beside the torso is
    outside, a ball centred on the torso's round side is a bit more than half out (the
    exact share, by sampling the ball, against the voxel figures: QA's grid and the finer
    one, whose surface voxels count as solid)."""
    rig = humanoid.rig
    hips, spine = _joint(rig, "Hips"), _joint(rig, "Spine")
    r, torso = 0.06, humanoid.radii[PREFIX + "Spine1"]  # Spine1: y 1.22 .. 1.34
    fits = [
        capsule("Inside", hips, spine, [0, 1.08, 0], [0, 1.30, 0], 0.06),
        capsule("Outside", hips, spine, [0.5, 1.1, 0], [0.5, 1.3, 0], 0.06),
        capsule("Half", hips, spine, [0, 1.28, torso], [0, 1.28, torso], r),
    ]
    rng = np.random.default_rng(3)
    ball = rng.uniform(-r, r, size=(200_000, 3))
    ball = ball[np.linalg.norm(ball, axis=1) <= r] + [0, 0, torso]
    exact = float(np.mean(np.hypot(ball[:, 0], ball[:, 2]) > torso))
    assert 0.5 < exact < 0.6
    result = evaluate(rig, fits, animations=[])
    shares = {p.part: p.outside_mesh for p in result.parts}
    assert shares["Inside"] == pytest.approx(0.0, abs=0.02)
    assert shares["Outside"] == pytest.approx(1.0, abs=1e-9)
    assert shares["Half"] == pytest.approx(exact, abs=0.2)
    fine = fq.refined_outside(rig, fits, [0, 1, 2])
    assert fine[0] == pytest.approx(0.0, abs=0.02)
    assert fine[1] == pytest.approx(1.0, abs=1e-9)
    assert fine[2] == pytest.approx(exact, abs=0.1)
    half = shares["Half"]
    assert half is not None and abs(fine[2] - exact) < abs(half - exact)


def test_capsules_too_small_for_qa_are_measured_on_the_finer_grid(humanoid):
    rig = humanoid.rig
    hand = _joint(rig, "LeftHand")
    a, b = _pos(rig, "LeftHand"), _pos(rig, "LeftHandMiddle1")
    fits = [capsule("Tiny", hand, hand, (a + b) / 2, (a + b) / 2, 0.01)]  # inside the hand
    result = evaluate(rig, fits, animations=[])
    assert result.parts[0].outside_mesh is None  # fewer than 27 of QA's voxels
    row = fq.measure_fit("synthetic", rig, fits, result)
    assert row.outside_refined == ["Tiny"]
    assert row.outside["Tiny"] == pytest.approx(0.0, abs=0.05)


def test_a_mirrored_pair_is_measured_on_one_grid(humanoid):
    """A 1 cm ball in the left hand is too small for QA's grid, a 4 cm ball in the right hand
    is not: both get the finer grid's figure."""
    rig = humanoid.rig
    left, right = _joint(rig, "LeftHand"), _joint(rig, "RightHand")
    at_left = (_pos(rig, "LeftHand") + _pos(rig, "LeftHandMiddle1")) / 2
    at_right = (_pos(rig, "RightHand") + _pos(rig, "RightHandMiddle1")) / 2
    fits = [capsule("LeftBall", left, left, at_left, at_left, 0.01),
            capsule("RightBall", right, right, at_right, at_right, 0.04)]
    result = evaluate(rig, fits, animations=[])
    assert [p.outside_mesh is None for p in result.parts] == [True, False]
    row = fq.measure_fit("synthetic", rig, fits, result)
    assert row.outside_refined == ["LeftBall", "RightBall"]
    # The 4 cm ball on the 3 cm hand cylinder: the shell r 0.03..0.04 is outside, 58 % of
    # the ball; the voxel solid counts the surface voxels as solid (a shell one voxel thick
    # outside the surface too), so on this thin part the grid reads less.
    share = row.outside["RightBall"]
    assert share is not None and 0.1 < share < 0.58


def test_readme_summary_counts_rigs_per_target():
    def row(name: str, **verdicts: bool | None) -> dict:
        base: dict[str, bool | None] = dict.fromkeys(fq.TARGETS) | {"seed": None}
        return {"rig": name, "skipped": "", "within": 3, "measured": 4, "seed": None,
                "verdicts": base | verdicts}

    before = [row("a", outside=False, volume=True), row("b", outside=False),
              {"rig": "c", "skipped": "capfit fit fails"}]
    after = [row("a", outside=True, volume=True), row("b", outside=False)]
    text = fq.readme_summary(before, after, "the work tree")
    assert ("| capsules <= 35 % outside the mesh (all rigs whose mesh encloses a volume) "
            "| 6 of 8 (75 %) | 6 of 8 (75 %) |") in text
    assert f"| rigs: {fq.TARGETS['outside']} | 0 of 2 | 1 of 2 |" in text
    assert f"| rigs: {fq.TARGETS['volume']} | 1 of 1 | 1 of 1 |" in text
    assert f"| rigs: {fq.TARGETS['radius']} | 0 of 0 | 0 of 0 |" in text


# --------------------------------------------------------------------------------------------
# End parts
# --------------------------------------------------------------------------------------------


def test_end_parts_are_chain_ends_spheres_and_virtual_tips(humanoid):
    rig = humanoid.rig
    j = {n: _joint(rig, n) for n in ("Neck", "Head", "HeadTop_End", "LeftFoot", "LeftToeBase",
                                     "LeftLeg", "LeftHand")}
    origin = [0, 0, 0]
    fits = [
        capsule("Neck", j["Neck"], j["Head"], origin, origin, 0.1),       # HeadTop follows
        capsule("HeadTop", j["Head"], j["HeadTop_End"], origin, origin, 0.1),
        capsule("LeftKnee", j["LeftLeg"], j["LeftFoot"], origin, origin, 0.1),
        capsule("LeftFoot", j["LeftFoot"], j["LeftToeBase"], origin, origin, 0.1),  # last
        capsule("LeftHand", j["LeftHand"], j["LeftHand"], origin, origin, 0.1),     # sphere
        capsule("Tip", j["LeftLeg"], j["LeftLeg"], origin, origin, 0.1,
                tail_point=(0.0, 0.0, 0.0)),
    ]
    fits[5] = replace(fits[5], tail=j["LeftFoot"])
    assert fq.end_part_indices(rig, fits) == [1, 3, 4, 5]


def test_end_reach_of_the_head(humanoid):
    """Head cylinder r = 0.10 from y = 1.60 to 1.82, its rings from 1.60 + 0.22 * 0.5 / 6 to
    1.60 + 0.22 * 5.5 / 6 (0.1833 of extent). A capsule Head -> HeadTop_End with r = 0.10
    reaches 1.92: 0.118 past the vertices; one ending 0.05 below the top ring leaves 0.05
    uncovered."""
    rig = humanoid.rig
    height = fq.height_of(rig)
    head, top = _joint(rig, "Head"), _joint(rig, "HeadTop_End")
    members = _members(rig, "Head")
    crown, extent = 1.60 + 0.22 * 5.5 / 6, 0.22 * 5 / 6
    long = capsule("HeadTop", head, top, _pos(rig, "Head"), _pos(rig, "HeadTop_End"), 0.10,
                   members)
    reach = fq.end_reach(rig, long, height)
    assert reach is not None
    assert reach.uncovered == 0.0 == reach.uncovered_of_height
    assert reach.overreach * extent == pytest.approx(1.92 - crown, abs=1e-6)
    assert reach.overreach_of_height * height == pytest.approx(1.92 - crown, abs=1e-6)
    assert reach.extent_of_height * height == pytest.approx(extent, abs=1e-6)
    short = capsule("HeadTop", head, top, _pos(rig, "Head"), [0, crown - 0.15, 0], 0.10, members)
    reach = fq.end_reach(rig, short, height)
    assert reach is not None
    assert reach.uncovered * extent == pytest.approx(0.05, abs=1e-6)
    assert reach.uncovered_of_height * height == pytest.approx(0.05, abs=1e-6)
    assert reach.overreach == 0.0
    # Reversed end order in the capsule's frame: the end nearer the head joint is its start.
    flipped = capsule("HeadTop", head, top, [0, crown - 0.15, 0], _pos(rig, "Head"), 0.10,
                      members)
    reach = fq.end_reach(rig, flipped, height)
    assert reach is not None and reach.uncovered * extent == pytest.approx(0.05, abs=1e-6)


def test_end_reach_of_a_sphere_points_at_its_vertices(humanoid):
    """A sphere at the hand joint (x = 0.72), r = 0.03: the hand's vertices run to x =
    0.72 + 0.10 * 5.5 / 6 along +X (their centroid's side): 0.0617 uncovered of their
    0.0833 extent."""
    rig = humanoid.rig
    hand = _joint(rig, "LeftHand")
    members = _members(rig, "LeftHand")
    ball = capsule("LeftHand", hand, hand, _pos(rig, "LeftHand"), _pos(rig, "LeftHand"), 0.03,
                   members)
    height = fq.height_of(rig)
    reach = fq.end_reach(rig, ball, height)
    assert reach is not None
    assert reach.uncovered == pytest.approx((0.10 * 5.5 / 6 - 0.03) / (0.10 * 5 / 6), abs=1e-6)


def test_below_ground(humanoid):
    rig = humanoid.rig
    height = fq.height_of(rig)
    floor = float(rig.bind_points()[:, 1].min())
    foot = _joint(rig, "LeftFoot")
    at = [0.1, floor + 0.05, 0.0]
    assert fq.below_ground(rig, [capsule("F", foot, foot, at, at, 0.05)], height) == 0.0
    sunk = fq.below_ground(rig, [capsule("F", foot, foot, at, at, 0.08)], height)
    assert sunk * height == pytest.approx(0.03, abs=1e-9)


# --------------------------------------------------------------------------------------------
# A whole character
# --------------------------------------------------------------------------------------------


def _limb_fits(rig: Rig, radii: dict[str, tuple[str, float]]) -> list[CapsuleFit]:
    """Capsules on each listed bone's segment with the given radius, its vertices as members."""
    out = []
    for bone, (end, r) in radii.items():
        out.append(capsule(bone, _joint(rig, bone), _joint(rig, end), _pos(rig, bone),
                           _pos(rig, end), r, _members(rig, bone)))
    return out


def test_measure_fit_on_true_radii(humanoid):
    """Capsules with the cylinders' own radii on their segments: no asymmetry on a
    symmetric mesh, the largest radius against the body, volumes as QA measures them."""
    rig = humanoid.rig
    radii = {b: (e, humanoid.radii[PREFIX + b]) for b, e in (
        ("LeftUpLeg", "LeftLeg"), ("RightUpLeg", "RightLeg"), ("LeftArm", "LeftForeArm"),
        ("RightArm", "RightForeArm"), ("Spine", "Spine1"))}
    fits = _limb_fits(rig, radii)
    result = evaluate(rig, fits, animations=[])
    row = fq.measure_fit("synthetic", rig, fits, result)
    assert row.symmetric_mesh is True
    assert {(p.left, p.right) for p in row.pairs} == {("LeftUpLeg", "RightUpLeg"),
                                                      ("LeftArm", "RightArm")}
    assert row.worst_pair is not None and result.plausibility is not None
    assert result.volume is not None
    assert row.worst_pair.radius_asymmetry == pytest.approx(0.0, abs=1e-12)
    size = result.plausibility.size
    assert row.radius_fraction == pytest.approx(0.14 / size)
    assert row.largest_part == "Spine"
    assert row.volume_ratio == pytest.approx(result.volume.ratio)
    verdicts = row.verdicts()
    assert verdicts["symmetry"] is True and verdicts["radius"] is True
    # A capsule on a cylinder's own segment and radius is mostly inside the mesh solid; its
    # caps stick out of the open cylinder's ends into the neighbours or the air.
    assert all(v is not None and v < 0.5 for v in row.outside.values())


def test_measure_fit_reports_radius_asymmetry(humanoid):
    rig = humanoid.rig
    fits = _limb_fits(rig, {"LeftUpLeg": ("LeftLeg", 0.093), "RightUpLeg": ("RightLeg", 0.045)})
    row = fq.measure_fit("synthetic", rig, fits, evaluate(rig, fits, animations=[]))
    assert row.worst_pair is not None
    assert row.worst_pair.radius_asymmetry == pytest.approx(0.093 / 0.045 - 1)
    assert row.verdicts()["symmetry"] is False
    assert row.worst_pair.mesh_asymmetry == pytest.approx(0.0, abs=1e-7)


def test_verdicts_thresholds():
    row = fq.RigQuality("r", outside={"a": 0.1, "b": 0.2, "c": 0.5, "d": None},
                        volume_ratio=1.7, radius_fraction=0.25, mesh_asymmetry=0.02)
    v = row.verdicts()
    assert row.within == 2 and len(row.measured) == 3
    assert v["outside"] is False and v["volume"] is False and v["radius"] is True
    assert v["symmetry"] is None  # the mesh itself is 2 % asymmetric
    assert v["end uncovered"] is None and v["seed"] is None
    shares: dict[str, float | None] = {f"p{i}": 0.3 for i in range(9)}
    row = replace(row, outside=shares | {"z": 0.4}, volume_ratio=0.8,
                  ends=[fq.EndReach("Head", 0.2, 0.0, 0.03, 0.031)])
    v = row.verdicts()
    assert v["outside"] is True and v["volume"] is True
    # Judged in shares of the character's height; the share of the part's own extent (here
    # 20 %) is shown, not judged.
    assert v["end uncovered"] is True and v["end overreach"] is False
    assert row.within_share == pytest.approx(0.9)


@pytest.mark.slow
def test_benchmark_measures_a_shared_rig():
    from conftest import shared_rig

    row = fq.measure_rig(shared_rig("Fox.glb"))
    assert not row.skipped
    assert row.colliders > 10 and row.measured
    assert row.symmetric_mesh is True  # the Fox mesh is mirror-symmetric
    assert row.pairs and row.ends


# --------------------------------------------------------------------------------------------
# Meshes that enclose no volume
# --------------------------------------------------------------------------------------------


def _grid_mesh(points: np.ndarray, quads: np.ndarray) -> Mesh:
    """A mesh of the given quads, every vertex bound to joint 0."""
    return Mesh(name="Sheet", points=points.astype(np.float64),
                face_vertex_counts=np.full(len(quads), 4, dtype=np.int32),
                face_vertex_indices=quads.reshape(-1).astype(np.int32),
                joint_indices=np.zeros((len(points), 1), dtype=np.int32),
                joint_weights=np.ones((len(points), 1)))


def _flat_grid(n: int = 11, size: float = 2.0) -> Mesh:
    """An n x n vertex grid lying in the ground plane (y = 0.5), single-sided and open."""
    u = np.linspace(-size / 2, size / 2, n)
    x, z = np.meshgrid(u, u, indexing="ij")
    points = np.stack([x.ravel(), np.full(n * n, 0.5), z.ravel()], axis=1)
    k = np.arange(n - 1)
    i, j = np.meshgrid(k, k, indexing="ij")
    a = (i * n + j).ravel()
    return _grid_mesh(points, np.stack([a, a + n, a + n + 1, a + 1], axis=1))


def _box(half: Sequence[float], top: bool = True) -> Mesh:
    """A closed box (or one without its +Y face), outward winding."""
    hx, hy, hz = half
    corners = np.array([[sx * hx, sy * hy + 1.0, sz * hz]
                        for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    # Corner index = 4 * (x > 0) + 2 * (y > 0) + (z > 0).
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [0, 2, 6, 4], [1, 5, 7, 3]]
    if top:
        quads.append([2, 3, 7, 6])
    return _grid_mesh(corners, np.array(quads))


def test_the_humanoid_encloses_a_volume(humanoid):
    """Its limbs are open tubes (no mesh is closed), but most of its voxel solid lies beyond
    the surface voxels."""
    found = fq.enclosure(humanoid.rig)
    assert found.closed_meshes == 0 and found.boundary_edges > 0
    assert found.interior_voxels > 0.1 * found.solid_voxels
    assert found.encloses and found.reason() == ""


def test_a_flat_grid_encloses_no_volume(humanoid):
    """10 x 10 quads, fan-triangulated: 220 grid edges and 100 diagonals, the 40 on the border
    used once; no voxel of its solid lies beyond its surface."""
    rig = replace(humanoid.rig, meshes=[_flat_grid()])
    found = fq.enclosure(rig)
    assert (found.meshes, found.closed_meshes) == (1, 0)
    assert (found.edges, found.boundary_edges) == (320, 40)
    assert found.surface_voxels > 0 and found.interior_voxels == 0
    assert found.thickness == pytest.approx(0.0, abs=1e-12)
    assert not found.encloses
    assert "encloses no volume" in found.reason() and "40 of 320 edges" in found.reason()


def test_a_closed_box_thinner_than_the_voxels_encloses_a_volume(humanoid):
    """2 % of its extent thick: about two voxels, none beyond the surface; closed, so it has an
    inside all the same."""
    rig = replace(humanoid.rig, meshes=[_box((0.5, 0.01, 0.5))])
    found = fq.enclosure(rig)
    assert found.closed_meshes == 1 and found.boundary_edges == 0
    assert found.interior_voxels < fq.ENCLOSED_MIN * found.solid_voxels
    assert found.encloses


def test_an_open_box_encloses_a_volume(humanoid):
    """A cube without its lid is open, yet the voxels between its walls are solid."""
    rig = replace(humanoid.rig, meshes=[_box((0.5, 0.5, 0.5), top=False)])
    found = fq.enclosure(rig)
    assert found.closed_meshes == 0 and found.boundary_edges == 4
    assert found.encloses and found.interior_voxels > 0.5 * found.solid_voxels


def test_outside_and_volume_are_not_applicable_on_a_flat_grid(humanoid):
    """A capsule lying on the grid is mostly "outside" a mesh that has no inside: the bench
    says n/a for both volume targets and still judges the lengths."""
    rig = replace(humanoid.rig, meshes=[_flat_grid()])
    members = np.arange(rig.meshes[0].vertex_count, dtype=np.int64)
    fits = [capsule("Sheet", 0, 0, [-0.9, 0.5, 0.0], [0.9, 0.5, 0.0], 0.1, members)]
    result = evaluate(rig, fits, animations=[])
    row = fq.measure_fit("grid", rig, fits, result)
    share = row.outside["Sheet"]
    assert share is not None and share > OUTSIDE_SHARE_ON_A_SHEET
    assert row.no_volume.startswith("the mesh encloses no volume")
    verdicts = row.verdicts()
    assert verdicts["outside"] is None and verdicts["volume"] is None
    assert verdicts["radius"] is True  # 0.1 of a 2-wide grid
    solid = fq.RigQuality("solid", outside={"A": 0.1}, volume_ratio=1.0)
    text = fq.overall([solid, row])
    assert "1 of 1 (100 %) over 1 rigs (not counted: grid, whose mesh encloses no volume)" in text
    assert "- outside: 1 of 1 rigs pass (n/a: grid, the mesh encloses no volume)" in text
    assert "- volume: 1 of 1 rigs pass (n/a: grid, the mesh encloses no volume)" in text
    assert "n/a (no enclosed volume)" in fq.summary_table([row])


OUTSIDE_SHARE_ON_A_SHEET = 0.5
"""A capsule of radius 0.1 across a sheet on a 2/96 grid: the sheet's one voxel layer is a
small part of it."""


def test_readme_summary_applies_a_mesh_without_volume_to_the_baseline_too():
    """The mesh is the file's: a rig without an enclosed volume now was one before as well."""
    def row(name: str, outside: bool, within: int, measured: int, no_volume: str = "") -> dict:
        verdicts: dict[str, bool | None] = dict.fromkeys(fq.TARGETS) | {"seed": None}
        return {"rig": name, "skipped": "", "within": within, "measured": measured,
                "seed": None, "verdicts": verdicts | {"outside": outside, "volume": outside},
                **({"no_volume": no_volume} if no_volume else {})}

    before = [row("body", False, 3, 4), row("sheet", False, 0, 14)]
    after = [row("body", True, 4, 4), row("sheet", False, 0, 14, "the mesh encloses no volume")]
    text = fq.readme_summary(before, after, "the work tree")
    assert "| 3 of 4 (75 %) | 4 of 4 (100 %) |" in text
    assert f"| rigs: {fq.TARGETS['outside']} | 0 of 1 | 1 of 1 |" in text
    assert f"| rigs: {fq.TARGETS['volume']} | 0 of 1 | 1 of 1 |" in text
    assert "encloses no volume (an open single-sided sheet has no inside: sheet)" in text
