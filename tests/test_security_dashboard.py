"""Issue 12, item 1 (read token): with ``CAPFIT_READ_TOKEN_REQUIRED`` at its default, the
dashboard in a real browser shows the fitted asset's files only once a token is saved, and
forgetting the token closes them again. Real ``capfit serve``, ``capfit worker`` and Redis."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.queue_support import (
    fitted_behind_api,
    flush_db,
    synthetic,
    wait_for,
)

pytestmark = pytest.mark.slow

DB = 13
TOKEN = "qa-read-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory,
        redis_base_url: str) -> Iterator[tuple[str, dict[str, Any]]]:
    root = tmp_path_factory.mktemp("secdash")
    assets, out = root / "assets", root / "out"
    assets.mkdir()
    rig = synthetic(assets, "gated", frames=3, sides=8)
    url = f"{redis_base_url}/{DB}"
    flush_db(url)
    env = {**os.environ, "CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
           "CAPFIT_ASSET_ROOTS": str(assets), "CAPFIT_API_TOKEN": TOKEN,
           "CAPFIT_QUEUE": "q-sec-dash"}
    for key in ("CAPFIT_RESULT_BACKEND", "CAPFIT_API_URL", "CAPFIT_PROFILE_DIRS",
                "CAPFIT_READ_TOKEN_REQUIRED"):
        env.pop(key, None)
    with fitted_behind_api(env, "secdash", root / "logs", rig, AUTH) as (server, job):
        yield server.url, job


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    if not Path(CHROMIUM).is_file():
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    profile = tempfile.mkdtemp(prefix="capfit-chromium-", dir=tmp_path_factory.mktemp("p"))
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
        try:
            yield context.new_page()
        finally:
            context.close()


def _widths(page: Any) -> list[int]:
    return list(page.eval_on_selector_all("img[data-preview]",
                                          "imgs => imgs.map(i => i.naturalWidth)"))


def _status(page: Any, url: str) -> int:
    return int(page.evaluate("u => fetch(u).then(r => r.status)", url))


def test_the_dashboard_reads_asset_files_only_with_a_saved_token(
        served: tuple[str, dict[str, Any]], page: Any) -> None:
    base, job = served
    glb = f"/qa/files/{job['id']}/gated.glb"
    assert httpx.get(base + glb).status_code == 401  # the default for serve
    page.goto(base + "/qa/asset/gated")
    page.wait_for_selector("body[data-loaded]")
    page.wait_for_selector("img[data-preview]")
    wait_for(lambda: page.evaluate("[...document.images].every(i => i.complete)"), 15,
             what="the previews to settle")
    assert _widths(page) and max(_widths(page)) == 0  # refused without the token
    assert _status(page, glb) == 401

    # Saving the token (with a decision) opens the files to this page: <img>, fetch, downloads.
    page.fill("#reviewer", "Sec QA")
    page.fill("#token", TOKEN)
    page.click("#approve")
    page.wait_for_selector("[data-review='approved']")
    cookies = {c["name"]: c for c in page.context.cookies()}
    assert cookies["capfit_token"]["path"] == "/qa/files"
    assert cookies["capfit_token"]["sameSite"] == "Strict"
    page.reload()
    page.wait_for_selector("body[data-loaded]")
    wait_for(lambda: min(_widths(page) or [0]) > 100, 30, what="the previews with the token")
    assert _status(page, glb) == 200

    page.click("#forget-token")
    assert "capfit_token" not in {c["name"] for c in page.context.cookies()}
    assert _status(page, glb) == 401
