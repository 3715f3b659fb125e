"""``python -m worker`` is the ``capfit`` command."""

from worker.cli import run

run()
