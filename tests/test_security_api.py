"""Issue 12, item 2 (the ``profile`` field) and the read token of item 1 (``/qa/files``),
through the real FastAPI app on a real Redis (no worker on the queue: accepted jobs stay
queued).

A profile given to the API is ``auto``, ``auto-bones``, a profile folder's profile by name, or
a ``.csv``/``.xlsx`` path inside the asset or profile roots; nothing else is opened, and no
error quotes a file's content. The fitted asset's files need the token unless
``CAPFIT_READ_TOKEN_REQUIRED=0`` (``--insecure-dev``: off).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from tests.queue_support import flush_db, synthetic
from worker.api import create_app
from worker.config import Settings, load_settings
from worker.contracts.jobs import JobStatus
from worker.issues import CapfitError
from worker.profiles.library import SHIPPED_PROFILE_DIR, load_profile

pytestmark = pytest.mark.slow

DB = 12
TOKEN = "sec-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SECRET = "hunter2-do-not-show"


@pytest.fixture(scope="module")
def area(tmp_path_factory: pytest.TempPathFactory, redis_base_url: str) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("secapi")
    assets, out, prof, cwd = root / "assets", root / "out", root / "profiles", root / "cwd"
    for folder in (assets, out, prof, cwd):
        folder.mkdir()
    # What the server's working folder holds: secrets, and a file that parses as a profile.
    (cwd / ".env").write_text(f"DATABASE_PASSWORD={SECRET}\n")
    (cwd / "leaky").write_text(f"Part Name,HeadBone,TailBone\n{SECRET},Hips,Spine\n")
    (cwd / "mixamo").write_text(f"{SECRET}\n")  # shadows a shipped profile's name
    (assets / "notes.csv").write_text(f"password,{SECRET}\n")
    (assets / "notes.txt").write_text(f"Part Name,HeadBone,TailBone\n{SECRET},Hips,Spine\n")
    (prof / "custom.csv").write_text((SHIPPED_PROFILE_DIR / "mixamo.csv").read_text())
    with pytest.MonkeyPatch.context() as mp:
        url = f"{redis_base_url}/{DB}"
        flush_db(url)
        mp.chdir(cwd)
        mp.setenv("CAPFIT_PROFILE_DIRS", str(prof))
        env = {"CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
               "CAPFIT_ASSET_ROOTS": str(assets), "CAPFIT_API_TOKEN": TOKEN,
               "CAPFIT_QUEUE": "q-sec-api"}
        yield {"root": root, "assets": assets, "out": out, "profiles": prof, "cwd": cwd,
               "env": env, "rig": synthetic(assets, "sec_rig", frames=3, sides=6)}


def _post(client: TestClient, area: dict[str, Any], profile: str) -> httpx.Response:
    # A distinct asset per call: an identical earlier check-in would answer instead.
    asset = "p_" + "".join(c if c.isalnum() else "_" for c in profile)[-60:]
    return client.post("/v1/jobs", headers=AUTH,
                       json={"input": str(area["rig"]), "profile": profile, "asset": asset})


@pytest.mark.parametrize("profile", [".env", "leaky", ".no-such-file"])
def test_a_profile_name_never_opens_a_file_of_the_working_folder(
        client: TestClient, area: dict[str, Any], profile: str) -> None:
    assert (Path.cwd() / ".env").is_file()  # the server's working folder holds it
    r = _post(client, area, profile)
    assert r.status_code == 422, r.text
    assert r.json()["code"] == "PROFILE_NOT_FOUND"  # the same whether the file exists
    assert SECRET not in r.text


@pytest.mark.parametrize("profile,code", [
    ("notes.csv", "PROFILE_SYNTAX"),  # in the roots, not a profile: refused, content unquoted
    ("notes.txt", "PROFILE_NOT_FOUND"),  # not a profile suffix: not opened
    ("/etc/passwd", "JOB_PATH_OUTSIDE_ROOTS"),
    ("/etc/no-such-file.csv", "JOB_PATH_OUTSIDE_ROOTS"),
    ("../cwd/.env", "JOB_PATH_OUTSIDE_ROOTS"),
    # Longer than a file name may be: coded like every path field (issue 12, item 8), from the
    # text alone, so it tells nothing about which files exist.
    ("a" * 300 + ".csv", "JOB_PATH_INVALID"),
])
def test_a_profile_path_is_confined_and_quoted_from_nothing(
        client: TestClient, area: dict[str, Any], profile: str, code: str) -> None:
    target = str(area["assets"] / profile) if profile.startswith("notes") else profile
    r = _post(client, area, target)
    assert r.status_code in (403, 422), r.text
    assert r.json()["code"] == code, r.text
    assert SECRET not in r.text


@pytest.mark.parametrize("profile", ["auto", "auto-bones", "mixamo", "custom"])
def test_documented_profiles_are_accepted(client: TestClient, area: dict[str, Any],
                                          profile: str) -> None:
    r = _post(client, area, profile)
    assert r.status_code == 202, r.text
    assert SECRET not in r.text


def test_a_profile_file_in_the_profile_roots_is_accepted_by_path(
        client: TestClient, area: dict[str, Any]) -> None:
    r = _post(client, area, str(area["profiles"] / "custom.csv"))
    assert r.status_code == 202, r.text


def test_the_worker_reads_a_named_profile_from_the_profile_folders_not_the_working_folder(
        area: dict[str, Any]) -> None:
    assert (Path.cwd() / "mixamo").is_file()
    profile = load_profile("mixamo")
    assert Path(profile.path).parent == SHIPPED_PROFILE_DIR


# --------------------------------------------------------------------------------------------
# The fitted asset's files need the token (CAPFIT_READ_TOKEN_REQUIRED)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fitted(client: TestClient, area: dict[str, Any], settings: Settings) -> str:
    """A job whose output folder holds a report (what /qa/files serves from)."""
    r = client.post("/v1/jobs", headers=AUTH, json={"input": str(area["rig"]),
                                                      "asset": "read_gate"})
    assert r.status_code == 202, r.text
    status = JobStatus.model_validate(r.json())
    folder = status.output_dir(settings.output_root)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "report.json").write_text(json.dumps({"secret": SECRET}))
    return status.id


def test_asset_files_need_the_token_by_default(client: TestClient, fitted: str) -> None:
    url = f"/qa/files/{fitted}/report.json"
    refused = client.get(url)
    assert refused.status_code == 401 and refused.json()["code"] == "JOB_UNAUTHORIZED"
    assert SECRET not in refused.text
    assert client.get(url, headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.get(url, headers={"Cookie": "capfit_token=wrong"}).status_code == 401
    assert SECRET in client.get(url, headers=AUTH).text
    # The dashboard's cookie (what <img> and download links carry).
    assert SECRET in client.get(url, headers={"Cookie": f"capfit_token={TOKEN}"}).text
    # The job records stay readable without it; a cookie is never a write credential.
    assert client.get(f"/v1/jobs/{fitted}").status_code == 200
    r = client.delete(f"/v1/jobs/{fitted}", headers={"Cookie": f"capfit_token={TOKEN}"})
    assert r.status_code == 401


def test_the_read_token_can_be_turned_off_and_is_off_for_insecure_dev(
        settings: Settings, fitted: str) -> None:
    url = f"/qa/files/{fitted}/report.json"
    with TestClient(create_app(replace(settings, read_token_required=False))) as open_reads:
        assert SECRET in open_reads.get(url).text
    with TestClient(create_app(replace(settings, api_token=None), insecure=True)) as dev:
        assert SECRET in dev.get(url).text
    with pytest.raises(CapfitError) as err:
        create_app(replace(settings, api_token=None, read_token_required=True), insecure=True)
    assert err.value.code == "JOB_CONFIG"
    for raw, expected in (("1", True), ("off", False), ("", None)):
        assert load_settings({"CAPFIT_READ_TOKEN_REQUIRED": raw}).read_token_required is expected
    with pytest.raises(CapfitError):
        load_settings({"CAPFIT_READ_TOKEN_REQUIRED": "maybe"})
