"""OpenBLAS on one thread while QA runs (:func:`single_thread_blas`)."""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_",
                 "openblas_set_num_threads")


_BLAS_GETTERS = ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_",
                 "openblas_get_num_threads")


_blas_threads: list[tuple[Callable[[], int], Callable[[int], None]] | None] = []
"""The loaded OpenBLAS's thread-count getter and setter once looked for (``None``: none)."""


def _find_blas_threads() -> tuple[Callable[[], int], Callable[[int], None]] | None:
    """numpy's OpenBLAS thread controls, from the libraries this process has mapped (Linux;
    elsewhere, or with another BLAS, ``None``)."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            paths = {line.split(None, 5)[-1].strip() for line in fh if "openblas" in line.lower()}
    except OSError:
        return None
    for path in sorted(p for p in paths if p.startswith("/")):
        try:
            lib = ctypes.CDLL(path)  # already mapped: the same handle numpy uses
        except OSError:
            continue
        getter = next((getattr(lib, n) for n in _BLAS_GETTERS if hasattr(lib, n)), None)
        setter = next((getattr(lib, n) for n in _BLAS_SETTERS if hasattr(lib, n)), None)
        if getter is not None and setter is not None:
            getter.restype, getter.argtypes = ctypes.c_int, []
            setter.restype, setter.argtypes = None, [ctypes.c_int]
            return getter, setter
    return None


@contextmanager
def single_thread_blas() -> Iterator[None]:
    """Run the block with OpenBLAS on one thread, then restore its thread count.

    QA's matrix products are a few milliseconds each: split over threads they gain little
    wall time, and OpenBLAS's idle threads then spin for a while after each product, which
    on the shared rigs cost more CPU than QA itself (Michelle 0.21 s with spinning, 0.11 s
    without; ``bench/bench_qa_speed.py`` counts it). A no-op without OpenBLAS.
    """
    if not _blas_threads:
        _blas_threads.append(_find_blas_threads() if sys.platform.startswith("linux") else None)
    controls = _blas_threads[0]
    if controls is None:
        yield
        return
    get, set_ = controls
    before = int(get())
    if before <= 1:
        yield
        return
    set_(1)
    try:
        yield
    finally:
        set_(before)
