"""Bone profiles: which body parts to fit, between which bones, for a kind of character.

A profile is a CSV file in the layout of the seed tool's Excel export (``boneExporter.xlsm``,
sheet "Editor"): one row per part with ``Part Name, HeadBone, TailBone``. This module reads
profiles, resolves their bone names against a :class:`~worker.core.rig.Skeleton` into
:class:`~worker.core.fitting.PartSpec` objects, and picks the best shipped profile for a
skeleton (``--profile auto``).

CSV format
----------
Two layouts are accepted, and may be mixed:

- **Seed export**: the header row is ``Part Name,HeadBone,TailBone,,Type:,Humanoid`` -- a cell
  ``Type:`` (any column, any row) is followed by the type in the next non-empty cell. Rows
  whose Part Name is ``0`` (Excel pads the sheet with ``0``) or that are entirely empty are
  ignored.
- **Clean**: comment lines ``# key: value`` (``# type: Humanoid``, ``# description: ...``)
  before or among the rows; or a ``Type`` column (the first non-empty value is used; different
  values are a syntax error).

Header cells are matched ignoring case, spaces, ``_`` and ``-`` (``Part Name`` = ``part_name``).
Optional per-part columns map to :class:`PartSpec` fields; an empty cell keeps the default:
``RadiusScale``, ``OffsetX``/``OffsetY``/``OffsetZ`` (head-joint frame, rig units),
``FixedRadius``, ``Membership`` (``segment``/``seed``/``any``/``dominant``, see
:class:`PartSpec`; an empty cell: ``capfit fit --membership``, else ``segment``),
``MinWeight``, ``RadiusMode`` (``median``/``percentile``/``cover``/``mean``/``max``),
``Percentile``, ``CoverFraction``; ragdoll joints (``--physics ragdoll``): ``Joint``
(``auto``/``spherical``/``revolute``/``fixed``/``none``), ``ConeLimit``, ``HingeLower``,
``HingeUpper`` (degrees). A profile may also be an Excel workbook (``.xlsx``,
:mod:`worker.profile_xlsx`): its "Editor" sheet holds the same rows.
The delimiter is ``,`` (``;`` or tab are detected from the header line). Text is UTF-8 (with or
without BOM), falling back to cp932 (Excel on Japanese Windows).

Capfit extension: a bone cell may list **alternatives** separated by ``|``
(``HeadTop_End|Head_end|Head``); the first alternative found in the skeleton is used, so one
profile covers rig variants that differ in leaf bones. ``HeadBone == TailBone`` gives a sphere.

Types file
----------
``types.csv`` in a profile folder lists the required parts of each character type, in the
layout of the seed's "Profile" sheet: the first row holds the type names, each column below
it the type's required parts. Type files of several folders are merged; a folder searched
earlier wins for a type it defines.

Lookup
------
Profile folders, searched in this order at every call (files are re-read when their mtime or
size changes, like the seed's "Reload CSV Files"): the folders in ``$CAPFIT_PROFILE_DIRS``
(separated by ``os.pathsep``), then the shipped ``profiles/`` folder. A profile's name is its
file stem; an earlier folder shadows a later one with the same name.

Bone-name matching
------------------
A profile bone ``P`` matches a skeleton joint ``J``, in this order of preference:

1. **exact**: ``P == J``; or ``J`` is a joint path (``Root/Hips/Spine``, as UsdSkel names
   joints) whose last element equals ``P``;
2. **namespace-insensitive**: ``local_name(P) == local_name(J)`` for exactly one joint
   (:func:`local_name` strips FBX/Maya namespaces ``ns:``, path prefixes ``a/`` and ``a|``, and
   the known exporter prefixes ``mixamorig_`` / ``mixamorig<digits>_``). Reported as a
   ``PROFILE_BONE_NAMESPACE`` warning. Two or more joints with the same local name are
   ``PROFILE_AMBIGUOUS_BONE``.

Anything else is ``PROFILE_UNKNOWN_BONE`` with the closest skeleton names (difflib).
"""

from __future__ import annotations

import csv
import difflib
import io
import os
import re
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from worker.core.fitting import PartSpec
from worker.core.rig import Skeleton
from worker.issues import CapfitError, Issue, Severity, issue
from worker.resources import shipped_profiles_dir

__all__ = [
    "PROFILE_DIRS_ENV",
    "SHIPPED_PROFILE_DIR",
    "BoneMatch",
    "Match",
    "PartOptions",
    "PartRow",
    "Profile",
    "ProfileInfo",
    "check_profile",
    "choose_profile",
    "list_profiles",
    "load_profile",
    "load_types",
    "local_name",
    "match_profile",
    "parse_profile",
    "profile_dirs",
    "resolve",
    "select_profile",
]

PROFILE_DIRS_ENV = "CAPFIT_PROFILE_DIRS"
SHIPPED_PROFILE_DIR = shipped_profiles_dir()
TYPES_FILE = "types.csv"

# --------------------------------------------------------------------------------------------
# Per-part options (shared with the overrides model)
# --------------------------------------------------------------------------------------------


