"""The check-in API: routes through FastAPI's TestClient against a real Redis (no worker on
their queue, so accepted jobs stay queued), then a real ``capfit serve`` + ``capfit worker``."""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from tests.queue_support import (
    CAPFIT,
    ApiServer,
    Worker,
    flush_db,
    free_port,
    stop_all,
    synthetic,
    wait_for,
)
from tests.support import SHARED_RIGS, shared_rig
from worker.api import create_app
from worker.config import Settings
from worker.issues import CapfitError

pytestmark = pytest.mark.slow

DB = 4
TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
UPLOAD_LIMIT = 400_000  # Fox.glb (163 kB) fits, mixamo_ybot.fbx (2.2 MB) does not


@pytest.fixture(scope="module")
def area(tmp_path_factory: pytest.TempPathFactory, redis_base_url: str) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("api")
    assets, out, outside = root / "assets", root / "out", root / "outside"
    for folder in (assets, out, outside):
        folder.mkdir()
    url = f"{redis_base_url}/{DB}"
    flush_db(url)
    env = {**os.environ, "CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
           "CAPFIT_ASSET_ROOTS": f"{assets}:{SHARED_RIGS}", "CAPFIT_API_TOKEN": TOKEN,
           "CAPFIT_MAX_UPLOAD_BYTES": str(UPLOAD_LIMIT), "CAPFIT_QUEUE": "q-api-routes"}
    for key in ("CAPFIT_RESULT_BACKEND", "CAPFIT_API_URL", "CAPFIT_PROFILE_DIRS"):
        env.pop(key, None)
    yield {"root": root, "assets": assets, "out": out, "outside": outside, "env": env,
           "url": url}


