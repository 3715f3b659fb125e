"""The QA dashboard (/qa) in headless Chromium (Debian's, driven by Playwright) against a real
``capfit serve`` and a real ``capfit worker`` on a real Redis: the list, the asset page (previews,
3D view that renders, animates and orbits, metrics with the offending values highlighted), and
approve / reject, which must survive a server restart and the loss of Redis."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.queue_support import CAPFIT, ApiServer, Worker, flush_db, stop_all, synthetic, wait_for

pytestmark = pytest.mark.slow

DB = 8
TOKEN = "qa-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
BAD_OVERRIDES = {"schema_version": 1, "parts": {"Spine": {"radius_scale": 3.0},
                                                "LeftArm": {"offset": [0, 0.25, 0]},
                                                "Head": {"fixed_radius": 0.02}}}
TIMINGS: dict[str, float] = {}
SCENARIO: set[str] = set()  # the steps of the module's story that passed, for later tests


@dataclass
class Stack:
    root: Path
    assets: Path
    out: Path
    env: dict[str, str]
    url: str
    worker: Worker
    server: ApiServer
    jobs: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def base(self) -> str:
        return self.server.url

    def submit(self, body: dict[str, Any]) -> dict[str, Any]:
        r = httpx.post(self.base + "/v1/jobs", json=body, headers=AUTH, timeout=30)
        assert r.status_code in (200, 202), r.text
        job: dict[str, Any] = r.json()
        return job

    def wait(self, job_id: str, timeout: float = 90) -> dict[str, Any]:
        def ended() -> dict[str, Any] | None:
            doc = httpx.get(f"{self.base}/v1/jobs/{job_id}", timeout=10).json()
            return doc if doc["state"] in ("succeeded", "failed", "cancelled") else None

        done: dict[str, Any] = wait_for(ended, timeout, interval=0.1, what=f"job {job_id}")
        return done


def _broken_glb(path: Path) -> Path:
    path.write_bytes(b"glTF\x02\x00\x00\x00\x00\x10\x00\x00" + b"\x00" * 64)
    return path


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, redis_base_url: str) -> Iterator[Stack]:
    root = tmp_path_factory.mktemp("dashboard")
    assets, out = root / "assets", root / "out"
    assets.mkdir()
    synthetic(assets, "hero")
    synthetic(assets, "hero_bad")
    _broken_glb(assets / "broken.glb")
    url = f"{redis_base_url}/{DB}"
    flush_db(url)
    env = {**os.environ, "CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
           "CAPFIT_ASSET_ROOTS": str(assets), "CAPFIT_API_TOKEN": TOKEN,
           "CAPFIT_QUEUE": "q-dashboard",
           # The page is tested before a token is saved; token-gated files (the default):
           # tests/test_security_api.py.
           "CAPFIT_READ_TOKEN_REQUIRED": "0"}
    for key in ("CAPFIT_RESULT_BACKEND", "CAPFIT_API_URL", "CAPFIT_PROFILE_DIRS"):
        env.pop(key, None)
    worker = Worker(env, "qaw", root / "logs" / "worker.log").start()
    server = ApiServer(env, root / "logs" / "api.log").start()
    s = Stack(root, assets, out, env, url, worker, server)
    try:
        worker.wait_ready()
        server.wait_ready()
        bodies: dict[str, dict[str, Any]] = {"hero": {"input": "hero.usda"},
                  "hero_bad": {"input": "hero_bad.usda", "overrides": BAD_OVERRIDES},
                  "broken": {"input": "broken.glb"}}
        submitted = {name: s.submit(body)["id"] for name, body in bodies.items()}
        s.jobs = {name: s.wait(job_id) for name, job_id in submitted.items()}
        assert [s.jobs[n]["state"] for n in bodies] == ["succeeded", "failed", "failed"]
        yield s
    finally:
        stop_all([s.server, s.worker])


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    if not Path(CHROMIUM).is_file():
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium "
                    "chromium-driver; scripts/test.sh does it)")
    profile = tempfile.mkdtemp(prefix="capfit-chromium-", dir=tmp_path_factory.mktemp("profile"))
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS,
            viewport={"width": 1400, "height": 900})
        try:
            yield context
        finally:
            context.close()


@pytest.fixture()
def page(browser: Any) -> Iterator[Any]:
    tab = browser.new_page()
    errors: list[str] = []
    tab.on("pageerror", lambda err: errors.append(str(err)))
    yield tab
    tab.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(png)) as img:
        return np.asarray(img.convert("RGB")).astype(np.float64)


def rows_of(page: Any) -> list[tuple[str, str]]:
    found: list[tuple[str, str]] = page.eval_on_selector_all(
        "#assets tbody tr", "rows => rows.map(r => [r.dataset.asset, r.dataset.state])")
    return found


def wait_viewer(page: Any) -> None:
    # A function, not an expression string: Playwright runs a string through eval(), which
    # the pages' Content-Security-Policy refuses.
    page.wait_for_function("() => window.capfitViewer && (window.capfitViewer.ready || "
                           "window.capfitViewer.error)", timeout=30_000)
    error = page.evaluate("window.capfitViewer.error || ''")
    if error == "three.js missing":
        pytest.skip("three.js is not installed: npm ci in worker/qa_web (scripts/test.sh does)")
    assert not error, error


def canvas_shot(page: Any) -> np.ndarray:
    page.wait_for_timeout(200)  # let the render that the last change asked for land
    return pixels(page.locator("#stage canvas").screenshot())


# --------------------------------------------------------------------------------------------


def test_list_shows_the_fitted_assets_and_follows_new_jobs(stack: Stack, page: Any) -> None:
    began = time.perf_counter()
    page.goto(stack.base + "/qa/")
    page.wait_for_selector("#assets tbody tr[data-asset='hero']")
    TIMINGS["list_load_s"] = time.perf_counter() - began
    assert dict(rows_of(page)) == {"hero": "fitted", "hero_bad": "failed", "broken": "failed"}
    worst = dict(page.eval_on_selector_all(
        "#assets tbody tr", "rows => rows.map(r => [r.dataset.asset, "
        "r.querySelector('[data-severity]').dataset.severity])"))
    assert worst == {"hero": "ok", "hero_bad": "error", "broken": "error"}
    issues = page.get_attribute("tr[data-asset='hero_bad'] td[data-issues]", "data-issues")
    assert issues is not None and int(issues) >= 5
    # The thumbnail loads after the row appears (a cold first server answers it slower).
    page.wait_for_function("() => { const img = document.querySelector(\"tr[data-asset='hero'] "
                           "img\"); return img && img.complete && img.naturalWidth > 0; }",
                           timeout=15_000)
    assert page.inner_text("[data-count='fitted'] b") == "1"

    page.fill("#q", "bad")
    assert [a for a, _ in rows_of(page)] == ["hero_bad"]
    page.fill("#q", "")
    page.select_option("#state", "fitted")
    assert [a for a, _ in rows_of(page)] == ["hero"]
    page.select_option("#state", "")
    page.click("th[data-sort='asset']")
    assert [a for a, _ in rows_of(page)] == ["broken", "hero", "hero_bad"]
    page.click("th[data-sort='asset']")
    assert [a for a, _ in rows_of(page)] == ["hero_bad", "hero", "broken"]
    assert "sort=asset" in page.url  # the view is in the address, to share

    # A new check-in appears by itself, queued (the worker is stopped for it), and follows its
    # job to the end once a worker runs again: no reload.
    stack.worker.stop()
    late = stack.submit({"input": str(synthetic(stack.assets, "late"))})
    page.wait_for_selector("tr[data-asset='late'][data-state='queued']", timeout=10_000)
    assert page.is_visible("tr[data-asset='late'].flash")  # new rows are marked
    stack.worker = Worker(stack.env, "qaw2", stack.root / "logs" / "worker2.log").start()
    stack.worker.wait_ready()
    page.wait_for_selector("tr[data-asset='late'][data-state='fitted']", timeout=60_000)
    stack.jobs["late"] = stack.wait(late["id"])
    assert page.inner_text("[data-count='fitted'] b") == "2"


def test_asset_page_shows_previews_metrics_and_a_live_3d_view(stack: Stack, page: Any) -> None:
    report = json.loads(Path(stack.jobs["hero_bad"]["output"]["report"]).read_text())
    began = time.perf_counter()
    page.goto(stack.base + "/qa/asset/hero_bad")
    page.wait_for_selector("body[data-loaded]")
    TIMINGS["asset_page_s"] = time.perf_counter() - began
    wait_viewer(page)
    TIMINGS["asset_3d_ready_s"] = time.perf_counter() - began

    widths = page.eval_on_selector_all("img[data-preview]", "imgs => Object.fromEntries("
                                       "imgs.map(i => [i.dataset.preview, i.naturalWidth]))")
    assert set(widths) == {"front", "side", "frames"} and min(widths.values()) > 200

    # Metrics: one row per collider; the offending values highlighted with their severity.
    parts = page.eval_on_selector_all("#metrics tbody tr:not([data-missing])",
                                      "rows => rows.map(r => r.dataset.part)")
    assert parts == [c["part"] for c in report["colliders"]]
    flag = "#metrics tr[data-part='{}'] td[data-cell='{}']"
    assert page.get_attribute(flag.format("LeftArm", "inside"), "data-flag") == "error"
    # 0.05 m of neck in a 0.02 m capsule: none of the part's own vertices inside (a warning),
    # each 1.5 radii out, within QA_OUTSIDE_FAR's 4.5 (the cell stays unflagged).
    assert page.get_attribute(flag.format("Head", "inside"), "data-flag") == "warning"
    assert page.get_attribute(flag.format("Head", "p90"), "data-flag") is None
    assert page.get_attribute(flag.format("Spine", "outmesh"), "data-flag") == "warning"
    assert page.get_attribute(flag.format("Neck", "inside"), "data-flag") is None
    assert "QA_LOW_COVERAGE" in (page.get_attribute(flag.format("Head", "inside"), "title") or "")
    codes = page.eval_on_selector_all("#issues li", "li => li.map(x => x.dataset.code)")
    assert "QA_CAPSULE_MISSES_PART" in codes and "QA_LOW_COVERAGE" in codes

    # The 3D view: not blank, severity colours visible (the offset LeftArm capsule is red).
    bind = canvas_shot(page)
    gray = bind.mean(axis=2)
    assert bind.shape[0] > 300 and bind.shape[1] > 500
    assert gray.std() > 8, "the canvas is blank"
    background = np.median(bind.reshape(-1, 3), axis=0)
    drawn = np.abs(bind - background).max(axis=2) > 20
    assert drawn.mean() > 0.05
    red = (bind[..., 0] > 150) & (bind[..., 1] < 120) & (bind[..., 2] < 120)
    green = (bind[..., 1] > bind[..., 0] + 30) & (bind[..., 1] > bind[..., 2] + 30)
    assert red.sum() > 100 and green.sum() > 1000, (red.sum(), green.sum())
    TIMINGS["canvas_std"] = float(gray.std())
    TIMINGS["canvas_drawn_fraction"] = float(drawn.mean())

    # Scrubbing a clip moves mesh and capsules; dragging orbits the camera.
    clips = page.evaluate("window.capfitViewer.clips")
    assert [c["name"] for c in clips] == ["Wave"]
    page.select_option("#clip", "Wave")
    page.fill("#scrub", "0")
    page.evaluate("window.capfitViewer.setFrame(15)")
    assert page.inner_text("#frame-text").startswith("frame 15")
    posed = canvas_shot(page)
    assert np.abs(posed - bind).mean() > 0.5, "the animation frame looks like the bind pose"
    box = page.locator("#stage canvas").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 260, cy + 30, steps=8)
    page.mouse.up()
    page.wait_for_timeout(400)  # damping settles
    orbited = canvas_shot(page)
    assert np.abs(orbited - posed).mean() > 0.5, "dragging did not orbit"
    TIMINGS["frame_change_mean_abs"] = float(np.abs(posed - bind).mean())
    TIMINGS["orbit_change_mean_abs"] = float(np.abs(orbited - posed).mean())
    page.locator("#stage").screenshot(path=str(stack.root / "viewer.png"))

    # Table and 3D view point at each other; the worst-frame link jumps to that frame.
    page.click("#metrics tr[data-part='LeftArm'] td >> nth=0")
    assert page.evaluate("window.capfitViewer.state.selected") == "LeftArm"
    anim = next(c for c in report["colliders"] if c["part"] == "Head")["qa"]["animation"]
    page.click("#metrics tr[data-part='Head'] td[data-cell='anim'] a")
    state = page.evaluate("window.capfitViewer.state")
    assert (state["clip"], state["frame"], state["selected"]) == ("Wave", anim["frame"], "Head")

    # Downloads: the layers, and a GLB with mesh + capsules.
    names = page.eval_on_selector_all(".downloads a", "a => a.map(x => x.dataset.download)")
    assert {"glb", "zip", "colliders.usda", "rig.usdc", "hero_bad.usda", "report.json"} <= set(names)
    glb = page.request.get(stack.base + page.get_attribute("[data-download='glb']", "href"))
    assert glb.ok and glb.headers["content-type"] == "model/gltf-binary"
    from pygltflib import GLTF2

    doc = GLTF2.load_from_bytes(glb.body())
    capsules = [n for n in doc.nodes if (n.extras or {}).get("capfit")]
    assert len(capsules) == len(report["colliders"])
    layer = page.request.get(stack.base + page.get_attribute("[data-download='colliders.usda']",
                                                             "href"))
    assert layer.ok and layer.body().startswith(b"#usda")


def test_approve_persists_across_a_server_restart(stack: Stack, page: Any) -> None:
    from pxr import Usd

    from worker.jobs.review import read_review

    folder = Path(stack.jobs["hero"]["output"]["folder"])
    layer = folder / "colliders.usda"
    page.goto(stack.base + "/qa/asset/hero")
    page.wait_for_selector("[data-review='none']")
    page.fill("#reviewer", "Ann QA")
    page.fill("#comment", "capsules hug the body; arms fine in Wave")
    page.fill("#token", "not-the-token")
    page.click("#approve")
    page.wait_for_selector("#review-message.error")
    assert "token" in page.inner_text("#review-message")
    assert read_review(layer) is None, "a refused decision was written"

    page.fill("#token", TOKEN)
    page.click("#approve")
    page.wait_for_selector("[data-review='approved']")
    assert "Ann QA" in page.inner_text("#decision")
    review = read_review(layer)
    assert review is not None and review.status == "approved" and review.reviewer == "Ann QA"
    assert review.job_id == stack.jobs["hero"]["id"]
    record = json.loads(Path(stack.jobs["hero"]["output"]["record"]).read_text())
    assert record["review"]["status"] == "approved"
    assert record["review"]["comment"] == "capsules hug the body; arms fine in Wave"
    # The asset still composes, with every collider, and carries the decision in its layer.
    stage = Usd.Stage.Open(str(folder / "hero.usda"))
    capsules = [p for p in stage.Traverse() if p.GetTypeName() == "Capsule"]
    assert len(capsules) == len(json.loads((folder / "report.json").read_text())["colliders"])
    (owned,) = [lyr for lyr in stage.GetLayerStack() if lyr.realPath == str(layer.resolve())]
    assert owned.customLayerData["capfit"]["review"]["status"] == "approved"
    # The token stays in this tab's sessionStorage only (per origin: the next server's port
    # asks again).
    assert page.evaluate("sessionStorage.getItem('capfit.qa.token')") == TOKEN
    assert page.evaluate("localStorage.getItem('capfit.qa.token')") is None

    # A new server process (new port): the decision is still there, in the page and the list.
    stack.server.stop()
    stack.server = ApiServer(stack.env, stack.root / "logs" / "api2.log").start().wait_ready()
    page.goto(stack.base + "/qa/asset/hero")
    page.wait_for_selector("[data-review='approved']")
    assert "capsules hug the body" in page.inner_text("#decision")
    page.goto(stack.base + "/qa/")
    page.wait_for_selector("tr[data-asset='hero'][data-state='approved']")

    # Reject another fit with a comment: it is required.
    page.goto(stack.base + "/qa/asset/late")
    page.wait_for_selector("[data-review='none']")
    page.fill("#reviewer", "Bo QA")
    page.click("#reject")
    assert "wrong" in page.inner_text("#review-message")
    page.fill("#comment", "feet capsules too long")
    page.fill("#token", TOKEN)
    page.click("#reject")
    page.wait_for_selector("[data-review='rejected']")
    SCENARIO.add("reviews")


def test_refit_of_a_changed_asset_needs_review_again(stack: Stack, page: Any) -> None:
    from worker.core.synthetic import make_humanoid
    from worker.usd.skel import write_rig

    old = stack.jobs["hero"]
    write_rig(make_humanoid(scale=1.1).rig, stack.assets / "hero.usda")  # the artist's fix
    new = stack.wait(stack.submit({"input": "hero.usda"})["id"])
    assert new["id"] != old["id"] and new["key"] != old["key"] and new["state"] == "succeeded"
    rows = {r["asset"]: r for r in httpx.get(stack.base + "/qa/api/assets").json()["items"]}
    assert rows["hero"]["job_id"] == new["id"] and rows["hero"]["state"] == "fitted"
    assert rows["hero"]["review"] is None and rows["hero"]["fits"] == 2
    detail = httpx.get(stack.base + "/qa/api/assets/hero").json()
    assert [h["display_state"] for h in detail["history"]] == ["fitted", "approved"]
    page.goto(stack.base + "/qa/")
    page.wait_for_selector("tr[data-asset='hero'][data-state='fitted']")
    page.goto(stack.base + f"/qa/asset/hero?job={old['id']}")
    page.wait_for_selector("[data-review='approved']")
    assert page.query_selector("#not-latest") is not None  # the old fit says a newer one exists
    SCENARIO.add("refit")


def test_review_and_file_routes_refuse_bad_requests(stack: Stack) -> None:
    hero = stack.jobs["hero_bad"]["id"]
    base = stack.base
    body = {"status": "approved", "reviewer": "x"}
    assert httpx.post(f"{base}/qa/api/jobs/{hero}/review", json=body).status_code == 401
    r = httpx.post(f"{base}/qa/api/jobs/{hero}/review", json={**body, "status": "maybe"},
                   headers=AUTH)
    assert r.status_code == 422 and r.json()["code"] == "JOB_BAD_REQUEST"
    r = httpx.post(f"{base}/qa/api/jobs/{stack.jobs['broken']['id']}/review", json=body,
                   headers=AUTH)
    assert r.status_code == 409 and r.json()["code"] == "JOB_NOT_REVIEWABLE"
    r = httpx.post(f"{base}/qa/api/jobs/nope/review", json=body, headers=AUTH)
    assert r.status_code == 404 and r.json()["code"] == "JOB_NOT_FOUND"
    for path in (f"/qa/files/{hero}/..%2F..%2Fhero_bad.job.json", f"/qa/files/{hero}/.x",
                 f"/qa/files/{hero}/rig.usdc/../../../etc/passwd", "/qa/vendor/three/package.json",
                 "/qa/vendor/three/../three/package.json", "/qa/static/asset.html",
                 f"/qa/files/{stack.jobs['broken']['id']}/broken.glb"):
        assert httpx.get(base + path).status_code == 404, path
    listing = httpx.get(f"{base}/qa/api/assets")
    again = httpx.get(f"{base}/qa/api/assets", headers={"If-None-Match": listing.headers["etag"]})
    assert again.status_code == 304  # the page's poll costs nothing while nothing changes


def test_decision_survives_losing_redis(stack: Stack) -> None:
    if not {"reviews", "refit"} <= SCENARIO:
        # The decisions checked here are made by the browser tests above; without them
        # (no Chromium, or this test run alone) there is nothing to survive.
        pytest.skip("needs the browser tests above to have passed (both reviews, the refit)")
    flush_db(stack.url)
    run = subprocess.run([CAPFIT, "reindex", "--no-requeue"], env=stack.env, capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    rows = {r["asset"]: r for r in httpx.get(stack.base + "/qa/api/assets").json()["items"]}
    assert rows["late"]["state"] == "rejected" and rows["hero"]["state"] == "fitted"
    detail = httpx.get(stack.base + "/qa/api/assets/hero",
                       params={"job": stack.jobs["hero"]["id"]}).json()
    assert detail["review"]["status"] == "approved" and detail["review"]["reviewer"] == "Ann QA"
    print("\ndashboard timings:", json.dumps({k: round(v, 3) for k, v in TIMINGS.items()}))
