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

import atexit
import contextlib
import ctypes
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
from dataclasses import dataclass, replace
from typing import Any, NoReturn, TypeVar

from worker.issues import CapfitError

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None  # type: ignore[assignment]

T = TypeVar("T")

_HEADER = struct.Struct("!BQ")  # kind (0 ok, 1 coded error, 2 other error), payload length
_ELAPSED = struct.Struct("!d")
"""An answer's payload starts with the seconds the child spent on the call: a load that took
longer than its budget is a timeout even when its answer was waiting, read late (the parent
was busy importing meanwhile)."""
_COUNT = struct.Struct("!Q")
"""Then the pickle's length and the number of out-of-band buffers, then each buffer's length
(pickle protocol 5): a rig's large arrays travel as their own bytes, written from the child's
arrays and unpickled as views of the one buffer the parent reads the answer into, so neither
side makes a copy of them (a 600k-vertex rig is ~40 MB)."""
_ALIGN = 64
"""Out-of-band buffers start at multiples of this many bytes from the answer's first byte."""
_PIPE_BYTES = 1 << 20
"""Pipe capacity asked for on Linux (default 64 KiB): fewer wake-ups per answer."""


def _answer_pipe() -> tuple[int, int]:
    """``os.pipe()``, with a larger capacity where the system allows it."""
    read_fd, write_fd = os.pipe()
    setsize = getattr(fcntl, "F_SETPIPE_SZ", None) if fcntl is not None else None
    if setsize is not None:
        with contextlib.suppress(OSError):
            fcntl.fcntl(write_fd, setsize, _PIPE_BYTES)
    return read_fd, write_fd


def run_isolated(
    func: Callable[..., T],
    *args: Any,
    timeout: float = 300.0,
    memory_bytes: int | None = None,
    file: str = "",
    meanwhile: Callable[[], object] | None = None,
) -> T:
    """Call ``func(*args)`` in a forked child and return its (picklable) result.

    A :class:`CapfitError` raised in the child is re-raised here. Any other exception in the
    child becomes ``IMPORT_PARSE_FAILED`` with its message; death by a signal becomes
    ``IMPORT_LOADER_CRASHED``; exceeding ``timeout`` kills the child and raises
    ``IMPORT_LOADER_TIMEOUT``; mapping more than ``memory_bytes`` of address space beyond
    what the child had at the fork raises ``IMPORT_LIMIT_EXCEEDED``. An exception that
    interrupts the wait (the job's soft time limit) kills the child.

    ``meanwhile``: work for this process while the child loads (``capfit fit`` imports the
    USD writer then: the two overlap instead of adding up); what it raises is ignored (it is
    preparation: whatever failed fails again where it is needed). A child still loading
    when it ends gets its whole ``timeout`` from then on; one whose call took longer than
    ``timeout`` is a timeout even if its answer was already waiting.
    """
    _reap_finished()  # children whose answers were read earlier (the reserve's, a step's)
    reserved = _send_to_reserve(func, args, memory_bytes)
    if reserved is not None:
        return _answer_of_reserve(reserved, timeout, file, memory_bytes, meanwhile)
    read_fd, write_fd = _answer_pipe()
    pid = os.fork()
    if pid == 0:  # child
        _child_main((read_fd,), lambda: _serve_call(write_fd, func, args, memory_bytes))
    os.close(write_fd)
    try:
        _prepare(meanwhile)
        data = _read_until_exit(read_fd, pid, timeout, file, memory_bytes)
    except BaseException as err:
        # Interrupted here (the job's soft time limit, a shutdown): the child must not outlive
        # the call and keep loading for nobody.
        if not isinstance(err, CapfitError):
            _kill_child(pid)
        raise
    finally:
        os.close(read_fd)
    return _decode(data, file, memory_bytes, timeout)


def _prepare(meanwhile: Callable[[], object] | None) -> None:
    """Run :func:`run_isolated`'s ``meanwhile``; what it raises is ignored (preparation:
    whatever failed fails again where it is needed), an interruption is not."""
    if meanwhile is not None:
        with contextlib.suppress(Exception):
            meanwhile()


