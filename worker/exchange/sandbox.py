"""Run a loader in a child process with time and memory limits.

Why a child: native loaders (ufbx's Python bindings) can segfault on corrupt files and leak
memory by design (see :mod:`worker.exchange._ufbx_safe`), and any loader can be made to run
long or allocate much by a hostile file. In a child, a crash becomes ``IMPORT_LOADER_CRASHED``,
a hang ``IMPORT_LOADER_TIMEOUT``, too much memory ``IMPORT_LIMIT_EXCEEDED``, and leaked memory
goes back to the OS when the child exits.

Two kinds of child:

- :func:`run_isolated` forks (fast; FBX and glTF). ``os.fork`` is used directly (not
  :mod:`multiprocessing`) because Celery's prefork pool children are daemonic and may not
  start ``multiprocessing`` children.
- :func:`run_spawned` starts a fresh interpreter (``python -m worker.exchange.sandbox``; USD):
  OpenUSD runs its work on a TBB thread pool, which a forked child inherits in a broken state,
  so a USD read must not happen in a fork of a process that has used USD. Costs about 0.25 s.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pickle
import resource
import select
import signal
import struct
import subprocess
import sys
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
        data = _read_until_exit(read_fd, pid, timeout, file, memory_bytes)
    finally:
        os.close(read_fd)
    return _decode(data, file, memory_bytes)


_spares: dict[str, tuple[subprocess.Popen[bytes], int]] = {}
"""Loader processes started ahead of need, by module: (process, read end of its answer pipe)."""
_keep_spares = False


def keep_spares(on: bool = True) -> None:
    """Keep one started loader process in reserve per loader module (queue workers): the next
    USD job then does not wait the ~0.3 s it takes a fresh interpreter to import pxr."""
    global _keep_spares
    _keep_spares = on


def _start_child(module_name: str, file: str) -> tuple[subprocess.Popen[bytes], int]:
    read_fd, write_fd = os.pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "worker.exchange.sandbox", module_name, str(write_fd)],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            pass_fds=(write_fd,), close_fds=True)
    except OSError as err:
        os.close(read_fd)
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file,
                          detail=f"could not start the loader process: {err}") from None
    finally:
        os.close(write_fd)
    return proc, read_fd


def _take_child(module_name: str, file: str) -> tuple[subprocess.Popen[bytes], int]:
    spare = _spares.pop(module_name, None)
    if spare is not None and spare[0].poll() is not None:  # it died waiting: start another
        os.close(spare[1])
        spare = None
    child = spare or _start_child(module_name, file)
    if _keep_spares:
        with contextlib.suppress(CapfitError):
            _spares[module_name] = _start_child(module_name, file)
    return child


def run_spawned(
    target: str,
    *args: Any,
    timeout: float = 300.0,
    memory_bytes: int | None = None,
    file: str = "",
) -> Any:
    """Call ``target`` (``"package.module:function"``) with ``args`` in a fresh interpreter.

    Same outcomes as :func:`run_isolated`. The child imports the module first (and its
    ``CHILD_PRELOAD`` modules), then reads the request, a pickle, from its stdin, applies the
    memory limit and answers on a private pipe; both ends are this package. The child's own
    stdout and stderr are discarded: a library's chatter must not corrupt the answer or fill a
    log per job.
    """
    module_name, func_name = target.split(":")
    proc, read_fd = _take_child(module_name, file)
    try:
        assert proc.stdin is not None
        with contextlib.suppress(BrokenPipeError):  # it died at once: its exit status tells
            proc.stdin.write(pickle.dumps((func_name, args, memory_bytes),
                                          protocol=pickle.HIGHEST_PROTOCOL))
            proc.stdin.close()
        data = _read_until_exit(read_fd, proc.pid, timeout, file, memory_bytes)
    finally:
        os.close(read_fd)
        if proc.returncode is None:
            proc.returncode = 0  # reaped by _read_until_exit; Popen must not wait again
    return _decode(data, file, memory_bytes)


def _spawned_child(module_name: str, answer_fd: int) -> None:
    """The child side of :func:`run_spawned`."""
    status = 0
    try:
        # The loader's own code (pxr and all) is imported before the limit: the limit is for
        # what the file makes it do.
        module = importlib.import_module(module_name)
        for name in getattr(module, "CHILD_PRELOAD", ()):  # what the loader imports lazily
            importlib.import_module(name)
        request = sys.stdin.buffer.read()
        if not request:
            os._exit(0)  # a spare whose parent went away
        func_name, args, memory_bytes = pickle.loads(request)
        if memory_bytes:
            resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
        try:
            payload = pickle.dumps(getattr(module, func_name)(*args),
                                   protocol=pickle.HIGHEST_PROTOCOL)
            kind = 0
        except CapfitError as err:
            payload, kind = pickle.dumps(err.issue), 1
        except MemoryError:
            payload, kind = pickle.dumps(("MemoryError", "")), 2
        except ImportError as err:  # a library that could not be mapped under the limit
            starved = bool(memory_bytes) and "map segment" in str(err)
            payload = pickle.dumps(("MemoryError", "") if starved else
                                   (f"{type(err).__name__}: {err}", ""))
            kind = 2
        except BaseException as err:
            payload = pickle.dumps((f"{type(err).__name__}: {err}",
                                    traceback.format_exc(limit=3)))
            kind = 2
        _write_all(answer_fd, _HEADER.pack(kind, len(payload)) + payload)
    except BaseException:
        status = 3
    finally:
        os._exit(status)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def _read_until_exit(fd: int, pid: int, timeout: float, file: str,
                     memory_bytes: int | None = None) -> bytes:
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
        # Native code may die rather than report a failed allocation: name the limit too.
        limit = f"; its memory limit was {memory_bytes / 2**20:.0f} MiB" if memory_bytes else ""
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file, detail=f"signal {sig}{limit}")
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


if __name__ == "__main__":
    _spawned_child(sys.argv[1], int(sys.argv[2]))
