"""The one generator of ``schemas/``: JSON Schema files of every versioned payload, and
``ISSUES.md`` from the issue catalogue.

``capfit schemas`` writes them; ``capfit schemas --check`` (and ``tests/test_schemas.py``)
fails when the committed files differ from what the code generates. The overrides schema is
produced by :func:`worker.contracts.overrides.schema_text` (absorbed here, not duplicated).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from worker.contracts.jobs import JobList, JobRequest, JobStatus, Problem
from worker.contracts.report import FitReport
from worker.issues import CATALOGUE
from worker.resources import schema_dir

SCHEMA_DIR = schema_dir()
DIALECT = "https://json-schema.org/draft/2020-12/schema"
ISSUES_FILE = "ISSUES.md"


def _models() -> dict[str, type[BaseModel]]:
    return {
        "fit_report.schema.json": FitReport,
        "job_request.schema.json": JobRequest,
        "job_status.schema.json": JobStatus,
        "job_list.schema.json": JobList,
        "problem.schema.json": Problem,
    }


def model_schema(model: type[BaseModel], file_name: str) -> dict[str, Any]:
    """The JSON Schema document of ``model`` as written to ``schemas/<file_name>``: pydantic's
    schema headed by the draft 2020-12 dialect and ``$id`` set to the file name."""
    return {"$schema": DIALECT, "$id": file_name, **model.model_json_schema()}


def _json_text(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"


def issues_markdown() -> str:
    """``schemas/ISSUES.md``: every issue code with its severity and message template."""
    families = {
        "IMPORT": "Reading the input file",
        "SKIN": "Skin and skeleton data",
        "PROFILE": "Bone profiles",
        "OVERRIDE": "Per-asset overrides",
        "FIT": "Capsule fitting",
        "USD": "Writing and validating the stage",
        "CLIP": "The default clip",
        "JOB": "Queue, jobs and the check-in API",
        "QA": "Fit-quality checks",
    }
    groups: dict[str, list[str]] = {}
    for code in CATALOGUE:
        groups.setdefault(code.split("_", 1)[0], []).append(code)
    lines = [
        "# capfit issue codes",
        "",
        "<!-- Generated from worker/issues.py by `capfit schemas`; do not edit by hand. -->",
        "",
        "Every problem capfit reports carries one of these codes. Codes are stable; scripts may",
        "match on them. `error` fails the job (or the part), `warning` and `info` are reported.",
        "Message templates are filled from the issue's arguments (`{name}`).",
        "",
        f"{len(CATALOGUE)} codes.",
    ]
    for family, codes in groups.items():
        lines += ["", f"## {family}_: {families.get(family, family)}", "",
                  "| Code | Severity | Message |", "|---|---|---|"]
        for code in codes:
            kind = CATALOGUE[code]
            template = kind.template.replace("|", "\\|")
            lines.append(f"| `{code}` | {kind.severity.value} | {template} |")
    return "\n".join(lines) + "\n"


def render_all() -> dict[str, str]:
    """File name -> exact text of every generated file in ``schemas/``."""
    # The overrides models are built lazily everywhere else (a fit without an overrides file
    # never needs them): only this export and the overrides loader import them.
    from worker.contracts.overrides import schema_text as overrides_schema_text

    files = {name: _json_text(model_schema(model, name)) for name, model in _models().items()}
    files["overrides.schema.json"] = overrides_schema_text()
    files[ISSUES_FILE] = issues_markdown()
    return dict(sorted(files.items()))


def stale_files(folder: Path = SCHEMA_DIR) -> list[str]:
    """Generated files that are missing or differ, plus ``*.schema.json`` files nobody generates."""
    expected = render_all()
    stale = []
    for name, text in expected.items():
        path = folder / name
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            stale.append(name)
    for path in sorted(folder.glob("*.schema.json")):
        if path.name not in expected:
            stale.append(path.name)
    return stale


def write_all(folder: Path = SCHEMA_DIR) -> list[str]:
    """Write every generated file whose content changed; returns their names."""
    folder.mkdir(parents=True, exist_ok=True)
    changed = []
    for name, text in render_all().items():
        path = folder / name
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
            changed.append(name)
    return changed