class PartOptions(BaseModel):
    """Optional :class:`PartSpec` settings of one part; ``None`` keeps the current value."""

    model_config = ConfigDict(extra="forbid")

    offset: tuple[float, float, float] | None = Field(
        None, description="Capsule translation in the head joint's bind frame (rig units).")
    fixed_radius: float | None = Field(
        None, gt=0, description="Radius in rig units instead of the fitted one.")
    radius_scale: float | None = Field(None, gt=0, description="Multiplies the radius.")
    membership: Literal["segment", "seed", "any", "dominant"] | None = Field(
        None, description="Which vertices belong to the part (see PartSpec): segment (the "
        "default: the part's own segment), seed (the seed tool's rule and counting), any (the "
        "seed's members, each vertex counted once), "
        "dominant. Set here it wins over the fit's --membership option.")
    min_weight: float | None = Field(
        None, ge=0, le=1, description="Smallest influence weight that counts for membership.")
    radius_mode: Literal["median", "percentile", "cover", "mean", "max"] | None = None
    percentile: float | None = Field(None, ge=0, le=100)
    cover_fraction: float | None = Field(None, gt=0, le=1)
    joint: Literal["auto", "spherical", "revolute", "fixed", "none"] | None = Field(
        None, description="Ragdoll joint to the parent part (--physics ragdoll).")
    cone_limit: float | None = Field(
        None, gt=0, le=180, description="Swing limit of a spherical ragdoll joint, degrees.")
    hinge_lower: float | None = Field(
        None, ge=-360, le=360, description="Lower limit of a revolute ragdoll joint, degrees.")
    hinge_upper: float | None = Field(
        None, ge=-360, le=360, description="Upper limit of a revolute ragdoll joint, degrees.")

    def spec_kwargs(self) -> dict[str, Any]:
        """The options that are set, as :class:`PartSpec` keyword arguments."""
        values = {name: getattr(self, name) for name in PartOptions.model_fields}
        return {k: v for k, v in values.items() if v is not None}


# CSV column (normalized header) -> PartOptions field; offsets are three columns.
_OPTION_COLUMNS = {
    "radiusscale": "radius_scale",
    "fixedradius": "fixed_radius",
    "membership": "membership",
    "minweight": "min_weight",
    "radiusmode": "radius_mode",
    "percentile": "percentile",
    "coverfraction": "cover_fraction",
    "joint": "joint",
    "conelimit": "cone_limit",
    "hingelower": "hinge_lower",
    "hingeupper": "hinge_upper",
}
_OFFSET_COLUMNS = {"offsetx": 0, "offsety": 1, "offsetz": 2}
_LOWERCASE_VALUES = {"membership", "radius_mode", "joint"}

# --------------------------------------------------------------------------------------------
# Data model
# --------------------------------------------------------------------------------------------

Origin = Literal["profile", "override"]


@dataclass(frozen=True)
class PartRow:
    """One part as written in a profile (bone names not yet resolved).

    Attributes
    ----------
    name : str
    head, tail : str
        Bone cells; may hold ``|``-separated alternatives.
    options : dict
        :class:`PartSpec` keyword arguments set for this part.
    line : int or None
        Line in the profile file (``None`` for parts added by overrides).
    origin : {"profile", "override"}
        ``override`` for a part added by an asset's overrides.
    file : str
        File the row came from, for issue reports.
    bones_from : (Origin, Origin)
        Where the head and the tail cell come from (an override may replace them); bones
        named by overrides that are not found are ``OVERRIDE_UNKNOWN_BONE``.
    """

    name: str
    head: str
    tail: str
    options: dict[str, Any] = field(default_factory=dict)
    line: int | None = None
    origin: Origin = "profile"
    file: str = ""
    bones_from: tuple[Origin, Origin] = ("profile", "profile")

    @property
    def where(self) -> str:
        """Issue pointer: ``LeftHips (line 8)`` or ``Tail (overrides)``."""
        return f"{self.name} (line {self.line})" if self.line else f"{self.name} (overrides)"


@dataclass(frozen=True)
class Profile:
    """A parsed profile.

    Attributes
    ----------
    name : str
        File stem (``mixamo``).
    path : str
    type : str or None
        Character type (``Humanoid``); ``None`` when the file names none (then no part is
        required).
    required : tuple of str
        Required parts of the type (from the types file).
    parts : tuple of PartRow
    issues : tuple of Issue
        Problems found while reading (``PROFILE_SYNTAX`` for a bad row, ``PROFILE_DUPLICATE_PART``,
        ``PROFILE_UNKNOWN_TYPE``); the rows concerned are left out of ``parts``.
    description : str
    exempt : frozenset of str
        Required parts that may be absent (deleted on purpose by an asset's overrides).
    qa : tuple of (str, float)
        Fit-quality thresholds set by ``# qa.<name>: value`` / ``# qa.<Part>.<name>: value``
        comment lines (keys without ``qa.``; :func:`worker.core.qa.parse_qa_setting`).
    """

    name: str
    path: str
    type: str | None
    required: tuple[str, ...]
    parts: tuple[PartRow, ...]
    issues: tuple[Issue, ...] = ()
    description: str = ""
    exempt: frozenset[str] = frozenset()
    qa: tuple[tuple[str, float], ...] = ()

    @property
    def character_type(self) -> str:
        """The type, ``""`` when the profile names none."""
        return self.type or ""

    def part(self, name: str) -> PartRow | None:
        return next((p for p in self.parts if p.name == name), None)

    @property
    def part_names(self) -> list[str]:
        return [p.name for p in self.parts]


