"""File formats, isolated from the core: importers keyed by suffix, each returning a Rig.

Every importer module exports ``LOADERS = {"suffix": load_function}`` where
``load_function(path: Path, limits: Limits) -> Rig``. Third-party importers register the same
mapping through the ``capfit.importers`` entry-point group. :func:`load_rig` is the one entry
point: it checks the path, picks the loader, runs it (in a child process where the loader
asks for isolation), validates the rig and turns every failure into a coded error.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

# np.unique imports numpy.ma on first use (numpy 2.3+, ~30 ms): imported here, a forked
# loader child inherits it instead of importing it again.
import numpy.ma  # noqa: F401

from worker.core.limits import Limits
from worker.core.rig import Rig, validate_rig
from worker.exchange import rig_cache
from worker.issues import CapfitError

Loader = Callable[[Path, Limits], Rig]

# Built-in importer modules; each is imported lazily so a missing optional dependency only
# fails when its format is used (trimesh's ExceptionWrapper idea).
_BUILTIN_MODULES = {
    "fbx": "worker.exchange.fbx",
    "glb": "worker.exchange.gltf.reader",
    "gltf": "worker.exchange.gltf.reader",
    "usd": "worker.exchange.usd",
    "usda": "worker.exchange.usd",
    "usdc": "worker.exchange.usd",
    "usdz": "worker.exchange.usd",
}

# Built-in loaders run in a child process with the job's time and memory limits: a forked
# one for FBX (native code that may crash or leak) and glTF, a fresh interpreter for USD
# (OpenUSD's thread pool does not survive a fork; see worker.exchange.sandbox).
ISOLATED_SUFFIXES = {"fbx", "glb", "gltf"}
SPAWNED_SUFFIXES = {"usd", "usda", "usdc", "usdz"}


def supported_suffixes() -> list[str]:
    """Every file suffix a loader exists for (built-in and ``capfit.importers`` plug-ins),
    lower case without the dot, sorted."""
    return sorted(set(_BUILTIN_MODULES) | set(_plugin_loaders()))


def _plugin_loaders() -> dict[str, Loader]:
    # Imported here: importlib.metadata costs ~15 ms, and a built-in suffix never asks.
    from importlib.metadata import entry_points

    found: dict[str, Loader] = {}
    for ep in entry_points(group="capfit.importers"):
        loaders = ep.load()
        found.update({k.lower().lstrip("."): v for k, v in dict(loaders).items()})
    return found


def get_loader(suffix: str, file: str = "") -> Loader:
    """The load function for ``suffix`` (without the dot), or ``IMPORT_UNSUPPORTED_FORMAT``."""
    key = suffix.lower().lstrip(".")
    module_name = _BUILTIN_MODULES.get(key)
    if module_name is None:
        plugins = _plugin_loaders()
        if key in plugins:
            return plugins[key]
        raise CapfitError("IMPORT_UNSUPPORTED_FORMAT", file=file, suffix=f".{key}" if key else "",
                          supported=", ".join("." + s for s in supported_suffixes()))
    return _builtin_loader(module_name, key, file)


def _builtin_loader(module_name: str, key: str, file: str) -> Loader:
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise CapfitError("IMPORT_LOADER_UNAVAILABLE", file=file, loader=key,
                          hint=f"pip install capfit (missing: {err.name})") from err
    loader: Loader = module.LOADERS[key]
    return loader


@dataclass(frozen=True)
class BuiltinLoader:
    """A built-in loader by the name of its module, imported where it is called: handed to
    a loader child that imported the module itself (:func:`start_loading`), it spares this
    process the import (FBX: ufbx and its generated enums, ~30 ms)."""

    module_name: str
    suffix: str

    def __call__(self, path: Path, limits: Limits) -> Rig:
        """The module's loader for the suffix, on ``path`` (``IMPORT_LOADER_UNAVAILABLE``
        when the module cannot be imported)."""
        return _builtin_loader(self.module_name, self.suffix, str(path))(path, limits)


def start_loading(path: str | Path) -> None:
    """Fork the child that will read ``path`` now, ahead of :func:`load_rig`, for the
    suffixes read in a forked child (:data:`ISOLATED_SUFFIXES`); a no-op for the others and
    for a path that is no file (:func:`load_rig` says what is wrong with it).

    The child imports the format's loader while this process goes on with its own imports
    (``capfit fit``: the pipeline's), and waits; the next :func:`load_rig` hands it the call
    (:func:`worker.exchange.sandbox.reserve_once`). For a process that loads one file: a
    queue worker keeps a child in reserve for every job
    (:func:`worker.exchange.sandbox.reserve_forks`)."""
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in ISOLATED_SUFFIXES:
        return
    try:
        if not path.is_file():
            return
    except (OSError, ValueError):
        return
    from worker.exchange.sandbox import reserve_once  # as load_rig: only when a file is read

    module_name = _BUILTIN_MODULES[suffix]
    reserve_once(functools.partial(importlib.import_module, module_name), module_name)


def check_input_path(path: Path, limits: Limits) -> None:
    """Raise the coded error for a path that is missing, not a file, empty or too big."""
    file = str(path)
    try:
        if not path.exists():
            raise CapfitError("IMPORT_FILE_NOT_FOUND", file=file, path=file)
        if not path.is_file():
            raise CapfitError("IMPORT_NOT_A_FILE", file=file, path=file)
        size = path.stat().st_size
    except (OSError, ValueError) as err:  # a name too long or with a NUL: no such file can be
        shown = file if len(file) <= 120 else f"{file[:120]}... ({len(file)} characters)"
        raise CapfitError("IMPORT_FILE_NOT_FOUND", file=shown,
                          path=f"{shown} ({getattr(err, 'strerror', None) or err})") from None
    if size == 0:
        raise CapfitError("IMPORT_EMPTY_FILE", file=file)
    limits.check("file size (bytes)", size, limits.max_file_bytes, file=file)


def load_rig(path: str | Path, limits: Limits | None = None, isolate: bool | None = None,
             meanwhile: Callable[[], object] | None = None) -> Rig:
    """Read any supported rig file into a validated :class:`Rig`.

    Parameters
    ----------
    path : str or Path
    limits : Limits, optional
    isolate : bool, optional
        Run the loader in a child process (forked, or a fresh interpreter for the suffixes in
        :data:`SPAWNED_SUFFIXES`). Default: for every built-in loader; False reads in this
        process (tests, tools that trust their input).
    meanwhile : callable, optional
        Work for this process while a forked loader child reads the file
        (:func:`worker.exchange.sandbox.run_isolated`); not called otherwise.

    Raises
    ------
    CapfitError
        With an ``IMPORT_...`` or ``SKIN_...`` code that names the file.
    """
    # The sandbox (multiprocessing, resource limits) only when a file is read, not when the
    # registry is asked which suffixes exist.
    from worker.exchange.sandbox import reserved_for, run_isolated, run_spawned

    limits = limits or Limits()
    path = Path(path)
    file = str(path)
    check_input_path(path, limits)
    suffix = path.suffix.lower().lstrip(".")
    builtin = suffix in ISOLATED_SUFFIXES | SPAWNED_SUFFIXES
    use_child = builtin if isolate is None else isolate
    loader: Loader
    if (use_child and suffix in ISOLATED_SUFFIXES
            and reserved_for() == (module_name := _BUILTIN_MODULES[suffix])):
        loader = BuiltinLoader(module_name, suffix)  # the waiting child imported it
    else:
        loader = get_loader(suffix, file)
    cached = None
    if builtin and rig_cache.enabled():  # a worker: the same bytes may have been loaded
        try:
            cached = rig_cache.key_for(path, suffix, limits)
        except OSError:
            cached = None  # unreadable: the loader says so with its code
        if cached is not None and (hit := rig_cache.get(cached[0])) is not None:
            return hit
    try:
        if use_child and suffix in SPAWNED_SUFFIXES and builtin:
            rig = run_spawned(f"{loader.__module__}:{loader.__qualname__}", path, limits,
                              timeout=limits.load_seconds,
                              memory_bytes=limits.load_memory_bytes, file=file)
        elif use_child:
            rig = run_isolated(loader, path, limits, timeout=limits.load_seconds,
                               memory_bytes=limits.load_memory_bytes, file=file,
                               meanwhile=meanwhile)
        else:
            rig = loader(path, limits)
        rig = validate_rig(rig)
    except CapfitError as err:
        raise err.with_file(file) from None
    except MemoryError:
        raise CapfitError("IMPORT_LIMIT_EXCEEDED", file=file, what="memory", value="more",
                          limit=limits.load_memory_bytes) from None
    except Exception as err:  # noqa: BLE001 - a loader bug or an unforeseen corrupt input: still coded
        raise CapfitError("IMPORT_PARSE_FAILED", file=file,
                          detail=f"{type(err).__name__}: {err}") from None
    limits.check("vertex count", sum(m.vertex_count for m in rig.meshes), limits.max_vertices,
                 file=file)
    limits.check("joint count", rig.skeleton.joint_count, limits.max_joints, file=file)
    if cached is not None:
        rig = rig_cache.put(*cached, path, rig)
    return rig
