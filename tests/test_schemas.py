"""The committed files in schemas/ are exactly what the code generates (run `capfit schemas`)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from pydantic import BaseModel

from tests.queue_support import CAPFIT
from worker.contracts import export
from worker.contracts.jobs import JobList, JobRequest, JobStatus, Problem
from worker.contracts.report import FitReport
from worker.issues import CATALOGUE

FIX = "run `capfit schemas` and commit the result"


@pytest.mark.parametrize("name", sorted(export.render_all()))
def test_committed_schema_file_matches_the_code(name: str) -> None:
    path = export.SCHEMA_DIR / name
    assert path.is_file(), f"schemas/{name} is missing: {FIX}"
    assert path.read_text(encoding="utf-8") == export.render_all()[name], \
        f"schemas/{name} differs from the code: {FIX}"


def test_every_payload_model_is_versioned_and_exported() -> None:
    exported = {name: json.loads(text) for name, text in export.render_all().items()
                if name.endswith(".json")}
    models: list[tuple[type[BaseModel], str, str]] = [
        (FitReport, "fit_report.schema.json", "FitReport.1"),
        (JobRequest, "job_request.schema.json", "JobRequest.1"),
        (JobStatus, "job_status.schema.json", "JobStatus.1"),
        (JobList, "job_list.schema.json", "JobList.1")]
    for model, file_name, version in models:
        doc = exported[file_name]
        assert doc["$schema"].endswith("2020-12/schema") and doc["$id"] == file_name
        assert doc["properties"]["schema_version"]["const"] == version
        assert model.model_fields["schema_version"].default == version
    assert exported["overrides.schema.json"]["properties"]["schema_version"]["const"] == 1
    assert set(Problem.model_json_schema()["required"]) >= {"type", "title", "status", "code"}
    # The job request embeds the overrides format rather than a loose object.
    assert "Overrides" in exported["job_request.schema.json"]["$defs"]


def test_issues_md_lists_every_code() -> None:
    text = export.issues_markdown()
    for code, kind in CATALOGUE.items():
        assert f"| `{code}` | {kind.severity.value} |" in text
    assert f"{len(CATALOGUE)} codes." in text


def test_check_command_detects_drift(tmp_path: Path) -> None:
    folder = tmp_path / "schemas"
    assert export.write_all(folder) == sorted(export.render_all())
    assert export.stale_files(folder) == []
    assert export.write_all(folder) == []  # nothing changed: nothing rewritten
    ok = subprocess.run([CAPFIT, "schemas", "--check", "--out", str(folder)],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr

    (folder / "job_status.schema.json").write_text("{}\n")
    (folder / "ISSUES.md").unlink()
    shutil.copyfile(folder / "problem.schema.json", folder / "orphan.schema.json")
    assert export.stale_files(folder) == ["ISSUES.md", "job_status.schema.json",
                                           "orphan.schema.json"]
    bad = subprocess.run([CAPFIT, "schemas", "--check", "--out", str(folder)],
                         capture_output=True, text=True)
    assert bad.returncode == 1 and "job_status.schema.json" in bad.stderr


def test_importers_report_only_precise_catalogue_codes() -> None:
    """Every code the importers raise or note is in the catalogue, and none is a generic
    free-text one: each condition has its own code (as glTF-Validator's)."""
    import re

    import worker.exchange

    exchange = Path(worker.exchange.__file__).resolve().parent
    named = {m.group(1) for path in exchange.rglob("*.py")
             for m in re.finditer(r'"((?:IMPORT|SKIN|USD)_[A-Z0-9_]+)"', path.read_text())}
    assert named and named <= CATALOGUE.keys(), sorted(named - CATALOGUE.keys())
    assert not {"IMPORT_NOTE", "IMPORT_WARNING", "USD_INPUT_INVALID"} & CATALOGUE.keys()
    for code, kind in CATALOGUE.items():
        if code.startswith(("IMPORT_GLTF_", "IMPORT_FBX_", "IMPORT_USD_")):
            assert kind.template != "{detail}", code
