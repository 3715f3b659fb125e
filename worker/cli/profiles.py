"""``capfit profiles list|check|template|export``: the bone profiles, seen from the command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from worker.cli.reporting import EXIT_ERROR, out_console, print_issues, run_guarded
from worker.issues import CapfitError, has_errors

profiles_app = typer.Typer(no_args_is_help=True, help="Bone profiles: list, check against a rig, "
                           "Excel templates for planners, export to CSV.")


@profiles_app.command("list")
def list_command() -> None:
    """List the profiles capfit can use (shipped and from $CAPFIT_PROFILE_DIRS)."""
    # rich and the profile library: only when this command runs, not at every capfit start.
    from rich.table import Table

    from worker.profiles.library import list_profiles  # the library: only for this command

    def body() -> int:
        table = Table(show_lines=False)
        for column in ("name", "type", "parts", "source", "path / problem"):
            table.add_column(column)
        for info in list_profiles():
            source = "shipped" if info.shipped else "extra"
            if info.shadowed:
                source += " (shadowed)"
            table.add_row(info.name, info.type or "—", str(info.part_count), source,
                          info.error or info.path)
        out_console.print(table)
        return 0

    run_guarded(body)


@profiles_app.command("check")
def check_command(
    profile: Annotated[str, typer.Argument(help="auto, a profile name, or a CSV path")],
    rig: Annotated[Path, typer.Option("--rig", help="Rig file to check the profile against")],
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Also print info notes")] = False,
) -> None:
    """Resolve a profile against a rig's skeleton and report every problem (exit 1 on errors)."""
    # The profile library and the rig readers (numpy, pxr): only when this command runs.
    from worker.pipeline.load import load_normalized
    from worker.profiles.matching import match_profile, select_profile  # only for this command

    def body() -> int:
        skeleton = load_normalized(rig).skeleton
        chosen, notes = select_profile(profile, skeleton)
        match = match_profile(chosen, skeleton)
        issues = [*notes, *match.issues]
        print_issues(issues, show_info=verbose or profile == "auto")
        out_console.print(f"{chosen.name}: {match.summary()}", markup=False)
        return EXIT_ERROR if has_errors(issues) else 0

    run_guarded(body)


@profiles_app.command("template")
def template_command(
    rig: Annotated[Path, typer.Option("--rig", help="Rig whose bone names fill the drop-downs")],
    character_type: Annotated[str, typer.Option("--type", help="Character type (types.csv): "
                                                "its required parts get rows")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Workbook to write (.xlsx)")],
) -> None:
    """Write an Excel profile workbook for planners: Editor sheet (parts, bone drop-downs),
    Bones sheet (the rig's bones), Profile sheet (required parts per type). Bones are
    pre-filled from the best-matching shipped profile of that type, if any."""
    # The profile library, the rig readers (numpy, pxr) and openpyxl: only for this command.
    from worker.pipeline.load import load_normalized
    from worker.profiles.library import list_profiles, load_profile, load_types  # as above
    from worker.profiles.matching import Match, match_profile  # as above
    from worker.profiles.model import PartRow  # as above
    from worker.profiles.xlsx import write_template  # openpyxl: only for this command

    def body() -> int:
        if output.suffix.lower() != ".xlsx":
            raise CapfitError("JOB_BAD_REQUEST", detail=f"-o must name a .xlsx file, not {output}")
        types = load_types()
        kind = next((t for t in types if t.lower() == character_type.lower()), None)
        if kind is None:
            raise CapfitError("PROFILE_UNKNOWN_TYPE", type=character_type,
                              known=", ".join(sorted(types)) or "none")
        loaded = load_normalized(rig)
        skeleton = loaded.skeleton
        best: Match | None = None
        for info in list_profiles():
            if info.shadowed or info.error or (info.type or "").lower() != kind.lower():
                continue
            match = match_profile(load_profile(info.path), skeleton)
            if best is None or match.score() > best.score():
                best = match
        prefill: list[PartRow] = []
        if best is not None and best.bones_found:
            resolved = {spec.name: spec for spec in best.parts}
            for row in best.profile.parts:
                spec = resolved.get(row.name)
                if spec is None:
                    prefill.append(PartRow(row.name, "", "", dict(row.options)))
                else:
                    prefill.append(PartRow(row.name, skeleton.names[spec.head],
                                           skeleton.names[spec.tail], dict(row.options)))
        write_template(output, loaded, kind, types, prefill)
        source = (f", bones pre-filled from '{best.profile.name}' ({best.summary()})"
                  if prefill and best is not None else ", bones to fill in")
        out_console.print(f"wrote {output}: {kind}, {skeleton.joint_count} bones in the "
                          f"drop-downs{source}", markup=False)
        return 0

    run_guarded(body)


@profiles_app.command("export")
def export_command(
    profile: Annotated[str, typer.Argument(help="A profile name or file (.xlsx or .csv)")],
    output: Annotated[Path, typer.Option("-o", "--output", help="CSV file to write")],
) -> None:
    """Export a profile (e.g. a planner's workbook) as CSV; exit 1 if it has errors."""
    # The profile library and openpyxl: only for this command.
    from worker.profiles.csv_io import profile_to_csv
    from worker.profiles.library import load_profile  # as above

    def body() -> int:
        loaded = load_profile(profile)
        issues = list(loaded.issues)
        print_issues(issues)
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(profile_to_csv(loaded), encoding="utf-8")
        out_console.print(f"wrote {output}: {len(loaded.parts)} parts", markup=False)
        return EXIT_ERROR if has_errors(issues) else 0

    run_guarded(body)
