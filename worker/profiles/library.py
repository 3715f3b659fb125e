"""The profile library: profile folders, the shipped profiles, and reading profiles by name.

Lookup
------
Profile folders, searched in this order at every call (files are re-read when they change,
like the seed's "Reload CSV Files"): the folders in ``$CAPFIT_PROFILE_DIRS`` (separated by
``os.pathsep``), then the shipped ``profiles/`` folder (:data:`SHIPPED_PROFILE_DIR`). A profile's
name is its file stem; an earlier folder shadows a later one with the same name. A profile file
is CSV (:mod:`worker.profiles.csv_io`) or an Excel workbook (:mod:`worker.profiles.xlsx`).

Types file
----------
``types.csv`` in a profile folder lists the required parts of each character type
(:func:`worker.profiles.csv_io.parse_types`). Type files of several folders are merged; a
folder searched earlier wins for a type it defines.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from worker.config import profile_dirs_setting
from worker.files import SignatureCache
from worker.issues import CapfitError
from worker.profiles.csv_io import decode_text, parse_profile, parse_types
from worker.profiles.model import Profile, ProfileInfo
from worker.profiles.xlsx import read_xlsx_profile
from worker.resources import shipped_profiles_dir

__all__ = [
    "PROFILE_DIRS_ENV",
    "PROFILE_SUFFIXES",
    "SHIPPED_PROFILE_DIR",
    "TYPES_FILE",
    "known_profile_names",
    "list_profiles",
    "load_profile",
    "load_profile_file",
    "load_request_profile",
    "load_types",
    "named_profile_path",
    "profile_dirs",
    "profile_files",
]

PROFILE_DIRS_ENV = "CAPFIT_PROFILE_DIRS"
SHIPPED_PROFILE_DIR = shipped_profiles_dir()
"""The profiles shipped with capfit: the one place that says where they are."""
TYPES_FILE = "types.csv"
PROFILE_SUFFIXES = (".csv", ".xlsx")
"""What a profile file given by path may be called (the API refuses other files unread)."""


def profile_dirs() -> list[Path]:
    """Profile folders in search order: ``$CAPFIT_PROFILE_DIRS`` entries, then the shipped one."""
    extra = profile_dirs_setting()
    dirs = []
    for d in [*extra, SHIPPED_PROFILE_DIR]:
        if d not in dirs:
            dirs.append(d)
    return dirs


def _read_bytes(path: Path) -> bytes:
    """The bytes of a profile or types file; a missing one is PROFILE_NOT_FOUND."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise CapfitError("PROFILE_NOT_FOUND", file=str(path), name=str(path),
                          known=known_profile_names()) from None
    except OSError as err:
        raise CapfitError("PROFILE_SYNTAX", file=str(path),
                          detail=f"cannot read: {err.strerror or err}") from None


TypesTable = dict[str, tuple[str, ...]]
"""Character type -> its required part names."""


def _read_types_file(path: Path) -> TypesTable:
    return parse_types(decode_text(_read_bytes(path), str(path)), str(path))

_types_cache: SignatureCache[TypesTable] = SignatureCache(_read_types_file)


def _read_profile_file(path: Path) -> tuple[TypesTable, Profile]:
    """A profile file parsed with the types of the moment, and those types (a profile's
    required parts come from them, so it is parsed again when they change)."""
    types = load_types()
    if path.suffix.lower() == ".xlsx":  # a planner's workbook
        return types, read_xlsx_profile(path, types)
    text = decode_text(_read_bytes(path), str(path))
    return types, parse_profile(text, path.stem, str(path), types=types)


_profile_cache: SignatureCache[tuple[TypesTable, Profile]] = SignatureCache(_read_profile_file)


def load_types(dirs: Sequence[Path] | None = None) -> TypesTable:
    """Character type -> required part names, merged from the ``types.csv`` of every folder.

    A folder earlier in :func:`profile_dirs` wins for a type it defines.
    """
    merged: TypesTable = {}
    for d in reversed(list(dirs if dirs is not None else profile_dirs())):
        path = d / TYPES_FILE
        if path.is_file():
            merged.update(_types_cache.get(path))
    return merged


def profile_files() -> list[tuple[Path, bool]]:
    """(path, shipped) of every profile CSV, folders in search order, names sorted."""
    found = []
    for d in profile_dirs():
        if not d.is_dir():
            continue
        for path in sorted(d.glob("*.csv")):
            if path.name.lower() != TYPES_FILE and path.is_file():
                found.append((path, d == SHIPPED_PROFILE_DIR))
    return found


def load_profile_file(path: Path) -> Profile:
    """The profile in file ``path`` (CSV, or ``.xlsx``), parsed again only when the file or the
    types have changed since the last call.

    Raises
    ------
    CapfitError
        ``PROFILE_NOT_FOUND``, ``PROFILE_SYNTAX``.
    """
    types, profile = _profile_cache.get(path)
    if types != load_types():  # the types file changed since: parse again
        _profile_cache.discard(path)
        types, profile = _profile_cache.get(path)
    return profile


