"""Membership rules: ``segment`` (the default), ``seed`` / ``any`` (the seed tool's), ``dominant``.

Known answers on built rigs (cylinders of known radius), the fallbacks, left/right ties, the
precedence of a profile's Membership column over ``--membership``, and the seed-compatibility
check on the real Y Bot against the literal port of the seed's loop (``bench/seed_port.py``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from tests.support import load_seed_port, shared_rig
from worker.contracts.jobs import JobOptions
from worker.core.fitting import FitOptions, Membership, PartSpec, fit_parts, fit_rig
from worker.core.rig import Rig, Skeleton, build_skeleton
from worker.core.synthetic import _SEGMENTS, make_humanoid
from worker.pipeline.fit import FitRequest, fit_asset, resolve_parts
from worker.pipeline.load import load_normalized

ROOT = Path(__file__).resolve().parents[1]
P = "mixamorig:"


seed_port = load_seed_port()


def chain_skeleton(names: list[str], parents: list[int],
                   positions: list[tuple[float, float, float]]) -> Skeleton:
    """Joints at the given rig-space positions (identity rotations)."""
    pos = np.asarray(positions, dtype=np.float64)
    rest = np.tile(np.eye(4), (len(pos), 1, 1))
    for j, parent in enumerate(parents):
        rest[j, :3, 3] = pos[j] - (pos[parent] if parent >= 0 else 0.0)
    skeleton, _, _ = build_skeleton(names, parents, rest)
    return skeleton


def ring_points(start: tuple[float, float, float], end: tuple[float, float, float], radius: float,
                rings: int, sides: int = 12) -> np.ndarray:
    """(rings * sides, 3) points on the cylinder of ``radius`` around ``start -> end``, ring
    centres evenly inside the segment."""
    a, b = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    axis = (b - a) / np.linalg.norm(b - a)
    u = np.cross(axis, [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    angles = np.linspace(0, 2 * math.pi, sides, endpoint=False)
    out = []
    for t in (np.arange(rings) + 0.5) / rings:
        centre = a + t * (b - a)
        out.append(centre + radius * (np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * v))
    return np.concatenate(out)


# --------------------------------------------------------------------------------------------
# Known answers
# --------------------------------------------------------------------------------------------


def _leg(blend: float) -> tuple[Skeleton, np.ndarray, np.ndarray, np.ndarray]:
    """Hip -> knee -> ankle -> toe: a thigh of radius 0.08 with 6 rings, a shin of 0.05 with
    24 rings (the shin outnumbers the thigh, as on many real rigs), each ring weighted to its
    bone; ``blend`` of the weight of the rings nearest the knee goes to the other bone."""
    skeleton = chain_skeleton(["UpLeg", "Leg", "Foot", "Toe"], [-1, 0, 1, 2],
                              [(0, 0, 1.0), (0, 0, 0.55), (0, 0, 0.1), (0, 0.12, 0.03)])
    thigh = ring_points((0, 0, 1.0), (0, 0, 0.55), 0.08, 6)
    shin = ring_points((0, 0, 0.55), (0, 0, 0.1), 0.05, 24)
    pts = np.concatenate([thigh, shin])
    idx = np.zeros((len(pts), 2), dtype=np.int32)
    wts = np.zeros((len(pts), 2))
    n_thigh = len(thigh)
    idx[:n_thigh] = [0, 1]
    idx[n_thigh:] = [1, 0]
    wts[:, 0] = 1.0
    near_knee = np.abs(pts[:, 2] - 0.55) < 0.05
    wts[near_knee, 0] = 1.0 - blend
    wts[near_knee, 1] = blend
    return skeleton, pts, idx, wts


@pytest.mark.parametrize("blend", [0.0, 0.3])
def test_thigh_measures_the_thigh_not_the_shin(blend: float) -> None:
    skeleton, pts, idx, wts = _leg(blend)
    parts = [PartSpec("Thigh", 0, 1), PartSpec("Shin", 1, 2)]
    fits, issues = fit_parts(pts, idx, wts, skeleton, parts)
    assert issues == [] and [f.part for f in fits] == ["Thigh", "Shin"]
    assert fits[0].radius == pytest.approx(0.08, rel=1e-9)
    assert fits[1].radius == pytest.approx(0.05, rel=1e-9)
    assert fits[0].vertex_count == 72  # the thigh's own 6 rings, no shin vertex
    # The seed's rule takes the shin into the thigh part: the median is a shin vertex's
    # distance to the knee, far from the thigh's surface.
    seed, _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("Thigh", 0, 1, membership="seed")])
    assert seed[0].vertex_count == len(pts)
    assert seed[0].radius > 1.5 * 0.08


@pytest.mark.parametrize("blend", [0.0, 0.3, 0.5])
def test_true_radius_of_every_synthetic_segment(blend: float) -> None:
    synth = make_humanoid(blend=blend, frames=0)
    skel = synth.rig.skeleton
    parts = [PartSpec(b, skel.index(P + b), skel.index(P + end)) for b, (end, _, _) in
             _SEGMENTS.items()]
    fits, issues = fit_rig(synth.rig, parts)
    assert issues == [] and len(fits) == len(parts)
    for fit in fits:
        assert fit.spec.membership == "segment"
        assert fit.radius == pytest.approx(synth.radii[P + fit.part], rel=1e-12), fit.part
        assert fit.issues == [], fit.part


def test_tail_vertices_count_only_inside_the_segment() -> None:
    """Blend-zone vertices the tail bone dominates before the joint are the part's; the tail
    bone's vertices beyond the joint are not."""
    skeleton = chain_skeleton(["a", "b", "c"], [-1, 0, 1], [(0, 0, 0), (0, 0, 10), (0, 0, 20)])
    pts = np.array([[1.0, 0, 2], [1.0, 0, 5], [0, 1.0, 8],   # head's own, at 1
                    [1.0, 0, 9.5],                          # tail-dominant before the joint
                    [3.0, 0, 12], [3.0, 0, 15]])            # tail's own, beyond the joint
    idx = np.array([[0, 1]] * 3 + [[1, 0]] * 3, dtype=np.int32)
    wts = np.array([[1.0, 0.0]] * 3 + [[0.6, 0.4]] + [[1.0, 0.0]] * 2)
    fits, _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("p", 0, 1)],
                        FitOptions(min_vertices=1, keep_members=True))
    assert sorted(np.asarray(fits[0].member_vertices).tolist()) == [0, 1, 2, 3]
    assert fits[0].radius == pytest.approx(1.0)


