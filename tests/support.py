"""Paths and the real-rig helpers the tests import (``from tests.support import ...``).

Tests that need the real rigs skip with a reason when ../shared is absent. Fixtures live in
``tests/conftest.py``; this module holds what test modules call directly, so nothing imports
conftest (which is not importable under ``--import-mode=importlib``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_RIGS = Path(os.environ.get("CAPFIT_SHARED_RIGS", ROOT.parent / "shared" / "rigs"))


def load_seed_port() -> ModuleType:
    """``bench/seed_port.py``, the literal port of the seed tool's radius loop (not a package
    module: loaded from its file, once)."""
    import importlib.util
    import sys

    if "seed_port" in sys.modules:
        return sys.modules["seed_port"]
    spec = importlib.util.spec_from_file_location("seed_port", ROOT / "bench" / "seed_port.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules["seed_port"] = module
    spec.loader.exec_module(module)
    return module


def shared_rig_names() -> list[str]:
    """File names of the real third-party rigs (empty when ../shared/rigs is absent)."""
    manifest = SHARED_RIGS / "manifest.json"
    if not manifest.exists():
        return []
    return sorted(entry["file"] for entry in json.loads(manifest.read_text()))


def shared_rig(name: str) -> Path:
    """Path of one shared rig, skipping the test when the shared folder is absent."""
    path = SHARED_RIGS / name
    if not path.exists():
        pytest.skip(f"real rig {name} not available: {SHARED_RIGS} is absent "
                    "(set CAPFIT_SHARED_RIGS or check out ../shared)")
    return path


def shared_rigs_with_suffix(*suffixes: str) -> list[str]:
    names = [n for n in shared_rig_names() if n.lower().endswith(suffixes)]
    # One placeholder param keeps the test visible (and skipped with a reason) without ../shared.
    return names or ["<shared rigs absent>"]


def churn_faults() -> int:
    """Page faults of five rounds of four 1 MiB arrays made and freed together, after one
    round to warm up: with glibc's defaults the freed top of the heap goes back to the kernel
    each round, and the next round faults every page in again (~1,000 a round)."""
    import resource

    import numpy as np

    def churn() -> None:
        arrays = [np.ones(1 << 17) for _ in range(4)]
        del arrays

    churn()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        churn()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
