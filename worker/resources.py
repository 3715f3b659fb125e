"""Where the data files that ship with capfit are: the shipped profiles, the schemas and the
QA dashboard's web files.

The repository keeps them at its top level (``profiles/``, ``schemas/``, the source of truth);
``worker/_data/profiles`` and ``worker/_data/schemas`` are symbolic links to those folders, and
the wheel carries their files as package data at the same place. So one lookup through
:mod:`importlib.resources` finds them in a checkout, an editable install and a regular
``pip install capfit`` alike.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["qa_web_dir", "schema_dir", "shipped_profiles_dir"]


def _package_dir(*parts: str) -> Path:
    """The folder ``worker/<parts...>``, resolved (through the symbolic links of a checkout, so
    that it names the top-level folder, ``<repo>/profiles/...``, in paths and messages)."""
    folder = resources.files("worker").joinpath(*parts)
    # A file-system install gives a Path; capfit is never imported from a zip archive.
    if not isinstance(folder, Path):
        raise RuntimeError(f"capfit's data folder {folder} is not on the file system")
    return folder.resolve()


def shipped_profiles_dir() -> Path:
    """The folder of the profiles that ship with capfit (``profiles/`` in the repository)."""
    return _package_dir("_data", "profiles")


def schema_dir() -> Path:
    """The folder of the JSON Schemas and ``ISSUES.md`` (``schemas/`` in the repository)."""
    return _package_dir("_data", "schemas")


def qa_web_dir() -> Path:
    """The QA dashboard's HTML, scripts and styles (``worker/qa_web``)."""
    return _package_dir("qa_web")
