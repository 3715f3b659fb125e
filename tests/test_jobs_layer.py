"""worker.jobs stays free of the queue and HTTP layers: no module of it loads Celery or FastAPI."""

from __future__ import annotations

import os
import subprocess
import sys

from tests.support import ROOT

MODULES = sorted(f"worker.jobs.{p.stem}" for p in (ROOT / "worker" / "jobs").glob("*.py")
                 if p.stem != "__init__")


def test_worker_jobs_imports_neither_celery_nor_fastapi() -> None:
    code = (f"import sys\nfor name in {MODULES!r}:\n    __import__(name)\n"
            "print(sorted(m for m in ('celery', 'fastapi', 'starlette', 'kombu') "
            "if m in sys.modules))")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120, check=True)
    assert len(MODULES) >= 9
    assert done.stdout.strip() == "[]", done.stdout
