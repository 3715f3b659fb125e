"""Resource limits for one job (configurable; exceeding one is a coded error)."""

from __future__ import annotations

from dataclasses import dataclass

from worker.issues import CapfitError

LOAD_MEMORY_BASE = 256 * 1024 * 1024
"""Memory a loader needs whatever the file: ufbx's and OpenUSD's working sets, the result's
pickle, Python objects."""
LOAD_MEMORY_PER_FILE_BYTE = 1
"""Loaders hold the file's bytes once (the FBX and glTF readers read the whole file)."""
LOAD_MEMORY_PER_VERTEX = 1024
"""Per allowed vertex: the scene library's arrays (positions, per-polygon-vertex normals, UVs,
colours, skin weights) and capfit's copies. Measured peak address-space growth of the FBX
loader: 790 B per vertex on AnimLabSimpleMale.fbx (23,652 vertices, normals, UVs, colours,
6 influences), 470 B on mixamo_ybot.fbx, 235 B on a bare 1 M-vertex grid."""
LOAD_MEMORY_PER_SAMPLE = 1024
"""Per allowed animation sample (frames x joints): sampled transforms, their 4x4 world and
joint-local matrices, the decomposed result and its pickle. Measured: 820 B per sample for the
FBX loader (2.4 M and 4.8 M samples: 1.84 and 3.63 GiB)."""


def derived_load_memory(max_file_bytes: int, max_vertices: int, max_animation_samples: int
                        ) -> int:
    """The loader memory limit that the input limits imply: what a file at every limit needs.

    ``256 MiB + file bytes + 1 KiB x vertices + 1 KiB x animation samples``; with the default
    limits (512 MiB files, 5 M vertices, 2 M samples) 7.4 GiB.
    """
    return (LOAD_MEMORY_BASE + LOAD_MEMORY_PER_FILE_BYTE * max_file_bytes
            + LOAD_MEMORY_PER_VERTEX * max_vertices
            + LOAD_MEMORY_PER_SAMPLE * max_animation_samples)


@dataclass(frozen=True)
class Limits:
    """The input limits of a job (``CAPFIT_MAX_*``, ``CAPFIT_LOAD_*``): a file over a size or
    count limit is refused with ``IMPORT_LIMIT_EXCEEDED`` instead of exhausting the worker; the
    time and memory limits bound the child process that reads it."""

    max_file_bytes: int = 512 * 1024 * 1024
    max_vertices: int = 5_000_000
    max_joints: int = 4096
    max_animation_samples: int = 2_000_000
    """Frames x joints, summed over clips (65 joints x 30,000 frames: 17 minutes at 30 fps).
    Each costs a loader about 1 KiB (:data:`LOAD_MEMORY_PER_SAMPLE`)."""
    load_seconds: float = 300.0
    """Wall time allowed to the child process that reads a file."""
    load_memory_bytes: int = 0
    """Address space that child process may map beyond what it had when it started reading
    (its libraries and threads, and the heap a fork inherits, are not the file's doing).
    0 (the default): :func:`derived_load_memory` of the other limits, so that lowering the
    input limits lowers what each loader may take."""
    layer_roots: tuple[str, ...] = ()
    """Folders besides the file's own that the layers a USD file composes may come from (the
    asset roots, ``CAPFIT_ASSET_ROOTS``: a studio's shared skeleton or geometry library)."""

    def __post_init__(self) -> None:
        if not self.load_memory_bytes:
            derived = derived_load_memory(self.max_file_bytes, self.max_vertices,
                                          self.max_animation_samples)
            object.__setattr__(self, "load_memory_bytes", derived)  # frozen: set once, here

    def check(self, what: str, value: int, limit: int, pointer: str = "", file: str = "") -> None:
        """Raise ``IMPORT_LIMIT_EXCEEDED`` when ``value`` (a count described by ``what``, e.g.
        ``"vertex count"``) is over ``limit``."""
        if value > limit:
            raise CapfitError("IMPORT_LIMIT_EXCEEDED", pointer, file, what=what, value=value,
                              limit=limit)
