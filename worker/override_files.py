"""Where an asset's overrides file is (:func:`find_overrides`), apart from
:mod:`worker.overrides`: every fit looks, few assets have one, and the overrides' pydantic
models are built only for those."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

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
