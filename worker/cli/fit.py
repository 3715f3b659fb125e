"""``capfit fit``, ``capfit convert`` and ``capfit demo``: one rig in, files out, no queue.

These are plain functions with typer annotations, registered by :mod:`worker.cli.main`; a plain
``fit`` / ``convert`` call is read straight from those annotations
(:mod:`worker.cli.fastpath`), so this module imports nothing heavy at the top: the pipeline,
pxr and rich load inside the command that needs them.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer

from worker.cli.reporting import EXIT_ERROR, EXIT_USAGE, out_console, print_issues, run_guarded
from worker.config import load_limits
from worker.issues import issue

MEMBERSHIPS = ("segment", "seed", "any", "dominant")
WEIGHTINGS = ("area", "vertex")
CLIP_HELP = ("The default clip by name: the stage's time range, the selected animationClip "
             "variant, the colliders' time samples (default: the file's active clip, else the "
             "one with the most joint motion)")


def convert(
    input: Annotated[Path, typer.Argument(help="Rig file: .fbx .glb .gltf .usd .usda .usdc .usdz")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output stage (.usd/.usda/.usdc)")],
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Also print info notes")] = False,
    clip: Annotated[str | None, typer.Option("--clip", help=CLIP_HELP)] = None,
) -> None:
    """Convert a rig to a UsdSkel stage."""

    def body() -> int:
        from worker.pipeline.convert import convert_file  # pxr and the importers: only when used

        started = time.perf_counter()
        result = convert_file(input, output, clip=clip)
        print_issues(result.issues, show_info=verbose)
        rig = result.rig
        out_console.print(
            f"wrote {output} ({rig.skeleton.joint_count} joints, {len(rig.meshes)} meshes, "
            f"{len(rig.animations)} clips) in {time.perf_counter() - started:.2f} s",
            markup=False)
        return 0

    run_guarded(body)


def _print_fit_summary(result: Any) -> None:
    from rich.table import Table  # rich only when a summary is printed (not with -q)

    report = result.report
    table = Table(title=f"{report.asset}: {len(report.colliders)} colliders "
                  f"(profile {report.profile.name})", show_lines=False)
    for column in ("part", "head -> tail", "radius m", "height m", "verts", "inside"):
        table.add_column(column, justify="right" if column not in ("part", "head -> tail")
                         else "left")
    for c in report.colliders:
        table.add_row(c.part, f"{c.head_joint} -> {c.tail_joint}", f"{c.radius_m:.4f}",
                      f"{c.height_m:.4f}", str(c.vertex_count), f"{c.inside_fraction:.0%}")
    out_console.print(table)
    if report.stage.default_clip is not None:
        out_console.print(f"clip:       {report.stage.default_clip} "
                          f"({report.stage.default_clip_reason})", markup=False)
    out_console.print(f"root layer: {report.outputs.root_layer}", markup=False)
    out_console.print(f"report:     {report.outputs.report}", markup=False)


def _fit(input: Path, output: Path, profile: str, overrides: Path | None, bake: bool,
         physics: str, max_influences: int, quiet: bool, verbose: bool,
         limits: dict[str, float | None] | None = None, clip: str | None = None,
         membership: str | None = None, weighting: str = "area") -> int:
    # The pipeline (numpy, pxr, the importers) loads here, not when the CLI starts: `--help`
    # and the queue commands never need it.
    from worker.core.fitting import FitOptions
    from worker.pipeline.fit import FitRequest, fit_asset  # numpy, pxr: only for a fit

    request = FitRequest(input_path=input, output_dir=output / input.stem, profile=profile,
                         overrides=overrides, bake=bake, physics=physics,
                         options=FitOptions(max_influences=max_influences,
                                            weighting=weighting),  # type: ignore[arg-type]
                         limits=load_limits(limits), clip=clip,
                         membership=membership,  # type: ignore[arg-type]  # checked in fit()
                         previews_beside=True)  # one fit, the machine's other cores idle
    result = fit_asset(request)
    print_issues(result.issues, show_info=verbose)
    if not quiet:
        _print_fit_summary(result)
    return 0 if result.ok else EXIT_ERROR


def fit(
    input: Annotated[Path, typer.Argument(help="Rig file: .fbx .glb .gltf .usd .usda .usdc .usdz")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder; the asset goes "
                                         "into OUTPUT/<asset>/")],
    profile: Annotated[str, typer.Option("--profile", help="auto, auto-bones (parts from the "
                                         "skeleton), a shipped profile name, or a path to a "
                                         "CSV / XLSX profile")] = "auto",
    overrides: Annotated[Path | None, typer.Option("--overrides", help="Per-asset overrides "
                         "(JSON/YAML); default: <input>.capfit.yaml|json if present")] = None,
    bake: Annotated[bool, typer.Option("--bake", help="Also write a layer of time-sampled "
                                       "collider transforms per clip (baked/<clip>.usda; the "
                                       "default clip's are in colliders.usda anyway)")] = False,
    clip: Annotated[str | None, typer.Option("--clip", help=CLIP_HELP)] = None,
    physics: Annotated[str, typer.Option("--physics", help="kinematic (animated kinematic "
                                         "bodies), none (colliders only) or ragdoll (kinematic "
                                         "hit boxes + a dynamic ragdoll layer)")] = "kinematic",
    max_influences: Annotated[int, typer.Option("-k", "--max-influences",
                                                help="Influences kept per vertex")] = 4,
    membership: Annotated[str | None, typer.Option(
        "--membership", help="Which vertices measure a part, for every part whose profile "
        "row does not set Membership: segment (the part's own segment; the default), seed "
        "(the seed tool's rule: any kept influence on the head or tail bone, counted as the "
        "seed counts), any (the seed's members, each vertex once), dominant (strongest "
        "influence only)")] = None,
    weighting: Annotated[str, typer.Option(
        "--weighting", help="How a part's members weigh in its radius median: area (each "
        "vertex by the surface around it, so dense joint loops do not pull the radius in; "
        "the default) or vertex (each vertex once, as the seed). Seed and any parts always "
        "count per vertex")] = "area",
    quiet: Annotated[bool, typer.Option("-q", "--quiet", help="No summary table")] = False,
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Also print info notes")] = False,
    max_file_bytes: Annotated[int | None, typer.Option(
        "--max-file-bytes", help="Largest input file (default $CAPFIT_MAX_FILE_BYTES or "
        "512 MiB)")] = None,
    max_vertices: Annotated[int | None, typer.Option(
        "--max-vertices", help="Most vertices (default $CAPFIT_MAX_VERTICES or 5000000)")] = None,
    max_joints: Annotated[int | None, typer.Option(
        "--max-joints", help="Most joints (default $CAPFIT_MAX_JOINTS or 4096)")] = None,
    max_animation_samples: Annotated[int | None, typer.Option(
        "--max-animation-samples", help="Most frames x joints over all clips (default "
        "$CAPFIT_MAX_ANIMATION_SAMPLES or 2000000)")] = None,
    load_seconds: Annotated[float | None, typer.Option(
        "--load-seconds", help="Wall time of the process reading the file (default "
        "$CAPFIT_LOAD_SECONDS or 300)")] = None,
    load_memory_bytes: Annotated[int | None, typer.Option(
        "--load-memory-bytes", help="Address space that process may add to "
        "its own start-up footprint (default $CAPFIT_LOAD_MEMORY_BYTES, else derived from the "
        "other limits: 256 MiB + file size + 1 KiB per vertex and per animation sample)")] = None,
) -> None:
    """Fit capsule colliders and write OUTPUT/<asset>/ (root layer, rig, colliders, report).

    Exceeding a limit is the coded error IMPORT_LIMIT_EXCEEDED (IMPORT_LOADER_TIMEOUT for time).
    """
    if physics not in ("kinematic", "none", "ragdoll"):
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--physics must be kinematic, none or "
                            f"ragdoll, not {physics!r}")])
        raise typer.Exit(EXIT_USAGE)
    if membership is not None and membership not in MEMBERSHIPS:
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--membership must be one of "
                            f"{', '.join(MEMBERSHIPS)}, not {membership!r}")])
        raise typer.Exit(EXIT_USAGE)
    if weighting not in WEIGHTINGS:
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--weighting must be one of "
                            f"{', '.join(WEIGHTINGS)}, not {weighting!r}")])
        raise typer.Exit(EXIT_USAGE)
    limits: dict[str, float | None] = {
        "max_file_bytes": max_file_bytes, "max_vertices": max_vertices, "max_joints": max_joints,
        "max_animation_samples": max_animation_samples, "load_seconds": load_seconds,
        "load_memory_bytes": load_memory_bytes}
    run_guarded(lambda: _fit(input, output, profile, overrides, bake, physics, max_influences,
                             quiet, verbose, limits, clip, membership, weighting))


def demo(
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder")] = Path(
        "capfit-out"),
) -> None:
    """Fit the built-in synthetic humanoid (no input file, no Redis, no network)."""

    def body() -> int:
        # numpy and pxr: only for the demo itself.
        from worker.core.synthetic import make_humanoid
        from worker.usd.skel import write_rig  # pxr: only for the demo itself

        source = output / "synthetic_humanoid.usda"
        write_rig(make_humanoid(bind_differs_from_rest=True).rig, source)
        out_console.print(f"synthetic rig written to {source}", markup=False)
        return _fit(source, output, "auto", None, True, "kinematic", 4, False, False)

    run_guarded(body)
