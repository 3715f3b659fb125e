"""``report.json`` of a fit (:class:`worker.contracts.report.FitReport`): what was fitted, how
well, and every issue.

Built as plain data conformed to the committed schema (:func:`worker.contracts.plain.conform`)
rather than as the pydantic models: a fit that only writes its report does not pay for
building them (``FitReport.model_validate`` of the result gives the model, the same payload).

Lengths of the rig are in stage units; the ``_m`` figures and the QA blocks are in metres (QA
results, :class:`worker.core.qa.results.QAResult`, are in rig units and converted here).
"""

from __future__ import annotations

from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from worker import __version__
from worker.contracts.plain import conform
from worker.core.clips import ClipChoice, default_first
from worker.core.fitting import CapsuleFit
from worker.core.qa.results import ClipPart, Outside, Overlap, PartQA, QAResult
from worker.core.rig import Rig
from worker.files import sha256_of
from worker.issues import Issue, has_errors

if TYPE_CHECKING:
    from worker.pipeline.write import WrittenLayers

REPORT_SCHEMA_FILE = "fit_report.schema.json"
"""The schema :func:`build_report`'s payload is conformed to (``FitReport``'s, in ``schemas/``)."""

Block = dict[str, Any]
"""One object of the report as plain data (the fields of its model)."""


def build_report(rig: Rig, asset_name: str, input_path: Path, destination: Path,
                 layers: WrittenLayers, fits: list[CapsuleFit], profile: Block,
                 options: Block, issues: list[Issue], timings: dict[str, float],
                 qa: QAResult | None = None, previews: dict[str, Path] | None = None,
                 clip_choice: ClipChoice | None = None) -> Block:
    """The report of a fit whose layers were written to ``layers``' folder and are published
    at ``destination`` (the paths in ``outputs`` are the published ones), as the plain
    ``FitReport`` payload (conformed to its schema: :func:`worker.contracts.plain.conform`).

    ``profile`` and ``options`` are the request's blocks as they go in the report
    (:func:`worker.pipeline.fit.request_reports`); ``timings`` in seconds per stage;
    ``previews``: view name -> PNG written beside the layers.
    """
    mpu = rig.meters_per_unit
    names = rig.skeleton.names
    collider_qa, qa_block = {}, None
    if qa is not None:
        collider_qa, qa_block = collider_qa_models(qa, mpu), qa_report_model(qa, mpu)
    colliders = []
    for fit, prim_path in zip(fits, layers.collider_paths, strict=True):
        axis = fit.bind_transform[:3, 2] / max(float(np.linalg.norm(fit.bind_transform[:3, 2])),
                                               1e-300)
        center = fit.bind_transform[:3, 3]
        spec = fit.spec
        colliders.append({
            "part": fit.part, "head_joint": names[fit.head], "tail_joint": names[fit.tail],
            "prim_path": prim_path, "radius": fit.radius, "height": fit.spine_length,
            "radius_m": fit.radius * mpu, "height_m": fit.spine_length * mpu,
            "center": (float(center[0]), float(center[1]), float(center[2])),
            "axis": (float(axis[0]), float(axis[1]), float(axis[2])),
            "vertex_count": fit.vertex_count,
            "surface_samples": None if fit.surface is None else len(fit.surface),
            "inside_fraction": fit.inside_fraction,
            "outside_p50": fit.outside_p50, "outside_p90": fit.outside_p90,
            "outside_max": fit.outside_max, "outside_p50_m": fit.outside_p50 * mpu,
            "outside_p90_m": fit.outside_p90 * mpu, "outside_max_m": fit.outside_max * mpu,
            "membership": spec.membership, "radius_mode": spec.radius_mode,
            "adjusted": (spec.radius_scale != 1.0 or spec.fixed_radius is not None
                         or any(spec.offset)),
            "split_of": spec.split_of, "qa": collider_qa.get(fit.part)})
    # rig.animations has the default clip first; clip_choice.clips are in file order.
    motions = default_first(list(clip_choice.clips), clip_choice.index) if clip_choice else []
    clips = [{"name": a.name, "fps": a.fps, "frames": a.frame_count,
              "prim_path": layers.animation_paths.get(a.name, ""),
              "default": n == 0,
              "static": motions[n].static if n < len(motions) else None,
              "motion": motions[n].motion if n < len(motions) else None}
             for n, a in enumerate(rig.animations)]
    rel = {k: str(v) for k, v in layers.baked_layers.items()}
    folder = destination
    return conform({
        "capfit_version": __version__,
        "asset": asset_name,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "input": {"path": str(input_path), "sha256": sha256_of(input_path),
                  "size_bytes": input_path.stat().st_size, "format": rig.source_format,
                  "source_application": rig.source_app},
        "stage": {"up_axis": "Z" if rig.up_axis == "Z" else "Y", "meters_per_unit": mpu,
                  "height": rig.height(), "joint_count": rig.skeleton.joint_count,
                  "mesh_count": len(rig.meshes),
                  "vertex_count": sum(m.vertex_count for m in rig.meshes), "clips": clips,
                  "default_clip": rig.animations[0].name if rig.animations else None,
                  "default_clip_reason": clip_choice.reason if clip_choice else ""},
        "profile": profile,
        "options": options,
        "colliders": colliders,
        "issues": [i.to_dict() for i in issues],
        "outputs": {
            "folder": str(folder),
            "root_layer": str(folder / layers.root_layer.name),
            "rig_layer": str(folder / layers.rig_layer.name),
            "colliders_layer": str(folder / layers.colliders_layer.name),
            "report": str(folder / "report.json"),
            "baked_layers": {k: str(folder / Path(v).relative_to(layers.root_layer.parent))
                             for k, v in rel.items()},
            "previews": {k: str(folder / Path(v).name) for k, v in (previews or {}).items()}},
        "timings": {k: round(v, 6) for k, v in timings.items()},
        "ok": not has_errors(issues),
        "qa": qa_block,
    }, REPORT_SCHEMA_FILE)


