"""``python -m worker.cli`` is the ``capfit`` command."""

from worker.cli import run

run()