def test_mirror_plane_ties_go_to_both_sides() -> None:
    """A vertex on the mirror plane weighted equally (up to float noise) to the left and the
    right bone is a member of both parts: the radii stay equal. ``dominant`` gives every
    such vertex to the lower joint index, so the left part is bigger."""
    skeleton = chain_skeleton(["Spine", "L", "LTip", "R", "RTip"], [-1, 0, 1, 0, 3],
                              [(0, 0, 0), (0, 1, 0), (0, 2, 0), (0, -1, 0), (0, -2, 0)])
    left = ring_points((0, 1, 0), (0, 2, 0), 0.2, 4)
    right = left * [1, -1, 1]
    tie = np.array([[0.0, 0.0, float(z)] for z in np.linspace(-0.3, 0.3, 8)])  # on x = y = 0
    pts = np.concatenate([left, right, tie])
    idx = np.concatenate([np.tile([1, 3], (len(left), 1)), np.tile([3, 1], (len(right), 1)),
                          np.tile([1, 3], (len(tie), 1))]).astype(np.int32)
    wts = np.concatenate([np.tile([1.0, 0.0], (2 * len(left), 1)),
                          np.tile([0.5 + 1e-7, 0.5 - 1e-7], (len(tie), 1))])
    parts = [PartSpec("Left", 1, 2), PartSpec("Right", 3, 4)]
    fits, _ = fit_parts(pts, idx, wts, skeleton, parts, FitOptions(keep_members=True))
    assert fits[0].vertex_count == fits[1].vertex_count == len(left) + len(tie)
    assert fits[0].radius == pytest.approx(fits[1].radius, rel=1e-12)
    dom, _ = fit_parts(pts, idx, wts, skeleton,
                       [PartSpec(p.name, p.head, p.tail, membership="dominant") for p in parts])
    assert dom[0].vertex_count == len(left) + len(tie) and dom[1].vertex_count == len(right)


