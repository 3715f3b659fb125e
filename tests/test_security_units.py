"""Issue 12, items 3 and 4 without services: forward-compatible record reads, task-message
validation, and output confinement at the point of writing."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from worker.config import load_settings
from worker.contracts.issue import IssueModel
from worker.contracts.jobs import JobRequest, JobState, JobStatus, now_iso, read_status
from worker.contracts.overrides import Overrides
from worker.issues import CapfitError
from worker.jobs.intake import inside_output
from worker.jobs.records import save_record
from worker.jobs.runner import MalformedMessage, parse_message
from worker.jobs.submit import new_job_id


def _status(**extra: Any) -> JobStatus:
    return JobStatus(id=new_job_id(), state=JobState.QUEUED, asset="hero",
                     key="ab" * 32, input="/assets/hero.usda", input_sha256="0" * 64,
                     request=JobRequest(input="/assets/hero.usda",
                                        overrides=Overrides(schema_version=1)),
                     created_at=now_iso(), updated_at=now_iso(), **extra)


def test_records_from_a_newer_version_are_read_without_their_unknown_fields() -> None:
    status = _status(issues=[IssueModel(code="IMPORT_NOTE", severity="info",
                                             message="m", pointer="", file="")])
    doc = status.model_dump(mode="json")
    doc["new_top_level"] = {"x": 1}
    doc["request"]["new_request_field"] = True
    doc["request"]["overrides"]["new_override_key"] = 2  # inside a union member
    doc["request"]["options"]["new_option"] = "fast"
    doc["issues"][0]["new_issue_field"] = 3  # inside a list item
    with pytest.raises(ValidationError):
        JobStatus.model_validate(doc)  # the strict model refuses it ...
    for form in (doc, json.dumps(doc), json.dumps(doc).encode()):
        assert read_status(form) == status  # ... the reader keeps what it knows
    wrong = {**doc, "attempts": "many"}
    with pytest.raises(ValidationError):  # anything else still does not validate
        read_status(wrong)


@pytest.mark.parametrize("args,kwargs,reason", [
    ((), {}, "expected (job_id, job)"),
    ((1, 2, 3), {}, "expected (job_id, job)"),
    (("x",), {"job": {}, "extra": 1}, "keyword(s) extra"),
    (("../x", {}), {}, "not a job id"),
    (("abc", []), {}, "not an object"),
    (("abc", {"id": "abc"}), {}, "does not validate"),
])
def test_malformed_task_arguments_are_refused_with_a_reason(
        args: tuple[Any, ...], kwargs: dict[str, Any], reason: str) -> None:
    with pytest.raises(MalformedMessage, match=reason.replace("(", r"\(").replace(")", r"\)")):
        parse_message(args, kwargs)


def test_a_message_must_carry_its_own_record() -> None:
    status = _status()
    doc = status.model_dump(mode="json")
    assert parse_message((status.id, doc), {}) == (status.id, status)
    assert parse_message((), {"job_id": status.id, "job": doc})[1] == status
    with pytest.raises(MalformedMessage, match="differs"):
        parse_message((new_job_id(), doc), {})
    for field, value in (("asset", "../../outside/pwned"), ("asset", "a/b"), ("key", "../" * 8),
                         ("id", "../x")):
        with pytest.raises(MalformedMessage, match=field):
            parse_message((status.id, {**doc, field: value}), {})


def test_output_paths_are_checked_where_they_are_written(tmp_path: Path) -> None:
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "linked").symlink_to(elsewhere, target_is_directory=True)
    settings = load_settings({"CAPFIT_OUTPUT_ROOT": str(out)})
    assert inside_output(out / "hero" / "k", settings) == out / "hero" / "k"
    for path in (out / "linked" / "k", out / ".." / "x", out):
        with pytest.raises(CapfitError) as err:
            inside_output(path, settings)
        assert err.value.code == "JOB_PATH_OUTSIDE_ROOTS"
    # A record built past the model (model_construct skips validation) is still not written.
    status = _status().model_copy(update={"asset": "../escaped"})
    with pytest.raises(CapfitError):
        save_record(status, settings)
    assert not (tmp_path / "escaped").exists()
