"""Exact weight ties broken by position, a part before a leaf that heads a part fitted on its
bone, and an end part beside its bone fitted on the mesh piece nearest it: known answers on a
built scene like OpenUSD's LBS test (a 2 x 1 x 1 box skinned to a three-joint chain, its
middle ring weighted 0.5 / 0.5, and two thin bars beside it whose far ends belong to the tip
joint)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from worker.core.autobones import auto_parts
from worker.core.fitting import FitOptions, PartSpec, dominant_joints, fit_parts
from worker.core.rig import Skeleton, build_skeleton
from worker.core.shaping import end_reason, mesh_pieces, piece_along_bone, shape_fits


def _chain() -> Skeleton:
    """joint1 (0,0,0) -> joint2 (1,0,0) -> joint3 (2,0,0), identity rotations."""
    rest = np.tile(np.eye(4), (3, 1, 1))
    rest[1, :3, 3] = rest[2, :3, 3] = (1.0, 0.0, 0.0)
    skeleton, _, _ = build_skeleton(["joint1", "joint2", "joint3"], [-1, 0, 1], rest)
    return skeleton


def _bar(centre_y: float, centre_z: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """A square bar along x from 0 to 2, rings at x = 0, 1, 2 (4 corners each), quads split
    into triangles; every quad has its own corners (split vertices, as the USD scene's)."""
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    points: list[tuple[float, float, float]] = []
    tris: list[tuple[int, int, int]] = []

    def quad(a: tuple[float, float, float], b: tuple[float, float, float],
             c: tuple[float, float, float], d: tuple[float, float, float]) -> None:
        n = len(points)
        points.extend([a, b, c, d])
        tris.extend([(n, n + 1, n + 2), (n, n + 2, n + 3)])

    def at(x: float, k: int) -> tuple[float, float, float]:
        cy, cz = corners[k % 4]
        return (x, centre_y + half * cy, centre_z + half * cz)

    for x0, x1 in ((0.0, 1.0), (1.0, 2.0)):
        for k in range(4):
            quad(at(x0, k), at(x1, k), at(x1, k + 1), at(x0, k + 1))
    for x in (0.0, 2.0):
        quad(at(x, 0), at(x, 1), at(x, 2), at(x, 3))
    return np.asarray(points), np.asarray(tris, dtype=np.int64)


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[slice]]:
    """The box (half-side 0.5 around the bone) and two bars of half-side 0.05 beside it, at
    (y, z) = (0.5, 0.5) (on the box's edge) and (0.5, 1.1) (off it). Weights: x = 0 joint1,
    x = 1 joint1 / joint2 0.5 each, x = 2 joint2 on the box and joint3 on the bars."""
    pieces = [_bar(0.0, 0.0, 0.5), _bar(0.5, 0.5, 0.05), _bar(0.5, 1.1, 0.05)]
    points: list[np.ndarray] = []
    tris: list[np.ndarray] = []
    idx: list[np.ndarray] = []
    wts: list[np.ndarray] = []
    where: list[slice] = []
    for n, (p, t) in enumerate(pieces):
        base = sum(len(q) for q in points)
        where.append(slice(base, base + len(p)))
        points.append(p)
        tris.append(t + base)
        x = p[:, 0]
        far = 1 if n == 0 else 2
        idx.append(np.where(x[:, None] < 1.5, [[0, 1]], [[far, 0]]))
        wts.append(np.where(np.isclose(x, 1.0)[:, None], [[0.5, 0.5]], [[1.0, 0.0]]))
    return (np.concatenate(points), np.concatenate(tris), np.concatenate(idx).astype(np.int32),
            np.concatenate(wts), where)


def test_a_tie_on_a_joints_plane_goes_to_the_bone_starting_there() -> None:
    skeleton = _chain()
    pts = np.array([[1.0, 0.5, 0.5], [0.9, 0.5, 0.5], [1.1, -0.5, 0.5], [0.5, 0.0, 0.0]])
    idx = np.array([[0, 1], [0, 1], [1, 0], [0, 1]], dtype=np.int32)
    wts = np.array([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [0.7, 0.3]])
    by_index, _ = dominant_joints(idx, wts)
    by_position, _ = dominant_joints(idx, wts, pts, skeleton)
    assert by_index.tolist() == [0, 0, 0, 0]
    # Level with joint2: as near joint1's bone as joint2's, nearer joint2: joint2's. Before
    # it: joint1's bone is nearer. Past it: joint2's. Not tied: the strongest.
    assert by_position.tolist() == [1, 0, 1, 0]