# --------------------------------------------------------------------------------------------
# Fallbacks: never empty where the seed's rule has vertices
# --------------------------------------------------------------------------------------------


def _shoulder_rig() -> tuple[Skeleton, np.ndarray, np.ndarray, np.ndarray]:
    """Chest -> Shoulder -> Arm -> Hand. The shoulder bone is never any vertex's strongest
    influence (as on Mixamo rigs): 10 vertices around it are 0.7 chest + 0.3 shoulder; the
    arm's 48 are the arm's."""
    skeleton = chain_skeleton(["Chest", "Shoulder", "Arm", "Hand"], [-1, 0, 1, 2],
                              [(0, 0, 0), (0.05, 0, 0), (0.18, 0, 0), (0.46, 0, 0)])
    around = ring_points((0.05, 0, 0), (0.18, 0, 0), 0.06, 1, sides=10)
    arm = ring_points((0.18, 0, 0), (0.46, 0, 0), 0.05, 4)
    pts = np.concatenate([around, arm])
    idx = np.concatenate([np.tile([0, 1], (len(around), 1)),
                          np.tile([2, 0], (len(arm), 1))]).astype(np.int32)
    wts = np.concatenate([np.tile([0.7, 0.3], (len(around), 1)),
                          np.tile([1.0, 0.0], (len(arm), 1))])
    return skeleton, pts, idx, wts


def test_a_bone_that_is_nobodys_strongest_widens_to_kept_influences() -> None:
    skeleton, pts, idx, wts = _shoulder_rig()
    fits, issues = fit_parts(pts, idx, wts, skeleton, [PartSpec("Shoulder", 1, 2)],
                             FitOptions(keep_members=True))
    assert issues == []
    fit = fits[0]
    assert sorted(np.asarray(fit.member_vertices).tolist()) == list(range(10))  # not the arm beyond
    assert fit.radius == pytest.approx(0.06, rel=1e-9)
    fallback = [i for i in fit.issues if i.code == "FIT_MEMBERSHIP_FALLBACK"]
    assert len(fallback) == 1 and fallback[0].severity.value == "info"
    assert fallback[0].args == {"part": "Shoulder", "count": 0, "minimum": 8,
                                "rule": "kept-influence", "members": 10}
    assert fallback[0].pointer == "part Shoulder"
    # dominant leaves it empty; the seed takes the whole arm too.
    _, dom_issues = fit_parts(pts, idx, wts, skeleton,
                              [PartSpec("Shoulder", 1, 2, membership="dominant")])
    assert [i.code for i in dom_issues] == ["FIT_NO_VERTICES"]
    seed, _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("Shoulder", 1, 2, membership="seed")])
    assert seed[0].vertex_count == len(pts)


def test_a_part_with_only_tail_vertices_beyond_its_end_takes_the_seeds() -> None:
    """Nothing of the part's own: the seed's members, said so, rather than no collider."""
    skeleton, pts, idx, wts = _shoulder_rig()
    only_arm = slice(10, None)
    pts, idx, wts = pts[only_arm], idx[only_arm], wts[only_arm]
    fits, issues = fit_parts(pts, idx, wts, skeleton, [PartSpec("Shoulder", 1, 2)],
                             FitOptions(keep_members=True))
    assert issues == [] and fits[0].vertex_count == len(pts)
    (fallback,) = [i for i in fits[0].issues if i.code == "FIT_MEMBERSHIP_FALLBACK"]
    assert fallback.args["rule"] == "seed" and fallback.args["members"] == len(pts)
    assert "fitted with seed membership" in fallback.message