@dataclass(frozen=True)
class ProfileInfo:
    """What :func:`list_profiles` reports about one profile file."""

    name: str
    path: str
    type: str | None = None
    description: str = ""
    part_count: int = 0
    shipped: bool = False
    shadowed: bool = False
    """A profile of the same name in an earlier folder hides this one."""
    error: str = ""
    """Why the file could not be read (empty when it could)."""


# --------------------------------------------------------------------------------------------
# Reading CSV
# --------------------------------------------------------------------------------------------

_COMMENT_META = re.compile(r"^#\s*([A-Za-z_ -]+?)\s*:\s*(.*?)\s*$")


def _norm(header: str) -> str:
    return re.sub(r"[\s_\-]", "", header).lower()


def _decode(data: bytes, file: str) -> str:
    for encoding in ("utf-8-sig", "cp932"):
        try:
            return data.decode(encoding)
        except UnicodeDecodeError:
            continue
    raise CapfitError("PROFILE_SYNTAX", "line 1", file, detail="not UTF-8 or cp932 text")


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise CapfitError("PROFILE_NOT_FOUND", file=str(path), name=str(path),
                          known=_known_names()) from None
    except OSError as err:
        raise CapfitError("PROFILE_SYNTAX", file=str(path),
                          detail=f"cannot read: {err.strerror or err}") from None


def _rows(text: str) -> tuple[list[tuple[int, list[str]]], dict[str, tuple[int, str]]]:
    """CSV rows with their line numbers, and ``# key: value`` metadata (key -> (line, value)).

    Comment lines are blanked (not removed) before parsing so line numbers stay true.
    """
    lines = text.splitlines()
    meta: dict[str, tuple[int, str]] = {}
    kept = []
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if stripped.startswith("#"):
            m = _COMMENT_META.match(stripped)
            if m:
                meta.setdefault(_norm(m.group(1)), (number, m.group(2)))
            kept.append("")
        else:
            kept.append(line)
    first = next((line for line in kept if line.strip()), "")
    delimiter = max((",", ";", "\t"), key=first.count) if first else ","
    reader = csv.reader(io.StringIO("\n".join(kept)), delimiter=delimiter, strict=True)
    rows = []
    try:
        for row in reader:
            rows.append((reader.line_num, [cell.strip() for cell in row]))
    except csv.Error as err:
        raise CapfitError("PROFILE_SYNTAX", f"line {reader.line_num}", detail=str(err)) from None
    return rows, meta


def _take_type_cells(row: list[str]) -> tuple[list[str], str | None]:
    """Remove a seed-style ``Type:`` cell and its value from a row; return (row, type)."""
    for i, cell in enumerate(row):
        if cell.lower() == "type:":
            value = next((c for c in row[i + 1:] if c), None)
            cleaned = list(row)
            cleaned[i] = ""
            if value is not None:
                cleaned[cleaned.index(value, i + 1)] = ""
            return cleaned, value
    return row, None


