"""Shared fixtures. Tests that need the real rigs skip with a reason when ../shared is absent."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_RIGS = Path(os.environ.get("CAPFIT_SHARED_RIGS", ROOT.parent / "shared" / "rigs"))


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
