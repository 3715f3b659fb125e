"""``python -m worker.cli`` is the ``capfit`` command."""

from worker.cli.main import run

run()
