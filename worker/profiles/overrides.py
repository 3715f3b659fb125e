"""An asset's overrides: where its file is (:func:`find_overrides`), and applying it to a
profile's part list (:func:`apply_overrides`).

The file's format, its pydantic models and their reading are :mod:`worker.contracts.overrides`;
this module uses the models only as types, so a fit looks for an overrides file without
building them (few assets have one).

Order of application: ``parts`` (changes and deletions), then ``add`` -- so a part may be
deleted and added again under the same name. A deleted *required* part is not reported as
missing (the artist removed it on purpose; an ``OVERRIDE_APPLIED`` note says so).
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from worker.issues import Issue, issue
from worker.profiles.model import PartRow, Profile, with_parts

if TYPE_CHECKING:
    from worker.contracts.overrides import Overrides

__all__ = ["OVERRIDE_SUFFIXES", "apply_overrides", "find_overrides"]

OVERRIDE_SUFFIXES = (".capfit.yaml", ".capfit.yml", ".capfit.json")


def find_overrides(asset_path: str | os.PathLike[str],
                   confine: Callable[[str], Path] | None = None) -> Path | None:
    """The overrides file of an asset, if there is one.

    Looked for next to the asset, in this order: ``<file name><suffix>`` (``hero.fbx.capfit.yaml``
    -- unambiguous when ``hero.fbx`` and ``hero.glb`` share a folder), then
    ``<stem><suffix>`` (``hero.capfit.yaml``), each with the suffixes
    ``.capfit.yaml``, ``.capfit.yml``, ``.capfit.json``. The first existing file wins.

    Parameters
    ----------
    confine : callable, optional
        The check an explicit overrides path gets (the API and queue workers pass
        :func:`worker.jobs.intake.confine_path` to the asset roots). The file found goes through it
        before anything of it is read, so a link next to the input that points out of the
        roots is refused (``JOB_PATH_OUTSIDE_ROOTS``) instead of read, and its content (key
        names in an ``OVERRIDE_SYNTAX`` message) never reaches a job record. With it a
        symbolic link counts as found whether or not its target exists, so the answer does
        not tell which files exist outside the roots. Returns the confined (resolved) path.

    Raises
    ------
    CapfitError
        Whatever ``confine`` raises.
    """
    asset = Path(asset_path)
    for base in (asset.name, asset.stem):
        for suffix in OVERRIDE_SUFFIXES:
            candidate = asset.with_name(base + suffix)
            if confine is not None and (candidate.is_symlink() or candidate.is_file()):
                return confine(str(candidate))
            if candidate.is_file():
                return candidate
    return None


def _describe(options: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={list(v) if isinstance(v, tuple) else v}" for k, v in options.items())


def apply_overrides(profile: Profile, overrides: Overrides) -> tuple[Profile, list[Issue]]:
    """The profile with the overrides applied to its part list (bones are not resolved here:
    bones named by overrides are checked when the result is resolved, so each problem is
    reported once).

    Returns
    -------
    profile : Profile
        A copy; changed parts keep their line unless their bones were replaced.
    issues : list of Issue
        ``OVERRIDE_APPLIED`` (info) per change, ``OVERRIDE_UNKNOWN_PART`` for a ``parts`` entry
        the profile lacks (with close part names in ``args["suggestions"]``),
        ``OVERRIDE_SYNTAX`` for an ``add`` entry whose name the profile already has.
        Unknown bones are found later by :func:`worker.profiles.matching.resolve`
        (``OVERRIDE_UNKNOWN_BONE``).
    """
    file = overrides.source
    issues: list[Issue] = []
    rows = list(profile.parts)
    names = [r.name for r in rows]
    deleted: list[str] = []
    for name, change in overrides.parts.items():
        pointer = f"parts.{name}"
        if name not in names:
            close = difflib.get_close_matches(name, names, n=3, cutoff=0.6)
            issues.append(issue("OVERRIDE_UNKNOWN_PART", pointer, file, part=name,
                                suggestions=", ".join(close) or "(none)"))
            continue
        at = names.index(name)
        row = rows[at]
        if change.delete:
            deleted.append(name)
            note = " (a required part)" if name in profile.required else ""
            issues.append(issue("OVERRIDE_APPLIED", pointer, file,
                                detail=f"deleted part {name}{note}"))
            continue
        options = change.spec_kwargs()
        head = change.head or row.head
        tail = change.tail or row.tail
        bones_from = (("override" if change.head else row.bones_from[0]),
                      ("override" if change.tail else row.bones_from[1]))
        replaced = change.head is not None or change.tail is not None
        rows[at] = replace(row, head=head, tail=tail, options={**row.options, **options},
                           bones_from=bones_from, line=None if replaced else row.line,
                           file=file if replaced else row.file)
        what = [_describe(options)] if options else []
        if replaced:
            what.append(f"bones {head} -> {tail}")
        issues.append(issue("OVERRIDE_APPLIED", pointer, file,
                            detail=f"part {name}: " + ("; ".join(what) or "no change")))
    rows = [r for r in rows if r.name not in deleted]
    current = {r.name for r in rows}
    for name, new in overrides.add.items():
        pointer = f"add.{name}"
        if name in current:
            issues.append(issue("OVERRIDE_SYNTAX", pointer, file,
                                detail=f"part '{name}' is already in profile "
                                f"'{profile.name}'; change it under parts.{name}"))
            continue
        options = new.spec_kwargs()
        rows.append(PartRow(name, new.head, new.tail, options, None, "override", file,
                            ("override", "override")))
        current.add(name)
        extra = f" ({_describe(options)})" if options else ""
        issues.append(issue("OVERRIDE_APPLIED", pointer, file,
                            detail=f"added part {name}: {new.head} -> {new.tail}{extra}"))
    return with_parts(profile, rows, exempt=[d for d in deleted if d not in current]), issues
