"""The fit that the CLI, the Celery task and the HTTP API all call: :func:`fit_asset`.

It is *the* job: import -> profile -> overrides -> fit -> QA -> write layers, previews and the
report. It is a plain function (no broker needed); it writes into a private temporary folder
beside the destination and renames it into place (:mod:`worker.pipeline.output`), so a reader
never sees a half-written asset. Its steps are functions of their own, for the benchmarks.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from worker.config import debug_enabled
from worker.core.fitting import (
    CapsuleFit,
    FitOptions,
    Membership,
    fit_parts,
    rig_influences,
    rig_vertex_areas,
)
from worker.core.limits import Limits
from worker.core.precision import stored_animations
from worker.core.rig import Animation, Rig
from worker.files import atomic_write
from worker.issues import CapfitError, Issue, Severity, has_errors, issue
from worker.pipeline.beside import Ahead, Beside
from worker.pipeline.load import load_normalized, with_default_clip
from worker.pipeline.output import staged_folder
from worker.pipeline.write import (  # noqa: F401 - validate_asset: the fit's step, named here too
    WriteOutcome,
    import_writer,
    validate_asset,
    write_and_validate,
)

if TYPE_CHECKING:
    from worker.contracts.report import FitReport
    from worker.core.autobones import AutoResult
    from worker.core.fitting import PartSpec
    from worker.core.qa.results import QAResult
    from worker.profiles.model import Profile, ProfileInfo

Progress = Callable[[str, float], None]
"""``progress(stage_name, fraction_done)``; fraction in 0..1."""


def _no_progress(stage: str, fraction: float) -> None:
    return None


def _import_fit_modules(previews: bool, usd: bool = True) -> None:
    """What a fit imports after the load (USD above all), imported while the loader child
    reads the file: ``capfit fit`` pays for both at once instead of one after the other (a
    queue worker has them already; the child was forked before, so it has no USD state).
    ``usd=False``: a writer child imports OpenUSD instead (``FitRequest.write_beside``)."""
    import importlib

    # The profile library and the shaping too: the steps right after the load import them.
    names = ["worker.profiles.matching", "worker.profiles.overrides", "worker.core.shaping",
             "worker.core.mirrored", "worker.core.qa.evaluate", "worker.pipeline.report"]
    if usd:
        names[:0] = ["worker.usd.asset", "worker.usd.validate"]
    if previews:  # (no PIL.PngImagePlugin: worker.pipeline.preview.save_png writes the PNGs)
        names += ["worker.pipeline.preview", "PIL.Image", "PIL.ImageDraw", "PIL.ImageFont"]
    for name in names:
        importlib.import_module(name)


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
    previews_beside: bool = False
    """Draw the previews in a forked child while the USD layers are written and validated
    (:mod:`worker.pipeline.beside`): a process doing one fit on an otherwise idle machine
    gains a core (``capfit fit`` does this where it cannot use ``write_beside``). A queue
    worker does not: its other pool processes, the broker and the main process keep the
    cores busy, and the fork's copy-on-write faults then cost more than the overlap saves
    (measured on 2 cores: bench/bench_queue.py)."""
    write_beside: bool = False
    """Write and validate the USD layers in a child forked before the load, which imports
    OpenUSD (~0.2 s) while this process loads, fits and checks the rig, then writes while
    this process draws the previews (:class:`~worker.pipeline.beside.Ahead`); this process
    never imports OpenUSD. ``capfit fit`` does: one fit on an otherwise idle machine gains
    a core. Takes the place of ``previews_beside`` (the previews are drawn here)."""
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
    """One fit (:func:`fit_file`): the report written, the asset folder, every issue, the
    fitted capsules, the rig they were fitted on and the QA of them (None: QA not run)."""

    report_data: dict[str, Any]
    """``report.json`` as plain data (:func:`worker.pipeline.report.build_report`)."""
    output_dir: Path
    issues: list[Issue]
    fits: list[CapsuleFit]
    rig: Rig
    qa: QAResult | None = None

    @property
    def ok(self) -> bool:
        """No issue is an error (the report's ``ok``)."""
        return not has_errors(self.issues)

    @functools.cached_property
    def report(self) -> FitReport:
        """The report as its model, validated when first asked for: a fit that only writes
        ``report.json`` (``capfit fit -q``) never builds the pydantic models."""
        from worker.contracts.report import FitReport  # pydantic: only for who reads the model

        return FitReport.model_validate(self.report_data)


def request_reports(request: FitRequest, profile: ProfileInfo, parts_fitted: int
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The report's ``profile`` and ``options`` blocks (``ProfileReport``,
    ``FitOptionsReport``) of a fit of ``request`` (:func:`worker.pipeline.report.build_report`)."""
    return (
        {"name": profile.name, "path": profile.path, "character_type": profile.character_type,
         "reason": profile.reason, "parts_requested": profile.part_count,
         "parts_fitted": parts_fitted},
        {"max_influences": request.options.max_influences,
         "min_vertices": request.options.min_vertices, "bake": request.bake,
         "physics": request.physics, "clip": request.clip, "membership": request.membership,
         "weighting": request.options.weighting})


def fit_asset(request: FitRequest, progress: Progress = _no_progress,
              interruptions: tuple[type[BaseException], ...] = ()) -> FitResult:
    """Run one fit job end to end. Raises :class:`CapfitError` only for fatal problems
    (unreadable input, unusable profile or overrides, unwritable output); per-part problems
    are in the result's issues and the report, and the other parts are still written.

    ``interruptions`` are exceptions that stop the job from outside wherever it is (Celery's
    soft time limit): the steps that turn their own failures into issues (QA, previews) let
    these through, so an interrupted job is not reported as a finished one."""
    # Forked before the load: it imports the writer while the rig is loaded, fitted and
    # checked here. Only from a process without OpenUSD: a fork of one that has used it
    # inherits its thread pool broken (worker.exchange.sandbox); such a process writes here
    # and draws the previews beside instead.
    writer: Ahead[WriteOutcome] | None = None
    if request.write_beside:
        if "pxr" in sys.modules:
            request = replace(request, write_beside=False, previews_beside=True)
        else:
            writer = Ahead(import_writer, label=str(request.input_path))
    try:
        return _fit_asset(request, progress, interruptions, writer)
    finally:
        if writer is not None:
            writer.cancel()


def _fit_asset(request: FitRequest, progress: Progress,
               interruptions: tuple[type[BaseException], ...],
               writer: Ahead[WriteOutcome] | None) -> FitResult:
    timings: dict[str, float] = {}
    started = time.perf_counter()
    input_path = Path(request.input_path)
    asset_name = request.asset_name or input_path.stem

    progress("import", 0.0)
    rig = load_normalized(
        input_path, request.limits,
        meanwhile=lambda: _import_fit_modules(request.previews, usd=writer is None))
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

    stored = stored_animations(rig)  # the clips as written: QA and previews see what USD has
    qa_result: QAResult | None = None
    try:
        qa_result = run_qa(rig, fits, profile_info, issues, request.options, stored)
        issues += qa_result.issues
    except Exception as err:
        if debug_enabled() or isinstance(err, interruptions):
            raise
        issues.append(issue("QA_FAILED", detail=f"{type(err).__name__}: {err}"))
    timings["qa_s"] = time.perf_counter() - mark

    progress("write", 0.6)
    destination = Path(request.output_dir)
    write_args = (rig, fits, asset_name, request.bake,
                  request.physics in ("kinematic", "ragdoll"), request.physics == "ragdoll")
    checked = qa_result if request.previews else None  # the previews draw what QA found
    preview_issues: list[Issue] = []
    previews: dict[str, Path] = {}

    def previews_of(draw: Callable[[], dict[str, Path]]) -> dict[str, Path]:
        """The pictures, or none and a QA_PREVIEW_FAILED for what went wrong."""
        try:
            return draw()
        except OSError:
            raise  # an unwritable folder is the asset's problem (USD_WRITE_FAILED)
        except CapfitError as err:  # the child died: the pictures are what is missing
            if debug_enabled():  # (debug draws here: the step's own error)
                raise
            preview_issues.append(issue("QA_PREVIEW_FAILED", detail=err.issue.message))
        except Exception as err:
            if debug_enabled() or isinstance(err, interruptions):
                raise
            preview_issues.append(issue("QA_PREVIEW_FAILED",
                                        detail=f"{type(err).__name__}: {err}"))
        return {}

    with staged_folder(destination) as tmp:  # an OSError in here: USD_WRITE_FAILED
        drawing: Beside[dict[str, Path]] | None = None
        try:
            if writer is not None:
                # The layers are written and validated in the writer's child while the
                # previews are drawn here.
                writer.start(write_and_validate, tmp, *write_args, stored)
                if checked is not None:
                    progress("preview", 0.7)
                    mark = time.perf_counter()
                    previews = previews_of(functools.partial(
                        _draw_previews, tmp, rig, fits, checked, asset_name, stored))
                    preview_s = time.perf_counter() - mark
                progress("validate", 0.9)
                outcome = _written(writer, destination)
            else:
                # The previews need QA but nothing the writer makes: drawn beside the write
                # and the validation on a second core when the request says so
                # (worker.pipeline.beside), else after the validation.
                if checked is not None:
                    drawing = Beside(_draw_previews, tmp, rig, fits, checked, asset_name,
                                     stored, label=str(input_path), fork=request.previews_beside)
                outcome = write_and_validate(tmp, *write_args,
                                             on_validate=lambda: progress("validate", 0.8))
                if drawing is not None:
                    progress("preview", 0.9)
                    previews = previews_of(drawing.result)
                    preview_s = drawing.seconds
        finally:
            if drawing is not None:
                drawing.cancel()
        issues += outcome.write_issues
        issues += outcome.validation_issues
        issues += preview_issues
        timings["write_s"] = outcome.write_s
        timings["validate_s"] = outcome.validate_s
        if checked is not None:
            timings["preview_s"] = preview_s
        timings["total_s"] = time.perf_counter() - started
        # Imported during the load (_import_fit_modules).
        from worker.contracts.plain import dumps
        from worker.pipeline.report import build_report

        profile_block, options_block = request_reports(request, profile_info, len(fits))
        report = build_report(rig, asset_name, input_path, destination, outcome.layers, fits,
                              profile_block, options_block, issues, timings, qa=qa_result,
                              previews=previews, clip_choice=clip_choice)
        # Inside the staged folder: published with it by one rename (see export_atomically).
        atomic_write(tmp / "report.json", dumps(report) + "\n", durable=False)
    progress("done", 1.0)
    return FitResult(report_data=report, output_dir=destination, issues=issues, fits=fits, rig=rig,
                     qa=qa_result)


def _written(writer: Ahead[WriteOutcome], folder: Path) -> WriteOutcome:
    """The writer child's outcome; its death is the failure of the asset at ``folder``
    (USD_WRITE_FAILED)."""
    try:
        return writer.result()
    except CapfitError as err:
        if not writer.died:
            raise
        raise CapfitError("USD_WRITE_FAILED", file=str(folder), path=str(folder),
                          detail=f"the writer process ended: {err.issue.args.get('detail', '')}"
                          ) from None


# --------------------------------------------------------------------------------------------
# steps
# --------------------------------------------------------------------------------------------


def resolve_parts(rig: Rig, request: FitRequest) -> tuple[list[PartSpec], ProfileInfo, list[Issue]]:
    """Profile (named, a path, or ``auto``) + overrides -> resolved part specs."""
    # The profile library and matching read CSV files: only when a fit resolves its parts.
    from worker.profiles.library import load_profile
    from worker.profiles.matching import choose_profile, resolve
    from worker.profiles.model import ProfileInfo
    from worker.profiles.overrides import apply_overrides, find_overrides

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
            profile, choice = choose_profile(skeleton)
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
        profile = load_profile(request.profile)
        reason = f"requested: {request.profile}"
    overrides_path = request.overrides
    if overrides_path is None and request.find_overrides:
        overrides_path = find_overrides(request.input_path)
    if overrides_path is not None:
        # its pydantic models: only for an asset with overrides
        from worker.contracts.overrides import load_overrides

        overrides = load_overrides(overrides_path)
        profile, override_issues = apply_overrides(profile, overrides)
        issues += override_issues
    resolve_issues: list[Issue] = []
    if auto is not None and overrides_path is None:
        parts = list(auto.parts)  # already joint indices: nothing to resolve
    else:
        parts, resolve_issues = resolve(profile, skeleton)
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
    return parts, ProfileInfo.of(profile, reason=reason), issues


AUTO_BONES = "auto-bones"
"""``--profile auto-bones``: parts generated from the skeleton (:mod:`worker.core.autobones`)."""


def _auto_bones(rig: Rig, request: FitRequest) -> AutoResult:
    # Only for a rig fitted with generated parts.
    from worker.core.autobones import AutoOptions, auto_parts_for_rig

    return auto_parts_for_rig(rig, AutoOptions(max_influences=request.options.max_influences))


def auto_bones_profile(auto: AutoResult) -> Profile:
    """The generated parts as a profile (bone names), so that overrides apply to them."""
    from dataclasses import fields

    # Only for auto-bones fits; the profile model comes with the library resolve_parts defers.
    from worker.core.fitting import PartSpec
    from worker.profiles.model import PartRow, Profile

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
    """Fit, shape and pool the mirrored ``parts`` of ``rig``; the fits and every issue about
    them. Members are kept on the fits only with ``options.keep_members`` (QA needs them)."""
    # mirrored and shaping import core.qa modules, which the fit imports while the loader reads
    # (_import_fit_modules); shaping with it, after the load.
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
    # Imported while the loader reads (_import_fit_modules).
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


def _draw_previews(folder: Path, rig: Rig, fits: list[CapsuleFit], qa: QAResult, asset_name: str,
                   stored: list[Animation]) -> dict[str, Path]:
    """The preview step (drawn here, or beside the USD write:
    :class:`~worker.pipeline.beside.Beside`)."""
    # PIL: only for a fit with previews (imported during the load, _import_fit_modules).
    from worker.pipeline.preview import write_previews

    return write_previews(folder, rig, fits, qa, asset_name, stored)
