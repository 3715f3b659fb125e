"""Check-in intake: what a request names, checked and resolved before a job is accepted.

Path confinement to the asset roots (and to the output root where a job writes), file-type
sniffing of the input's first bytes, the content key that names a job's output folder
(:func:`content_key`), and :func:`prepare`, which runs every check a check-in must pass.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from worker import __version__
from worker.config import Settings
from worker.contracts.jobs import JobOptions, JobRequest
from worker.contracts.overrides import Overrides, load_overrides
from worker.exchange import check_input_path, supported_suffixes
from worker.files import sha256_of
from worker.issues import CapfitError
from worker.profiles.library import load_request_profile, profile_dirs
from worker.profiles.overrides import find_overrides


def asset_id_for(path: Path) -> str:
    """A folder-safe asset id from a file name (``Hero Run.fbx`` -> ``Hero_Run``)."""
    stem = path.name
    for suffix in path.suffixes[-1:]:
        stem = stem[: -len(suffix)]
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._-")[:128]
    return cleaned or "asset"


def _canonical(doc: Any) -> bytes:
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()



def inside_output(path: Path, settings: Settings) -> Path:
    """``path`` if it lies inside the output root once resolved (symlinks too), else
    ``JOB_PATH_OUTSIDE_ROOTS``: checked where a job writes, whatever built the path."""
    root = settings.output_root.resolve()
    resolved = path.resolve()
    if resolved == root or not resolved.is_relative_to(root):
        raise CapfitError("JOB_PATH_OUTSIDE_ROOTS", "output", path=str(path))
    return path


NAME_MAX = 255
"""Longest file-name component in bytes (Linux file systems)."""
PATH_MAX = 4096
"""Longest path in bytes the kernel takes (Linux)."""


def _shown(raw: str, width: int = 80) -> str:
    return raw if len(raw) <= width else f"{raw[:width]}... ({len(raw)} characters)"


def check_path_text(raw: str, what: str = "input") -> None:
    """Refuse a path the file system cannot take, before any file-system call sees it (which
    would raise ``OSError: File name too long`` or ``ValueError: embedded null byte``).

    Raises
    ------
    CapfitError
        ``JOB_BAD_REQUEST`` for a NUL byte; ``JOB_PATH_INVALID`` for a path longer than
        :data:`PATH_MAX` bytes, a component longer than :data:`NAME_MAX` bytes, or text that
        is no file name (a lone surrogate).
    """
    if "\x00" in raw:
        raise CapfitError("JOB_BAD_REQUEST", what, detail=f"{what} path contains a NUL byte")
    try:
        encoded = os.fsencode(raw)
    except UnicodeError:
        raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                          detail="it is not encodable as a file name") from None
    if len(encoded) > PATH_MAX:
        raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                          detail=f"{len(encoded)} bytes, longer than a path may be "
                          f"({PATH_MAX})")
    longest = max((len(os.fsencode(part)) for part in Path(raw).parts), default=0)
    if longest > NAME_MAX:
        raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                          detail=f"a component of {longest} bytes, longer than a file name "
                          f"may be ({NAME_MAX})")


def confine_path(raw: str, roots: Iterable[Path], what: str = "input") -> Path:
    """Resolve ``raw`` (absolute, or relative to a root) and require it inside ``roots``.

    ``..`` components are refused outright; symlinks are resolved before the check, so a
    link that points out of the roots is refused too.

    Raises
    ------
    CapfitError
        ``JOB_PATH_OUTSIDE_ROOTS`` (``pointer`` names the field), ``JOB_BAD_REQUEST``,
        ``JOB_PATH_INVALID`` (:func:`check_path_text`, or the file system refusing the path).
    """
    roots = [Path(r).resolve() for r in roots]
    check_path_text(raw, what)
    candidate = Path(raw).expanduser()
    if not roots or ".." in candidate.parts:
        raise CapfitError("JOB_PATH_OUTSIDE_ROOTS", what, path=raw)
    if candidate.is_absolute():
        options = [candidate]
    else:
        options = [root / candidate for root in roots]
        # The first root that has the file wins; otherwise report against the first root.
        try:
            options = [p for p in options if p.exists()] or options[:1]
        except OSError as err:  # a root plus the relative path past PATH_MAX
            raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                              detail=err.strerror or type(err).__name__) from None
    resolved = options[0].resolve()
    if not any(resolved == root or resolved.is_relative_to(root) for root in roots):
        raise CapfitError("JOB_PATH_OUTSIDE_ROOTS", what, path=raw)
    return resolved


_TEXT_FBX = re.compile(rb"^\s*(;|FBXHeaderExtension\s*:)")


_SNIFFED = frozenset({"fbx", "glb", "gltf", "usdc", "usda", "usd", "usdz"})
"""The built-in suffixes :func:`sniff_format` checks the first bytes of."""


def sniff_format(path: Path, suffix: str | None = None) -> None:
    """Check that the file's first bytes match its suffix (before anything is queued).

    Raises
    ------
    CapfitError
        ``IMPORT_UNSUPPORTED_FORMAT`` for an unknown suffix, ``IMPORT_FORMAT_MISMATCH`` when the
        content does not look like the format the suffix claims.
    """
    file = str(path)
    key = (suffix if suffix is not None else path.suffix).lower().lstrip(".")
    # Built-in suffixes first: listing the plugins scans every installed distribution's
    # entry points (tens of ms per job).
    if key not in _SNIFFED and key not in supported_suffixes():
        raise CapfitError("IMPORT_UNSUPPORTED_FORMAT", file=file, suffix=f".{key}" if key else "",
                          supported=", ".join("." + s for s in supported_suffixes()))
    with path.open("rb") as handle:
        head = handle.read(4096)
    checks: dict[str, tuple[str, Callable[[bytes], bool]]] = {
        "fbx": ("FBX (binary or ASCII)",
                lambda h: h.startswith(b"Kaydara FBX Binary") or bool(_TEXT_FBX.match(h))),
        "glb": ("binary glTF", lambda h: h.startswith(b"glTF")),
        "gltf": ("glTF JSON", lambda h: h.lstrip(b"\xef\xbb\xbf \t\r\n")[:1] == b"{"),
        "usdc": ("USD crate", lambda h: h.startswith(b"PXR-USDC")),
        "usda": ("USD text", lambda h: h.startswith(b"#usda")),
        "usd": ("USD", lambda h: h.startswith((b"PXR-USDC", b"#usda"))),
        "usdz": ("USDZ (zip)", lambda h: h.startswith(b"PK\x03\x04")),
    }
    assert set(checks) == _SNIFFED
    if key in checks:
        expected, ok = checks[key]
        if not ok(head):
            shown = head[:16].decode("latin-1").encode("unicode_escape").decode("ascii")
            raise CapfitError("IMPORT_FORMAT_MISMATCH", file=file, expected=expected,
                              detail=f"the file starts with '{shown}'")



def profile_fingerprint(extra: Path | None = None) -> list[list[str]]:
    """(folder rank, file name, sha256) of every profile and types file the worker would see.

    All of them, not only the requested profile: ``auto`` may choose any, and overrides may
    name another. A changed, added or removed profile file therefore changes the key.
    """
    rows: list[list[str]] = []
    for rank, folder in enumerate(profile_dirs()):
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.csv")):
            if path.is_file():
                rows.append([str(rank), path.name, sha256_of(path)])
    if extra is not None:
        rows.append(["path", extra.name, sha256_of(extra)])
    return rows


def content_key(input_sha256: str, profile: str, profile_path: Path | None,
                overrides: Overrides | Path | None, options: JobOptions,
                asset_name: str | None) -> str:
    """The sha256 (hex) that names a job's output folder.

    Parameters
    ----------
    input_sha256 : str
        Of the input file's bytes.
    profile : str
        The request's profile spec; ``profile_path`` is its file when the spec is a path.
    overrides : Overrides or Path or None
        Inline overrides (hashed as canonical JSON) or an overrides file (hashed as bytes).
    options : JobOptions
    asset_name : str or None
        Names the default prim, so it is part of the content.
    """
    if isinstance(overrides, Overrides):
        overrides_fp: Any = ["inline", hashlib.sha256(
            _canonical(overrides.model_dump(mode="json"))).hexdigest()]
    elif overrides is not None:
        overrides_fp = ["file", sha256_of(overrides)]
    else:
        overrides_fp = None
    doc = {
        "key": 1,
        "capfit": __version__,
        "input": input_sha256,
        "profile": profile if profile_path is None else "path",
        "profiles": profile_fingerprint(profile_path),
        "overrides": overrides_fp,
        "options": options.model_dump(mode="json"),
        "asset_name": asset_name,
    }
    return hashlib.sha256(_canonical(doc)).hexdigest()


@dataclass
class Prepared:
    """A request checked and resolved against the file system."""

    request: JobRequest
    input: Path
    input_sha256: str
    asset: str
    key: str
    profile_path: Path | None
    overrides: Overrides | Path | None


def roots_for(settings: Settings) -> list[Path]:
    """Where inputs may come from: the asset roots and the upload folder."""
    return [*settings.asset_roots, settings.upload_dir]


def prepare(request: JobRequest, settings: Settings, confine: bool = True,
            input_path: Path | None = None, input_sha256: str | None = None) -> Prepared:
    """Validate a request before it is accepted; every refusal is a coded :class:`CapfitError`.

    Parameters
    ----------
    confine : bool
        Require the input, a profile path and an overrides path inside the asset roots (always
        for the API; for direct submission only when roots are configured).
    input_path : Path, optional
        An already resolved input (an upload that the API wrote itself).
    input_sha256 : str, optional
        The input's hash when the caller has just computed it.
    """
    roots = roots_for(settings)

    def resolve(raw: str, what: str) -> Path:
        if confine:
            return confine_path(raw, roots, what)
        check_path_text(raw, what)
        return Path(raw).expanduser().resolve()

    path = input_path if input_path is not None else resolve(request.input, "input")
    # The job's file-size limit (the upload limit is for HTTP bodies): refused before queueing.
    check_input_path(path, settings.limits)
    sniff_format(path)

    # auto, auto-bones, a profile folder's profile by name (never a file of the working
    # folder), or a profile file by path: inside the asset or profile roots for the API.
    profile_roots = [*roots, *profile_dirs()]
    profile_path = load_request_profile(
        request.profile,
        (lambda raw: confine_path(raw, profile_roots, "profile")) if confine else None)

    overrides: Overrides | Path | None
    if isinstance(request.overrides, Overrides):
        overrides = request.overrides
    elif isinstance(request.overrides, str):
        overrides = resolve(request.overrides, "overrides")
        load_overrides(overrides)  # a bad file is refused at check-in, not by the worker
    else:
        # The file found next to the input gets the explicit path's confinement: a link out
        # of the roots is refused before it is read (issue 12, item 6).
        overrides = find_overrides(
            path, (lambda raw: confine_path(raw, roots, "overrides")) if confine else None
        ) if request.find_overrides else None
        if overrides is not None:
            load_overrides(overrides)

    sha = input_sha256 or sha256_of(path)
    asset = request.asset or asset_id_for(path)
    key = content_key(sha, request.profile, profile_path, overrides, request.options,
                      request.asset)
    return Prepared(request, path, sha, asset, key, profile_path, overrides)
