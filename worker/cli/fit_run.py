"""What ``capfit fit`` and ``capfit convert`` do once their arguments are read, without typer.

The commands' interface (names, options, defaults, help) is their typer signatures in
:mod:`worker.cli.fit`; those call these functions, and so does the direct route
(:mod:`worker.cli.direct`) for a plain call, which never imports typer. Each returns the exit
status. The pipeline, pxr and rich load inside the function that needs them.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from worker.cli.reporting import EXIT_ERROR, EXIT_USAGE, guarded, out_console, print_issues
from worker.config import load_limits
from worker.issues import issue

MEMBERSHIPS = ("segment", "seed", "any", "dominant")
WEIGHTINGS = ("area", "vertex")


def convert_command(input: Path, output: Path, verbose: bool = False,
                    clip: str | None = None) -> int:
    """``capfit convert``: the rig as a UsdSkel stage."""

    def body() -> int:
        from worker.exchange import start_loading  # the loader child first, as fit_rig's

        start_loading(input)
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

    return guarded(body)


def fit_command(input: Path, output: Path, profile: str = "auto", overrides: Path | None = None,
                bake: bool = False, clip: str | None = None, physics: str = "kinematic",
                max_influences: int = 4, membership: str | None = None,
                weighting: str = "area", quiet: bool = False, verbose: bool = False,
                max_file_bytes: int | None = None, max_vertices: int | None = None,
                max_joints: int | None = None, max_animation_samples: int | None = None,
                load_seconds: float | None = None, load_memory_bytes: int | None = None) -> int:
    """``capfit fit``: the options checked, then :func:`fit_rig` (parameters:
    :func:`worker.cli.fit.fit`)."""
    if physics not in ("kinematic", "none", "ragdoll"):
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--physics must be kinematic, none or "
                            f"ragdoll, not {physics!r}")])
        return EXIT_USAGE
    if membership is not None and membership not in MEMBERSHIPS:
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--membership must be one of "
                            f"{', '.join(MEMBERSHIPS)}, not {membership!r}")])
        return EXIT_USAGE
    if weighting not in WEIGHTINGS:
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--weighting must be one of "
                            f"{', '.join(WEIGHTINGS)}, not {weighting!r}")])
        return EXIT_USAGE
    limits: dict[str, float | None] = {
        "max_file_bytes": max_file_bytes, "max_vertices": max_vertices, "max_joints": max_joints,
        "max_animation_samples": max_animation_samples, "load_seconds": load_seconds,
        "load_memory_bytes": load_memory_bytes}
    return guarded(lambda: fit_rig(input, output, profile, overrides, bake, physics,
                                   max_influences, quiet, verbose, limits, clip, membership,
                                   weighting))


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


def fit_rig(input: Path, output: Path, profile: str, overrides: Path | None, bake: bool,
            physics: str, max_influences: int, quiet: bool, verbose: bool,
            limits: dict[str, float | None] | None = None, clip: str | None = None,
            membership: str | None = None, weighting: str = "area") -> int:
    """One fit into ``output/<input stem>/``, its issues printed; the exit status."""
    # The pipeline (numpy, pxr, the importers) loads here, not when the CLI starts: `--help`
    # and the queue commands never need it. The loader child first, forked once numpy is
    # imported (worker.exchange): it imports the format's loader while this process imports
    # the pipeline.
    from worker.exchange import start_loading

    start_loading(input)
    from worker.core.fitting import FitOptions  # numpy: only for a fit
    from worker.pipeline.fit import FitRequest, fit_asset  # numpy, pxr: only for a fit

    request = FitRequest(input_path=input, output_dir=output / input.stem, profile=profile,
                         overrides=overrides, bake=bake, physics=physics,
                         options=FitOptions(max_influences=max_influences,
                                            weighting=weighting),  # type: ignore[arg-type]
                         limits=load_limits(limits), clip=clip,
                         membership=membership,  # type: ignore[arg-type]  # checked in fit()
                         write_beside=True)  # one fit, the machine's other cores idle
    result = fit_asset(request)
    print_issues(result.issues, show_info=verbose)
    if not quiet:
        _print_fit_summary(result)
    return 0 if result.ok else EXIT_ERROR