# --- a forked child in reserve (queue workers; capfit fit's, forked ahead) -------------------
#
# Forking a warm worker (hundreds of MiB mapped) costs tens of ms, and so does tearing the
# child down when it exits; a job waited for both. With a reserve, the child is forked between
# jobs (:func:`refill_reserve`) and waits for its one call on a pipe; the answer is read as soon
# as it is complete and the child is reaped later. Each load still gets a child of its own, with
# the same limits and outcomes as a direct fork. ``capfit fit`` forks one such child itself,
# before its own imports (:func:`reserve_once`), and never replaces it.


@dataclass
class _Reserved:
    pid: int
    requests: int
    """Write end of the pipe the child reads its call from (closing it lets the child go)."""
    answers: int
    prepared: str = ""
    """What the child prepared while it waited (:func:`reserve_once`'s ``label``)."""


_reserved: _Reserved | None = None
_reserving = False
_unreaped: list[int] = []


def reserve_forks(on: bool = True) -> None:
    """Keep one forked loader child ready for the next :func:`run_isolated` call (a queue
    worker's pool process turns this on; :func:`refill_reserve` forks the next one)."""
    global _reserving, _reserved
    _reserving = on
    if on:
        refill_reserve()
    elif _reserved is not None:
        old, _reserved = _reserved, None
        _release(old)


def refill_reserve() -> None:
    """Fork the reserve child now if there is none (call it between jobs, while idle), and
    reap children whose answers were read earlier."""
    global _reserved
    _reap_finished()
    if not _reserving:
        return
    if _reserved is not None:
        try:
            done, _ = os.waitpid(_reserved.pid, os.WNOHANG)
        except ChildProcessError:
            done = _reserved.pid
        if not done:
            return
        with contextlib.suppress(OSError):
            os.close(_reserved.requests)
            os.close(_reserved.answers)
        _reserved = None
    _reserved = _fork_reserve()


def _child_main(unused_fds: tuple[int, ...], work: Callable[[], None]) -> NoReturn:
    """A forked child's whole life: the parent's pipe ends closed, default signal handling,
    ``work``, then exit (status 3 when ``work`` raised: the parent reads no whole answer)."""
    status = 0
    try:
        for fd in unused_fds:
            os.close(fd)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        work()
    except BaseException:  # noqa: BLE001 - the child reports any failure by its exit status, never a traceback
        status = 3
    finally:
        os._exit(status)


def _serve_call(answer_fd: int, func: Callable[..., Any], args: tuple[Any, ...],
                memory_bytes: int | None) -> None:
    """In a child: the memory limit, the call, its framed answer written to ``answer_fd``."""
    _limit_child(memory_bytes)
    _keep_freed_memory()
    _write_all(answer_fd, _answer(func, args, memory_bytes))


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
"""glibc's ``mallopt`` parameters."""
_MMAP_THRESHOLD = 32 << 20
"""glibc's own ceiling for the threshold it moves by itself (``DEFAULT_MMAP_THRESHOLD_MAX``)."""
_TRIM_THRESHOLD = 1 << 30


def _find_mallopt() -> Callable[[int, int], int] | None:
    try:
        function = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):  # not glibc
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_int]
    function.restype = ctypes.c_int
    mallopt: Callable[[int, int], int] = function
    return mallopt


_MALLOPT = _find_mallopt()
"""Found here, before any fork: in a child, finding it costs ~1 ms (0.1 ms to call it)."""


def _keep_freed_memory() -> None:
    """In a forked child (it exits after one call): let glibc's malloc keep the memory the
    call frees for the call's next allocations, instead of returning it to the kernel and
    taking fresh pages again, each one a page fault (~5 us on a VM). A load's numpy
    temporaries above 128 KiB came and went that way: quaternius_AnimatedHuman's loader
    child takes 6,200 page faults without this, 5,400 with it (mixamo_ybot 4,650 / 4,100),
    the CPU of the load 1-4 % less (a child of a process that has loaded before gains
    nothing: glibc had raised its thresholds there). Its peak memory stays the same (within
    1 MiB on the shared rigs: the freed blocks are what is reused); the limit set above is
    unchanged. No-op where ``mallopt`` is missing (not glibc) or refuses."""
    if _MALLOPT is not None:
        # Both set: setting either turns off glibc's own moving of the mmap threshold.
        _MALLOPT(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)
        _MALLOPT(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)