# --------------------------------------------------------------------------------------------
# QA results (rig units) -> report blocks (metres)
# --------------------------------------------------------------------------------------------


def _outside(o: Outside, mpu: float) -> dict[str, float]:
    return {"inside_fraction": o.inside_fraction, "outside_p50_m": o.p50 * mpu,
            "outside_p90_m": o.p90 * mpu, "outside_max_m": o.max * mpu,
            "outside_p50_rel": o.p50_rel, "outside_p90_rel": o.p90_rel,
            "outside_max_rel": o.max_rel}


def _overlap(o: Overlap, mpu: float) -> Block:
    return {"part": o.a, "other": o.b, "depth_m": o.depth * mpu, "depth_rel": o.rel, "clip": o.clip,
                "frame": o.frame}


def _frame(cp: ClipPart, clip: str, mpu: float) -> Block:
    return dict(clip=clip, frame=cp.frame, **_outside(cp.outside, mpu))


def collider_qa(part: PartQA, mpu: float) -> Block:
    """The ``colliders[].qa`` block of one part (``ColliderQA``); ``mpu`` (metres per rig unit)
    turns its rig-unit distances into the report's metres."""
    return {
        "severity": part.severity, "codes": list(part.codes), "vertex_count": part.vertex_count,
        "surface_samples": part.surface_samples, "bind": _outside(part.bind, mpu),
        "outside_mesh_fraction": part.outside_mesh,
        "bind_overlap": _overlap(part.bind_overlap, mpu) if part.bind_overlap else None,
        "animation": (_frame(part.animation, part.animation_clip or "", mpu)
                   if part.animation is not None else None)}


def collider_qa_models(result: QAResult, mpu: float) -> dict[str, Block]:
    """Part name -> its ``colliders[].qa`` block."""
    return {p.part: collider_qa(p, mpu) for p in result.parts}


def qa_report_model(result: QAResult, mpu: float) -> Block:
    """The top-level ``qa`` block (``QAReport``)."""
    base = asdict(result.settings.base)
    part_limits = {
        part: {k: v for k, v in asdict(limits).items() if v != base[k]}
        for part, limits in result.settings.parts.items()}
    clips = [{
        "name": c.name, "frames": c.frame_count, "sampled_frames": list(c.sampled_frames),
        "colliders": [{"part": cp.part, "clip": c.name, "frame": cp.frame,
                       **_outside(cp.outside, mpu)} for cp in c.parts],
        "overlaps": [_overlap(o, mpu) for o in c.overlaps],
        "worst_overlap": _overlap(c.worst_overlap, mpu) if c.worst_overlap else None}
        for c in result.clips]
    volume = None
    if result.volume is not None and result.volume.mesh.volume > 0:
        v = result.volume
        cube = mpu ** 3
        volume = {"colliders_m3": v.colliders * cube, "union_m3": v.union * cube,
                  "mesh_m3": v.mesh.volume * cube, "ratio": v.ratio, "method": v.mesh.method,
                  "voxel_pitch_m": v.mesh.pitch * mpu if v.mesh.method == "voxel" else None,
                  "open_meshes": list(v.mesh.open_meshes),
                  "encloses_volume": v.mesh.encloses}
    body = None
    if result.plausibility is not None:
        b = result.plausibility
        sp = b.spine
        body = {"extents_m": list(b.extents), "size_m": b.size, "up_axis": b.up_axis,
                "lying": b.lying,
                "spine": None if sp is None else {
                    "hips": sp.hips_name, "chest": sp.chest_name, "tilt_deg": sp.tilt,
                    "limb_tilts_deg": list(sp.limb_tilts)}}
    return {
        "severity": result.severity, "severities": dict(result.severities),
        "thresholds": {k: float(v) for k, v in base.items()}, "part_thresholds": part_limits,
        "bind_overlaps": [_overlap(o, mpu) for o in result.overlaps], "clips": clips,
        "symmetry": [{"left": s.left, "right": s.right, "radius_ratio": s.radius_ratio,
                      "length_ratio": s.length_ratio} for s in result.symmetry],
        "missing_parts": [{"part": m.part, "reason": m.reason, "required": m.required}
                          for m in result.missing],
        "volume": volume, "body": body, "sampling": _sampling(result)}


def _sampling(result: QAResult) -> Block | None:
    used = result.sampling
    if used is None:
        return None
    return {
        "vertices_per_part": used.vertices_per_part, "parts": used.parts,
        "member_vertices": used.member_vertices, "selection_vertices": used.selection_vertices,
        "frames": used.frames, "sampled_frames": used.sampled_frames,
        "vertex_frames_full": used.vertex_frames_full,
        "vertex_frames_skinned": used.vertex_frames_skinned, "sampled": used.sampled,
        "exact": used.exact}
