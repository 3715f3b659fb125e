"""Loaded rigs kept by the input's content in a long-lived process (queue workers).

The same input bytes come back often: a re-check-in with another profile, other overrides or
options, another asset name, a retry. A worker that kept the :class:`~worker.core.rig.Rig`
the loader child returned for those bytes need not fork a loader and read the file again.

The key is the sha256 of the file's bytes, its suffix and the load limits; a rig is kept only
when the file's size, times and inode did not change while it was read (so the key is the
content that was read). Every array of a kept rig is made read-only, so no job can change what
a later job gets: the pipeline builds new rigs (``dataclasses.replace``) and new arrays; an
in-place write would raise instead of leaking into the next job. At most
:data:`MAX_ENTRIES` rigs and :data:`MAX_BYTES` of arrays are kept, least recently used out.

Off unless :func:`enable` is called (``capfit worker`` pool processes do); ``capfit fit``
loads once and exits.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from worker.core.limits import Limits
from worker.core.rig import Rig

MAX_ENTRIES = 4
MAX_BYTES = 256 * 2**20
"""The arrays of kept rigs together, per process; a bigger rig is not kept."""

Key = tuple[str, str, str]

_enabled = False
_entries: OrderedDict[Key, tuple[Rig, int]] = OrderedDict()
_derived: dict[Key, dict[str, Rig]] = {}
hits = 0
misses = 0


def enable(on: bool = True) -> None:
    """Turn the cache on (a long-lived worker process) or off, which also drops every kept rig."""
    global _enabled
    _enabled = on
    if not on:
        _entries.clear()
        _derived.clear()


def enabled() -> bool:
    """Whether :func:`enable` turned the cache on in this process."""
    return _enabled


def _identity(st: os.stat_result) -> tuple[int, ...]:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def key_for(path: Path, suffix: str, limits: Limits) -> tuple[Key, tuple[int, ...]]:
    """(the cache key of ``path``'s current bytes, the file's identity when it was hashed)."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        identity = _identity(os.fstat(handle.fileno()))
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return (digest.hexdigest(), suffix, repr(limits)), identity


def get(key: Key) -> Rig | None:
    """The kept rig of ``key`` (made most recently used), None when it is not kept; counted
    in :data:`hits` / :data:`misses`."""
    global hits, misses
    found = _entries.get(key)
    if found is None:
        misses += 1
        return None
    hits += 1
    _entries.move_to_end(key)
    return found[0]


def derived(rig: Rig, make: Callable[[Rig], Rig]) -> Rig:
    """``make(rig)``, remembered with ``rig`` when ``rig`` is a kept one (``make`` must be a
    pure function of the rig, :func:`worker.core.rig.normalize_unit_scale` say): a later job
    with the same bytes then gets the same objects, and what is remembered by their identity
    (:func:`worker.core.precision.stored_animations`) is found again."""
    for key, (kept, size) in _entries.items():
        if kept is rig:
            memo = _derived.setdefault(key, {})
            name = f"{make.__module__}.{make.__qualname__}"
            if name not in memo:
                memo[name] = made = make(rig)
                _entries[key] = (kept, size + (_freeze(made) if made is not rig else 0))
            return memo[name]
    return make(rig)


def put(key: Key, identity: tuple[int, ...], path: Path, rig: Rig) -> Rig:
    """Keep ``rig`` (frozen) under ``key`` if ``path`` is still the file that was hashed;
    returns the rig to use (the frozen one when kept)."""
    try:
        if _identity(path.stat()) != identity:
            return rig  # changed while it was read: the key may not be what was loaded
    except OSError:
        return rig
    size = _freeze(rig)
    if size > MAX_BYTES:
        return rig
    _derived.pop(key, None)
    _entries[key] = (rig, size)
    _entries.move_to_end(key)
    while len(_entries) > MAX_ENTRIES or sum(s for _, s in _entries.values()) > MAX_BYTES:
        gone, _ = _entries.popitem(last=False)
        _derived.pop(gone, None)
    return rig


def _freeze(value: Any, seen: set[int] | None = None) -> int:
    """Make every numpy array reachable from ``value`` read-only; returns their bytes."""
    seen = set() if seen is None else seen
    if id(value) in seen:
        return 0
    seen.add(id(value))
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
        return int(value.nbytes)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(_freeze(getattr(value, f.name), seen) for f in dataclasses.fields(value))
    if isinstance(value, list | tuple):
        return sum(_freeze(v, seen) for v in value)
    if isinstance(value, dict):
        return sum(_freeze(v, seen) for v in value.values())
    return 0