def _fork_reserve(prepare: Callable[[], object] | None = None) -> _Reserved:
    # (a call of up to the pipe's capacity is handed over without waiting for the child to
    # have finished ``prepare``; a larger one waits for it to read)
    request_read, request_write = _answer_pipe()
    answer_read, answer_write = _answer_pipe()
    pid = os.fork()
    if pid == 0:  # child: wait for the call, then behave as a directly forked child
        def wait_for_call() -> None:
            if prepare is not None:
                with contextlib.suppress(Exception):  # preparation: the call fails again itself
                    prepare()
            try:
                request = _read_answer(lambda: None, request_read, None, _refused_request)
            finally:
                os.close(request_read)
            if request is not None:  # None: the parent let it go (or died)
                _serve_call(answer_write, *_decode(request, "", None))

        _child_main((request_write, answer_read), wait_for_call)
    os.close(request_read)
    os.close(answer_write)
    return _Reserved(pid, request_write, answer_read)


def _release(reserved: _Reserved) -> None:
    """Let an unused reserve child go: it reads the end of its pipe and exits."""
    with contextlib.suppress(OSError):
        os.close(reserved.requests)
    with contextlib.suppress(OSError):
        os.close(reserved.answers)
    _unreaped.append(reserved.pid)


def reap_children() -> None:
    """Wait for every child whose answer was read (registered with :mod:`atexit`): a process
    that ends leaves none of them to init, and their CPU time and memory are counted as its
    children's (``wait4``, ``RUSAGE_CHILDREN``), where a caller measuring it looks."""
    while _unreaped:
        with contextlib.suppress(ChildProcessError, InterruptedError):
            os.waitpid(_unreaped[-1], 0)
        _unreaped.pop()


atexit.register(reap_children)


def _reap_finished() -> None:
    for pid in list(_unreaped):
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            done = pid
        if done:
            _unreaped.remove(pid)


def _send_to_reserve(func: Callable[..., Any], args: tuple[Any, ...],
                     memory_bytes: int | None) -> _Reserved | None:
    """Hand the call to the reserve child; None when there is none (or the call cannot be
    pickled, a function defined in a test, say): then the caller forks as usual."""
    global _reserved
    reserved, _reserved = _reserved, None
    if reserved is None:
        return None
    return _send(reserved, func, args, memory_bytes)


def _send(reserved: _Reserved, func: Callable[..., Any], args: tuple[Any, ...],
          memory_bytes: int | None) -> _Reserved | None:
    """Write the call to a waiting child; None (the child let go) when it cannot be sent."""
    try:
        # Framed as an answer is: the arguments' large arrays go out of band, written to the
        # pipe from where they are, and the child's unpickled arrays are views of its buffer.
        request = _framed(0, 0.0, (func, args, memory_bytes))
    except Exception:  # noqa: BLE001 - unpicklable arguments (any type can refuse): the caller forks instead
        _release(reserved)
        return None
    try:
        _write_all(reserved.requests, request)
    except OSError:  # it died while waiting: fork one now
        _release(reserved)
        return None
    with contextlib.suppress(OSError):
        os.close(reserved.requests)
    return reserved


def _answer_of_reserve(reserved: _Reserved, timeout: float, file: str,
                       memory_bytes: int | None,
                       meanwhile: Callable[[], object] | None = None) -> Any:
    """Read the reserve child's framed answer as soon as it is whole (its exit, which
    unmaps a copy of the whole worker, is not waited for: :func:`refill_reserve` reaps it),
    after ``meanwhile`` (as :func:`run_isolated`'s, the whole ``timeout`` from then on)."""
    try:
        _prepare(meanwhile)
    except BaseException:
        _stop_waiting(reserved)  # interrupted (the job's soft time limit): nobody wants the load
        raise
    return Forked(reserved.pid, reserved.answers, time.monotonic() + timeout, timeout, file,
                  memory_bytes).result()


