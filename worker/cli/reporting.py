"""How every ``capfit`` command reports: consoles, coded one-line issues and exit codes.

Every command reports problems as one line per issue starting with its code
(``PROFILE_UNKNOWN_BONE: ...``) on stderr, and exits 0 only when no error occurred. No
traceback reaches the user (set ``CAPFIT_DEBUG=1`` to see one).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any, cast

from worker.config import debug_enabled
from worker.issues import CapfitError, Issue, Severity, issue

if TYPE_CHECKING:
    from rich.console import Console

EXIT_ERROR = 1
EXIT_USAGE = 2


class _ConsoleOnFirstUse:
    """A ``rich.console.Console`` made when first used: importing rich costs about 0.06 s of
    CPU, and a quiet fit with nothing to report prints nothing. (Console looks ``sys.stdout``
    / ``sys.stderr`` up when it writes, so making it later changes nothing.)"""

    def __init__(self, **options: Any) -> None:
        self._options = options
        self._console: Console | None = None

    def _made(self) -> Console:
        if self._console is None:
            from rich.console import Console  # ~0.06 s of CPU: only once something is printed

            self._console = Console(**self._options)
        return self._console

    def __getattr__(self, name: str) -> Any:
        return getattr(self._made(), name)

    # Special methods are looked up on the type, not through __getattr__: rich's Progress and
    # Live enter the console they are given.
    def __enter__(self) -> Console:
        return self._made().__enter__()

    def __exit__(self, *exc: object) -> None:
        self._made().__exit__(*exc)


err_console = cast("Console", _ConsoleOnFirstUse(stderr=True, highlight=False, soft_wrap=True))
out_console = cast("Console", _ConsoleOnFirstUse(highlight=False, soft_wrap=True))


def print_issues(issues: Iterable[Issue], show_info: bool = False) -> None:
    """Print each issue as its one coded line on stderr (info notes only with ``show_info``)."""
    styles = {Severity.ERROR: "bold red", Severity.WARNING: "yellow", Severity.INFO: "dim"}
    for item in issues:
        if item.severity is Severity.INFO and not show_info:
            continue
        err_console.print(item.line(), style=styles[item.severity], markup=False)


def guarded(action: Callable[[], int]) -> int:
    """Run a command body and return its exit status; coded errors and unexpected exceptions
    become one line and status 1. typer's own exits pass through (a body may raise them)."""
    try:
        return action()
    except CapfitError as err:
        print_issues([err.issue])
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 130
    except Exception as err:
        typer = sys.modules.get("typer")  # imported by whoever could raise its exits
        if typer is not None and isinstance(err, (typer.Exit, typer.Abort)):
            raise
        if debug_enabled():
            raise
        # Redis (or a broker) out of reach is an outage, not a bug of ours.
        unreachable = type(err).__module__.split(".")[0] in ("redis", "kombu", "amqp")
        print_issues([issue("JOB_UNAVAILABLE" if unreachable else "JOB_INTERNAL",
                            detail=f"{type(err).__name__}: {err}")])
        return EXIT_ERROR


def run_guarded(action: Callable[[], int]) -> None:
    """:func:`guarded` for a typer command: its status as ``typer.Exit``."""
    import typer  # the commands that call this are typer's

    raise typer.Exit(guarded(action))
