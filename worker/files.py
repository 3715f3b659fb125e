"""Files written whole or not at all, and values cached by the identity of the file they came from.

Every writer of a file other processes may read at any moment (job records, USD layers, GLB
exports, uploads, reports) goes through :func:`atomic_path` or :func:`atomic_write`: the bytes
land in a temporary file in the destination's own folder (a rename is atomic only within one
file system), are flushed to disk, get the permissions an ordinary new file would have, and
replace the destination by a rename; the folder is then synced so the rename itself survives a
crash. A reader therefore sees the old file or the new one, never a part of either.

:class:`SignatureCache` memoizes what is derived from a file (a parsed profile, a layer's review,
a JSON report) on the file's signature (device, inode, modification time, size): a rewrite by
rename changes the inode, an in-place edit the time or the size, so a changed file is read again.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Generic, TypeVar

__all__ = ["FileSignature", "SignatureCache", "atomic_path", "atomic_write", "current_umask",
           "file_signature", "fsync_folder", "sha256_of"]

T = TypeVar("T")

FileSignature = tuple[int, int, int, int]


def current_umask() -> int:
    """The process's umask.

    Read from ``/proc/self/status`` where there is one: setting it and putting it back (the
    only portable way, there is no getter) opens a moment in which another thread of the
    process (the API's) would create files and folders with no mask at all.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _default_mode() -> int:
    """The permissions ``open(..., "w")`` would give a new file under the current umask."""
    return 0o666 & ~current_umask()


def fsync_folder(folder: Path) -> None:
    """Flush ``folder``'s entries (a rename into it) to disk; best effort, as some file systems
    cannot sync a directory."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, mode: int | None = None, *, suffix: str = ".tmp",
                durable: bool = True) -> Iterator[Path]:
    """A temporary path beside ``path``; when the block ends without an exception, the file
    written there replaces ``path``.

    For writers that want a file name rather than a handle (``Sdf.Layer.Export``). The file is
    synced, given ``mode`` (default: the mode of the file it replaces, or what a new file would
    get under the umask; ``mkstemp``'s 0600 would hide it from readers running as other users)
    and renamed over ``path``. On an exception the temporary file is removed and ``path`` is
    left as it was.

    Parameters
    ----------
    path : str or Path
        The destination; its folder is created when missing.
    mode : int, optional
        Permission bits of the result.
    suffix : str
        End of the temporary file's name. A writer that picks the format by the extension
        (``Sdf.Layer.Export``: a ``.tmp`` file would be written as text) passes ``path``'s.
    durable : bool
        Sync the file and the folder to disk (default). A file inside a folder that is itself
        published by one rename (an asset folder: a crash leaves the previous folder and the
        job, being idempotent, runs again) may skip the syncs, which cost tens of milliseconds
        per layer on a loaded disk; readers still never see a partial file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, raw = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(raw)
    try:
        yield tmp
        if mode is None:
            try:
                mode = path.stat().st_mode & 0o777
            except OSError:
                mode = _default_mode()
        if durable:
            with tmp.open("rb") as handle:
                os.fsync(handle.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if durable:
        fsync_folder(path.parent)


def atomic_write(path: str | Path, data: bytes | str, mode: int | None = None, *,
                 durable: bool = True) -> None:
    """Write ``data`` (``str`` as UTF-8) to ``path`` whole or not at all (see :func:`atomic_path`)."""
    payload = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path, mode, durable=durable) as tmp:
        tmp.write_bytes(payload)


def sha256_of(path: str | Path) -> str:
    """Hex SHA-256 of the file's bytes, read in 1 MiB chunks (a fit report's ``input.sha256``
    and the job content key)."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def file_signature(path: str | Path) -> FileSignature:
    """(device, inode, mtime in ns, size) of ``path``; raises ``OSError`` when it cannot be read."""
    st = os.stat(path)
    return st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size


class SignatureCache(Generic[T]):
    """Values built from files, kept while the file's :func:`file_signature` is unchanged.

    Thread-safe; holds at most ``capacity`` files and starts over when full (the values are
    cheap to rebuild, and a bound keeps a long-running service from growing).

    Parameters
    ----------
    build : callable
        ``build(path) -> value``; called outside the lock.
    capacity : int
        Most files kept.
    """

    def __init__(self, build: Callable[[Path], T], capacity: int = 4096) -> None:
        self._build = build
        self._capacity = capacity
        self._entries: dict[str, tuple[FileSignature, T]] = {}
        self._lock = threading.Lock()

    def get(self, path: str | Path) -> T:
        """``build(path)``, or the value built for the same signature before.

        A file that cannot be stat'ed is built uncached (``build`` decides what a missing file
        means).
        """
        path = Path(path)
        try:
            signature = file_signature(path)
        except OSError:
            return self._build(path)
        key = str(path)
        with self._lock:
            hit = self._entries.get(key)
        if hit is not None and hit[0] == signature:
            return hit[1]
        value = self._build(path)
        with self._lock:
            if len(self._entries) >= self._capacity:
                self._entries.clear()
            self._entries[key] = (signature, value)
        return value

    def discard(self, path: str | Path) -> None:
        """Forget the value of ``path``, so the next :meth:`get` builds it again (the value
        depends on something besides the file that has changed)."""
        with self._lock:
            self._entries.pop(str(Path(path)), None)

    def clear(self) -> None:
        """Forget every value (tests; a service reloading its configuration)."""
        with self._lock:
            self._entries.clear()
