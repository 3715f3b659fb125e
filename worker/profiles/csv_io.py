"""Profile CSV: reading a profile or a types file from text, and writing a profile back.

A profile is a CSV file in the layout of the seed tool's Excel export (``boneExporter.xlsm``,
sheet "Editor"): one row per part with ``Part Name, HeadBone, TailBone``.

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
:mod:`worker.profiles.xlsx`): its "Editor" sheet holds the same rows.
The delimiter is ``,`` (``;`` or tab are detected from the header line). Text is UTF-8 (with or
without BOM), falling back to cp932 (Excel on Japanese Windows).

Capfit extension: a bone cell may list **alternatives** separated by ``|``
(``HeadTop_End|Head_end|Head``); the first alternative found in the skeleton is used, so one
profile covers rig variants that differ in leaf bones. ``HeadBone == TailBone`` gives a sphere.

Types file
----------
``types.csv`` in a profile folder lists the required parts of each character type, in the
layout of the seed's "Profile" sheet: the first row holds the type names, each column below
it the type's required parts (:func:`parse_types`).
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Mapping
from typing import Any

from worker.core.qa.settings import parse_qa_setting
from worker.issues import CapfitError, Issue, issue
from worker.profiles.model import PartRow, Profile

__all__ = ["OFFSET_HEADERS", "OPTION_HEADERS", "decode_text", "normalize_header",
           "parse_profile", "parse_types", "profile_to_csv"]

OPTION_HEADERS = {
    "radius_scale": "RadiusScale",
    "fixed_radius": "FixedRadius",
    "membership": "Membership",
    "min_weight": "MinWeight",
    "radius_mode": "RadiusMode",
    "percentile": "Percentile",
    "cover_fraction": "CoverFraction",
    "joint": "Joint",
    "cone_limit": "ConeLimit",
    "hinge_lower": "HingeLower",
    "hinge_upper": "HingeUpper",
}
"""PartSpec keyword -> column header, in the order :func:`profile_to_csv` writes them."""
OFFSET_HEADERS = ("OffsetX", "OffsetY", "OffsetZ")
"""The three columns of a part's ``offset``."""


def normalize_header(header: str) -> str:
    """A header cell as matched: no case, spaces, ``_`` or ``-`` (``Part Name`` -> ``partname``)."""
    return re.sub(r"[\s_\-]", "", header).lower()


# CSV column (normalized header) -> PartOptions field; offsets are three columns.
_OPTION_COLUMNS = {normalize_header(h): fld for fld, h in OPTION_HEADERS.items()}
_OFFSET_COLUMNS = {normalize_header(h): i for i, h in enumerate(OFFSET_HEADERS)}
_LOWERCASE_VALUES = {"membership", "radius_mode", "joint"}

_COMMENT_META = re.compile(r"^#\s*([A-Za-z_ -]+?)\s*:\s*(.*?)\s*$")


def decode_text(data: bytes, file: str) -> str:
    """File bytes as text: UTF-8 (BOM or not), else cp932 (Excel on Japanese Windows)."""
    for encoding in ("utf-8-sig", "cp932"):
        try:
            return data.decode(encoding)
        except UnicodeDecodeError:
            continue
    raise CapfitError("PROFILE_SYNTAX", "line 1", file, detail="not UTF-8 or cp932 text")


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
                meta.setdefault(normalize_header(m.group(1)), (number, m.group(2)))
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


def parse_profile(text: str, name: str = "profile", path: str = "", *,
                  types: Mapping[str, tuple[str, ...]]) -> Profile:
    """Parse profile CSV text.

    Parameters
    ----------
    text : str
    name : str
        Profile name (normally the file stem).
    path : str
        File name for issue reports.
    types : mapping
        Character type -> required parts (:func:`worker.profiles.library.load_types` gives the
        profile folders' types); a type the profile names that is not here is
        ``PROFILE_UNKNOWN_TYPE``.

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
    columns = {normalize_header(h): i for i, h in reversed(list(enumerate(header))) if h}
    missing = [h for h, key in (("Part Name", "partname"), ("HeadBone", "headbone"),
                                ("TailBone", "tailbone")) if key not in columns]
    if missing:
        raise CapfitError("PROFILE_SYNTAX", f"line {header_line}", path,
                          detail="header row lacks " + ", ".join(missing)
                          + f" (found: {', '.join(h for h in header if h) or 'nothing'})")
    known = {"partname", "headbone", "tailbone", "type", *_OPTION_COLUMNS, *_OFFSET_COLUMNS}
    unknown = [h for h in header if h and normalize_header(h) not in known]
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
    # pydantic: only for a profile whose rows set options (the shipped ones set none, and
    # building the model is ~0.1 s of a fit's CPU).
    from pydantic import ValidationError

    from worker.contracts.part_options import PartOptions

    try:
        return PartOptions.model_validate(raw).spec_kwargs()
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        issues.append(issue("PROFILE_SYNTAX", f"line {line}", path,
                            detail=f"{loc}: {first['msg']} (got {first.get('input')!r})"))
        return None


def parse_types(text: str, file: str) -> dict[str, tuple[str, ...]]:
    """Character type -> required part names, from a types file's text (see the module docstring).

    Raises
    ------
    CapfitError
        ``PROFILE_SYNTAX`` for an empty file, a first row with an empty or repeated type, or a
        row longer than the first.
    """
    rows, _ = _rows(text)
    rows = [(line, row) for line, row in rows if any(row)]
    if not rows:
        raise CapfitError("PROFILE_SYNTAX", "line 1", file, detail="empty types file")
    header_line, header = rows[0]
    if not all(header):
        raise CapfitError("PROFILE_SYNTAX", f"line {header_line}", file,
                          detail="every column of the first row must name a type")
    if len(set(header)) != len(header):
        raise CapfitError("PROFILE_SYNTAX", f"line {header_line}", file,
                          detail="a type is named twice")
    required: dict[str, list[str]] = {t: [] for t in header}
    for line, row in rows[1:]:
        if len(row) > len(header) and any(row[len(header):]):
            raise CapfitError("PROFILE_SYNTAX", f"line {line}", file,
                              detail="more cells than types in the first row")
        for t, part in zip(header, row, strict=False):
            if part and part != "0" and part not in required[t]:
                required[t].append(part)
    return {t: tuple(parts) for t, parts in required.items()}


def profile_to_csv(profile: Profile) -> str:
    """The profile as CSV text in the clean layout (``# type:`` comment, one row per part)."""
    used = [k for k in OPTION_HEADERS if any(k in row.options for row in profile.parts)]
    offsets = any("offset" in row.options for row in profile.parts)
    buffer = io.StringIO()
    if profile.type:
        buffer.write(f"# type: {profile.type}\n")
    if profile.description:
        buffer.write(f"# description: {' '.join(profile.description.split())}\n")
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["Part Name", "HeadBone", "TailBone", *(OPTION_HEADERS[k] for k in used),
                     *(OFFSET_HEADERS if offsets else ())])
    for row in profile.parts:
        values = ["" if row.options.get(k) is None else str(row.options[k]) for k in used]
        if offsets:
            values += [str(v) for v in row.options.get("offset", ("", "", ""))]
        writer.writerow([row.name, row.head, row.tail, *values])
    return buffer.getvalue()