def parse_profile(text: str, name: str = "profile", path: str = "",
                  types: dict[str, tuple[str, ...]] | None = None) -> Profile:
    """Parse profile CSV text.

    Parameters
    ----------
    text : str
    name : str
        Profile name (normally the file stem).
    path : str
        File name for issue reports.
    types : dict, optional
        Character type -> required parts; default: :func:`load_types`.

    Returns
    -------
    Profile
        Row-level problems are in ``Profile.issues``.

    Raises
    ------
    CapfitError
        ``PROFILE_SYNTAX`` when the text has no header row with Part Name, HeadBone and
        TailBone, or is not CSV at all.
    """
    try:
        rows, meta = _rows(text)
    except CapfitError as err:
        raise err.with_file(path) from None
    issues: list[Issue] = []

    def syntax(line: int, detail: str) -> None:
        issues.append(issue("PROFILE_SYNTAX", f"line {line}", path, detail=detail))

    types_found: list[tuple[int, str, str]] = []  # (line, type, how)
    if "type" in meta:
        line, value = meta["type"]
        types_found.append((line, value, "comment"))
    header_at = next((k for k, (_, row) in enumerate(rows) if any(row)), None)
    if header_at is None:
        raise CapfitError("PROFILE_SYNTAX", "line 1", path, detail="no rows (empty profile)")
    header_line, header = rows[header_at]
    header, seed_type = _take_type_cells(header)
    if seed_type:
        types_found.append((header_line, seed_type, "Type: cell"))
    columns = {_norm(h): i for i, h in reversed(list(enumerate(header))) if h}
    missing = [h for h, key in (("Part Name", "partname"), ("HeadBone", "headbone"),
                                ("TailBone", "tailbone")) if key not in columns]
    if missing:
        raise CapfitError("PROFILE_SYNTAX", f"line {header_line}", path,
                          detail="header row lacks " + ", ".join(missing)
                          + f" (found: {', '.join(h for h in header if h) or 'nothing'})")
    known = {"partname", "headbone", "tailbone", "type", *_OPTION_COLUMNS, *_OFFSET_COLUMNS}
    unknown = [h for h in header if h and _norm(h) not in known]
    if unknown:
        syntax(header_line, "unknown column(s) " + ", ".join(unknown) + " (ignored); known: "
               "Part Name, HeadBone, TailBone, Type, RadiusScale, OffsetX/Y/Z, FixedRadius, "
               "Membership, MinWeight, RadiusMode, Percentile, CoverFraction, Joint, ConeLimit, "
               "HingeLower, HingeUpper")

    def cell(row: list[str], key: str) -> str:
        i = columns.get(key)
        return row[i] if i is not None and i < len(row) else ""

    parts: list[PartRow] = []
    seen: dict[str, int] = {}
    for line, raw in rows[header_at + 1:]:
        row, row_type = _take_type_cells(raw)
        if row_type:
            types_found.append((line, row_type, "Type: cell"))
        if cell(row, "type"):
            types_found.append((line, cell(row, "type"), "Type column"))
        part_name, head, tail = cell(row, "partname"), cell(row, "headbone"), cell(row, "tailbone")
        if part_name == "0" or not any(row):
            continue  # the seed's export pads the sheet with "0" rows
        if not part_name:
            if head or tail:
                syntax(line, "a row with bones but no Part Name")
            continue
        if not head or not tail:
            syntax(line, f"part '{part_name}' needs both HeadBone and TailBone "
                   "(use the same bone twice for a sphere)")
            continue
        options = _row_options(row, columns, line, path, issues)
        if options is None:
            continue
        if part_name in seen:
            issues.append(issue("PROFILE_DUPLICATE_PART", f"{part_name} (line {line})", path,
                                part=part_name, first_line=seen[part_name]))
            continue
        seen[part_name] = line
        parts.append(PartRow(part_name, head, tail, options, line, "profile", path))

    char_type: str | None = None
    for line, value, how in types_found:
        if char_type is None:
            char_type = value
        elif value != char_type:
            syntax(line, f"type '{value}' ({how}) contradicts type '{char_type}'")
    required: tuple[str, ...] = ()
    if char_type is not None:
        types = load_types() if types is None else types
        match = next((t for t in types if t.lower() == char_type.lower()), None)
        if match is None:
            line = next(line for line, value, _ in types_found if value == char_type)
            issues.append(issue("PROFILE_UNKNOWN_TYPE", f"line {line}", path, type=char_type,
                                known=", ".join(sorted(types)) or "none"))
        else:
            char_type, required = match, types[match]
    description = meta.get("description", (0, ""))[1]
    qa = _qa_settings(text, path, issues)
    return Profile(name, path, char_type, required, tuple(parts), tuple(issues), description,
                   qa=qa)


_QA_LINE = re.compile(r"^#\s*qa\.(\S+?)\s*:\s*(.*?)\s*$", re.IGNORECASE)


def _qa_settings(text: str, path: str, issues: list[Issue]) -> tuple[tuple[str, float], ...]:
    """``# qa.<name>: value`` comment lines, validated (a bad one is a PROFILE_SYNTAX issue)."""
    from worker.core.qa import parse_qa_setting

    found: dict[str, float] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        m = _QA_LINE.match(line.strip())
        if not m:
            continue
        try:
            part, name, value = parse_qa_setting(m.group(1), m.group(2))
        except ValueError as err:
            issues.append(issue("PROFILE_SYNTAX", f"line {number}", path, detail=str(err)))
            continue
        found[name if part is None else f"{part}.{name}"] = value
    return tuple(found.items())


def _row_options(row: list[str], columns: dict[str, int], line: int, path: str,
                 issues: list[Issue]) -> dict[str, Any] | None:
    """Validated option columns of one row, or ``None`` (with a PROFILE_SYNTAX issue)."""
    raw: dict[str, Any] = {}
    offset: list[str] = ["", "", ""]
    for key, i in columns.items():
        value = row[i] if i < len(row) else ""
        if not value:
            continue
        if key in _OPTION_COLUMNS:
            fld = _OPTION_COLUMNS[key]
            raw[fld] = value.lower() if fld in _LOWERCASE_VALUES else value
        elif key in _OFFSET_COLUMNS:
            offset[_OFFSET_COLUMNS[key]] = value
    if any(offset):
        raw["offset"] = [v or "0" for v in offset]
    if not raw:
        return {}
    try:
        return PartOptions.model_validate(raw).spec_kwargs()
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        issues.append(issue("PROFILE_SYNTAX", f"line {line}", path,
                            detail=f"{loc}: {first['msg']} (got {first.get('input')!r})"))
        return None


# --------------------------------------------------------------------------------------------
# Folders, types, cache
# --------------------------------------------------------------------------------------------

_cache_lock = threading.Lock()
_cache: dict[str, tuple[tuple[int, int], Any]] = {}


def _cached(path: Path, build: Any) -> Any:
    """``build(path)`` memoized on (mtime_ns, size); a changed file is re-read."""
    try:
        st = path.stat()
    except OSError:
        return build(path)
    key = (st.st_mtime_ns, st.st_size)
    with _cache_lock:
        hit = _cache.get(str(path))
    if hit is not None and hit[0] == key:
        return hit[1]
    value = build(path)
    with _cache_lock:
        _cache[str(path)] = (key, value)
    return value


