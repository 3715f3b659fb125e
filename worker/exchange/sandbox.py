"""Run a loader in a forked child process with time and memory limits.

Why a child: native loaders (ufbx's Python bindings) can segfault on corrupt files and leak
memory by design (see :mod:`worker.exchange._ufbx_safe`). In a child, a crash becomes
``IMPORT_LOADER_CRASHED``, a hang ``IMPORT_LOADER_TIMEOUT``, and leaked memory goes back to
the OS when the child exits. ``os.fork`` is used directly (not :mod:`multiprocessing`) because
Celery's prefork pool children are daemonic and may not start ``multiprocessing`` children.
"""

from __future__ import annotations

import os
import pickle
import resource
import select
import signal
import struct
import time
import traceback
from collections.abc import Callable
from typing import Any, TypeVar

from worker.issues import CapfitError

T = TypeVar("T")

_HEADER = struct.Struct("!BQ")  # kind (0 ok, 1 coded error, 2 other error), payload length


def run_isolated(
    func: Callable[..., T],
    *args: Any,
    timeout: float = 300.0,
    memory_bytes: int | None = None,
    file: str = "",
) -> T:
    """Call ``func(*args)`` in a forked child and return its (picklable) result.

    A :class:`CapfitError` raised in the child is re-raised here. Any other exception in the
    child becomes ``IMPORT_PARSE_FAILED`` with its message; death by a signal becomes
    ``IMPORT_LOADER_CRASHED``; exceeding ``timeout`` kills the child and raises
    ``IMPORT_LOADER_TIMEOUT``; running out of the ``memory_bytes`` address space raises
    ``IMPORT_LIMIT_EXCEEDED``.
    """
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        status = 0
        try:
            os.close(read_fd)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            if memory_bytes:
                resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
            try:
                payload = pickle.dumps(func(*args), protocol=pickle.HIGHEST_PROTOCOL)
                kind = 0
            except CapfitError as err:
                payload, kind = pickle.dumps(err.issue), 1
            except MemoryError:
                payload, kind = pickle.dumps(("MemoryError", "")), 2
            except BaseException as err:
                detail = f"{type(err).__name__}: {err}"
                payload = pickle.dumps((detail, traceback.format_exc(limit=3)))
                kind = 2
            _write_all(write_fd, _HEADER.pack(kind, len(payload)) + payload)
        except BaseException:
            status = 3
        finally:
            os._exit(status)
    os.close(write_fd)
    try:
        data = _read_until_exit(read_fd, pid, timeout, file)
    finally:
        os.close(read_fd)
    return _decode(data, file, memory_bytes)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def _read_until_exit(fd: int, pid: int, timeout: float, file: str) -> bytes:
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            raise CapfitError("IMPORT_LOADER_TIMEOUT", file=file, seconds=round(timeout, 1))
        ready, _, _ = select.select([fd], [], [], min(remaining, 1.0))
        if not ready:
            continue
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            break
        chunks.append(chunk)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        sig = signal.Signals(os.WTERMSIG(status)).name
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file, detail=f"signal {sig}")
    data = b"".join(chunks)
    if os.WEXITSTATUS(status) != 0 or len(data) < _HEADER.size:
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file,
                          detail=f"exit status {os.WEXITSTATUS(status)}")
    return data


def _decode(data: bytes, file: str, memory_bytes: int | None) -> Any:
    kind, length = _HEADER.unpack_from(data)
    payload = data[_HEADER.size:_HEADER.size + length]
    if len(payload) != length:
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file, detail="result was cut short")
    value = pickle.loads(payload)
    if kind == 0:
        return value
    if kind == 1:
        err = CapfitError.__new__(CapfitError)
        err.issue = value
        Exception.__init__(err, value.line())
        return _raise(err.with_file(file))
    detail, _tb = value
    if detail == "MemoryError":
        raise CapfitError("IMPORT_LIMIT_EXCEEDED", file=file, what="loader memory",
                          value="more", limit=memory_bytes)
    raise CapfitError("IMPORT_PARSE_FAILED", file=file, detail=detail)


def _raise(err: BaseException) -> Any:
    raise err