def test_a_tie_between_mirrored_bones_keeps_the_lower_index() -> None:
    rest = np.tile(np.eye(4), (3, 1, 1))
    rest[1, :3, 3], rest[2, :3, 3] = (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)
    skeleton, _, _ = build_skeleton(["root", "left", "right"], [-1, 0, 0], rest)
    pts = np.array([[0.0, 0.5, 0.0]])  # on the mirror plane x = 0
    idx = np.array([[2, 1]], dtype=np.int32)
    wts = np.array([[0.5, 0.5]])
    assert dominant_joints(idx, wts, pts, skeleton)[0].tolist() == [1]


def test_a_part_before_a_leaf_that_heads_a_part_is_no_end_part() -> None:
    skeleton = _chain()
    points, _, idx, wts, _ = _scene()
    parts = auto_parts(skeleton, points, idx, wts, height=1.6).parts
    middle = next(p for p in parts if p.head == 1)
    assert middle.tail == 2
    assert end_reason(middle, skeleton, {p.head for p in parts}) is None


def _fit_scene() -> tuple[np.ndarray, list[slice], list, list, list]:
    """The scene fitted with auto-bones and shaped: points, where, fits, shaped, notes."""
    skeleton = _chain()
    points, tris, idx, wts, where = _scene()
    parts = auto_parts(skeleton, points, idx, wts, height=1.6).parts
    opts = FitOptions(keep_members=True)
    fits, _ = fit_parts(points, idx, wts, skeleton, parts, opts)
    shaped, notes = shape_fits(points, idx, wts, skeleton, fits, 1.6, "Y", opts, triangles=tris)
    return points, where, fits, shaped, notes


def test_the_middle_bone_owns_its_ring_and_runs_its_bone() -> None:
    points, where, _, shaped, _ = _fit_scene()
    by_head = {f.spec.head: f for f in shaped}
    # joint2 owns the middle ring (the tie) and runs its bone, x = 1 .. 2, inside the box.
    middle = by_head[1]
    ring = np.flatnonzero(np.isclose(points[:, 0], 1.0) & (np.arange(len(points)) < where[0].stop))
    assert np.isin(ring, middle.member_vertices).all()
    assert np.allclose(middle.bind_transform[:3, 3], (1.5, 0.0, 0.0))
    assert np.isclose(middle.spine_length, 1.0)


def test_a_tie_before_a_bent_childs_plane_stays_with_the_parent() -> None:
    # joint1 -> joint2 bends down to joint3 (a leg to its foot): a vertex tied 0.5 / 0.5
    # just before joint2's plane, in front of the knee, is nearer the bone after it than the
    # bone it lies on; the plane, not the nearer bone, decides.
    rest = np.tile(np.eye(4), (3, 1, 1))
    rest[1, :3, 3], rest[2, :3, 3] = (1.0, 0.0, 0.0), (0.3, -0.5, 0.0)
    skeleton, _, _ = build_skeleton(["joint1", "joint2", "joint3"], [-1, 0, 1], rest)
    pts = np.array([[0.95, -0.2, 0.0], [1.0, -0.2, 0.0]])
    idx = np.array([[0, 1], [1, 0]], dtype=np.int32)
    wts = np.full((2, 2), 0.5)
    assert dominant_joints(idx, wts, pts, skeleton)[0].tolist() == [0, 1]


def test_ties_follow_a_rigid_motion_and_a_uniform_scale() -> None:
    # Far from the origin and small, the same vertices on and near joint2's plane: the same
    # joints (a tolerance in rig units, or one read off the absolute positions, is not).
    skeleton = _chain()
    pts = np.array([[1.0, 0.5, 0.5], [1.0 - 1e-3, 0.5, 0.5], [1.0 + 1e-3, 0.0, 0.5]])
    idx = np.array([[0, 1], [0, 1], [1, 0]], dtype=np.int32)
    wts = np.full((3, 2), 0.5)
    expected = dominant_joints(idx, wts, pts, skeleton)[0].tolist()
    assert expected == [1, 0, 1]
    c, s = np.cos(0.7), np.sin(0.7)
    move = np.eye(4)
    move[:3, :3] = 0.001 * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    move[:3, 3] = (100.0, -100.0, 100.0)
    moved = replace(skeleton, bind_world=move @ skeleton.bind_world)
    moved_pts = pts @ move[:3, :3].T + move[:3, 3]
    assert dominant_joints(idx, wts, moved_pts, moved)[0].tolist() == expected


