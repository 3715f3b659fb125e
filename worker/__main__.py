"""``python -m worker`` is the ``capfit`` command."""

from worker.cli.main import run

run()