def profile_dirs() -> list[Path]:
    """Profile folders in search order: ``$CAPFIT_PROFILE_DIRS`` entries, then the shipped one."""
    extra = [Path(p).expanduser() for p in os.environ.get(PROFILE_DIRS_ENV, "").split(os.pathsep)
             if p.strip()]
    dirs = []
    for d in [*extra, SHIPPED_PROFILE_DIR]:
        if d not in dirs:
            dirs.append(d)
    return dirs


def _parse_types_file(path: Path) -> dict[str, tuple[str, ...]]:
    text = _decode(_read_bytes(path), str(path))
    rows, _ = _rows(text)
    rows = [(line, row) for line, row in rows if any(row)]
    if not rows:
        raise CapfitError("PROFILE_SYNTAX", "line 1", str(path), detail="empty types file")
    header_line, header = rows[0]
    if not all(header):
        raise CapfitError("PROFILE_SYNTAX", f"line {header_line}", str(path),
                          detail="every column of the first row must name a type")
    if len(set(header)) != len(header):
        raise CapfitError("PROFILE_SYNTAX", f"line {header_line}", str(path),
                          detail="a type is named twice")
    required: dict[str, list[str]] = {t: [] for t in header}
    for line, row in rows[1:]:
        if len(row) > len(header) and any(row[len(header):]):
            raise CapfitError("PROFILE_SYNTAX", f"line {line}", str(path),
                              detail="more cells than types in the first row")
        for t, part in zip(header, row, strict=False):
            if part and part != "0" and part not in required[t]:
                required[t].append(part)
    return {t: tuple(parts) for t, parts in required.items()}


def load_types(dirs: Sequence[Path] | None = None) -> dict[str, tuple[str, ...]]:
    """Character type -> required part names, merged from the ``types.csv`` of every folder.

    A folder earlier in :func:`profile_dirs` wins for a type it defines.
    """
    merged: dict[str, tuple[str, ...]] = {}
    for d in reversed(list(dirs if dirs is not None else profile_dirs())):
        path = d / TYPES_FILE
        if path.is_file():
            merged.update(_cached(path, _parse_types_file))
    return merged


def _profile_files() -> list[tuple[Path, bool]]:
    """(path, shipped) of every profile CSV, folders in search order, names sorted."""
    found = []
    for d in profile_dirs():
        if not d.is_dir():
            continue
        for path in sorted(d.glob("*.csv")):
            if path.name.lower() != TYPES_FILE and path.is_file():
                found.append((path, d == SHIPPED_PROFILE_DIR))
    return found


def _load_path(path: Path) -> Profile:
    types = load_types()

    def build(p: Path) -> tuple[dict[str, tuple[str, ...]], Profile]:
        if p.suffix.lower() == ".xlsx":  # a planner's workbook (worker.profile_xlsx)
            from worker.profile_xlsx import read_xlsx_profile

            return types, read_xlsx_profile(p, types)
        text = _decode(_read_bytes(p), str(p))
        return types, parse_profile(text, p.stem, str(p), types)

    cached_types, profile = _cached(path, build)
    if cached_types != types:  # the types file changed since: parse again
        with _cache_lock:
            _cache.pop(str(path), None)
        cached_types, profile = _cached(path, build)
    result: Profile = profile
    return result


def list_profiles() -> list[ProfileInfo]:
    """Every profile in the profile folders (re-read from disk), shadowed ones included."""
    infos = []
    taken: set[str] = set()
    for path, shipped in _profile_files():
        shadowed = path.stem in taken
        taken.add(path.stem)
        try:
            p = _load_path(path)
        except CapfitError as err:
            infos.append(ProfileInfo(path.stem, str(path), shipped=shipped, shadowed=shadowed,
                                     error=str(err)))
            continue
        infos.append(ProfileInfo(p.name, p.path, p.type, p.description, len(p.parts), shipped,
                                 shadowed))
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
            return _load_path(named)
    if looks_like_path or as_path.is_file():
        if not as_path.is_file():
            raise CapfitError("PROFILE_NOT_FOUND", name=text, known=_known_names())
        return _load_path(as_path)
    raise CapfitError("PROFILE_NOT_FOUND", name=text, known=_known_names())


def named_profile_path(name: str) -> Path | None:
    """The file of the profile called ``name`` in :func:`profile_dirs` (exact stem first, then
    case-insensitive), or None. Only those folders are looked in: never the working folder."""
    files = _profile_files()
    for wanted in (lambda p: p.stem == name, lambda p: p.stem.lower() == name.lower()):
        for path, _ in files:
            if wanted(path):
                return path
    return None