def test_a_ring_of_a_closed_body_with_a_face_among_it_is_no_sheet() -> None:
    # joint2's own vertices: a square ring round its bone at x = 1 and two more at x = 1.2
    # that close one quad on the ring's top side, its only face (a ring of a low-poly torso
    # with a face among it). Six members, the sheet rule's size, but two of them lie on no face
    # of the part: strips over that one face would leave the rest of the ring bare.
    skeleton = _chain()
    r = 0.3
    ring = [(1.0, r * np.cos(a), r * np.sin(a)) for a in np.radians([45, 135, 225, 315])]
    points = np.array([(0.0, 0.0, r), (0.0, 0.0, -r), (0.0, r, 0.0), *ring,
                       (1.2, ring[0][1], ring[0][2]), (1.2, ring[1][1], ring[1][2]),
                       (2.0, 0.0, r), (2.0, 0.0, -r), (2.0, r, 0.0)])
    tris = np.array([[0, 1, 2], [3, 4, 8], [3, 8, 7], [9, 10, 11]])
    joint = np.array([0, 0, 0, 1, 1, 1, 1, 1, 1, 2, 2, 2])
    idx = np.stack([joint, np.zeros_like(joint)], axis=1).astype(np.int32)
    wts = np.stack([np.ones(len(joint)), np.zeros(len(joint))], axis=1)
    parts = [PartSpec("joint2", 1, 2, membership="dominant")]
    opts = FitOptions(keep_members=True)
    areas = np.zeros(len(points))  # a third of each face's area at each of its corners
    for tri in tris:
        a, b, c = points[tri]
        areas[tri] += float(np.linalg.norm(np.cross(b - a, c - a))) / 6.0
    fits, _ = fit_parts(points, idx, wts, skeleton, parts, opts, areas)
    shaped, issues = shape_fits(points, idx, wts, skeleton, fits, 2.0, "Y", opts,
                                vertex_areas=areas, triangles=tris)
    assert [f.part for f in shaped] == ["joint2"]
    assert not [i for i in issues if i.code == "FIT_FLAT_SHEET_STRIPS"]


def test_pieces_weld_split_vertices_and_part_coincident_but_separate_meshes() -> None:
    points, tris, _, _, where = _scene()
    members = np.arange(len(points))
    piece = mesh_pieces(points, tris, members, 1e-6)
    # Each bar is one piece though every quad has its own corners; the three are three.
    assert len(np.unique(piece)) == 3
    for s in where:
        assert len(np.unique(piece[s])) == 1


def test_pieces_are_dropped_only_where_none_goes_round_the_bone() -> None:
    points, tris, _, _, where = _scene()
    members = np.arange(len(points))
    piece = mesh_pieces(points, tris, members, 1e-6)
    start, end = np.array([1.0, 0, 0]), np.array([2.0, 0, 0])
    # The box goes round the bone: the bars beside it stay (a head's hair and eyes do).
    assert piece_along_bone(points, members, piece, start, end).tolist() == members.tolist()
    # Only the two bars: neither goes round it, the nearer one is the part.
    bars = np.arange(where[1].start, where[2].stop)
    bar_piece = mesh_pieces(points, tris[len(tris) // 3:], bars, 1e-6)
    kept = piece_along_bone(points, bars, bar_piece, start, end)
    assert kept.tolist() == list(range(where[1].start, where[1].stop))


def test_the_tip_joint_fits_the_bar_nearer_its_bone() -> None:
    _, where, fits, shaped, notes = _fit_scene()
    # The tip joint's vertices are the two bars' far ends: its capsule lies on the nearer
    # bar, not across the gap between them (centre at z = 0.8 before).
    tip = next(f for f in shaped if f.spec.head == 2)
    centre = tip.bind_transform[:3, 3]
    assert np.hypot(centre[1] - 0.5, centre[2] - 0.5) < 0.05 + 1e-9
    assert set(tip.member_vertices.tolist()) <= set(range(where[1].start, where[1].stop))
    # The report counts the other bar's vertices as left out, not as a negative addition.
    tip_fit = next(f for f in fits if f.spec.head == 2)
    (note,) = [n for n in notes if n.code == "FIT_END_PART" and n.args["part"] == tip.part]
    assert note.args["added"] == 0
    assert note.args["left_out"] == tip_fit.vertex_count - len(tip.member_vertices) > 0
