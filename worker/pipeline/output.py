"""The asset folder of a fit, published whole: a reader sees the old folder or the new one.

The fit writes into a private folder beside the destination (same file system, so a rename
moves it), named ``.<asset>.tmp-*``; publishing renames an existing destination aside into
``.<asset>.old-*``, renames the new folder into place and removes the old one. Those two name
patterns are what a killed attempt can leave behind (the job runner removes them before a rerun).
The files inside are written with :func:`worker.files.atomic_path` / :func:`~worker.files.atomic_write`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from worker.files import current_umask, fsync_folder
from worker.issues import CapfitError


@contextlib.contextmanager
def staged_folder(destination: Path) -> Iterator[Path]:
    """A private folder beside ``destination`` to write the asset into; when the block ends
    without an exception it replaces ``destination`` (:func:`publish_folder`), otherwise it is
    removed and ``destination`` is left as it was.

    Raises
    ------
    CapfitError
        ``USD_WRITE_FAILED`` for an ``OSError`` making, filling or publishing the folder (other
        exceptions, ``CapfitError`` among them, pass through unchanged).
    """
    folder = private_folder_beside(destination)
    try:
        yield folder
        publish_folder(folder, destination)
    except OSError as err:
        raise _write_failed(destination, err) from None
    finally:
        shutil.rmtree(folder, ignore_errors=True)  # gone already once published


def private_folder_beside(destination: Path) -> Path:
    """A new empty ``.<name>.tmp-*`` folder in ``destination``'s parent (created if missing)."""
    try:
        destination.parent.mkdir(parents=True, exist_ok=True)
        folder = Path(tempfile.mkdtemp(prefix=f".{destination.name}.tmp-", dir=destination.parent))
        # mkdtemp makes 0700; the asset is for readers running as other users too.
        folder.chmod(0o777 & ~current_umask())
        return folder
    except OSError as err:
        raise _write_failed(destination, err) from None


def publish_folder(folder: Path, destination: Path) -> None:
    """Move ``folder`` to ``destination``; an existing destination is swapped out, then removed."""
    if destination.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{destination.name}.old-", dir=destination.parent))
        os.replace(destination, old / "asset")
        os.replace(folder, destination)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(folder, destination)
    fsync_folder(destination.parent)  # the rename itself survives a crash


def _write_failed(destination: Path, err: OSError) -> CapfitError:
    return CapfitError("USD_WRITE_FAILED", file=str(destination), path=str(destination),
                       detail=f"{type(err).__name__}: {err}")
