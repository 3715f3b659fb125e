"""Where the data files that ship with capfit are: the shipped profiles and the schemas.

The repository keeps them at its top level (``profiles/``, ``schemas/``, the source of truth);
``worker/_data/profiles`` and ``worker/_data/schemas`` are symbolic links to those folders, and
the wheel carries their files as package data at the same place. So one lookup through
:mod:`importlib.resources` finds them in a checkout, an editable install and a regular
``pip install capfit`` alike.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["schema_dir", "shipped_profiles_dir"]


def _data_dir(name: str) -> Path:
    """The folder ``worker/_data/<name>``, through the symbolic link in a checkout.

    Resolved, so that a checkout names the top-level folder (``<repo>/profiles/...``) in
    profile paths and messages, as it always did.
    """
    folder = resources.files("worker").joinpath("_data", name)
    # A file-system install gives a Path; capfit is never imported from a zip archive.
    if not isinstance(folder, Path):
        raise RuntimeError(f"capfit's data folder {name!r} is not on the file system: {folder}")
    return folder.resolve()


def shipped_profiles_dir() -> Path:
    """The folder of the profiles that ship with capfit (``profiles/`` in the repository)."""
    return _data_dir("profiles")


def schema_dir() -> Path:
    """The folder of the JSON Schemas and ``ISSUES.md`` (``schemas/`` in the repository)."""
    return _data_dir("schemas")
