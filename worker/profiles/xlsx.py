"""Bone profiles as Excel workbooks, for planners (the seed tool's ``boneExporter.xlsm`` layout).

A workbook made by :func:`write_template` (``capfit profiles template``) has three sheets:

- **Editor**: the profile rows, ``Part Name | HeadBone | TailBone`` with the seed's
  ``Type: | <type>`` cells in the header row (columns E/F), option columns after them
  (``RadiusScale``, ``Membership``, ``Joint``, ... -- any column of the CSV format). The bone
  columns carry a drop-down list validation of the rig's bone names.
- **Bones**: the rig's joint names (the drop-down source), their parent and how many vertices
  each one deforms (0 for IK / control / end bones).
- **Profile**: the required parts of every character type (the seed's "Profile" sheet, same
  layout as ``types.csv``).

:func:`read_xlsx_profile` reads the Editor sheet (or the first sheet) into a
:class:`~worker.profiles.model.Profile` through the CSV parser, so the two formats have one set
of rules; its problems point at cells (``Editor!B7``).
:func:`worker.profiles.csv_io.profile_to_csv` writes any profile as CSV
(``capfit profiles export``). openpyxl does the file format; the functions that need it import
it, since only planners' workbooks do and it takes about 0.3 s to import.
"""

from __future__ import annotations

import csv
import datetime
import io
import re
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from worker.core.fitting import rig_influences
from worker.core.rig import Rig
from worker.issues import CapfitError, Issue, issue
from worker.profiles.csv_io import OPTION_HEADERS, normalize_header, parse_profile
from worker.profiles.model import PartRow, Profile

__all__ = ["BONES_SHEET", "EDITOR_SHEET", "TEMPLATE_ROWS", "TYPES_SHEET", "read_xlsx_profile",
           "write_template"]

EDITOR_SHEET = "Editor"
BONES_SHEET = "Bones"
TYPES_SHEET = "Profile"
TEMPLATE_ROWS = 200
"""Rows of the Editor sheet that carry the bone drop-downs."""

_LINE = re.compile(r"^line (\d+)$")


def _column_letter(index: int) -> str:
    from openpyxl.utils import get_column_letter  # heavy: only for workbooks

    return str(get_column_letter(index + 1))


def _cell_text(value: Any, sheet: str, row: int, col: int, path: str) -> str:
    """A cell as profile text; cells that cannot be a name or number are PROFILE_SYNTAX."""
    if value is None:
        return ""
    if isinstance(value, bool):
        raise CapfitError("PROFILE_SYNTAX", f"{sheet}!{_column_letter(col)}{row}", path,
                          detail=f"a TRUE/FALSE cell ({value}) where a name or number belongs")
    if isinstance(value, int | float):
        return repr(value) if isinstance(value, float) and not value.is_integer() else (
            str(int(value)) if isinstance(value, float) else str(value))
    if isinstance(value, datetime.date | datetime.time | datetime.timedelta):
        raise CapfitError("PROFILE_SYNTAX", f"{sheet}!{_column_letter(col)}{row}", path,
                          detail=f"a date/time cell ({value}) where a name or number belongs")
    text = str(value)
    if text.startswith("#") and text.endswith(("!", "?", "/0", "A")):  # #REF! #NAME? #N/A
        raise CapfitError("PROFILE_SYNTAX", f"{sheet}!{_column_letter(col)}{row}", path,
                          detail=f"an Excel error value {text}")
    return text.replace("\r", " ").replace("\n", " ")


def read_xlsx_profile(path: str | Path, types: Mapping[str, tuple[str, ...]]) -> Profile:
    """Read a profile workbook (see the module docstring).

    Parameters
    ----------
    path : str or Path
    types : mapping
        Character type -> required parts, as for :func:`~worker.profiles.csv_io.parse_profile`.

    Raises
    ------
    CapfitError
        ``PROFILE_SYNTAX`` for a file that is not a readable .xlsx, or a cell that cannot be
        read (pointer ``Sheet!B7``); row problems are in ``Profile.issues`` with the same kind
        of pointer.
    """
    from openpyxl import load_workbook  # heavy: only for workbooks

    path = Path(path)
    try:
        book = load_workbook(path, read_only=True, data_only=True)
    except Exception as err:  # noqa: BLE001 - openpyxl raises many types on a corrupt workbook
        raise CapfitError("PROFILE_SYNTAX", "", str(path),
                          detail=f"not a readable .xlsx workbook ({type(err).__name__}: {err})"
                          ) from None
    try:
        sheet = book[EDITOR_SHEET] if EDITOR_SHEET in book.sheetnames else book.worksheets[0]
        name = sheet.title
        rows: list[list[str]] = []
        for r, values in enumerate(sheet.iter_rows(values_only=True), start=1):
            rows.append([_cell_text(v, name, r, c, str(path)) for c, v in enumerate(values)])
    finally:
        book.close()
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    for row in rows:
        # "#" starts a comment line in CSV profiles; in a sheet it is just text.
        writer.writerow([f" {c}" if i == 0 and c.startswith("#") else c for i, c in enumerate(row)])
    try:
        profile = parse_profile(buffer.getvalue(), path.stem, str(path), types=types)
    except CapfitError as err:
        raise CapfitError(err.issue.code, _cell_pointer(err.issue, name, rows), str(path),
                          **err.issue.args) from None
    return _point_at_cells(profile, name, rows)


