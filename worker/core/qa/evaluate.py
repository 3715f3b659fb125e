"""The QA entry point, :func:`evaluate`: every metric of a fitted character and the ``QA_``
issues its thresholds raise (definitions: :mod:`worker.core.qa`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from worker.core.fitting import CapsuleFit
from worker.core.geometry import capsule_endpoints, capsule_volume
from worker.core.precision import stored_animations
from worker.core.qa.blas import single_thread_blas
from worker.core.qa.coverage import surface_outside, worst_key
from worker.core.qa.motion import animation_qa
from worker.core.qa.overlaps import non_adjacent_pairs, overlap_depths
from worker.core.qa.plausibility import plausibility
from worker.core.qa.results import (
    ClipResult,
    MissingPart,
    Outside,
    Overlap,
    PartQA,
    QAResult,
    SamplingUsed,
    SeverityName,
    Symmetry,
    VolumeResult,
)
from worker.core.qa.settings import QASampling, QASettings
from worker.core.qa.sides import is_left, mirror_name
from worker.core.qa.volume import ENCLOSED_MIN, bind_solids
from worker.core.rig import Animation, Rig
from worker.issues import Issue, Severity, issue


def _severity_name(sev: Severity | None) -> SeverityName:
    if sev is Severity.ERROR:
        return "error"
    if sev is Severity.WARNING:
        return "warning"
    return "ok"


def evaluate(rig: Rig, fits: Sequence[CapsuleFit], settings: QASettings | None = None, *,
             animations: Sequence[Animation] | None = None,
             requested: Sequence[str] = (), required: Sequence[str] = (),
             missing_reasons: Mapping[str, str] | None = None,
             inside_tolerance: float = 1e-9, volume: bool = True,
             sampling: QASampling | None = None) -> QAResult:
    """Every QA metric of a fitted character, and the ``QA_`` issues its thresholds raise.

    Parameters
    ----------
    rig : Rig
    fits : sequence of CapsuleFit
        With ``member_vertices`` (``FitOptions.keep_members``) for the animation figures; a
        fit without them gets bind figures only.
    settings : QASettings, optional
    animations : sequence of Animation, optional
        The clips as stored (default: :func:`~worker.core.precision.stored_animations`).
    requested : sequence of str
        Parts the profile asked for (after overrides; deleted parts left out).
    required : sequence of str
        Required parts of the character type (not deleted by overrides).
    missing_reasons : mapping, optional
        Part -> the code of the issue that explains why it has no collider.
    inside_tolerance : float
        As :attr:`FitOptions.inside_tolerance`.
    volume : bool
        Measure the mesh volume.
    sampling : QASampling, optional
        How much of the animation work is sampled (default :class:`QASampling`;
        :meth:`QASampling.full` for none).

    Returns
    -------
    QAResult
        Issue pointers are ``part <name>`` (two parts: ``part A, part B``).
    """
    with single_thread_blas():
        return _evaluate(rig, fits, settings, animations=animations, requested=requested,
                         required=required, missing_reasons=missing_reasons,
                         inside_tolerance=inside_tolerance, volume=volume, sampling=sampling)


def _evaluate(rig: Rig, fits: Sequence[CapsuleFit], settings: QASettings | None = None, *,
              animations: Sequence[Animation] | None = None,
              requested: Sequence[str] = (), required: Sequence[str] = (),
              missing_reasons: Mapping[str, str] | None = None,
              inside_tolerance: float = 1e-9, volume: bool = True,
              sampling: QASampling | None = None) -> QAResult:
    """The body of :func:`evaluate`."""
    cfg = settings or QASettings()
    base = cfg.base
    bind_points = [m.bind_points() for m in rig.meshes]  # once: QA's steps all need them
    all_points = np.concatenate(bind_points) if bind_points else np.zeros((0, 3))
    names = [f.part for f in fits]
    radii = np.array([f.radius for f in fits], dtype=np.float64)
    lengths = np.array([f.spine_length for f in fits], dtype=np.float64)
    parents = np.asarray(rig.skeleton.parents)
    issues: list[Issue] = []
    concerns: dict[str, list[Issue]] = {n: list(f.issues) for n, f in zip(names, fits, strict=True)}

    def add(item: Issue, *parts: str) -> None:
        issues.append(item)
        for p in parts:
            concerns.setdefault(p, []).append(item)

    # --- bind pose: coverage ----------------------------------------------------------------
    parts: list[PartQA] = []
    for f in fits:
        bind = (Outside(f.inside_fraction, f.outside_p50, f.outside_p90, f.outside_max, f.radius)
                if f.surface is None else surface_outside(f, all_points, inside_tolerance))
        parts.append(PartQA(f.part, f.vertex_count, bind, None,
                            surface_samples=None if f.surface is None else len(f.surface)))
        lim = cfg.of(f.part)
        pointer = f"part {f.part}"
        if bind.inside_fraction < lim.miss_inside_fraction_max and \
                bind.p50_rel > lim.miss_outside_p50_rel_min:
            add(issue("QA_CAPSULE_MISSES_PART", pointer, part=f.part,
                      inside=f"{bind.inside_fraction:.0%}", p50_rel=f"{bind.p50_rel:.2f}"), f.part)
            continue
        if bind.inside_fraction < lim.inside_fraction_min:
            add(issue("QA_LOW_COVERAGE", pointer, part=f.part, inside=f"{bind.inside_fraction:.0%}",
                      minimum=f"{lim.inside_fraction_min:.0%}"), f.part)
        if bind.p90_rel > lim.outside_p90_rel_max:
            add(issue("QA_OUTSIDE_FAR", pointer, part=f.part, p90_rel=f"{bind.p90_rel:.2f}",
                      maximum=f"{lim.outside_p90_rel_max:g}"), f.part)

    # --- bind pose: overlaps ----------------------------------------------------------------
    pairs = non_adjacent_pairs(fits, parents) if fits else np.zeros((0, 2), dtype=np.int64)
    overlaps: list[Overlap] = []
    if len(fits) and len(pairs):
        placements = np.stack([f.bind_transform for f in fits])
        start, end = capsule_endpoints(placements, lengths)
        depth, rel = overlap_depths(start, end, radii, pairs)
        for q in np.argsort(-rel, kind="stable"):
            if depth[q] <= 0:
                break
            i, k = (int(x) for x in pairs[q])
            ov = Overlap(names[i], names[k], float(depth[q]), float(rel[q]))
            overlaps.append(ov)
            for me in (i, k):
                if parts[me].bind_overlap is None:
                    other = names[k] if me == i else names[i]
                    parts[me].bind_overlap = Overlap(names[me], other, ov.depth, ov.rel)
            limit = max(cfg.of(names[i]).overlap_rel_max, cfg.of(names[k]).overlap_rel_max)
            if ov.rel > limit:
                add(issue("QA_OVERLAP", f"part {names[i]}, part {names[k]}", part=names[i],
                          other=names[k], depth_rel=f"{ov.rel:.2f}", maximum=f"{limit:g}"),
                    *_blamed(names[i], names[k], radii[i], radii[k]))

    # --- animation ----------------------------------------------------------------------------
    clips: list[ClipResult] = []
    anims = list(stored_animations(rig) if animations is None else animations)
    with_members = [i for i, f in enumerate(fits) if f.member_vertices is not None
                    and len(f.member_vertices)]
    used: SamplingUsed | None = None
    if anims and fits:
        clips, used = animation_qa(rig, fits, anims, cfg, pairs, with_members, inside_tolerance,
                                    sampling or QASampling(), all_points)
        anim_overlap: dict[tuple[str, str], Overlap] = {}
        for clip in clips:
            for cp in clip.parts:
                pq = parts[names.index(cp.part)]
                if pq.animation is None or worst_key(cp.outside) > worst_key(
                        pq.animation.outside):
                    pq.animation, pq.animation_clip = cp, clip.name
        for pq in parts:
            if pq.animation is None:
                continue
            lim = cfg.of(pq.part)
            growth = pq.animation.outside.p90_rel - pq.bind.p90_rel
            if growth > lim.animation_outside_growth_max:
                add(issue("QA_ANIMATION_OUTSIDE", f"part {pq.part}", part=pq.part,
                          clip=pq.animation_clip, frame=f"{pq.animation.frame:g}",
                          p90_rel=f"{pq.animation.outside.p90_rel:.2f}",
                          bind_p90_rel=f"{pq.bind.p90_rel:.2f}",
                          maximum=f"{lim.animation_outside_growth_max:g}"), pq.part)
        for clip in clips:
            for ov in clip.overlaps:
                key = (ov.a, ov.b)
                if key not in anim_overlap or ov.rel > anim_overlap[key].rel:
                    anim_overlap[key] = ov
        at_bind = {(i.args["part"], i.args["other"]) for i in issues if i.code == "QA_OVERLAP"}
        for (a, b), ov in sorted(anim_overlap.items(), key=lambda kv: -kv[1].rel):
            limit = max(cfg.of(a).animation_overlap_rel_max, cfg.of(b).animation_overlap_rel_max)
            if ov.rel > limit and (a, b) not in at_bind:
                add(issue("QA_ANIMATION_OVERLAP", f"part {a}, part {b}", part=a, other=b,
                          clip=ov.clip, frame=f"{ov.frame:g}", depth_rel=f"{ov.rel:.2f}",
                          maximum=f"{limit:g}"),
                    *_blamed(a, b, radii[names.index(a)], radii[names.index(b)]))

    # --- symmetry -----------------------------------------------------------------------------
    symmetry: list[Symmetry] = []
    asymmetric: list[tuple[Issue, str, str]] = []  # blamed at the end (see below)
    by_name = {f.part: f for f in fits}
    for f in fits:
        twin = mirror_name(f.part)
        if twin is None or twin not in by_name or not is_left(f.part):
            continue
        g = by_name[twin]
        length_ratio = (None if f.spine_length == 0 and g.spine_length == 0 else
                        (f.spine_length / g.spine_length if g.spine_length > 0 else math.inf))
        sym = Symmetry(f.part, g.part, f.radius / g.radius, length_ratio)
        symmetry.append(sym)
        worst = max(_spread(sym.radius_ratio), _spread(sym.length_ratio))
        if worst > base.symmetry_ratio_max:
            item = issue("QA_ASYMMETRIC", f"part {f.part}, part {g.part}", part=f.part,
                         other=g.part, radius_ratio=f"{sym.radius_ratio:.3f}",
                         length_ratio="-" if length_ratio is None else f"{length_ratio:.3f}",
                         maximum=f"{base.symmetry_ratio_max:g}")
            add(item)
            asymmetric.append((item, f.part, g.part))

    # --- missing parts ------------------------------------------------------------------------
    missing: list[MissingPart] = []
    reasons = dict(missing_reasons or {})
    fitted = set(names)
    wanted = list(dict.fromkeys([*requested, *required]))
    for part in wanted:
        if part not in fitted:
            why = reasons.get(part) or ("not in the profile" if part not in requested
                                        else "no collider")
            missing.append(MissingPart(part, why, part in required))
    listed = {m.part for m in missing} | fitted | set(wanted)
    for f in fits:
        twin = mirror_name(f.part)
        if twin is not None and twin not in listed:
            listed.add(twin)
            missing.append(MissingPart(twin, f"mirror of {f.part} is not in the profile", False))
    for m in missing:
        add(issue("QA_MISSING_PART", f"part {m.part}", part=m.part, why=m.reason))

    # --- volume -------------------------------------------------------------------------------
    vol: VolumeResult | None = None
    if volume and fits and rig.meshes:
        start, end = capsule_endpoints(np.stack([f.bind_transform for f in fits]), lengths)
        solids = bind_solids(rig, start, end, radii, (sampling or QASampling()).surface_triangles,
                         bind_points)
        mv = solids.mesh
        vol = VolumeResult(float(capsule_volume(radii, lengths).sum()), solids.union, mv)
        if not mv.encloses:
            add(issue("QA_NO_ENCLOSED_VOLUME", "",
                      share=f"{mv.beyond_surface or 0.0:.1%}", minimum=f"{ENCLOSED_MIN:.0%}"))
        for pq, share in zip(parts, solids.outside, strict=True):
            pq.outside_mesh = share
            lim = cfg.of(pq.part)
            if share is not None and share > lim.capsule_outside_mesh_max and mv.encloses:
                add(issue("QA_CAPSULE_OUTSIDE_MESH", f"part {pq.part}", part=pq.part,
                          share=f"{share:.0%}", maximum=f"{lim.capsule_outside_mesh_max:.0%}"),
                    pq.part)
        if mv.method == "voxel":
            why = (f"{len(rig.meshes)} meshes (their union)" if len(rig.meshes) > 1
                   else f"mesh '{rig.meshes[0].name}' is not closed")
            add(issue("QA_VOLUME_ESTIMATED", "", why=why,
                      pitch=f"{mv.pitch * rig.meters_per_unit:.4g}"))
        if (mv.volume > 0 and mv.encloses
                and not base.volume_ratio_min <= vol.ratio <= base.volume_ratio_max):
            add(issue("QA_VOLUME_RATIO", "", ratio=f"{vol.ratio:.2f}",
                      minimum=f"{base.volume_ratio_min:g}", maximum=f"{base.volume_ratio_max:g}"))

    # --- plausibility: size, orientation, capsules against the body ------------------------
    figures, found = plausibility(rig, fits, cfg, all_points)
    for item, blamed in found:
        add(item, *([blamed] if blamed else []))

    # An asymmetric pair counts against the side that has other findings (its own problem
    # explains the difference), against both when neither or both have.
    for item, left, right in asymmetric:
        flagged = [p for p in (left, right)
                   if any(i.severity is not Severity.INFO for i in concerns.get(p, []))]
        for p in flagged if len(flagged) == 1 else (left, right):
            concerns.setdefault(p, []).append(item)

    for pq in parts:
        worst_sev = max((i.severity for i in concerns.get(pq.part, [])), key=lambda s: s.rank,
                        default=None)
        pq.severity = _severity_name(worst_sev)
        pq.codes = list(dict.fromkeys(i.code for i in concerns.get(pq.part, [])
                                      if i.severity is not Severity.INFO))
    return QAResult(cfg, parts, overlaps, clips, symmetry, missing, vol, issues, figures, used)


def _blamed(a: str, b: str, radius_a: float, radius_b: float) -> tuple[str, ...]:
    """The collider an overlap counts against: the larger one (a capsule swallowing a
    non-adjacent neighbour is usually the one that is too fat); both when the radii are
    within 5 % of each other."""
    if radius_a > 1.05 * radius_b:
        return (a,)
    if radius_b > 1.05 * radius_a:
        return (b,)
    return (a, b)


def _spread(ratio: float | None) -> float:
    """max(ratio, 1/ratio): how far a ratio is from 1, either way."""
    if ratio is None:
        return 1.0
    if ratio <= 0 or not math.isfinite(ratio):
        return math.inf
    return max(ratio, 1.0 / ratio)