def reserve_once(prepare: Callable[[], object], label: str) -> None:
    """Fork a child now for the next :func:`run_isolated` call, one that runs ``prepare()``
    while it waits for the call (``label`` says what that is: :func:`reserved_for`), and is
    not replaced once used (:func:`reserve_forks` keeps one ready for every call).

    ``capfit fit`` forks its loader child this way as soon as numpy is imported, the loader
    module imported in the child (``prepare``) while this process imports the pipeline:
    the two overlap instead of adding up, and this process never imports the loader. No-op
    when a child is waiting already. One never called is stopped at exit."""
    global _reserved
    _reap_finished()
    if _reserved is None:
        _reserved = replace(_fork_reserve(prepare), prepared=label)


def reserved_for() -> str | None:
    """The ``label`` of the :func:`reserve_once` child the next :func:`run_isolated` call
    goes to; None when there is none (or the waiting child is a worker's reserve)."""
    return _reserved.prepared if _reserved is not None and _reserved.prepared else None


def _stop_unused_reserve() -> None:
    """At exit (before :func:`reap_children`): kill a :func:`reserve_once` child given no
    call, what it prepares is for nobody now (a worker's reserve exits by itself)."""
    global _reserved
    if _reserved is not None and _reserved.prepared:
        reserved, _reserved = _reserved, None
        _stop_waiting(reserved)


atexit.register(_stop_unused_reserve)  # after reap_children: atexit runs it first


def _stop_waiting(reserved: _Reserved) -> None:
    """Kill a child still waiting for its call and close its pipes."""
    _kill_child(reserved.pid)
    for fd in (reserved.requests, reserved.answers):
        with contextlib.suppress(OSError):
            os.close(fd)


# --- a call beside this process's own work ----------------------------------------------


@dataclass
class Forked:
    """A call running in a forked child (:func:`fork_call`, the reserve, :class:`Waiting`):
    :meth:`result` reads its answer, :meth:`cancel` stops it."""

    pid: int
    answers: int
    """Read end of the pipe the child answers on (closed once the answer is read)."""
    deadline: float
    """``time.monotonic()`` past which the child is killed (``IMPORT_LOADER_TIMEOUT``)."""
    timeout: float
    file: str
    memory_bytes: int | None = None
    done: bool = False

    def result(self) -> Any:
        """The call's value, or its error, as :func:`run_isolated` reports them; read as soon
        as the answer is whole (the child's exit is not waited for: it is reaped later)."""
        if self.done:
            raise RuntimeError("the answer of a forked call is read once")
        self.done = True
        pid, fd, file = self.pid, self.answers, self.file
        try:
            data = _read_answer(
                lambda: _wait_readable(fd, pid, self.deadline, self.timeout, file), fd,
                self.memory_bytes, lambda n: _oversized(file, n, lambda: _kill_child(pid)))
            if data is None:  # it ended without a whole answer: how it ended is the error
                _, status = os.waitpid(pid, 0)
                raise _exit_error(os.waitstatus_to_exitcode(status), file, self.memory_bytes)
        except BaseException as err:
            if not isinstance(err, CapfitError):
                _kill_child(pid)  # interrupted (the job's soft time limit): it must not go on
            raise
        else:
            _unreaped.append(pid)
        finally:
            os.close(fd)
        return _decode(data, file, self.memory_bytes, self.timeout)

    def cancel(self) -> None:
        """Stop the child if its answer was not read (the caller failed or was interrupted)."""
        if not self.done:
            self.done = True
            _kill_child(self.pid)
            with contextlib.suppress(OSError):
                os.close(self.answers)