def _header(rows: list[list[str]]) -> tuple[int, dict[str, int]]:
    for r, row in enumerate(rows):
        if any(row):
            return r + 1, {normalize_header(h): i for i, h in reversed(list(enumerate(row))) if h}
    return 1, {}


def _cell_pointer(item: Issue, sheet: str, rows: list[list[str]]) -> str:
    """``Editor!B7`` for an issue at ``line 7``: the column named by its detail, else A."""
    m = _LINE.match(item.pointer)
    if not m:
        return item.pointer
    line = int(m.group(1))
    _, columns = _header(rows)
    detail = str(item.args.get("detail", ""))
    col = 0
    candidates = {normalize_header(v): k for k, v in OPTION_HEADERS.items()}
    lowered = detail.lower()
    row = rows[line - 1] if 0 < line <= len(rows) else []

    def empty(key: str, default: int) -> bool:
        i = columns.get(key, default)
        return i >= len(row) or not row[i]

    if "needs both" in lowered:  # point at the empty bone cell
        col = columns.get("headbone", 1) if empty("headbone", 1) else columns.get("tailbone", 2)
    elif "headbone" in lowered.replace(" ", ""):
        col = columns.get("headbone", 1)
    elif "tailbone" in lowered.replace(" ", ""):
        col = columns.get("tailbone", 2)
    else:
        field = detail.split(":", 1)[0].split(".", 1)[0].strip()
        for header, spec_field in candidates.items():
            if spec_field == field and header in columns:
                col = columns[header]
                break
        else:
            if field == "offset":
                col = columns.get("offsetx", 0)
    return f"{sheet}!{_column_letter(col)}{line}"


def _point_at_cells(profile: Profile, sheet: str, rows: list[list[str]]) -> Profile:
    issues = tuple(
        issue(i.code, _cell_pointer(i, sheet, rows), i.file, **i.args)
        if i.code == "PROFILE_SYNTAX" or _LINE.match(i.pointer) else i for i in profile.issues)
    return replace(profile, issues=issues)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def write_template(path: str | Path, rig: Rig, character_type: str,
                   types: dict[str, tuple[str, ...]], prefill: Sequence[PartRow] = ()) -> Path:
    """Write a profile workbook for ``rig`` and ``character_type`` (see the module docstring).

    ``prefill`` rows (a matching shipped profile's, bones renamed to the rig's joints) come
    first; every required part of the type they do not name gets a row with empty bones.
    """
    # heavy: only for workbooks
    from openpyxl import Workbook
    from openpyxl.styles import Font, PatternFill
    from openpyxl.worksheet.datavalidation import DataValidation

    path = Path(path)
    book = Workbook()
    editor = book.active
    editor.title = EDITOR_SHEET
    bold = Font(bold=True)
    editor.append(["Part Name", "HeadBone", "TailBone", None, "Type:", character_type])
    for cell in editor[1]:
        cell.font = bold
    rows = list(prefill)
    named = {r.name for r in rows}
    rows += [PartRow(part, "", "") for part in types.get(character_type, ()) if part not in named]
    required = set(types.get(character_type, ()))
    mark = PatternFill("solid", fgColor="FFF2CC")
    for row in rows:
        editor.append([row.name, row.head or None, row.tail or None])
        if row.name in required:
            editor.cell(editor.max_row, 1).fill = mark
    editor.column_dimensions["A"].width = 22
    editor.column_dimensions["B"].width = 30
    editor.column_dimensions["C"].width = 30
    editor.freeze_panes = "A2"

    bones = book.create_sheet(BONES_SHEET)
    bones.append(["Bone", "Parent", "Deformed vertices"])
    for cell in bones[1]:
        cell.font = bold
    skeleton = rig.skeleton
    _, idx, wts = rig_influences(rig)
    live = wts > 0
    counts = np.bincount(idx[live].astype(np.int64), minlength=skeleton.joint_count)
    deformed = np.zeros(skeleton.joint_count, dtype=np.int64)
    for j in range(skeleton.joint_count):  # vertices with any weight on the joint
        deformed[j] = int(np.count_nonzero(((idx == j) & live).any(axis=1))) if counts[j] else 0
    for j, name in enumerate(skeleton.names):
        parent = int(skeleton.parents[j])
        bones.append([name, skeleton.names[parent] if parent >= 0 else None, int(deformed[j])])
    bones.column_dimensions["A"].width = 30
    bones.column_dimensions["B"].width = 30
    last = skeleton.joint_count + 1
    validation = DataValidation(type="list", formula1=f"={BONES_SHEET}!$A$2:$A${last}",
                                allow_blank=True, showErrorMessage=True,
                                errorTitle="Unknown bone",
                                error="Pick a bone of the rig (sheet Bones); a profile may also "
                                      "list alternatives as A|B, type them in after a warning.")
    validation.errorStyle = "warning"  # "A|B" alternatives are legal: warn, do not forbid
    editor.add_data_validation(validation)
    validation.add(f"B2:C{max(TEMPLATE_ROWS, len(rows) + 1)}")

    sheet = book.create_sheet(TYPES_SHEET)
    names = list(types)
    sheet.append(names)
    for cell in sheet[1]:
        cell.font = bold
    depth = max((len(v) for v in types.values()), default=0)
    for i in range(depth):
        sheet.append([types[t][i] if i < len(types[t]) else None for t in names])
    path.parent.mkdir(parents=True, exist_ok=True)
    book.save(path)
    return path
