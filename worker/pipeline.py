"""The pipeline functions that the CLI, the Celery task and the HTTP API all call.

:func:`fit_asset` is *the* job: import -> profile -> overrides -> fit -> write layers + report.
It is a plain function (no broker needed); it writes into a private temporary folder beside
the destination and renames it into place, so a reader never sees a half-written asset.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from worker import __version__
from worker.core.fitting import CapsuleFit, FitOptions, Membership
from worker.core.limits import Limits
from worker.core.rig import Animation, Rig, normalize_unit_scale
from worker.issues import CapfitError, Issue, Severity, has_errors, issue

if TYPE_CHECKING:
    from worker.core.autobones import AutoResult
    from worker.core.clips import ClipChoice
    from worker.core.fitting import PartSpec
    from worker.core.qa.results import QAResult
    from worker.models import FitReport
    from worker.profiles import Profile
    from worker.usd.asset import AssetLayers

Progress = Callable[[str, float], None]
"""``progress(stage_name, fraction_done)``; fraction in 0..1."""


def _no_progress(stage: str, fraction: float) -> None:
    return None


@dataclass
class ConvertResult:
    rig: Rig
    output: Path
    issues: list[Issue] = field(default_factory=list)


def load_normalized(path: str | Path, limits: Limits | None = None,
                    meanwhile: Callable[[], object] | None = None) -> Rig:
    """Import a rig file and move any shared unit scale out of the joints.

    ``meanwhile``: work for this process while a loader child reads the file
    (:func:`worker.exchange.load_rig`)."""
    from worker.exchange import load_rig, rig_cache

    # A worker that kept these bytes' rig also keeps its normalized form (same objects).
    return rig_cache.derived(load_rig(path, limits, meanwhile=meanwhile), normalize_unit_scale)


def _import_fit_modules(previews: bool) -> None:
    """What a fit imports after the load (USD above all), imported while the loader child
    reads the file: ``capfit fit`` pays for both at once instead of one after the other (a
    queue worker has them already; the child was forked before, so it has no USD state)."""
    import importlib

    names = ["worker.usd.asset", "worker.usd.validate", "worker.core.qa.evaluate", "worker.qa_report",
             "worker.models"]
    if previews:  # (no PIL.PngImagePlugin: worker.preview.save_png writes the PNGs)
        names += ["worker.preview", "PIL.Image", "PIL.ImageDraw"]
    for name in names:
        importlib.import_module(name)


def convert_file(input_path: str | Path, output: str | Path, limits: Limits | None = None,
                 clip: str | None = None) -> ConvertResult:
    """``capfit convert``: rig file -> standalone UsdSkel stage (written atomically).

    ``clip``: the default clip by name (default: :func:`worker.core.clips.choose_default_clip`).
    """
    from worker.usd.skel import write_rig

    rig = load_normalized(input_path, limits)
    rig, choice = with_default_clip(rig, clip)
    write_rig(rig, output, asset_name=Path(input_path).stem)
    return ConvertResult(rig=rig, output=Path(output),
                         issues=[*rig.notes, *choice.issues(rig.source_path)])


def with_default_clip(rig: Rig, requested: str | None = None) -> tuple[Rig, ClipChoice]:
    """``rig`` with its default clip first (the writer, previews and GLB export take the
    first clip as the default) and the choice (its ``issues()`` are the ``CLIP_`` notes).

    Raises ``CLIP_UNKNOWN`` when ``requested`` names no clip of the rig.
    """
    from worker.core.clips import choose_default_clip, default_first

    choice = choose_default_clip(rig, requested)
    return replace(rig, animations=default_first(rig.animations, choice.index)), choice


@dataclass
class FitRequest:
    """Everything one fit needs. ``output_dir`` is the asset folder to create or replace."""

    input_path: Path
    output_dir: Path
    profile: str = "auto"
    overrides: Path | None = None
    """None: use ``<asset>.capfit.yaml|json`` next to the input if there is one."""
    find_overrides: bool = True
    bake: bool = False
    physics: str = "kinematic"
    """``kinematic`` (animated kinematic bodies), ``none`` (colliders only), ``ragdoll``
    (the kinematic hit boxes plus a dynamic ragdoll layer, :mod:`worker.usd.ragdoll`)."""
    options: FitOptions = field(default_factory=FitOptions)
    limits: Limits = field(default_factory=Limits)
    asset_name: str | None = None
    previews: bool = True
    """Write PNG previews next to the report (front, side, animation contact sheet)."""
    clip: str | None = None
    """The default clip by name; None: :func:`worker.core.clips.choose_default_clip` picks it
    (the file's active clip, else the one with the most joint motion)."""
    membership: Membership | None = None
    """Membership rule of every part whose profile row (or overrides) does not set one
    (``segment``, ``seed``, ``any``, ``dominant``: :class:`~worker.core.fitting.PartSpec`);
    None: each part's default (``segment`` for profile parts, ``dominant`` for auto-bones
    parts)."""


@dataclass
class FitResult:
    report: FitReport
    output_dir: Path
    issues: list[Issue]
    fits: list[CapsuleFit]
    rig: Rig
    qa: QAResult | None = None

    @property
    def ok(self) -> bool:
        return not has_errors(self.issues)


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def fit_asset(request: FitRequest, progress: Progress = _no_progress,
              interruptions: tuple[type[BaseException], ...] = ()) -> FitResult:
    """Run one fit job end to end. Raises :class:`CapfitError` only for fatal problems
    (unreadable input, unusable profile or overrides, unwritable output); per-part problems
    are in the result's issues and the report, and the other parts are still written.

    ``interruptions`` are exceptions that stop the job from outside wherever it is (Celery's
    soft time limit): the steps that turn their own failures into issues (QA, previews) let
    these through, so an interrupted job is not reported as a finished one."""
    timings: dict[str, float] = {}
    started = time.perf_counter()
    input_path = Path(request.input_path)
    asset_name = request.asset_name or input_path.stem

    progress("import", 0.0)
    rig = load_normalized(input_path, request.limits,
                          meanwhile=lambda: _import_fit_modules(request.previews))
    rig, clip_choice = with_default_clip(rig, request.clip)
    timings["import_s"] = time.perf_counter() - started
    issues: list[Issue] = [*rig.notes, *clip_choice.issues(str(input_path))]

    progress("profile", 0.3)
    mark = time.perf_counter()
    parts, profile_info, profile_issues = resolve_parts(rig, request)
    issues += profile_issues
    timings["profile_s"] = time.perf_counter() - mark

    progress("fit", 0.4)
    mark = time.perf_counter()
    # QA needs each part's member vertices (to skin them over the clips).
    fits, fit_issues = fit_parts_of(rig, parts, replace(request.options, keep_members=True))
    issues += fit_issues
    timings["fit_s"] = time.perf_counter() - mark

    progress("qa", 0.5)
    mark = time.perf_counter()
    from worker.core.precision import stored_animations

    stored = stored_animations(rig)  # the clips as written: QA and previews see what USD has
    qa_result: QAResult | None = None
    try:
        qa_result = run_qa(rig, fits, profile_info, issues, request.options, stored)
        issues += qa_result.issues
    except Exception as err:  # QA reports on the fit; a bug in it must not cost the colliders
        if os.environ.get("CAPFIT_DEBUG") or isinstance(err, interruptions):
            raise
        issues.append(issue("QA_FAILED", detail=f"{type(err).__name__}: {err}"))
    timings["qa_s"] = time.perf_counter() - mark

    progress("write", 0.6)
    mark = time.perf_counter()
    # Imported here, not before the load: the loader child is forked without USD and the
    # import overlaps its read (:func:`_import_fit_modules`).
    from worker.usd.asset import write_asset

    destination = Path(request.output_dir)
    tmp = _private_folder_beside(destination)
    try:
        layers = write_asset(tmp, rig, fits, asset_name, bake=request.bake,
                             kinematic=request.physics in ("kinematic", "ragdoll"),
                             ragdoll=request.physics == "ragdoll")
        issues += layers.issues
        timings["write_s"] = time.perf_counter() - mark
        progress("validate", 0.8)
        mark = time.perf_counter()
        issues += validate_asset(layers.root_layer)
        timings["validate_s"] = time.perf_counter() - mark
        previews: dict[str, Path] = {}
        if request.previews and qa_result is not None:
            from worker.preview import write_previews

            progress("preview", 0.9)
            mark = time.perf_counter()
            try:
                previews = write_previews(tmp, rig, fits, qa_result, asset_name, stored)
            except OSError:
                raise  # an unwritable folder is the asset's problem (USD_WRITE_FAILED below)
            except Exception as err:  # pictures must not cost the asset either
                if os.environ.get("CAPFIT_DEBUG") or isinstance(err, interruptions):
                    raise
                issues.append(issue("QA_PREVIEW_FAILED", detail=f"{type(err).__name__}: {err}"))
            timings["preview_s"] = time.perf_counter() - mark
        timings["total_s"] = time.perf_counter() - started
        report = build_report(rig, request, asset_name, input_path, destination, layers, fits,
                              profile_info, issues, timings, qa=qa_result, previews=previews,
                              clip_choice=clip_choice)
        (tmp / "report.json").write_text(report.model_dump_json(indent=2) + "\n")
        _replace_folder(tmp, destination)
    except CapfitError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise CapfitError("USD_WRITE_FAILED", file=str(destination), path=str(destination),
                          detail=f"{type(err).__name__}: {err}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    progress("done", 1.0)
    return FitResult(report=report, output_dir=destination, issues=issues, fits=fits, rig=rig,
                     qa=qa_result)


# --------------------------------------------------------------------------------------------
# steps
# --------------------------------------------------------------------------------------------


@dataclass
class ProfileInfo:
    name: str
    path: str = ""
    character_type: str = ""
    reason: str = ""
    parts_requested: int = 0
    part_names: list[str] = field(default_factory=list)
    """Parts of the profile after overrides (deleted parts left out)."""
    required: list[str] = field(default_factory=list)
    """Required parts of the character type that overrides did not delete."""
    qa_settings: list[tuple[str, float]] = field(default_factory=list)
    """The profile's ``# qa.`` thresholds."""


def resolve_parts(rig: Rig, request: FitRequest) -> tuple[list[PartSpec], ProfileInfo, list[Issue]]:
    """Profile (named, a path, or ``auto``) + overrides -> resolved part specs."""
    import worker.profiles as profiles
    from worker.override_files import find_overrides

    issues: list[Issue] = []
    skeleton = rig.skeleton
    auto: AutoResult | None = None
    if request.profile == AUTO_BONES:
        auto = _auto_bones(rig, request)
        profile = auto_bones_profile(auto)
        reason = f"requested: {AUTO_BONES}"
        issues += auto.issues(str(request.input_path))
    elif request.profile in ("", "auto"):
        try:
            profile, choice = profiles.choose_profile(skeleton)
            issues.append(choice)
            reason = choice.message
        except CapfitError as err:
            if err.code != "PROFILE_NO_MATCH":
                raise
            # No shipped profile fits this skeleton: generate the parts from it instead.
            fallback = issue("PROFILE_AUTO_BONES_FALLBACK", file=str(request.input_path),
                             detail=str(err.issue.args.get("detail", "")))
            auto = _auto_bones(rig, request)
            profile = auto_bones_profile(auto)
            reason = fallback.message
            issues += [fallback, *auto.issues(str(request.input_path))]
    else:
        profile = profiles.load_profile(request.profile)
        reason = f"requested: {request.profile}"
    overrides_path = request.overrides
    if overrides_path is None and request.find_overrides:
        overrides_path = find_overrides(request.input_path)
    if overrides_path is not None:
        import worker.overrides as ovr  # its pydantic models: only for an asset with overrides

        overrides = ovr.load_overrides(overrides_path)
        profile, override_issues = ovr.apply_overrides(profile, overrides, skeleton)
        issues += override_issues
    resolve_issues: list[Issue] = []
    if auto is not None and overrides_path is None:
        parts = list(auto.parts)  # already joint indices: nothing to resolve
    else:
        parts, resolve_issues = profiles.resolve(profile, skeleton)
        if auto is not None:
            parts = _keep_auto_tips(parts, auto)
    issues += resolve_issues
    if request.membership is not None:
        # A membership set per part (profile column, overrides) wins over the fit's option.
        # The rows of generated parts carry the generator's rule, not a choice: there only
        # the overrides' count.
        if auto is None:
            explicit = {r.name for r in profile.parts if "membership" in r.options}
        else:
            changes = {**overrides.parts, **overrides.add} if overrides_path is not None else {}
            explicit = {n for n, o in changes.items() if o.membership is not None}
        parts = [p if p.name in explicit else replace(p, membership=request.membership)
                 for p in parts]
    info = ProfileInfo(name=profile.name, path=str(profile.path or ""),
                       character_type=profile.character_type, reason=reason,
                       parts_requested=len(profile.parts), part_names=profile.part_names,
                       required=[p for p in profile.required if p not in profile.exempt],
                       qa_settings=list(getattr(profile, "qa", ())))
    return parts, info, issues


AUTO_BONES = "auto-bones"
"""``--profile auto-bones``: parts generated from the skeleton (:mod:`worker.core.autobones`)."""


def _auto_bones(rig: Rig, request: FitRequest) -> AutoResult:
    from worker.core.autobones import AutoOptions, auto_parts_for_rig

    return auto_parts_for_rig(rig, AutoOptions(max_influences=request.options.max_influences))


def auto_bones_profile(auto: AutoResult) -> Profile:
    """The generated parts as a profile (bone names), so that overrides apply to them."""
    from dataclasses import fields

    from worker.core.fitting import PartSpec
    from worker.profiles import PartRow, Profile

    names = auto.skeleton.names
    defaults = {f.name: f.default for f in fields(PartSpec) if f.name not in ("name", "head", "tail")}
    rows = []
    for spec in auto.parts:
        options = {k: getattr(spec, k) for k, v in defaults.items() if getattr(spec, k) != v}
        rows.append(PartRow(spec.name, names[spec.head], names[spec.tail], options=options))
    return Profile(name=AUTO_BONES, path="", type=None, required=(), parts=tuple(rows),
                   description="parts generated from the skeleton")


def _keep_auto_tips(parts: list[PartSpec], auto: AutoResult) -> list[PartSpec]:
    """A virtual tip belongs to the generated segment: drop it where overrides moved a bone."""
    from dataclasses import replace

    generated = {p.name: p for p in auto.parts}
    out = []
    for spec in parts:
        original = generated.get(spec.name)
        if spec.tail_point is not None and (
                original is None or (original.head, original.tail) != (spec.head, spec.tail)):
            spec = replace(spec, tail_point=None)
        out.append(spec)
    return out


def fit_parts_of(rig: Rig, parts: list[PartSpec], options: FitOptions
                 ) -> tuple[list[CapsuleFit], list[Issue]]:
    from worker.core.fitting import fit_parts, rig_influences, rig_vertex_areas
    from worker.core.mirrored import pool_mirrored
    from worker.core.shaping import rig_triangles, shape_fits

    points, idx, wts = rig_influences(rig, fitting=True)  # once for the fit and the shaping
    areas = rig_vertex_areas(rig) if options.weighting == "area" else None
    fits, fit_issues = fit_parts(points, idx, wts, rig.skeleton, parts,
                                 replace(options, keep_members=True), areas)
    # End parts along their own vertices, flat parts bounded by their thickness.
    # Coarse parts (a box's corners) are measured over their own faces: the triangles.
    fits, shape_issues = shape_fits(points, idx, wts, rig.skeleton, fits, rig.height(),
                                    rig.up_axis, options, vertex_areas=areas,
                                    triangles=rig_triangles(rig))
    # Mirrored parts measure the same anatomy: one radius for both within weight noise.
    fits, mirror_issues = pool_mirrored(points, fits, options)
    shape_issues = [*shape_issues, *mirror_issues]
    all_issues = list(fit_issues)
    for fit in fits:
        all_issues += fit.issues
        if not options.keep_members:
            fit.member_vertices = None
    return fits, all_issues + shape_issues


def run_qa(rig: Rig, fits: list[CapsuleFit], profile: ProfileInfo, issues: list[Issue],
           options: FitOptions, stored: list[Animation] | None = None) -> QAResult:
    """Fit-quality metrics and ``QA_`` issues (:func:`worker.core.qa.evaluate.evaluate`) with the
    profile's thresholds; ``issues`` (found so far) explain missing parts; ``stored``: the
    clips as written (:func:`worker.core.precision.stored_animations`, the default)."""
    from worker.core.precision import stored_animations
    from worker.core.qa.evaluate import evaluate
    from worker.core.qa.settings import QASettings

    wanted = set(profile.part_names) | set(profile.required)
    reasons: dict[str, str] = {}
    for item in issues:
        if item.severity is not Severity.ERROR:
            continue
        part = item.args.get("part")
        if part is None:  # profile issues point at "<part> (line n)"
            part = item.pointer.split(" (", 1)[0]
        if part in wanted:
            reasons.setdefault(str(part), item.code)
    return evaluate(rig, fits, QASettings.from_pairs(profile.qa_settings),
                    animations=stored if stored is not None else stored_animations(rig),
                    requested=profile.part_names,
                    required=profile.required, missing_reasons=reasons,
                    inside_tolerance=options.inside_tolerance)


def validate_asset(root_layer: Path) -> list[Issue]:
    """UsdValidation errors of the composed asset stage, as coded issues."""
    from pxr import Usd

    from worker.usd.validate import validate_stage

    stage = Usd.Stage.Open(str(root_layer))
    found = []
    for finding in validate_stage(stage):
        if finding.severity == "error":
            found.append(issue("USD_VALIDATION_ERROR", ", ".join(finding.sites),
                               validator=finding.validator, detail=finding.message))
    return found


def build_report(rig: Rig, request: FitRequest, asset_name: str, input_path: Path,
                 destination: Path, layers: AssetLayers, fits: list[CapsuleFit],
                 profile: ProfileInfo, issues: list[Issue], timings: dict[str, float],
                 qa: QAResult | None = None, previews: dict[str, Path] | None = None,
                 clip_choice: ClipChoice | None = None) -> FitReport:
    from worker.models import (
        ClipReport,
        ColliderReport,
        FitOptionsReport,
        FitReport,
        InputReport,
        IssueModel,
        OutputReport,
        ProfileReport,
        StageReport,
    )

    mpu = rig.meters_per_unit
    names = rig.skeleton.names
    prim_of = {id(c.fit): str(c.path) for c in layers.colliders}
    collider_qa, qa_block = {}, None
    if qa is not None:
        from worker.qa_report import collider_qa_models, qa_report_model

        collider_qa, qa_block = collider_qa_models(qa, mpu), qa_report_model(qa, mpu)
    colliders = []
    for fit in fits:
        axis = fit.bind_transform[:3, 2] / max(float(np.linalg.norm(fit.bind_transform[:3, 2])),
                                               1e-300)
        center = fit.bind_transform[:3, 3]
        spec = fit.spec
        colliders.append(ColliderReport(
            part=fit.part, head_joint=names[fit.head], tail_joint=names[fit.tail],
            prim_path=prim_of[id(fit)], radius=fit.radius, height=fit.spine_length,
            radius_m=fit.radius * mpu, height_m=fit.spine_length * mpu,
            center=(float(center[0]), float(center[1]), float(center[2])),
            axis=(float(axis[0]), float(axis[1]), float(axis[2])),
            vertex_count=fit.vertex_count,
            surface_samples=None if fit.surface is None else len(fit.surface),
            inside_fraction=fit.inside_fraction,
            outside_p50=fit.outside_p50, outside_p90=fit.outside_p90,
            outside_max=fit.outside_max, outside_p50_m=fit.outside_p50 * mpu,
            outside_p90_m=fit.outside_p90 * mpu, outside_max_m=fit.outside_max * mpu,
            membership=spec.membership, radius_mode=spec.radius_mode,
            adjusted=(spec.radius_scale != 1.0 or spec.fixed_radius is not None
                      or any(spec.offset)),
            split_of=spec.split_of, qa=collider_qa.get(fit.part)))
    prims = layers.prims
    # rig.animations has the default clip first; clip_choice.clips are in file order.
    from worker.core.clips import default_first

    motions = default_first(list(clip_choice.clips), clip_choice.index) if clip_choice else []
    clips = [ClipReport(name=a.name, fps=a.fps, frames=a.frame_count,
                        prim_path=str(prims.animations.get(a.name, "")) if prims else "",
                        default=n == 0,
                        static=motions[n].static if n < len(motions) else None,
                        motion=motions[n].motion if n < len(motions) else None)
             for n, a in enumerate(rig.animations)]
    rel = {k: str(v) for k, v in layers.baked_layers.items()}
    folder = destination
    return FitReport(
        capfit_version=__version__,
        asset=asset_name,
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
        input=InputReport(path=str(input_path), sha256=sha256_of(input_path),
                          size_bytes=input_path.stat().st_size, format=rig.source_format,
                          source_application=rig.source_app),
        stage=StageReport(up_axis="Z" if rig.up_axis == "Z" else "Y", meters_per_unit=mpu,
                          height=rig.height(), joint_count=rig.skeleton.joint_count,
                          mesh_count=len(rig.meshes),
                          vertex_count=sum(m.vertex_count for m in rig.meshes), clips=clips,
                          default_clip=rig.animations[0].name if rig.animations else None,
                          default_clip_reason=clip_choice.reason if clip_choice else ""),
        profile=ProfileReport(name=profile.name, path=profile.path,
                              character_type=profile.character_type, reason=profile.reason,
                              parts_requested=profile.parts_requested, parts_fitted=len(fits)),
        options=FitOptionsReport(max_influences=request.options.max_influences,
                                 min_vertices=request.options.min_vertices, bake=request.bake,
                                 physics=request.physics, clip=request.clip,
                                 membership=request.membership,
                                 weighting=request.options.weighting),
        colliders=colliders,
        issues=[IssueModel.of(i) for i in issues],
        outputs=OutputReport(
            folder=str(folder),
            root_layer=str(folder / layers.root_layer.name),
            rig_layer=str(folder / layers.rig_layer.name),
            colliders_layer=str(folder / layers.colliders_layer.name),
            report=str(folder / "report.json"),
            baked_layers={k: str(folder / Path(v).relative_to(layers.root_layer.parent))
                          for k, v in rel.items()},
            previews={k: str(folder / Path(v).name) for k, v in (previews or {}).items()}),
        timings={k: round(v, 6) for k, v in timings.items()},
        ok=not has_errors(issues),
        qa=qa_block,
    )


def _private_folder_beside(destination: Path) -> Path:
    try:
        destination.parent.mkdir(parents=True, exist_ok=True)
        folder = Path(tempfile.mkdtemp(prefix=f".{destination.name}.tmp-", dir=destination.parent))
        # mkdtemp makes 0700; the asset is for readers running as other users too.
        folder.chmod(0o777 & ~_umask())
        return folder
    except OSError as err:
        raise CapfitError("USD_WRITE_FAILED", file=str(destination), path=str(destination),
                          detail=f"{type(err).__name__}: {err}") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _replace_folder(tmp: Path, destination: Path) -> None:
    """Move ``tmp`` to ``destination``; an existing destination is swapped out, then removed."""
    if destination.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{destination.name}.old-", dir=destination.parent))
        os.replace(destination, old / "asset")
        os.replace(tmp, destination)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, destination)