def test_min_vertices_zero_still_never_leaves_a_part_empty() -> None:
    skeleton, pts, idx, wts = _shoulder_rig()
    fits, issues = fit_parts(pts, idx, wts, skeleton, [PartSpec("Shoulder", 1, 2)],
                             FitOptions(min_vertices=0))
    assert issues == [] and fits[0].vertex_count == 10


def test_min_weight_applies_to_every_step() -> None:
    skeleton, pts, idx, wts = _shoulder_rig()
    # The shoulder's weight 0.3 passes 0.25: the widened members are its 10 vertices.
    fits, _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("Shoulder", 1, 2, min_weight=0.25)])
    assert fits[0].vertex_count == 10
    # Not 0.35: only the seed's rule with the same threshold has vertices (the arm's, by
    # the tail), so those, as the seed would.
    fits, _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("Shoulder", 1, 2, min_weight=0.35)])
    assert fits[0].vertex_count == 48
    assert [i.args["rule"] for i in fits[0].issues if i.code == "FIT_MEMBERSHIP_FALLBACK"] == [
        "seed"]
    # Nothing at all passes 1.0 on the shoulder or the arm's blend: no collider, as the seed.
    _, issues = fit_parts(pts[:10], idx[:10], wts[:10], skeleton,
                          [PartSpec("Shoulder", 1, 2, min_weight=0.35)])
    assert [i.code for i in issues] == ["FIT_NO_VERTICES"]


# --------------------------------------------------------------------------------------------
# The seed's rule stays reproducible
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("blend", [0.0, 0.3])
def test_seed_membership_is_the_seed_port_exactly(blend: float) -> None:
    """``seed`` with the default FitOptions: the port's radius and sample count (its
    counting and upper median are part of the rule, whatever FitOptions say)."""
    rig = make_humanoid(blend=blend, frames=0).rig
    skel = rig.skeleton
    parts = [PartSpec(b, skel.index(P + b), skel.index(P + e), membership="seed")
             for b, (e, _, _) in _SEGMENTS.items()]
    port = seed_port.fit(seed_port.prepare(rig),
                         [(p.name, skel.names[p.head], skel.names[p.tail]) for p in parts])
    fits, _ = fit_rig(rig, parts)
    for fit in fits:
        radius, samples = port[fit.part]
        assert fit.sample_count == samples, fit.part
        assert fit.radius == pytest.approx(radius, rel=1e-12), fit.part
    # `any` is the same members, counted once per vertex.
    anys, _ = fit_rig(rig, [PartSpec(p.name, p.head, p.tail, membership="any") for p in parts])
    assert all(a.vertex_count == f.vertex_count for a, f in zip(anys, fits, strict=True))
    if blend:
        assert any(a.sample_count < f.sample_count for a, f in zip(anys, fits, strict=True))


SEED_SHEET_ROWS = [line for line in (ROOT / "profiles" / "mixamo.csv").read_text().splitlines()
                   if line and not line.startswith("#")][1:]


def seed_sheet(folder: Path) -> Path:
    """The Mixamo profile in the seed's own export layout (``Type:`` cell, ``0`` padding)."""
    path = folder / "seed_sheet.csv"
    path.write_text("Part Name,HeadBone,TailBone,,Type:,Humanoid\n" + "\n".join(SEED_SHEET_ROWS)
                    + "\n0,0,0\n0,0,0\n")
    return path


def seed_deviations(rig: Rig, fits: Sequence[Any]) -> dict[str, tuple[float, float]]:
    """part -> (relative radius difference, relative length difference) against the port."""
    rows = [tuple(r.split(",")[:3]) for r in SEED_SHEET_ROWS]
    port = seed_port.fit(seed_port.prepare(rig), rows)
    positions = dict(zip(rig.skeleton.names, rig.skeleton.bind_positions(), strict=True))
    out = {}
    for fit in fits:
        _, head, tail = next(r for r in rows if r[0] == fit.part)
        radius, _ = port[fit.part]
        length = float(np.linalg.norm(positions[tail] - positions[head]))
        out[fit.part] = (fit.radius / radius - 1, fit.spine_length / length - 1)
    return out