PROFILE_SUFFIXES = (".csv", ".xlsx")
"""What a profile file given by path may be called (the API refuses other files unread)."""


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
    from worker.core.autobones import AUTO_PROFILE_NAME

    if spec in ("", "auto", AUTO_PROFILE_NAME):
        return None
    looks_like_path = "/" in spec or os.sep in spec or spec.lower().endswith(PROFILE_SUFFIXES)
    if not looks_like_path:
        named = named_profile_path(spec)
        if named is None:
            raise CapfitError("PROFILE_NOT_FOUND", name=spec, known=_known_names())
        _load_path(named)  # PROFILE_SYNTAX now: a profile folder's file, the operator's own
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
        raise CapfitError("PROFILE_NOT_FOUND", name=spec[:200], known=_known_names())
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


def _known_names() -> str:
    names = sorted({p.stem for p, _ in _profile_files()})
    return ", ".join(names) or "none"


# --------------------------------------------------------------------------------------------
# Bone-name matching
# --------------------------------------------------------------------------------------------

_SEPARATORS = re.compile(r"[:/|]")
# Exporter prefixes joined with "_" that are namespaces in disguise (a ``mixamorig:`` namespace
# after a tool replaced ":" by "_"). Only known ones: "_" is also a word separator inside
# names (thigh_l, spine_01, b_Hip_01, HeadTop_End), so no general "strip before _" rule.
_KNOWN_PREFIX = re.compile(r"^mixamorig\d*_(?=.)", re.IGNORECASE)


def local_name(name: str) -> str:
    """A joint name without namespaces, path prefixes and known exporter prefixes.

    The rule: take the part after the last ``:``, ``/`` or ``|`` (FBX/Maya namespaces, nested
    ones too, UsdSkel joint paths, Maya DAG paths); then drop one leading ``mixamorig_`` or
    ``mixamorig<digits>_`` (case-insensitive). Case is kept. A name that would become empty is
    returned unchanged.

    Examples
    --------
    >>> [local_name(n) for n in ("mixamorig6:Neck", "Model:Hips", "mixamorig_Hips", "a:b:Hips")]
    ['Neck', 'Hips', 'Hips', 'Hips']
    >>> [local_name(n) for n in ("Root/Hips/Spine", "thigh_l", "b_Hip_01", "HeadTop_End")]
    ['Spine', 'thigh_l', 'b_Hip_01', 'HeadTop_End']
    """
    pieces = [p for p in _SEPARATORS.split(name) if p]
    if not pieces:
        return name
    return _KNOWN_PREFIX.sub("", pieces[-1])


def _has_namespace(name: str) -> bool:
    return local_name(name) != name.rsplit("/", 1)[-1]


MatchKind = Literal["exact", "namespace", "ambiguous", "unknown"]


@dataclass(frozen=True)
class BoneMatch:
    """How one bone cell of a part resolved."""

    cell: str
    kind: MatchKind
    joint: int | None = None
    bone: str = ""
    """The alternative that matched (or the first one when none did)."""
    candidates: tuple[str, ...] = ()
    """Joint names for ``ambiguous``; closest names for ``unknown``."""


class _BoneIndex:
    def __init__(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.exact: dict[str, int] = {}
        self.leaf: dict[str, list[int]] = {}
        self.local: dict[str, list[int]] = {}
        for j, n in enumerate(self.names):
            self.exact.setdefault(n, j)
            if "/" in n:
                self.leaf.setdefault(n.rsplit("/", 1)[-1], []).append(j)
            self.local.setdefault(local_name(n), []).append(j)

    def find(self, cell: str, suggestions: bool = True) -> BoneMatch:
        alternatives = [a.strip() for a in cell.split("|") if a.strip()] or [cell]
        for bone in alternatives:
            if bone in self.exact:
                return BoneMatch(cell, "exact", self.exact[bone], bone)
            if len(self.leaf.get(bone, ())) == 1:
                return BoneMatch(cell, "exact", self.leaf[bone][0], bone)
            hits = self.local.get(local_name(bone), [])
            if len(hits) == 1:
                return BoneMatch(cell, "namespace", hits[0], bone)
            if len(hits) > 1:
                return BoneMatch(cell, "ambiguous", None, bone,
                                 tuple(self.names[j] for j in hits))
        return BoneMatch(cell, "unknown", None, alternatives[0],
                         tuple(self.suggest(alternatives[0])) if suggestions else ())

    def suggest(self, bone: str, count: int = 3) -> list[str]:
        """Closest joint names: by full name, then by local name."""
        out = difflib.get_close_matches(bone, self.names, n=count, cutoff=0.6)
        locals_: dict[str, str] = {}
        for n in self.names:
            locals_.setdefault(local_name(n), n)
        for hit in difflib.get_close_matches(local_name(bone), list(locals_), n=count, cutoff=0.5):
            if locals_[hit] not in out:
                out.append(locals_[hit])
        return out[:count]


def _on_one_chain(skeleton: Skeleton, a: int, b: int) -> bool:
    return a == b or a in skeleton.ancestors(b) or b in skeleton.ancestors(a)


# --------------------------------------------------------------------------------------------
# Resolution
# --------------------------------------------------------------------------------------------


@dataclass
class Match:
    """The result of resolving one profile against one skeleton, with match statistics.

    Attributes
    ----------
    profile : Profile
    parts : list of PartSpec
        Parts that resolved (both bones found, on one chain).
    issues : list of Issue
        Reading problems of the profile, then resolution problems, in part order.
    bones_total, bones_exact, bones_namespace : int
        Bone cells (two per part); found exactly; found ignoring namespaces.
    namespace_swaps : int
        Cells matched ignoring namespaces where both names had a (different) namespace
        (``mixamorig:Hips`` vs ``Model:Hips``); a profile without namespaces matching a
        namespaced skeleton is a closer fit than one with the wrong namespace.
    required_total, required_ok : int
    namespaces : set of (str, str)
        (profile namespace, skeleton namespace) pairs of the cells matched ignoring namespaces
        (``("mixamorig:", "Model:")``; ``""`` for none).
    """

    profile: Profile
    parts: list[PartSpec] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)
    bones_total: int = 0
    bones_exact: int = 0
    bones_namespace: int = 0
    namespace_swaps: int = 0
    required_total: int = 0
    required_ok: int = 0
    namespaces: set[tuple[str, str]] = field(default_factory=set)

    @property
    def bones_found(self) -> int:
        return self.bones_exact + self.bones_namespace

    @property
    def part_count(self) -> int:
        return len(self.profile.parts)

    @property
    def acceptable(self) -> bool:
        """Every required part resolved, at least 80 % of the bones found, one part fitted."""
        return (self.required_ok == self.required_total and bool(self.parts)
                and self.bones_found >= 0.8 * self.bones_total)

    def score(self) -> tuple[float, ...]:
        """Sort key, higher is better: acceptable, required-part share, found share,
        exact share, fewer namespace swaps, more resolved parts."""
        total = max(self.bones_total, 1)
        return (float(self.acceptable),
                self.required_ok / self.required_total if self.required_total else 1.0,
                self.bones_found / total, self.bones_exact / total,
                -float(self.namespace_swaps), float(len(self.parts)))

    def summary(self) -> str:
        """``30/30 bones found (30 exact), 15/15 required parts, 21/21 parts``."""
        text = f"{self.bones_found}/{self.bones_total} bones found ({self.bones_exact} exact"
        if self.bones_namespace:
            pairs = ", ".join(f"{_show_ns(p)} -> {_show_ns(s)}" for p, s in sorted(self.namespaces))
            text += f", {self.bones_namespace} ignoring namespaces {pairs}"
        text += ")"
        if self.profile.type:
            text += f", {self.required_ok}/{self.required_total} required {self.profile.type} parts"
        return text + f", {len(self.parts)}/{self.part_count} parts resolved"


