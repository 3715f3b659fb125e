"""How every ``capfit`` command reports: consoles, coded one-line issues and exit codes.

Every command reports problems as one line per issue starting with its code
(``PROFILE_UNKNOWN_BONE: ...``) on stderr, and exits 0 only when no error occurred. No
traceback reaches the user (set ``CAPFIT_DEBUG=1`` to see one).
"""

from __future__ import annotations

import os
import re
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
    plain = not _is_terminal(sys.stderr)
    for item in issues:
        if item.severity is Severity.INFO and not show_info:
            continue
        line = item.line()
        if plain and _rich_writes_as_is(line):
            sys.stderr.write(line + "\n")  # what rich writes, without its ~0.06 s import
        else:
            err_console.print(line, style=styles[item.severity], markup=False)


_REWRITTEN = re.compile(r"[\t\x07\x08\x0b\x0c\x0d]|:\S*?:")
"""What rich would change in a line it writes to a file: tabs (expanded by cell width),
the control codes it strips, and anything its emoji codes (``:name:``) could match."""


def _rich_writes_as_is(line: str) -> bool:
    return _REWRITTEN.search(line) is None


def _is_terminal(stream: Any) -> bool:
    """Whether rich would treat ``stream`` as a terminal (styles, colours): its
    ``Console.is_terminal`` rules; a notebook or IDLE counts as one here (rich decides)."""
    if "ipykernel" in sys.modules or "idlelib" in sys.modules:
        return True
    tty_compatible = os.environ.get("TTY_COMPATIBLE", "")
    if tty_compatible in ("0", "1"):
        return tty_compatible == "1"
    force_color = os.environ.get("FORCE_COLOR")
    if force_color is not None:
        return force_color != ""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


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