@pytest.mark.shared
def test_seed_sheet_on_ybot_reproduces_the_seed_within_3_percent(tmp_path: Path) -> None:
    """The seed-compatibility check: a seed-format profile with ``--membership seed``, through
    the whole CLI, gives every part's radius and length within 3 % of the port's."""
    from worker.cli.program import main

    rig_path = shared_rig("mixamo_ybot.fbx")
    with pytest.raises(SystemExit) as done:
        main(["fit", str(rig_path), "-o", str(tmp_path / "out"), "--profile",
              str(seed_sheet(tmp_path)), "--membership", "seed", "-q"])
    assert done.value.code == 0
    report = json.loads((tmp_path / "out" / "mixamo_ybot" / "report.json").read_text())
    assert report["options"]["membership"] == "seed"
    assert {c["membership"] for c in report["colliders"]} == {"seed"}
    assert len(report["colliders"]) == len(SEED_SHEET_ROWS)
    rig = load_normalized(rig_path)

    class Reported:
        def __init__(self, c: dict) -> None:
            self.part, self.radius, self.spine_length = c["part"], c["radius"], c["height"]

    deviations = seed_deviations(rig, [Reported(c) for c in report["colliders"]])
    worst = max(max(abs(r), abs(h)) for r, h in deviations.values())
    assert worst < 0.03, deviations


# --------------------------------------------------------------------------------------------
# Where the rule comes from: profile column > --membership > default
# --------------------------------------------------------------------------------------------


def _synthetic_input(folder: Path) -> Path:
    from worker.usd.skel import write_rig

    path = folder / "synthetic_humanoid.usda"
    write_rig(make_humanoid(frames=0).rig, path)
    return path


def _profile_with_column(folder: Path) -> Path:
    path = folder / "mixed.csv"
    path.write_text("# type: Humanoid\nPart Name,HeadBone,TailBone,Membership\n"
                    f"LeftArm,{P}LeftArm,{P}LeftForeArm,dominant\n"
                    f"RightArm,{P}RightArm,{P}RightForeArm,\n"
                    f"LeftHips,{P}LeftUpLeg,{P}LeftLeg,any\n")
    return path


@pytest.mark.parametrize(("flag", "expected"), [
    (None, {"LeftArm": "dominant", "RightArm": "segment", "LeftHips": "any"}),
    ("seed", {"LeftArm": "dominant", "RightArm": "seed", "LeftHips": "any"}),
])
def test_profile_column_wins_over_the_option(tmp_path: Path, flag: Membership | None,
                                             expected: dict[str, str]) -> None:
    rig = load_normalized(_synthetic_input(tmp_path))
    request = FitRequest(tmp_path / "x.usda", tmp_path / "out",
                         profile=str(_profile_with_column(tmp_path)), membership=flag)
    parts, _, _ = resolve_parts(rig, request)
    assert {p.name: p.membership for p in parts} == expected


def test_option_reaches_auto_bones_parts_and_the_report(tmp_path: Path) -> None:
    source = _synthetic_input(tmp_path)
    rig = load_normalized(source)
    default, _, _ = resolve_parts(rig, FitRequest(source, tmp_path / "o", profile="auto-bones"))
    assert {p.membership for p in default} == {"dominant"}
    seeded, _, _ = resolve_parts(rig, FitRequest(source, tmp_path / "o", profile="auto-bones",
                                                 membership="seed"))
    assert {p.membership for p in seeded} == {"seed"}
    result = fit_asset(FitRequest(source, tmp_path / "a", membership="seed", previews=False))
    assert result.report.options.membership == "seed"
    assert {c.membership for c in result.report.colliders} == {"seed"}
    plain = fit_asset(FitRequest(source, tmp_path / "b", previews=False))
    assert plain.report.options.membership is None
    assert {c.membership for c in plain.report.colliders} == {"segment"}