def _show_ns(namespace: str) -> str:
    return f"'{namespace}'" if namespace else "none"


def _namespace_of(name: str) -> str:
    leaf = name.rsplit("/", 1)[-1]
    local = local_name(leaf)
    return leaf[: len(leaf) - len(local)] if leaf.endswith(local) else leaf


def match_profile(profile: Profile, skeleton: Skeleton, suggestions: bool = True) -> Match:
    """Resolve ``profile`` against ``skeleton``, keeping the match statistics.

    Never raises for per-part problems: each becomes an issue and the other parts resolve.
    ``suggestions=False`` leaves the closest-name suggestions of unknown bones out of the
    issues (the statistics are the same; ranking needs only those, and fuzzy matching every
    unknown bone of every candidate profile was most of the time ``--profile auto`` took).
    """
    index = _BoneIndex(skeleton.names)
    result = Match(profile, issues=list(profile.issues))
    warned: set[tuple[str, int]] = set()
    resolved: set[str] = set()
    for row in profile.parts:
        ok = True
        joints: list[int] = []
        for cell, origin in zip((row.head, row.tail), row.bones_from, strict=True):
            found = index.find(cell, suggestions)
            result.bones_total += 1
            code_family = "OVERRIDE" if origin == "override" else "PROFILE"
            if found.kind in ("exact", "namespace") and found.joint is not None:
                joints.append(found.joint)
                joint_name = skeleton.names[found.joint]
                if found.kind == "exact":
                    result.bones_exact += 1
                else:
                    result.bones_namespace += 1
                    result.namespaces.add((_namespace_of(found.bone), _namespace_of(joint_name)))
                    if _has_namespace(found.bone) and _has_namespace(joint_name):
                        result.namespace_swaps += 1
                    if (found.bone, found.joint) not in warned:
                        warned.add((found.bone, found.joint))
                        result.issues.append(issue("PROFILE_BONE_NAMESPACE", row.where, row.file,
                                                   bone=found.bone, joint=joint_name,
                                                   part=row.name))
                continue
            ok = False
            if found.kind == "ambiguous":
                result.issues.append(issue("PROFILE_AMBIGUOUS_BONE", row.where, row.file,
                                           bone=found.bone, part=row.name,
                                           candidates=", ".join(found.candidates)))
            else:
                result.issues.append(issue(
                    f"{code_family}_UNKNOWN_BONE", row.where, row.file, bone=found.bone,
                    part=row.name, suggestions=", ".join(found.candidates) or "(none)",
                    choices=list(found.candidates)))
        if not ok:
            continue
        head, tail = joints
        if not _on_one_chain(skeleton, head, tail):
            result.issues.append(issue("PROFILE_NOT_A_CHAIN", row.where, row.file,
                                       head=skeleton.names[head], tail=skeleton.names[tail],
                                       part=row.name))
            continue
        result.parts.append(PartSpec(row.name, head, tail, **row.options))
        resolved.add(row.name)
    in_profile = set(profile.part_names)
    for part in profile.required:
        if part in profile.exempt:
            continue
        result.required_total += 1
        if part in resolved:
            result.required_ok += 1
            continue
        why = "unresolvable" if part in in_profile else "not in the profile"
        req_row = profile.part(part)
        result.issues.append(issue("PROFILE_MISSING_REQUIRED_PART",
                                   req_row.where if req_row else part, profile.path, part=part,
                                   type=profile.type, why=why))
    return result