def list_profiles() -> list[ProfileInfo]:
    """Every profile in the profile folders (re-read from disk), shadowed ones included."""
    infos = []
    taken: set[str] = set()
    for path, shipped in profile_files():
        shadowed = path.stem in taken
        taken.add(path.stem)
        try:
            p = load_profile_file(path)
        except CapfitError as err:
            infos.append(ProfileInfo(path.stem, str(path), shipped=shipped, shadowed=shadowed,
                                     error=str(err)))
            continue
        infos.append(ProfileInfo.of(p, shipped=shipped, shadowed=shadowed))
    return infos


def load_profile(name_or_path: str | os.PathLike[str]) -> Profile:
    """A profile by name (``mixamo``, searched in :func:`profile_dirs`) or by file path.

    Raises
    ------
    CapfitError
        ``PROFILE_NOT_FOUND``; ``PROFILE_SYNTAX`` for a file that cannot be read as a profile.
    """
    text = os.fspath(name_or_path)
    as_path = Path(text).expanduser()
    looks_like_path = (isinstance(name_or_path, os.PathLike) or os.sep in text
                       or "/" in text or text.lower().endswith((".csv", ".xlsx")))
    if not looks_like_path:
        # A name is looked up in the profile folders first: a file of that name in the
        # working folder must not shadow it (the worker runs jobs from the API there).
        named = named_profile_path(text)
        if named is not None:
            return load_profile_file(named)
    if looks_like_path or as_path.is_file():
        if not as_path.is_file():
            raise CapfitError("PROFILE_NOT_FOUND", name=text, known=known_profile_names())
        return load_profile_file(as_path)
    raise CapfitError("PROFILE_NOT_FOUND", name=text, known=known_profile_names())


def named_profile_path(name: str) -> Path | None:
    """The file of the profile called ``name`` in :func:`profile_dirs` (exact stem first, then
    case-insensitive), or None. Only those folders are looked in: never the working folder."""
    files = profile_files()
    for wanted in (lambda p: p.stem == name, lambda p: p.stem.lower() == name.lower()):
        for path, _ in files:
            if wanted(path):
                return path
    return None


def load_request_profile(spec: str, confine: Callable[[str], Path] | None = None
                         ) -> Path | None:
    """Check a job request's ``profile`` before the job is accepted; return its file when
    ``spec`` is a path.

    ``spec`` is ``auto``, ``auto-bones``, the name of a profile in :func:`profile_dirs`, or a
    path to a ``.csv`` / ``.xlsx`` profile. A name is never looked up as a file in the working
    folder. With ``confine`` (the API), a path goes through it (``JOB_PATH_OUTSIDE_ROOTS``
    outside the roots), must end in a profile suffix, and a file that does not parse is
    refused with a ``PROFILE_SYNTAX`` that quotes nothing of it: a job record is readable
    by anyone who can reach the API, and the file may not be a profile at all.

    Raises
    ------
    CapfitError
        ``PROFILE_NOT_FOUND``, ``PROFILE_SYNTAX``, ``JOB_PATH_OUTSIDE_ROOTS``.
    """
    # Only for the name: auto-bones imports the fitter and shaping (~20 ms), which the API
    # and `capfit profiles list` do not need.
    from worker.core.autobones import AUTO_PROFILE_NAME

    if spec in ("", "auto", AUTO_PROFILE_NAME):
        return None
    looks_like_path = "/" in spec or os.sep in spec or spec.lower().endswith(PROFILE_SUFFIXES)
    if not looks_like_path:
        named = named_profile_path(spec)
        if named is None:
            raise CapfitError("PROFILE_NOT_FOUND", name=spec, known=known_profile_names())
        load_profile_file(named)  # PROFILE_SYNTAX now: a profile folder's file, the operator's own
        return None
    if confine is None:
        path = Path(spec).expanduser().resolve()
        load_profile(path)
        return path
    try:
        path = confine(spec)
        found = path.suffix.lower() in PROFILE_SUFFIXES and path.is_file()
    except OSError:  # a name too long for the file system, say: no such profile either
        found = False
    if not found:
        raise CapfitError("PROFILE_NOT_FOUND", name=spec[:200], known=known_profile_names())
    try:
        load_profile(path)
    except CapfitError as err:
        if err.code != "PROFILE_SYNTAX":
            raise
        raise CapfitError("PROFILE_SYNTAX", "", spec,
                          detail="not a capfit profile (a CSV or xlsx with Part Name, HeadBone "
                                 "and TailBone columns); `capfit profiles check` on the file "
                                 "says why") from None
    return path


def known_profile_names() -> str:
    """The names of the profiles in :func:`profile_dirs`, for ``PROFILE_NOT_FOUND`` messages."""
    names = sorted({p.stem for p, _ in profile_files()})
    return ", ".join(names) or "none"
