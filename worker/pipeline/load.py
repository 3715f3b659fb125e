"""A rig file as every command fits or converts it: read, unit scale out of the joints, the
default clip first."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from worker.core.clips import ClipChoice, choose_default_clip, default_first
from worker.core.limits import Limits
from worker.core.rig import Rig, normalize_unit_scale
from worker.exchange import load_rig, rig_cache


def load_normalized(path: str | Path, limits: Limits | None = None,
                    meanwhile: Callable[[], object] | None = None) -> Rig:
    """Import a rig file and move any shared unit scale out of the joints.

    ``meanwhile``: work for this process while a loader child reads the file
    (:func:`worker.exchange.load_rig`)."""
    # A worker that kept these bytes' rig also keeps its normalized form (same objects).
    return rig_cache.derived(load_rig(path, limits, meanwhile=meanwhile), normalize_unit_scale)


def with_default_clip(rig: Rig, requested: str | None = None) -> tuple[Rig, ClipChoice]:
    """``rig`` with its default clip first (the writer, previews and GLB export take the
    first clip as the default) and the choice (its ``issues()`` are the ``CLIP_`` notes).

    Raises ``CLIP_UNKNOWN`` when ``requested`` names no clip of the rig.
    """
    choice = choose_default_clip(rig, requested)
    return replace(rig, animations=default_first(rig.animations, choice.index)), choice