def resolve(profile: Profile, skeleton: Skeleton) -> tuple[list[PartSpec], list[Issue]]:
    """Resolve a profile's parts to joint indices.

    Returns
    -------
    parts : list of PartSpec
        The parts whose bones were found and lie on one ancestor chain, in profile order.
    issues : list of Issue
        ``PROFILE_SYNTAX`` / ``PROFILE_DUPLICATE_PART`` / ``PROFILE_UNKNOWN_TYPE`` from reading,
        ``PROFILE_BONE_NAMESPACE`` (warning), ``PROFILE_UNKNOWN_BONE``,
        ``PROFILE_AMBIGUOUS_BONE``, ``PROFILE_NOT_A_CHAIN``, ``PROFILE_MISSING_REQUIRED_PART``,
        and ``OVERRIDE_UNKNOWN_BONE`` for bones named by overrides. Pointers name the part
        and its line (``LeftHips (line 8)``).
    """
    m = match_profile(profile, skeleton)
    return m.parts, m.issues


def check_profile(profile: Profile, skeleton: Skeleton) -> list[Issue]:
    """The issues :func:`resolve` would report (for ``capfit profiles check``)."""
    return match_profile(profile, skeleton).issues


def _candidates(profiles: Iterable[Profile] | None) -> list[Profile]:
    if profiles is not None:
        return list(profiles)
    out: list[Profile] = []
    taken: set[str] = set()
    for path, _ in _profile_files():
        if path.stem in taken:
            continue
        taken.add(path.stem)
        try:
            out.append(_load_path(path))
        except CapfitError:
            continue  # an unreadable user profile must not break auto choice (list_profiles says)
    return out


def choose_profile(skeleton: Skeleton, profiles: Iterable[Profile] | None = None
                   ) -> tuple[Profile, Issue]:
    """The profile that fits ``skeleton`` best (``--profile auto``).

    Candidates are every profile in :func:`profile_dirs` (or ``profiles``), ranked by
    :meth:`Match.score`; ties go to the earlier profile (folder order, then name).

    Returns
    -------
    profile : Profile
    choice : Issue
        ``PROFILE_AUTO_CHOICE`` (info) naming the profile and why, e.g.
        ``"42/42 bones found (42 exact), 15/15 required Humanoid parts, 21/21 parts resolved"``.

    Raises
    ------
    CapfitError
        ``PROFILE_NO_MATCH`` when no candidate is :attr:`Match.acceptable`; the detail
        describes the best candidate.
    """
    matches = [match_profile(p, skeleton, suggestions=False) for p in _candidates(profiles)]
    if not matches:
        raise CapfitError("PROFILE_NO_MATCH", detail="there are no profiles")
    best = max(matches, key=lambda m: m.score())  # max keeps the first of equal scores
    if best.bones_found == 0:
        sample = ", ".join(skeleton.names[:6]) + (", ..." if skeleton.joint_count > 6 else "")
        raise CapfitError("PROFILE_NO_MATCH", detail=f"none of the {len(matches)} profiles "
                          f"({', '.join(m.profile.name for m in matches)}) names any of its "
                          f"{skeleton.joint_count} joints ({sample})")
    if not best.acceptable:
        raise CapfitError("PROFILE_NO_MATCH", detail=f"closest is '{best.profile.name}' with "
                          + best.summary())
    runner_up = [m for m in matches if m is not best and m.acceptable]
    reason = best.summary()
    if runner_up:
        second = max(runner_up, key=lambda m: m.score())
        reason += f"; next best '{second.profile.name}': {second.summary()}"
    return best.profile, issue("PROFILE_AUTO_CHOICE", profile=best.profile.name, reason=reason,
                               summary=best.summary())


def select_profile(name_or_path: str | os.PathLike[str] | None, skeleton: Skeleton
                   ) -> tuple[Profile, list[Issue]]:
    """``--profile`` handling: ``None``/``"auto"`` -> :func:`choose_profile`, else
    :func:`load_profile`. Returns the profile and the issues to report (the choice)."""
    if name_or_path is None or os.fspath(name_or_path) == "auto":
        profile, choice = choose_profile(skeleton)
        return profile, [choice]
    return load_profile(name_or_path), []


def with_parts(profile: Profile, parts: Sequence[PartRow], exempt: Iterable[str] = ()) -> Profile:
    """A copy of ``profile`` with another part list (used by overrides)."""
    return replace(profile, parts=tuple(parts), exempt=profile.exempt | frozenset(exempt))


def errors(issues: Iterable[Issue]) -> list[Issue]:
    return [i for i in issues if i.severity is Severity.ERROR]