class Waiting:
    """A forked child that runs ``prepare()`` and then waits for one call.

    Where :func:`fork_call` needs its arguments at the fork, this child is forked before they
    exist and spends the time until then on ``prepare`` (``capfit fit``'s writer imports
    OpenUSD while this process loads and fits the rig); the call's function and arguments
    are pickled to it by :meth:`call`, their large arrays out of band (as answers are).
    """

    def __init__(self, prepare: Callable[[], object] | None = None) -> None:
        _reap_finished()
        self._reserved: _Reserved | None = _fork_reserve(prepare)

    def call(self, func: Callable[..., Any], *args: Any, timeout: float = 300.0,
             file: str = "") -> Forked | None:
        """Hand ``func(*args)`` to the child; its answer comes back as :func:`fork_call`'s.
        None when it cannot be sent (unpicklable arguments, a child that died): the caller
        runs the call itself. A waiting child takes one call."""
        reserved, self._reserved = self._reserved, None
        if reserved is None:
            raise RuntimeError("a waiting child takes one call")
        sent = _send(reserved, func, args, None)
        if sent is None:
            return None
        return Forked(sent.pid, sent.answers, time.monotonic() + timeout, timeout, file)

    def release(self) -> None:
        """Stop the child if it was given no call (the caller failed first): what it was
        preparing is for nobody now."""
        reserved, self._reserved = self._reserved, None
        if reserved is not None:
            _stop_waiting(reserved)


def fork_call(func: Callable[..., Any], *args: Any, timeout: float = 300.0,
              memory_bytes: int | None = None, file: str = "") -> Forked:
    """Start ``func(*args)`` in a forked child and return at once; the child sees this
    process's memory as it is now (nothing is pickled on the way in), its answer comes back
    as :func:`run_isolated`'s does. The child must not use OpenUSD (see the module)."""
    _reap_finished()
    read_fd, write_fd = _answer_pipe()
    pid = os.fork()
    if pid == 0:  # child
        _child_main((read_fd,), lambda: _serve_call(write_fd, func, args, memory_bytes))
    os.close(write_fd)
    return Forked(pid, read_fd, time.monotonic() + timeout, timeout, file, memory_bytes)


MAX_LOADS_PER_PROCESS = 25
"""A reused loader process is replaced after this many loads (what a load leaves behind goes
back to the OS), as Celery replaces pool processes."""


@dataclass
class _Loader:
    proc: subprocess.Popen[bytes]
    answers: int
    """Read end of the pipe the child answers on."""
    memory_bytes: int | None
    served: int = 0


_loaders: dict[str, _Loader] = {}
_reuse = False


def reuse_loaders(on: bool = True) -> None:
    """Keep each loader process for the next loads (queue workers): a USD job then does not pay
    the ~0.3 s of CPU a fresh interpreter needs to import pxr. Each load still has its own
    wall-time limit (the process is killed and replaced when it runs over); the memory limit
    covers the process, which is replaced after :data:`MAX_LOADS_PER_PROCESS` loads, and a
    load that fails for memory or dies in a reused process is tried once in a fresh one."""
    global _reuse
    _reuse = on
    if not on:
        while _loaders:
            _retire(_loaders.popitem()[1])


def _start_loader(module_name: str, memory_bytes: int | None, file: str) -> _Loader:
    read_fd, write_fd = _answer_pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "worker.exchange.sandbox", module_name, str(write_fd),
             str(memory_bytes or 0)],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            pass_fds=(write_fd,), close_fds=True)
    except OSError as err:
        os.close(read_fd)
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file,
                          detail=f"could not start the loader process: {err}") from None
    finally:
        os.close(write_fd)
    return _Loader(proc, read_fd, memory_bytes)


def _retire(loader: _Loader) -> None:
    """Close its stdin (it exits at the end of its input), or kill it if it will not."""
    with contextlib.suppress(OSError):
        if loader.proc.stdin is not None:
            loader.proc.stdin.close()
    try:
        loader.proc.wait(5)
    except subprocess.TimeoutExpired:
        loader.proc.kill()
        loader.proc.wait()
    with contextlib.suppress(OSError):
        os.close(loader.answers)


def _exit_error(status: int, file: str, memory_bytes: int | None) -> CapfitError:
    if status < 0:
        sig = signal.Signals(-status).name
        # Native code may die rather than report a failed allocation: name the limit too.
        limit = f"; its memory limit was {memory_bytes / 2**20:.0f} MiB" if memory_bytes else ""
        return CapfitError("IMPORT_LOADER_CRASHED", file=file, detail=f"signal {sig}{limit}")
    return CapfitError("IMPORT_LOADER_CRASHED", file=file, detail=f"exit status {status}")