def assert_problem(response: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    doc: dict[str, Any] = response.json()
    assert doc["status"] == status and doc["code"] == code, doc
    assert doc["type"] == f"/v1/issues/{code}" and doc["title"] and doc["detail"]
    assert doc["issues"][0]["code"] == code
    return doc


# --------------------------------------------------------------------------------------------
# Routes (TestClient)
# --------------------------------------------------------------------------------------------


def test_every_write_needs_the_bearer_token(client: TestClient, area: dict[str, Any]) -> None:
    fox = synthetic(area["assets"], "auth_rig")
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
        r = client.post("/v1/jobs", json={"input": str(fox)}, headers=headers)
        doc = assert_problem(r, 401, "JOB_UNAUTHORIZED")
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert "token" in doc["detail"]
    with fox.open("rb") as handle:
        assert_problem(client.post("/v1/checkins", files={"file": ("a.usda", handle)}), 401,
                       "JOB_UNAUTHORIZED")
    assert_problem(client.delete("/v1/jobs/whatever"), 401, "JOB_UNAUTHORIZED")
    assert client.get("/v1/jobs").status_code == 200  # reads are open
    assert client.get("/healthz").status_code == 200


def test_the_server_refuses_to_start_without_a_token(settings: Settings, area: dict[str, Any]
                                                     ) -> None:
    from dataclasses import replace

    with pytest.raises(CapfitError) as err:
        create_app(replace(settings, api_token=None))
    assert err.value.code == "JOB_CONFIG"
    env = {k: v for k, v in area["env"].items() if k != "CAPFIT_API_TOKEN"}
    run = subprocess.run([CAPFIT, "serve", "--port", str(free_port())], env=env,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and run.stderr.startswith("JOB_CONFIG:"), run.stderr
    # The explicit development flag serves writes without a token.
    with TestClient(create_app(replace(settings, api_token=None), insecure=True)) as dev:
        r = dev.post("/v1/jobs", json={"input": str(synthetic(area["assets"], "dev_rig"))})
        assert r.status_code == 202, r.text


def test_paths_are_confined_to_the_asset_roots(client: TestClient, area: dict[str, Any]
                                               ) -> None:
    assets, outside = area["assets"], area["outside"]
    secret = synthetic(outside, "secret")
    (assets / "escape").symlink_to(outside)
    (assets / "escape_file.usda").symlink_to(secret)
    inside = synthetic(assets, "inside")
    for raw in ["../outside/secret.usda", str(secret), "escape/secret.usda",
                str(assets / "escape" / "secret.usda"), "escape_file.usda",
                f"{assets}/sub/../../outside/secret.usda", "/etc/passwd"]:
        doc = assert_problem(client.post("/v1/jobs", json={"input": raw}, headers=AUTH), 403,
                             "JOB_PATH_OUTSIDE_ROOTS")
        assert doc["issues"][0]["pointer"] == "input"
    for field, value in (("profile", str(outside / "evil.csv")),
                         ("overrides", str(outside / "evil.capfit.json"))):
        doc = assert_problem(client.post("/v1/jobs", json={"input": str(inside), field: value},
                                         headers=AUTH), 403, "JOB_PATH_OUTSIDE_ROOTS")
        assert doc["issues"][0]["pointer"] == field
    # Overrides name no profile at all (issue 12, item 9): the key is refused, nothing opened.
    inline = {"schema_version": 1, "profile": str(outside / "evil.csv")}
    assert_problem(client.post("/v1/jobs", json={"input": str(inside), "overrides": inline},
                               headers=AUTH), 422, "OVERRIDE_SYNTAX")
    # Relative paths resolve against the roots; the shared rigs are a root too.
    assert client.post("/v1/jobs", json={"input": "inside.usda"}, headers=AUTH
                       ).status_code == 202
    fox = shared_rig("Fox.glb")
    r = client.post("/v1/jobs", json={"input": str(fox)}, headers=AUTH)
    assert r.status_code == 202 and r.json()["input"] == str(fox)


def test_uploads_are_checked_for_size_and_type_before_queueing(client: TestClient,
                                                               settings: Settings) -> None:
    from worker.jobs.store import JobStore

    store = JobStore.from_url(settings.store_url)
    before = store.counts()["queued"]
    big = shared_rig("mixamo_ybot.fbx")
    with big.open("rb") as handle:
        assert_problem(client.post("/v1/checkins", files={"file": (big.name, handle)},
                                   headers=AUTH), 413, "JOB_UPLOAD_TOO_LARGE")

    boundary = "x0x0x0"

    def chunked() -> Iterator[bytes]:  # no Content-Length: cut off while streaming
        yield (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; "
               f"filename=\"huge.glb\"\r\n\r\n").encode()
        for _ in range(20):
            yield b"glTF" + b"\0" * 65532
        yield f"\r\n--{boundary}--\r\n".encode()

    r = client.post("/v1/checkins", content=chunked(), headers={
        **AUTH, "Content-Type": f"multipart/form-data; boundary={boundary}"})
    assert_problem(r, 413, "JOB_UPLOAD_TOO_LARGE")

    assert_problem(client.post("/v1/checkins", files={"file": ("notes.txt", b"hello")},
                               headers=AUTH), 415, "IMPORT_UNSUPPORTED_FORMAT")
    doc = assert_problem(client.post("/v1/checkins", files={"file": ("fake.glb", b"{}" * 50)},
                                     headers=AUTH), 415, "IMPORT_FORMAT_MISMATCH")
    assert "binary glTF" in doc["detail"] and doc["issues"][0]["file"] == "fake.glb"
    assert_problem(client.post("/v1/checkins", files={"file": ("fake.fbx", b"PK\x03\x04zip")},
                               headers=AUTH), 415, "IMPORT_FORMAT_MISMATCH")
    assert_problem(client.post("/v1/checkins", files={"file": ("empty.usda", b"")},
                               headers=AUTH), 422, "IMPORT_EMPTY_FILE")
    assert store.counts()["queued"] == before, "a refused upload was queued"
    assert not list(settings.upload_dir.glob("*/*/fake.glb")), "a refused upload was kept"

    fox = shared_rig("Fox.glb")
    r = client.post("/v1/checkins", files={"file": (fox.name, fox.read_bytes())},
                    data={"profile": "fox", "options": json.dumps({"max_influences": 3})},
                    headers=AUTH)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["state"] == "queued" and job["source"] == "upload" and job["asset"] == "Fox"
    assert Path(job["input"]).read_bytes() == fox.read_bytes()
    assert job["request"]["options"]["max_influences"] == 3


def test_bad_requests_are_coded_problems(client: TestClient, area: dict[str, Any]) -> None:
    rig = synthetic(area["assets"], "bad_requests")
    cases = [
        ({"input": str(rig), "options": {"max_influences": 0}}, 422, "JOB_BAD_REQUEST"),
        ({"input": str(rig), "options": {"physics": "ragdoll-ish"}}, 422, "JOB_BAD_REQUEST"),
        ({"input": str(rig), "surprise": 1}, 422, "JOB_BAD_REQUEST"),
        ({"profile": "auto"}, 422, "JOB_BAD_REQUEST"),
        ({"input": str(rig), "overrides": {"schema_version": 1, "parts": {"X": {"radius_scale":
                                                                               "big"}}}},
         422, "OVERRIDE_SYNTAX"),
        ({"input": str(rig), "profile": "no_such_profile"}, 422, "PROFILE_NOT_FOUND"),
        ({"input": str(area["assets"] / "missing.fbx")}, 404, "IMPORT_FILE_NOT_FOUND"),
        ({"input": str(rig), "asset": "../up"}, 422, "JOB_BAD_REQUEST"),
    ]
    for body, status, code in cases:
        assert_problem(client.post("/v1/jobs", json=body, headers=AUTH), status, code)
    r = client.post("/v1/jobs", content=b"{not json", headers={**AUTH, "Content-Type":
                                                               "application/json"})
    assert_problem(r, 422, "JOB_BAD_REQUEST")
    assert_problem(client.get("/v1/jobs/nope"), 404, "JOB_NOT_FOUND")
    assert "no such endpoint" in assert_problem(client.get("/v1/nowhere"), 404,
                                                "JOB_BAD_REQUEST")["detail"]
    assert_problem(client.put("/v1/jobs", headers=AUTH), 405, "JOB_BAD_REQUEST")
    assert client.get("/v1/issues/JOB_UNAUTHORIZED").json()["severity"] == "error"


def test_accept_deduplicate_list_and_cancel(client: TestClient, area: dict[str, Any]) -> None:
    rigs = [synthetic(area["assets"], f"listed_{i}") for i in range(3)]
    ids = []
    for rig in rigs:
        r = client.post("/v1/jobs", json={"input": str(rig), "profile": "auto"}, headers=AUTH)
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["state"] == "queued" and r.headers["location"] == f"/v1/jobs/{job['id']}"
        assert job["schema_version"] == "JobStatus.1" and len(job["key"]) == 64
        ids.append(job["id"])
    again = client.post("/v1/jobs", json={"input": str(rigs[0])}, headers=AUTH)
    assert again.status_code == 202 and again.json()["id"] == ids[0]  # same check-in, same job
    other = client.post("/v1/jobs", json={"input": str(rigs[0]), "options": {"bake": True}},
                        headers=AUTH)
    assert other.json()["id"] != ids[0]  # different options, different job

    got = client.get(f"/v1/jobs/{ids[1]}").json()
    assert got["id"] == ids[1] and got["state"] == "queued" and got["output"] is None
    page = client.get("/v1/jobs", params={"status": "queued", "limit": 2}).json()
    assert page["schema_version"] == "JobList.1" and len(page["items"]) == 2
    assert page["next_offset"] == 2 and page["total"] >= 4
    rest = client.get("/v1/jobs", params={"status": "queued", "limit": 2, "offset": 2}).json()
    assert not {i["id"] for i in rest["items"]} & {i["id"] for i in page["items"]}
    mine = client.get("/v1/jobs", params={"asset": "listed_0"}).json()
    assert mine["total"] == 2 and {i["asset"] for i in mine["items"]} == {"listed_0"}
    assert_problem(client.get("/v1/jobs", params={"status": "bogus"}), 422, "JOB_BAD_REQUEST")

    cancelled = client.delete(f"/v1/jobs/{ids[2]}", headers=AUTH)
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    assert_problem(client.delete(f"/v1/jobs/{ids[2]}", headers=AUTH), 409,
                   "JOB_NOT_CANCELLABLE")
    assert_problem(client.delete("/v1/jobs/nope", headers=AUTH), 404, "JOB_NOT_FOUND")
    listed = client.get("/v1/jobs", params={"status": "cancelled", "asset": "listed_2"}).json()
    assert [i["id"] for i in listed["items"]] == [ids[2]]
    renewed = client.post("/v1/jobs", json={"input": str(rigs[2])}, headers=AUTH).json()
    assert renewed["id"] != ids[2] and renewed["state"] == "queued"


def test_health_metrics_and_openapi(client: TestClient, settings: Settings) -> None:
    health = client.get("/healthz").json()
    assert health["status"] == "ok" and health["checks"] == {"store": "ok", "broker": "ok"}
    assert health["queue_depth"] >= 1
    text = client.get("/metrics").text
    assert 'capfit_jobs{state="queued"}' in text and 'capfit_jobs{state="succeeded"}' in text
    assert 'capfit_queue_depth{queue="q-api-routes"}' in text
    assert 'capfit_fit_duration_seconds_bucket{le="+Inf"}' in text
    spec = client.get("/openapi.json").json()
    assert {"/v1/jobs", "/v1/jobs/{job_id}", "/v1/checkins", "/healthz", "/metrics"} <= set(
        spec["paths"])
    assert spec["paths"]["/v1/jobs"]["post"]["operationId"] == "create_job"
    assert "bearer" in json.dumps(spec["components"]["securitySchemes"]).lower()
    assert client.get("/docs").status_code == 404  # off unless CAPFIT_API_DOCS=1 (issue 12)


def test_healthz_and_writes_report_an_unreachable_redis(settings: Settings,
                                                        area: dict[str, Any]) -> None:
    from dataclasses import replace

    gone = f"redis://127.0.0.1:{free_port()}/0"
    with TestClient(create_app(replace(settings, broker_url=gone, result_backend=gone))) as c:
        doc = assert_problem(c.get("/healthz"), 503, "JOB_UNAVAILABLE")
        assert "store" not in doc.get("checks", {})
        r = c.post("/v1/jobs", json={"input": str(synthetic(area["assets"], "nowhere"))},
                   headers=AUTH)
        assert_problem(r, 503, "JOB_UNAVAILABLE")


# --------------------------------------------------------------------------------------------
# A real server and a real worker
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live(area: dict[str, Any]) -> Iterator[ApiServer]:
    # Its own database and output root: the route tests left identical check-ins queued on a
    # queue nobody serves, and deduplication would (rightly) hand those back.
    url = area["url"].rsplit("/", 1)[0] + f"/{DB + 1}"
    flush_db(url)
    env = {**area["env"], "CAPFIT_QUEUE": "q-api-live", "CAPFIT_BROKER_URL": url,
           "CAPFIT_OUTPUT_ROOT": str(area["root"] / "live-out")}
    server = ApiServer(env, area["root"] / "logs" / "api.log").start()
    worker = Worker(env, "apiw", area["root"] / "logs" / "api-worker.log").start()
    try:
        worker.wait_ready()
        yield server.wait_ready()
    finally:
        stop_all([server, worker])


def test_real_server_status_follows_the_worker(live: ApiServer, area: dict[str, Any]) -> None:
    slow = synthetic(area["assets"], "api_slow", ".usdc", frames=6000, sides=16)
    r = httpx.post(live.url + "/v1/jobs", json={"input": str(slow), "profile": "auto"},
                   headers=AUTH)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    seen: list[tuple[str, str]] = []

    def finished() -> dict[str, Any] | None:
        doc = httpx.get(f"{live.url}/v1/jobs/{job_id}").json()
        if not seen or seen[-1] != (doc["state"], doc["progress"]["stage"]):
            seen.append((doc["state"], doc["progress"]["stage"]))
        return doc if doc["state"] in ("succeeded", "failed", "cancelled") else None

    final = wait_for(finished, 90, interval=0.01, what="the live job")
    assert final["state"] == "succeeded", final["issues"]
    running = [stage for state, stage in seen if state == "running"]
    assert {"import", "write"} & set(running), seen
    assert seen[-1] == ("succeeded", "done")
    order = ["queued", "running", "succeeded"]
    assert [s for s in order if s in {state for state, _ in seen}] == \
        sorted({state for state, _ in seen}, key=order.index)
    out = final["output"]
    assert Path(out["root_layer"]).is_file() and Path(out["report"]).is_file()
    assert final["worker_host"].startswith("apiw@") and final["attempts"] == 1

    # The same check-in: the same job and result, at once (200, nothing refitted).
    mtime = Path(out["report"]).stat().st_mtime_ns
    dup = httpx.post(live.url + "/v1/jobs", json={"input": str(slow)}, headers=AUTH)
    assert dup.status_code == 200 and dup.json()["id"] == job_id
    assert dup.json()["output"] == out
    # An upload, then the same upload again and the same bytes by path: one job, one result.
    small = synthetic(area["assets"], "api_small", ".usdc")
    first = httpx.post(live.url + "/v1/checkins", headers=AUTH,
                       files={"file": (small.name, small.read_bytes())})
    assert first.status_code == 202, first.text
    done = wait_for(lambda: (d := httpx.get(f"{live.url}/v1/jobs/{first.json()['id']}").json())[
        "state"] == "succeeded" and d, 60, what="the uploaded job")
    again = httpx.post(live.url + "/v1/checkins", headers=AUTH,
                       files={"file": (small.name, small.read_bytes())})
    by_path = httpx.post(live.url + "/v1/jobs", json={"input": str(small)}, headers=AUTH)
    for response in (again, by_path):
        assert response.status_code == 200 and response.json()["id"] == done["id"]
        assert response.json()["output"] == done["output"]
    time.sleep(0.3)
    assert Path(out["report"]).stat().st_mtime_ns == mtime
    metrics = httpx.get(live.url + "/metrics").text
    assert 'capfit_jobs{state="succeeded"}' in metrics


def test_capfit_submit_through_the_api(live: ApiServer, area: dict[str, Any]) -> None:
    env = {**live.env, "CAPFIT_API_URL": live.url}
    good = shared_rig("Fox.glb")
    corrupt = area["assets"] / "broken.glb"
    corrupt.write_bytes(good.read_bytes()[:5000])
    run = subprocess.run([CAPFIT, "submit", "--wait", "--timeout", "120", str(good),
                          str(corrupt)], env=env, capture_output=True, text=True, timeout=180)
    assert run.returncode == 1, run.stdout + run.stderr
    lines = [line.split("\t") for line in run.stdout.splitlines()]
    assert [line[1] for line in lines[:2]] == ["queued", "queued"] or lines[0][1] == "succeeded"
    finals = {line[2]: line for line in lines[2:]}
    assert "Fox.glb" in finals and "broken.glb" in finals, run.stdout + run.stderr
    assert finals["Fox.glb"][1] == "succeeded" and finals["Fox.glb"][3].endswith("Fox.usda")
    assert finals["broken.glb"][1] == "failed" and finals["broken.glb"][3] == "IMPORT_TRUNCATED"

    ok = subprocess.run([CAPFIT, "submit", "--wait", "--by-path", str(good)], env=env,
                        capture_output=True, text=True, timeout=180)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert ok.stdout.splitlines()[-1].split("\t")[1] == "succeeded"
    refused = subprocess.run([CAPFIT, "submit", "--by-path", "/etc/hostname"], env=env,
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 1 and "JOB_PATH_OUTSIDE_ROOTS" in refused.stderr