def test_cli_refuses_an_unknown_membership(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    from worker.cli.program import main

    with pytest.raises(SystemExit) as done:
        main(["fit", str(tmp_path / "none.fbx"), "-o", str(tmp_path), "--membership", "most"])
    assert done.value.code == 2
    err = capsys.readouterr().err
    assert "JOB_BAD_REQUEST" in err and "--membership must be one of" in err


def test_job_option_membership() -> None:
    assert JobOptions().membership is None
    assert JobOptions(membership="seed").membership == "seed"
    with pytest.raises(ValidationError):
        JobOptions(membership="most")  # type: ignore[arg-type]


def test_job_option_membership_reaches_the_fit(tmp_path: Path, redis_base_url: str) -> None:
    """Through a real Redis and the job runner, as a check-in would: the report says which
    rule was asked for, every collider was fitted with it."""
    from tests.queue_support import flush_db
    from worker.config import load_settings
    from worker.contracts.jobs import JobRequest, JobState, JobStatus
    from worker.jobs.runner import RunContext, run_job
    from worker.jobs.store import JobStore
    from worker.jobs.submit import submit

    source = _synthetic_input(tmp_path)
    url = f"{redis_base_url}/7"
    flush_db(url)
    settings = load_settings({"CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT":
                              str(tmp_path / "out"), "CAPFIT_QUEUE": "q-membership"})
    store = JobStore.from_url(settings.store_url)
    request = JobRequest.model_validate({"input": str(source),
                                         "options": {"membership": "seed"}})
    queued: list[JobStatus] = []
    job = submit(request, settings, store, queued.append, confine=False).status
    done = run_job(job.id, queued[0].model_dump(mode="json"),
                   RunContext(settings=settings, store=store))
    flush_db(url)
    assert done.state is JobState.SUCCEEDED, done.issues
    assert done.output is not None
    report = json.loads(Path(done.output.report).read_text())
    assert report["options"]["membership"] == "seed"
    assert report["colliders"] and {c["membership"] for c in report["colliders"]} == {"seed"}


# --------------------------------------------------------------------------------------------
# Real rigs: never emptier than the seed, mirrored parts mirrored
# --------------------------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.parametrize("name", ["mixamo_ybot.fbx", "mixamo_Michelle.glb", "mannequiny.glb",
                                  "quaternius_AnimatedHuman.fbx", "Fox.glb",
                                  "ufbx_maya_kenney_character_7700_binary.fbx",
                                  "AnimLabSimpleMale.fbx", "quaternius_Stegosaurus.fbx"])
def test_segment_fills_every_part_the_seed_fills(name: str) -> None:
    rig = load_normalized(shared_rig(name))
    parts, _, _ = resolve_parts(rig, FitRequest(Path(name), Path("/nonexistent")))
    profile_parts = [PartSpec(p.name, p.head, p.tail, extra_joints=p.extra_joints,
                              tail_point=p.tail_point) for p in parts]
    seed, _ = fit_rig(rig, [PartSpec(p.name, p.head, p.tail, membership="seed",
                                     extra_joints=p.extra_joints, tail_point=p.tail_point)
                            for p in parts])
    ours, issues = fit_rig(rig, profile_parts)
    assert {f.part for f in seed} <= {f.part for f in ours}, [i.line() for i in issues]
    by = {f.part: f for f in ours}
    # A thigh never takes the shin: its radius stays near or below the seed's on every
    # humanoid leg (the seed's median takes the shin: 1.5-3x the thigh on low-poly legs; the
    # area-weighted median of the thigh's own flesh is at most a few % above it: ybot +3.5 %).
    for f in seed:
        if f.part in ("LeftHips", "RightHips"):
            assert by[f.part].radius <= f.radius * 1.05, f.part