def _ask(loader: _Loader, request: bytes, timeout: float, file: str) -> bytearray:
    """Send one request and read its whole answer; on a timeout or a death the loader is
    retired and a coded error raised."""
    assert loader.proc.stdin is not None
    try:
        loader.proc.stdin.write(_HEADER.pack(0, len(request)) + request)
        loader.proc.stdin.flush()
    except BrokenPipeError:
        pass  # it died: reading finds the end at once
    deadline = time.monotonic() + timeout

    def wait_readable() -> None:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                loader.proc.kill()
                _retire(loader)
                raise CapfitError("IMPORT_LOADER_TIMEOUT", file=file, seconds=round(timeout, 1))
            ready, _, _ = select.select([loader.answers], [], [], min(remaining, 1.0))
            if ready:
                return

    def stop() -> None:
        loader.proc.kill()
        _retire(loader)

    data = _read_answer(wait_readable, loader.answers, loader.memory_bytes,
                        lambda n: _oversized(file, n, stop))
    if data is None:
        status = loader.proc.wait()
        _retire(loader)
        raise _exit_error(status, file, loader.memory_bytes)
    return data


def run_spawned(
    target: str,
    *args: Any,
    timeout: float = 300.0,
    memory_bytes: int | None = None,
    file: str = "",
) -> Any:
    """Call ``target`` (``"package.module:function"``) with ``args`` in a separate interpreter.

    Same outcomes as :func:`run_isolated`. The child imports the module (and its
    ``CHILD_PRELOAD`` modules) and calls the module's ``CHILD_WARM_UP`` function, if it names
    one, before its memory limit applies (the limit counts from there), then answers requests read
    from its stdin on a private pipe, pickles both ways; both ends are this package. Its own
    stdout and stderr are discarded: a library's chatter must not corrupt an answer or fill
    a log per job. See :func:`reuse_loaders` for keeping the child between loads.
    """
    module_name, func_name = target.split(":")
    request = pickle.dumps((func_name, args), protocol=pickle.HIGHEST_PROTOCOL)
    for attempt in (0, 1):
        loader = _loaders.pop(module_name, None)
        if loader is not None and (loader.proc.poll() is not None
                                   or loader.memory_bytes != memory_bytes):
            _retire(loader)
            loader = None
        reused = loader is not None
        loader = loader or _start_loader(module_name, memory_bytes, file)
        try:
            data = _ask(loader, request, timeout, file)
        except CapfitError as err:
            if reused and attempt == 0 and err.code == "IMPORT_LOADER_CRASHED":
                continue  # maybe what earlier loads left behind: once more, fresh
            raise
        except BaseException:
            # Interrupted mid-answer (the job's soft time limit, a shutdown): the loader still
            # owes that answer, so it can serve no later load; it goes now, not when collected.
            loader.proc.kill()
            _retire(loader)
            raise
        loader.served += 1
        if _reuse and loader.served < MAX_LOADS_PER_PROCESS:
            _loaders[module_name] = loader
        else:
            _retire(loader)
        try:
            return _decode(data, file, memory_bytes, timeout)
        except CapfitError as err:
            if reused and attempt == 0 and err.code == "IMPORT_LIMIT_EXCEEDED":
                stale = _loaders.pop(module_name, None)
                if stale is not None:
                    _retire(stale)
                continue
            raise
    raise AssertionError("unreachable")  # the second attempt returns or raises


def _read_exactly(stream: Any, size: int) -> bytes | None:
    data = b""
    while len(data) < size:
        chunk = stream.read(size - len(data))
        if not chunk:
            return None
        data += chunk
    return data


def _spawned_child(module_name: str, answer_fd: int, memory_bytes: int) -> None:
    """The child side of :func:`run_spawned`: answer requests until stdin ends."""
    status = 0
    try:
        # The loader's own code (pxr and all) is imported before the limit: the limit is for
        # what the files make it do.
        module = importlib.import_module(module_name)
        for name in getattr(module, "CHILD_PRELOAD", ()):  # what the loader imports lazily
            importlib.import_module(name)
        if warm_up := getattr(module, "CHILD_WARM_UP", None):
            getattr(module, warm_up)()
        _limit_child(memory_bytes)
        stdin = sys.stdin.buffer
        while (header := _read_exactly(stdin, _HEADER.size)) is not None:
            body = _read_exactly(stdin, _HEADER.unpack(header)[1])
            if body is None:
                break
            func_name, args = pickle.loads(body)
            _write_all(answer_fd, _answer(getattr(module, func_name), args, memory_bytes))
    except BaseException:  # noqa: BLE001 - the loader process reports any failure by its exit status
        status = 3
    finally:
        os._exit(status)


