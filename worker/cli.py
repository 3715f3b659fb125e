"""The ``capfit`` command line.

Every command reports problems as one line per issue starting with its code
(``PROFILE_UNKNOWN_BONE: ...``) on stderr, and exits 0 only when no error occurred. No
traceback reaches the user (set ``CAPFIT_DEBUG=1`` to see one).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from worker.issues import CapfitError, Issue, Severity, issue

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Fit capsule colliders to skinned characters and write them into USD.")
err_console = Console(stderr=True, highlight=False, soft_wrap=True)
out_console = Console(highlight=False, soft_wrap=True)

EXIT_ERROR = 1
EXIT_USAGE = 2


@app.callback()
def _root() -> None:
    """capfit: capsule colliders for skinned characters, in USD."""


def print_issues(issues: Iterable[Issue], show_info: bool = False) -> None:
    styles = {Severity.ERROR: "bold red", Severity.WARNING: "yellow", Severity.INFO: "dim"}
    for item in issues:
        if item.severity is Severity.INFO and not show_info:
            continue
        err_console.print(item.line(), style=styles[item.severity], markup=False)


def run_guarded(action: Callable[[], int]) -> None:
    """Run a command body; coded errors and unexpected exceptions become one line + exit 1."""
    try:
        code = action()
    except CapfitError as err:
        print_issues([err.issue])
        raise typer.Exit(EXIT_ERROR) from None
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    except (typer.Exit, typer.Abort):
        raise
    except Exception as err:
        if os.environ.get("CAPFIT_DEBUG"):
            raise
        print_issues([issue("JOB_INTERNAL", detail=f"{type(err).__name__}: {err}")])
        raise typer.Exit(EXIT_ERROR) from None
    raise typer.Exit(code)


@app.command()
def convert(
    input: Annotated[Path, typer.Argument(help="Rig file: .fbx .glb .gltf .usd .usda .usdc .usdz")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output stage (.usd/.usda/.usdc)")],
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Also print info notes")] = False,
) -> None:
    """Convert a rig to a UsdSkel stage."""

    def body() -> int:
        from worker.pipeline import convert_file

        started = time.perf_counter()
        result = convert_file(input, output)
        print_issues(result.issues, show_info=verbose)
        rig = result.rig
        out_console.print(
            f"wrote {output} ({rig.skeleton.joint_count} joints, {len(rig.meshes)} meshes, "
            f"{len(rig.animations)} clips) in {time.perf_counter() - started:.2f} s",
            markup=False)
        return 0

    run_guarded(body)


def main(argv: list[str] | None = None) -> Any:
    """Console-script entry point."""
    return app(args=argv if argv is not None else sys.argv[1:], prog_name="capfit")


if __name__ == "__main__":
    main()
