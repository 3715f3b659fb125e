"""``/v1/issues``: the issue-code catalogue, the ``type`` every problem document links to."""

from __future__ import annotations

from fastapi import APIRouter

from worker.api.problems import PROBLEM_RESPONSES, catalogue_entry
from worker.issues import CATALOGUE, CapfitError

router = APIRouter()


@router.get("/v1/issues", summary="The issue-code catalogue")
def list_issues() -> list[dict[str, str]]:
    return [e for code in CATALOGUE if (e := catalogue_entry(code)) is not None]


@router.get("/v1/issues/{code}", responses=PROBLEM_RESPONSES, summary="One issue code")
def get_issue(code: str) -> dict[str, str]:
    entry = catalogue_entry(code)
    if entry is None:
        raise CapfitError("JOB_NOT_FOUND", code, id=code)
    return entry
