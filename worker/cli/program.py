"""The ``capfit`` program without typer until it is needed: :func:`main` and :func:`run`.

A plain ``capfit fit RIG -o OUT -q`` (one call per asset in a batch pipeline) is read straight
from argv (:mod:`worker.cli.direct`) and runs its command's body (:mod:`worker.cli.fit_run`):
importing typer and the other command groups (the queue, the watcher, the HTTP client) costs
about 0.1 s of CPU, as much as a small fit's own step. Everything else, help and every error
of the command line included, goes to the typer app (:mod:`worker.cli.main`), as before.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import errno
import gc
import os
import sys
import threading
from typing import Any, NoReturn

from worker.cli.direct import direct_call


def main(argv: list[str] | None = None) -> Any:
    """Console-script entry point.

    A plain ``fit`` or ``convert`` call runs its command directly (see
    :mod:`worker.cli.direct`: typer's import and argument handling cost more CPU than a small
    fit); everything else, help and errors included, goes through typer.
    """
    args = list(argv if argv is not None else sys.argv[1:])
    call = direct_call(args)
    if call is None:
        # typer and every command group: only for what the direct route leaves to them.
        from worker.cli.main import app
        from worker.logs import configure

        # Plain lines for people; the service commands (worker, serve) switch to JSON lines.
        # Not on the direct route: nothing a plain fit runs logs, and `logging` costs ~7 ms.
        configure("plain")
        return app(args=args, prog_name="capfit")
    try:
        code = call()
    except OSError as err:  # as click does: a closed pipe (capfit fit ... | head) is exit 1
        if err.errno != errno.EPIPE:
            raise
        sys.exit(1)
    sys.exit(code)


def run() -> NoReturn:
    """The ``capfit`` program (console script, ``python -m worker``): :func:`main`, then the
    process ends without the interpreter's teardown.

    Tearing down a process that has loaded numpy, pxr and pydantic (every module's objects
    freed one by one, then OpenUSD's static destructors) costs about 0.1 s of CPU, a tenth of
    a small ``capfit fit`` (mixamo_ybot, medians of 9 alternating: 1.19 -> 1.06 s), and
    leaves nothing behind that the caller sees: every file capfit writes is closed when its
    step ends. What an exit does that matters is done here, in the interpreter's order:
    the atexit handlers, then Python's and C's standard streams flushed; the status is the
    ``SystemExit``'s, as Python would give it. With a non-daemon thread still running, or a
    stream that cannot be flushed, the interpreter exits as usual (it joins the thread,
    reports the stream). An exception other than ``SystemExit`` leaves as usual too.
    """
    if sys.argv[1:2] in (["fit"], ["convert"]):
        # One job, then the process ends: no cyclic garbage collection. A fit's own objects
        # form no reference cycles (tests/test_cli_exit.py checks it), so the collector's
        # passes only traverse, again and again, the objects the imports made: ~50 ms of CPU
        # per fit (mixamo_ybot, Michelle: 120 young, 11 middle and one full pass).
        gc.disable()
    code: str | int | None = None
    try:
        main()
    except SystemExit as done:
        code = done.code
    if any(t.is_alive() and not t.daemon for t in threading.enumerate()
           if t is not threading.main_thread()):
        sys.exit(code)
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # as Python does with sys.exit("message"), before its teardown
        with contextlib.suppress(Exception):
            print(code, file=sys.stderr)
        status = 1
    atexit._run_exitfuncs()  # runs and clears them: a fallback exit below does not rerun them
    try:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
    except (OSError, ValueError):
        sys.exit(status)
    ctypes.CDLL(None).fflush(None)  # C stdio of native libraries, as exit() would
    os._exit(status)
