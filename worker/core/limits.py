"""Resource limits for one job (configurable; exceeding one is a coded error)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    max_file_bytes: int = 512 * 1024 * 1024
    max_vertices: int = 5_000_000
    max_joints: int = 4096
    max_animation_samples: int = 50_000_000
    """Frames x joints, summed over clips."""
    load_seconds: float = 300.0
    """Wall time allowed to the child process that reads a file."""
    load_memory_bytes: int = 8 * 1024 * 1024 * 1024
    """Address space that child process may map beyond what it had when it started reading
    (its libraries and threads, and the heap a fork inherits, are not the file's doing)."""
    layer_roots: tuple[str, ...] = ()
    """Folders besides the file's own that the layers a USD file composes may come from (the
    asset roots, ``CAPFIT_ASSET_ROOTS``: a studio's shared skeleton or geometry library)."""

    def check(self, what: str, value: int, limit: int, pointer: str = "", file: str = "") -> None:
        from worker.issues import CapfitError

        if value > limit:
            raise CapfitError("IMPORT_LIMIT_EXCEEDED", pointer, file, what=what, value=value,
                              limit=limit)