def _limit_child(memory_bytes: int | None) -> None:
    """Apply a loader child's limits: ``memory_bytes`` more address space than it has now (its
    libraries, threads and the parent's heap a fork inherits are not the file's doing), and no
    core dump (a crash on a corrupt file would write one into the worker's folder each time)."""
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    if memory_bytes:
        try:  # (os.read: in a fresh fork the text file stack costs ~0.8 ms, this 0.1)
            statm = os.open("/proc/self/statm", os.O_RDONLY)
            try:
                mapped = int(os.read(statm, 256).split()[0]) * resource.getpagesize()
            finally:
                os.close(statm)
        except (OSError, ValueError, IndexError):
            mapped = 0  # no /proc: the limit is absolute, which is only stricter
        limit = mapped + memory_bytes
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _answer(func: Callable[..., Any], args: tuple[Any, ...], memory_bytes: int | None
            ) -> list[bytes | memoryview]:
    """The child's framed answer to one call, as the pieces to write one after the other: the
    result, a coded error or another error, after the seconds it took (:data:`_ELAPSED`), the
    pickle and its out-of-band buffers (:data:`_COUNT`)."""
    started = time.monotonic()
    try:
        value = func(*args)
        return _framed(0, time.monotonic() - started, value)
    except CapfitError as err:
        payload, kind = pickle.dumps(err.issue), 1
    except MemoryError:
        payload, kind = pickle.dumps(("MemoryError", "")), 2
    except ImportError as err:  # a library that could not be mapped under the limit
        starved = bool(memory_bytes) and "map segment" in str(err)
        payload = pickle.dumps(("MemoryError", "") if starved else
                               (f"{type(err).__name__}: {err}", ""))
        kind = 2
    except BaseException as err:  # noqa: BLE001 - any failure of the loader goes back to the parent, coded there
        payload = pickle.dumps((f"{type(err).__name__}: {err}", traceback.format_exc(limit=3)))
        kind = 2
    return _pieces(kind, time.monotonic() - started, payload, [])


def _framed(kind: int, elapsed: float, value: Any) -> list[bytes | memoryview]:
    """``value`` pickled (protocol 5, its large buffers out of band) as a framed message."""
    buffers: list[pickle.PickleBuffer] = []
    payload = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    return _pieces(kind, elapsed, payload, buffers)


def _refused_request(claimed: int) -> CapfitError:
    return CapfitError("IMPORT_LOADER_CRASHED", detail=f"a call of {claimed} bytes")


def _pieces(kind: int, elapsed: float, payload: bytes, buffers: list[pickle.PickleBuffer]
            ) -> list[bytes | memoryview]:
    """The frame of one message, as the pieces to write one after the other (:func:`_answer`)."""
    raws = [b.raw() for b in buffers]
    lengths = [len(payload), len(raws), *(r.nbytes for r in raws)]
    head = _ELAPSED.pack(elapsed) + b"".join(_COUNT.pack(n) for n in lengths)
    pieces: list[bytes | memoryview] = [head, payload]
    at = _HEADER.size + len(head) + len(payload)
    for raw in raws:
        pad = -at % _ALIGN
        pieces += [bytes(pad), raw]
        at += pad + raw.nbytes
    return [_HEADER.pack(kind, at - _HEADER.size), *pieces]


def _write_all(fd: int, data: bytes | list[bytes | memoryview]) -> None:
    for piece in [data] if isinstance(data, bytes) else data:
        view = memoryview(piece).cast("B")
        while view:
            written = os.write(fd, view)
            view = view[written:]


_MAX_ANSWER = 1 << 33
"""The largest answer a loader without a memory limit may announce (8 GiB)."""


