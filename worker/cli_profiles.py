"""``capfit profiles list`` and ``capfit profiles check PROFILE --rig RIG``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

profiles_app = typer.Typer(no_args_is_help=True, help="Bone profiles: list, check against a rig.")


@profiles_app.command("list")
def list_command() -> None:
    """List the profiles capfit can use (shipped and from $CAPFIT_PROFILE_DIRS)."""
    from rich.table import Table

    from worker import profiles
    from worker.cli import out_console, run_guarded

    def body() -> int:
        table = Table(show_lines=False)
        for column in ("name", "type", "parts", "source", "path / problem"):
            table.add_column(column)
        for info in profiles.list_profiles():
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
    from worker import profiles
    from worker.cli import EXIT_ERROR, out_console, print_issues, run_guarded
    from worker.issues import has_errors
    from worker.pipeline import load_normalized

    def body() -> int:
        skeleton = load_normalized(rig).skeleton
        chosen, notes = profiles.select_profile(profile, skeleton)
        match = profiles.match_profile(chosen, skeleton)
        issues = [*notes, *match.issues]
        print_issues(issues, show_info=verbose or profile == "auto")
        out_console.print(f"{chosen.name}: {match.summary()}", markup=False)
        return EXIT_ERROR if has_errors(issues) else 0

    run_guarded(body)


def register(app: typer.Typer) -> None:
    app.add_typer(profiles_app, name="profiles")
