"""QA results (:class:`worker.core.qa.results.QAResult`, rig units) -> report models (metres)."""

from __future__ import annotations

from dataclasses import asdict

from worker.core.qa.results import ClipPart, Outside, Overlap, PartQA, QAResult
from worker.models import (
    BodyQA,
    ClipColliderQA,
    ClipQA,
    ColliderQA,
    FrameOutsideQA,
    MissingPartQA,
    OutsideQA,
    OverlapQA,
    QAReport,
    SamplingQA,
    SpineQA,
    SymmetryQA,
    VolumeQA,
)


def _outside(o: Outside, mpu: float) -> dict[str, float]:
    return {"inside_fraction": o.inside_fraction, "outside_p50_m": o.p50 * mpu,
            "outside_p90_m": o.p90 * mpu, "outside_max_m": o.max * mpu,
            "outside_p50_rel": o.p50_rel, "outside_p90_rel": o.p90_rel,
            "outside_max_rel": o.max_rel}


def _overlap(o: Overlap, mpu: float) -> OverlapQA:
    return OverlapQA(part=o.a, other=o.b, depth_m=o.depth * mpu, depth_rel=o.rel, clip=o.clip,
                     frame=o.frame)


def _frame(cp: ClipPart, clip: str, mpu: float) -> FrameOutsideQA:
    return FrameOutsideQA(clip=clip, frame=cp.frame, **_outside(cp.outside, mpu))


def collider_qa(part: PartQA, mpu: float) -> ColliderQA:
    return ColliderQA(
        severity=part.severity, codes=part.codes, vertex_count=part.vertex_count,
        surface_samples=part.surface_samples, bind=OutsideQA(**_outside(part.bind, mpu)),
        outside_mesh_fraction=part.outside_mesh,
        bind_overlap=_overlap(part.bind_overlap, mpu) if part.bind_overlap else None,
        animation=(_frame(part.animation, part.animation_clip or "", mpu)
                   if part.animation is not None else None))


def collider_qa_models(result: QAResult, mpu: float) -> dict[str, ColliderQA]:
    """Part name -> its ``colliders[].qa`` block."""
    return {p.part: collider_qa(p, mpu) for p in result.parts}


def qa_report_model(result: QAResult, mpu: float) -> QAReport:
    """The top-level ``qa`` block."""
    base = asdict(result.settings.base)
    part_limits = {
        part: {k: v for k, v in asdict(limits).items() if v != base[k]}
        for part, limits in result.settings.parts.items()}
    clips = [ClipQA(
        name=c.name, frames=c.frame_count, sampled_frames=c.sampled_frames,
        colliders=[ClipColliderQA(part=cp.part, clip=c.name, frame=cp.frame,
                                  **_outside(cp.outside, mpu)) for cp in c.parts],
        overlaps=[_overlap(o, mpu) for o in c.overlaps],
        worst_overlap=_overlap(c.worst_overlap, mpu) if c.worst_overlap else None)
        for c in result.clips]
    volume = None
    if result.volume is not None and result.volume.mesh.volume > 0:
        v = result.volume
        cube = mpu ** 3
        volume = VolumeQA(colliders_m3=v.colliders * cube, union_m3=v.union * cube,
                          mesh_m3=v.mesh.volume * cube,
                          ratio=v.ratio, method=v.mesh.method,
                          voxel_pitch_m=v.mesh.pitch * mpu if v.mesh.method == "voxel" else None,
                          open_meshes=v.mesh.open_meshes, encloses_volume=v.mesh.encloses)
    body = None
    if result.plausibility is not None:
        b = result.plausibility
        sp = b.spine
        body = BodyQA(extents_m=list(b.extents), size_m=b.size, up_axis=b.up_axis, lying=b.lying,
                      spine=None if sp is None else SpineQA(
                          hips=sp.hips_name, chest=sp.chest_name, tilt_deg=sp.tilt,
                          limb_tilts_deg=sp.limb_tilts))
    return QAReport(
        severity=result.severity, severities=result.severities,
        thresholds={k: float(v) for k, v in base.items()}, part_thresholds=part_limits,
        bind_overlaps=[_overlap(o, mpu) for o in result.overlaps], clips=clips,
        symmetry=[SymmetryQA(left=s.left, right=s.right, radius_ratio=s.radius_ratio,
                             length_ratio=s.length_ratio) for s in result.symmetry],
        missing_parts=[MissingPartQA(part=m.part, reason=m.reason, required=m.required)
                       for m in result.missing],
        volume=volume, body=body, sampling=_sampling(result))


def _sampling(result: QAResult) -> SamplingQA | None:
    used = result.sampling
    if used is None:
        return None
    return SamplingQA(
        vertices_per_part=used.vertices_per_part, parts=used.parts,
        member_vertices=used.member_vertices, selection_vertices=used.selection_vertices,
        frames=used.frames, sampled_frames=used.sampled_frames,
        vertex_frames_full=used.vertex_frames_full,
        vertex_frames_skinned=used.vertex_frames_skinned, sampled=used.sampled,
        exact=used.exact)
