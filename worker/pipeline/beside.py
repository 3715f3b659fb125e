"""A step of a fit run in a forked child while this process goes on with the next ones.

Two kinds: :class:`Beside` forks with the step and its arguments (the previews, beside the
USD write); :class:`Ahead` forks before the arguments exist, lets the child prepare (import)
meanwhile, and hands it the step by pickle later (``capfit fit``'s USD writer, forked before
the load: its OpenUSD import overlaps the load, the fit and QA here).

The previews need the QA result but nothing the USD writer makes, and the writer needs
nothing from them: on a machine with a second core they can be drawn while the layers are
written and validated. A thread would not do: both steps are many small numpy, Pillow and
OpenUSD calls that hold the GIL (measured: no wall time saved, 10 % more CPU). A forked
child sees the rig, the fits and the QA result as they are (copy-on-write, nothing pickled
on the way in) and sends back only what the step returns.

The step behaves as if it ran here: its value, or the exception it raised (re-raised here,
so the caller's handling of an unwritable folder, a failure or an interruption is the same),
and the seconds it took in the child. A child that dies or cannot answer is a
:class:`~worker.issues.CapfitError` from :meth:`Beside.result`. Where there is no ``fork``
(or with ``CAPFIT_DEBUG``, for a traceback of the step itself), the step runs here when its
result is asked for.

It pays only where a core is idle: ``capfit fit`` on a workstation (wall -4 to -16 % on the
speed rigs of bench_speed, 2 cores), not a queue worker, whose other processes keep the
cores busy: there the fork's cost (page tables, copy-on-write faults on both sides) made a
Michelle job slower (bench/bench_queue.py, 2 cores: 0.45 -> 0.52 s), so the worker draws in
its own process (``FitRequest.previews_beside``).
"""

from __future__ import annotations

import os
import pickle
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from worker.config import debug_enabled
from worker.exchange.sandbox import Forked, Waiting, fork_call
from worker.issues import CapfitError

T = TypeVar("T")

STEP_TIMEOUT_S = 900.0
"""A step's child is killed after this long (a job's own time limit is shorter)."""


def _outcome(func: Callable[..., T], args: tuple[Any, ...]) -> tuple[bool, Any, float]:
    """In the child: ``(True, value, seconds)`` or ``(False, exception, seconds)``."""
    started = time.perf_counter()
    try:
        value = func(*args)
    except BaseException as err:  # noqa: BLE001 - the step's own error goes back to be raised in the parent
        try:
            pickle.loads(pickle.dumps(err))
        except Exception:  # noqa: BLE001 - any exception type may refuse (un)pickling: send its text
            err = RuntimeError(f"{type(err).__name__}: {err}")
        return False, err, time.perf_counter() - started
    return True, value, time.perf_counter() - started


class _Step(Generic[T]):
    """A step that runs in a forked child (``_forked``) or here: its value, its error, the
    seconds it took."""

    def __init__(self) -> None:
        self._call: tuple[Callable[..., T], tuple[Any, ...]] | None = None
        self._forked: Forked | None = None
        self.seconds = 0.0
        """How long the step took (in the child, or here)."""
        self.died = False
        """The child died or ran out of time (the CapfitError :meth:`result` raised is that,
        not the step's own)."""

    def result(self) -> T:
        """The step's value; raises what it raised (or the child's death as a CapfitError)."""
        if self._call is None:
            raise RuntimeError("the step's result asked for before it was started")
        if self._forked is None:
            func, args = self._call
            started = time.perf_counter()
            try:
                return func(*args)
            finally:
                self.seconds = time.perf_counter() - started
        try:
            ok, value, self.seconds = self._forked.result()
        except CapfitError:
            self.died = True
            raise
        if not ok:
            raise value
        return value


class Beside(_Step[T]):
    """``func(*args)`` started now in a forked child; :meth:`result` waits for it. With
    ``fork=False`` (or no ``fork``, or ``CAPFIT_DEBUG``) :meth:`result` runs it here."""

    def __init__(self, func: Callable[..., T], *args: Any, label: str = "", fork: bool = True
                 ) -> None:
        super().__init__()
        self._call = (func, args)
        if fork and hasattr(os, "fork") and not debug_enabled():
            self._forked = fork_call(_outcome, func, args, timeout=STEP_TIMEOUT_S, file=label)

    def cancel(self) -> None:
        """Stop the child if its result was not asked for (the caller failed first)."""
        if self._forked is not None:
            self._forked.cancel()


class Ahead(_Step[T]):
    """A step whose child is forked now, before its arguments exist: the child runs
    ``prepare()`` (imports) meanwhile; :meth:`start` hands it the step (pickled) and
    :meth:`result` waits for it, with :class:`Beside`'s outcomes.

    ``capfit fit`` writes the USD layers so: the writer's child imports OpenUSD (~0.2 s)
    while this process loads, fits and checks the rig, then writes and validates while this
    process draws the previews; this process never imports OpenUSD. With ``fork=False`` (or
    no ``fork``, or ``CAPFIT_DEBUG``), or when the arguments cannot be pickled, the step
    runs here when its result is asked for.
    """

    def __init__(self, prepare: Callable[[], object], *, label: str = "", fork: bool = True
                 ) -> None:
        super().__init__()
        self._label = label
        self._waiting: Waiting | None = None
        if fork and hasattr(os, "fork") and not debug_enabled():
            self._waiting = Waiting(prepare)

    def start(self, func: Callable[..., T], *args: Any) -> None:
        """Give the step to the child (or keep it for :meth:`result` to run here)."""
        self._call = (func, args)
        if self._waiting is not None:
            waiting, self._waiting = self._waiting, None
            self._forked = waiting.call(_outcome, func, args, timeout=STEP_TIMEOUT_S,
                                        file=self._label)

    def cancel(self) -> None:
        """Stop the child if its result was not asked for (the caller failed first)."""
        if self._waiting is not None:
            self._waiting.release()
            self._waiting = None
        if self._forked is not None:
            self._forked.cancel()
