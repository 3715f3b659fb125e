"""The ``capfit`` typer app, with every command registered here.

Each command group lives in its own module and is registered below, explicitly and in the
order ``capfit --help`` lists them; the groups share :mod:`worker.cli.reporting` and import
nothing from here, so there is no cycle. The program itself (``main``, ``run``) is
:mod:`worker.cli.program`, which imports this module only for a call that needs typer.
"""

from __future__ import annotations

import typer

from worker.cli.fit import convert, demo, fit
from worker.cli.profiles import profiles_app
from worker.cli.queue import (
    reindex_command,
    schemas_command,
    serve_command,
    submit_command,
    sweep_command,
    worker_command,
)
from worker.cli.watch import watch_command

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Fit capsule colliders to skinned characters and write them into USD.")


@app.callback()
def _root() -> None:
    """capfit: capsule colliders for skinned characters, in USD."""


app.command()(convert)
app.command()(fit)
app.command()(demo)
app.add_typer(profiles_app, name="profiles")
app.command("worker")(worker_command)
app.command("serve")(serve_command)
app.command("submit")(submit_command)
app.command("watch")(watch_command)
app.command("schemas")(schemas_command)
app.command("reindex")(reindex_command)
app.command("sweep")(sweep_command)