def _read_answer(wait_readable: Callable[[], None], fd: int, most: int | None,
                 refuse: Callable[[int], CapfitError]) -> bytearray | None:
    """One framed answer from ``fd`` into one buffer (None: the other end closed before it was
    whole); ``wait_readable`` returns once ``fd`` can be read (it raises on a timeout).

    The buffer is allocated for the length the child's header announces, so a length above
    ``most`` (the child's memory limit: no honest answer is larger) is refused, before any
    allocation, with ``refuse(length)``'s error (it stops the child): a child subverted by
    its file must not make the worker allocate what it likes."""
    data = bytearray(_HEADER.size)
    have = 0
    while have < len(data):
        wait_readable()
        got = os.readv(fd, [memoryview(data)[have:]])
        if not got:
            return None
        have += got
        if have == _HEADER.size == len(data):
            claimed = _HEADER.unpack_from(data)[1]
            if claimed > (most or _MAX_ANSWER):
                raise refuse(claimed)
            whole = bytearray(_HEADER.size + claimed)
            whole[:_HEADER.size] = data
            data = whole
    return data


def _oversized(file: str, claimed: int, stop: Callable[[], None]) -> CapfitError:
    stop()
    return CapfitError("IMPORT_LOADER_CRASHED", file=file,
                       detail=f"it announced an answer of {claimed} bytes, more than it may hold")


def _read_until_exit(fd: int, pid: int, timeout: float, file: str,
                     memory_bytes: int | None = None) -> bytearray:
    deadline = time.monotonic() + timeout
    data = _read_answer(lambda: _wait_readable(fd, pid, deadline, timeout, file), fd,
                        memory_bytes, lambda n: _oversized(file, n, lambda: _kill_child(pid)))
    if data is not None:  # the whole answer: the child has nothing more to say, it is exiting
        while True:
            _wait_readable(fd, pid, deadline, timeout, file)
            if not os.read(fd, 1 << 16):
                break
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)  # negative: the signal that killed it
    if code != 0 or data is None:
        raise _exit_error(code, file, memory_bytes)
    return data


def _wait_readable(fd: int, pid: int, deadline: float, timeout: float, file: str) -> None:
    """Return once the child's answer pipe can be read (data, or its end closed); past
    ``deadline`` the child is killed and the load is ``IMPORT_LOADER_TIMEOUT``."""
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            _kill_child(pid)
            raise CapfitError("IMPORT_LOADER_TIMEOUT", file=file, seconds=round(timeout, 1))
        ready, _, _ = select.select([fd], [], [], min(remaining, 1.0))
        if ready:
            return


def _kill_child(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError, ChildProcessError):
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)


def _decode(data: bytearray, file: str, memory_bytes: int | None,
            timeout: float | None = None) -> Any:
    """The value (or the raised error) of a framed answer; the out-of-band buffers become
    views of ``data`` (no copies)."""
    view = memoryview(data)
    kind, length = _HEADER.unpack_from(view)
    at = _HEADER.size + _ELAPSED.size + 2 * _COUNT.size
    if len(view) != _HEADER.size + length or len(view) < at:
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file, detail="result was cut short")
    (elapsed,) = _ELAPSED.unpack_from(view, _HEADER.size)
    if timeout is not None and elapsed > timeout:
        raise CapfitError("IMPORT_LOADER_TIMEOUT", file=file, seconds=round(timeout, 1))
    (pickled,) = _COUNT.unpack_from(view, at - 2 * _COUNT.size)
    (count,) = _COUNT.unpack_from(view, at - _COUNT.size)
    if len(view) < at + count * _COUNT.size:
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file, detail="result was cut short")
    sizes = [_COUNT.unpack_from(view, at + k * _COUNT.size)[0] for k in range(count)]
    at += count * _COUNT.size
    payload = view[at:at + pickled]
    at += pickled
    buffers = []
    for size in sizes:
        at += -at % _ALIGN
        buffers.append(view[at:at + size])
        at += size
    if at != len(view) or len(payload) != pickled:
        raise CapfitError("IMPORT_LOADER_CRASHED", file=file, detail="result was cut short")
    value = pickle.loads(payload, buffers=buffers)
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
    _spawned_child(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
