"""Issue 12, items 6 and 7, through the real FastAPI app on a real Redis with real files (no
worker on the queue: jobs are run in this process with :func:`worker.jobs.runner.run_job`, the
function the Celery task calls).

6. The overrides file found next to the input (``hero.capfit.yaml``, ``hero.usda.capfit.yaml``)
   is confined like an explicit overrides path: a symlink out of the roots is refused with
   ``JOB_PATH_OUTSIDE_ROOTS`` before anything of it is read, so no key name leaks.
7. One durable record per job (``<asset>/<key16>.<job id>.job.json``), not per content key: a
   re-check-in of the same content that makes a new job keeps the earlier job's record and
   its review; the job record is the one source of truth for a review (``/v1/jobs``, the QA
   JSON and so the dashboard read it); ``capfit reindex`` restores every job, also from
   records in the old per-key layout; a re-check-in of content an earlier job already
   fitted makes that job the asset's latest again.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.queue_support import CAPFIT, flush_db, synthetic
from worker.config import Settings
from worker.contracts.jobs import (
    KEY_DIGITS,
    TERMINAL_STATES,
    JobOutput,
    JobRequest,
    JobState,
    JobStatus,
    now_iso,
)
from worker.jobs.records import save_record
from worker.jobs.runner import RunContext, run_job
from worker.jobs.store import store_for
from worker.jobs.submit import new_job_id

pytestmark = pytest.mark.slow

DB = 14
TOKEN = "rec-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
KEY_NAMES = ("AWS_SECRET_ACCESS_KEY", "db_password")
# Parts a synthetic humanoid has, changed so much that QA fails the fit: a failed job with
# an output, which can be reviewed, and whose identical re-check-in makes a new job.
BAD_OVERRIDES = {"schema_version": 1, "parts": {"Spine": {"radius_scale": 3.0},
                                                "LeftArm": {"offset": [0, 0.25, 0]},
                                                "Head": {"fixed_radius": 0.02}}}


@pytest.fixture(scope="module")
def area(tmp_path_factory: pytest.TempPathFactory, redis_base_url: str) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("secrec")
    assets, out, outside = root / "assets", root / "out", root / "outside"
    for folder in (assets, out, outside):
        folder.mkdir()
    secret = outside / "secrets.yaml"
    secret.write_text("".join(f"{k}: hunter2\n" for k in KEY_NAMES))
    url = f"{redis_base_url}/{DB}"
    flush_db(url)
    env = {"CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
           "CAPFIT_ASSET_ROOTS": str(assets), "CAPFIT_API_TOKEN": TOKEN,
           "CAPFIT_QUEUE": "q-sec-records", "CAPFIT_READ_TOKEN_REQUIRED": "0"}
    yield {"root": root, "assets": assets, "out": out, "outside": outside,
           "secret": secret, "env": env, "url": url}
    flush_db(url)


def _rig(folder: Path, name: str, frames: int = 3) -> Path:
    return synthetic(folder, name, frames=frames, sides=6)


def _submit(client: TestClient, body: dict[str, Any]) -> tuple[int, dict[str, Any]]:
    r = client.post("/v1/jobs", json=body, headers=AUTH)
    assert r.status_code in (200, 202), r.text
    doc: dict[str, Any] = r.json()
    return r.status_code, doc


def _run(settings: Settings, client: TestClient, job_id: str) -> dict[str, Any]:
    """Run the job here, as the Celery task would, and return its record from the API."""
    store = store_for(settings)
    message = store.get(job_id)
    assert message is not None
    final = run_job(job_id, message, RunContext(settings, store))
    assert final.state in TERMINAL_STATES, final
    doc: dict[str, Any] = client.get(f"/v1/jobs/{job_id}").json()
    return doc


def _approve(client: TestClient, job_id: str) -> None:
    r = client.post(f"/qa/api/jobs/{job_id}/review", headers=AUTH,
                    json={"status": "approved", "reviewer": "Ann QA", "comment": "fine"})
    assert r.status_code == 200, r.text


def _reindex(area: dict[str, Any]) -> str:
    """Wipe Redis, then ``capfit reindex`` (no requeue: nothing consumes this queue)."""
    flush_db(area["url"])
    env = {**os.environ, **area["env"]}
    run = subprocess.run([CAPFIT, "reindex", "--no-requeue"], env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    return run.stdout


# --------------------------------------------------------------------------------------------
# Item 6: the overrides file found next to the input
# --------------------------------------------------------------------------------------------


def test_an_overrides_file_next_to_the_input_is_confined_like_an_explicit_one(
        client: TestClient, area: dict[str, Any]) -> None:
    assets, secret = area["assets"], area["secret"]
    rigs = {name: _rig(assets, name) for name in ("ovr", "ovr_full", "ovr_dangling")}
    (assets / "ovr.capfit.yaml").symlink_to(secret)            # <stem>.capfit.yaml
    (assets / "ovr_full.usda.capfit.yml").symlink_to(secret)   # <file name>.capfit.yml
    (assets / "ovr_dangling.capfit.json").symlink_to(area["outside"] / "absent.json")
    for name in rigs:
        r = client.post("/v1/jobs", json={"input": f"{name}.usda"}, headers=AUTH)
        assert r.status_code == 403, r.text
        doc = r.json()
        assert doc["code"] == "JOB_PATH_OUTSIDE_ROOTS", doc
        assert doc["issues"][0]["pointer"] == "overrides"
        for leak in (*KEY_NAMES, "hunter2", str(area["outside"])):
            assert leak not in r.text, f"{name}: the refusal quotes {leak!r}"
    # Exactly the refusal an explicit overrides path to the same file gets.
    explicit = client.post("/v1/jobs", json={"input": "ovr.usda", "overrides": str(secret)},
                           headers=AUTH).json()
    assert (explicit["code"], explicit["issues"][0]["pointer"]) == (
        "JOB_PATH_OUTSIDE_ROOTS", "overrides")
    # Not looking for one accepts the job; a link that stays inside the roots is read.
    assert client.post("/v1/jobs", json={"input": "ovr.usda", "find_overrides": False},
                       headers=AUTH).status_code == 202
    inside = assets / "shared_overrides.yaml"
    inside.write_text("schema_version: 1\nparts:\n  Head: {radius_scale: 1.1}\n")
    _rig(assets, "ovr_inside")
    (assets / "ovr_inside.capfit.yaml").symlink_to(inside)
    r = client.post("/v1/jobs", json={"input": "ovr_inside.usda"}, headers=AUTH)
    assert r.status_code == 202, r.text


# --------------------------------------------------------------------------------------------
# Item 7: one record per job, one source of truth for a review, reindex, the latest check-in
# --------------------------------------------------------------------------------------------


def test_a_recheckin_that_makes_a_new_job_keeps_the_earlier_record_and_review(
        client: TestClient, settings: Settings, area: dict[str, Any]) -> None:
    _rig(area["assets"], "again")
    body = {"input": "again.usda", "overrides": BAD_OVERRIDES}
    _, first = _submit(client, body)
    first = _run(settings, client, first["id"])
    assert first["state"] == "failed" and first["output"], first["issues"]
    _approve(client, first["id"])

    code, second = _submit(client, body)  # identical; the failed job is not reused
    assert code == 202 and second["id"] != first["id"] and second["key"] == first["key"]
    second = _run(settings, client, second["id"])
    assert second["reused"] and second["state"] == "failed"

    # Both records are on disk, each where its job says; the first keeps its review.
    records = {p.name for p in (area["out"] / "again").glob("*.job.json")}
    assert records == {Path(first["output"]["record"]).name, Path(second["output"]["record"]).name}
    kept = JobStatus.model_validate_json(Path(first["output"]["record"]).read_bytes())
    assert kept.id == first["id"] and kept.review and kept.review.status == "approved"

    # One source of truth: the job API and the dashboard's JSON say the same of each job.
    for job_id, expected in ((first["id"], "approved"), (second["id"], None)):
        api = client.get(f"/v1/jobs/{job_id}").json()["review"]
        qa = client.get("/qa/api/assets/again", params={"job": job_id}).json()
        assert (api or {}).get("status") == expected, job_id
        assert (qa["review"] or {}).get("status") == expected, job_id
        assert qa["row"]["state"] == (expected or "failed")
    listed = client.get("/qa/api/assets").json()["items"]
    (row,) = [r for r in listed if r["asset"] == "again"]
    assert (row["job_id"], row["review"]) == (second["id"], None)

    # After Redis lost everything, reindex brings both jobs back, the first still approved.
    _reindex(area)
    for job_id in (first["id"], second["id"]):
        assert client.get(f"/v1/jobs/{job_id}").status_code == 200, job_id
    assert client.get(f"/v1/jobs/{first['id']}").json()["review"]["status"] == "approved"


def test_reindex_after_wiping_redis_restores_every_job(
        client: TestClient, settings: Settings, area: dict[str, Any]) -> None:
    assets, out = area["assets"], area["out"]
    ids: list[str] = []
    # Cancelled check-ins re-submitted: a new job for the same content each time.
    for name in ("cx_a", "cx_b"):
        _rig(assets, name)
        for _ in range(3):
            _, doc = _submit(client, {"input": f"{name}.usda"})
            ids.append(doc["id"])
            assert client.delete(f"/v1/jobs/{doc['id']}", headers=AUTH).status_code == 200
    _, queued = _submit(client, {"input": "cx_a.usda"})
    ids.append(queued["id"])
    # A record in the old layout (one per content key), from before this version.
    legacy = JobStatus.model_validate({**queued, "id": new_job_id(), "asset": "legacy",
                                       "state": "cancelled", "output": None})
    legacy_path = out / "legacy" / f"{legacy.key[:KEY_DIGITS]}.job.json"
    legacy_path.parent.mkdir()
    legacy_path.write_text(legacy.model_dump_json(indent=2))
    ids.append(legacy.id)
    before = {i: client.get(f"/v1/jobs/{i}").json() for i in ids if i != legacy.id}
    known = {i["id"] for i in client.get("/v1/jobs", params={"limit": 500}).json()["items"]}

    line = _reindex(area)
    assert len(set(ids)) == 8
    restored = {i: client.get(f"/v1/jobs/{i}") for i in ids}
    missing = [i for i, r in restored.items() if r.status_code != 200]
    assert not missing, f"{len(missing)} of {len(ids)} jobs missing after reindex: {line}"
    for job_id, doc in before.items():
        again = restored[job_id].json()
        assert (again["state"], again["key"], again["asset"]) == (
            doc["state"], doc["key"], doc["asset"])
    # Every job the API knew before the wipe is known again, no more and no fewer.
    after = {i["id"] for i in client.get("/v1/jobs", params={"limit": 500}).json()["items"]}
    assert after == known | {legacy.id}
    # The old record was migrated to the per-job layout on the way.
    assert not legacy_path.exists()
    assert JobStatus.model_validate_json(legacy.record_path(out).read_bytes()).id == legacy.id


def test_a_recheckin_of_earlier_content_is_the_assets_latest(
        client: TestClient, settings: Settings, area: dict[str, Any]) -> None:
    assets = area["assets"]
    rig = assets / "vv.usda"
    v1_bytes = _rig(area["root"], "vv_v1").read_bytes()
    v2_bytes = _rig(area["root"], "vv_v2", frames=4).read_bytes()
    assert v1_bytes != v2_bytes

    rig.write_bytes(v1_bytes)
    _, v1 = _submit(client, {"input": "vv.usda"})
    _run(settings, client, v1["id"])
    _approve(client, v1["id"])
    rig.write_bytes(v2_bytes)
    _, v2 = _submit(client, {"input": "vv.usda"})
    _run(settings, client, v2["id"])

    def latest() -> dict[str, Any]:
        (row,) = [r for r in client.get("/qa/api/assets").json()["items"] if r["asset"] == "vv"]
        return row

    assert latest()["job_id"] == v2["id"]
    rig.write_bytes(v1_bytes)
    code, again = _submit(client, {"input": "vv.usda"})
    assert (code, again["id"]) == (200, v1["id"])  # the identical earlier job, not a new one
    row = latest()
    assert (row["job_id"], row["state"]) == (v1["id"], "approved")
    detail = client.get("/qa/api/assets/vv").json()
    assert detail["latest_job_id"] == v1["id"] and detail["is_latest"]
    assert [h["job_id"] for h in detail["history"]] == [v1["id"], v2["id"]]
    # The order is in the records, so it survives the loss of Redis.
    _reindex(area)
    assert latest()["job_id"] == v1["id"]
    record = JobStatus.model_validate(again).record_path(area["out"])
    assert json.loads(record.read_text())["last_checkin_at"]


def test_a_record_of_the_old_layout_moves_when_its_job_is_saved_and_only_its_own(
        settings: Settings, area: dict[str, Any]) -> None:
    out = area["out"]

    def legacy_record(asset: str) -> JobStatus:
        stamp = now_iso()
        job = JobStatus(id=new_job_id(), state=JobState.SUCCEEDED, asset=asset,
                        key="cd" * 32, input="/assets/x.usda", input_sha256="0" * 64,
                        request=JobRequest(input="/assets/x.usda"), created_at=stamp,
                        updated_at=stamp)
        path = job.legacy_record_path(out)
        folder = str(path.with_name(job.key[:KEY_DIGITS]))
        job.output = JobOutput(folder=folder, root_layer="", rig_layer="",
                                    colliders_layer="", report="", record=str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(job.model_dump_json())
        return job

    mine = legacy_record("moved")
    save_record(mine, settings)
    assert not mine.legacy_record_path(out).exists()
    saved = JobStatus.model_validate_json(mine.record_path(out).read_bytes())
    assert saved.output is not None and saved.output.record == str(mine.record_path(out))
    # Another job's record under the same content key is history: it stays.
    other = legacy_record("kept")
    newer = other.model_copy(update={"id": new_job_id()})
    save_record(newer, settings)
    assert other.legacy_record_path(out).exists() and newer.record_path(out).exists()
