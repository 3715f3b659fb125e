"""The ``capfit`` command line: one module per command group, registered in :mod:`worker.cli.main`.

:func:`run` is the ``capfit`` program (console script, ``python -m worker``,
``python -m worker.cli``).

=========================== =================================================================
:mod:`worker.cli.program`   ``main`` and ``run``: the program, typer only when needed
:mod:`worker.cli.main`      the typer app, every command registered explicitly
:mod:`worker.cli.reporting` consoles, coded one-line issues, exit codes (shared by all groups)
:mod:`worker.cli.direct`    argv read directly for a plain ``fit`` / ``convert`` call
:mod:`worker.cli.fastpath`  the direct route's argument table, read from the typer annotations
:mod:`worker.cli.fit_run`   the bodies of ``fit`` and ``convert``, without typer
:mod:`worker.cli.fit`       ``fit``, ``convert``, ``demo``
:mod:`worker.cli.profiles`  ``profiles list|check|template|export``
:mod:`worker.cli.client`    the check-in API client, or the broker directly (``submit``, ``watch``)
:mod:`worker.cli.queue`     ``worker``, ``serve``, ``submit``, ``schemas``, ``reindex``, ``sweep``
:mod:`worker.cli.watch`     ``watch``: a check-in drop folder
=========================== =================================================================
"""

import os

# One OpenBLAS thread per capfit process (before numpy loads it, so here, ahead of every CLI
# module; a caller's setting wins): the fit's matrix products are small, and idle BLAS threads
# spinning after each one cost more CPU than they save (`capfit fit -q`, medians of 3
# alternating: Michelle 2.96 -> 2.60 s CPU, ybot 2.37 -> 2.12 s). Queue workers run one
# process per job slot, so they gain nothing from BLAS threads either.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# The console script's entry point (pyproject.toml: ``capfit = "worker.cli:run"``).
from worker.cli.program import run

__all__ = ["run"]
