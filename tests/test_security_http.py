"""Issue 12, items 8 and 9, against a real ``capfit serve`` + ``capfit worker`` + Redis: no
request the server refuses is an uncoded 500; every response carries the security headers;
``HEAD`` answers on every ``GET`` route; ``/docs`` is off by default and, when on, fetches
nothing from outside the server; the 413 message quotes ``CAPFIT_MAX_UPLOAD_BYTES``. In
Chromium: the dashboard (list, asset page, its three.js 3D view) and ``/docs`` work under the
Content-Security-Policy with no violation, the policy stops an injected inline script, and no
request leaves 127.0.0.1."""

from __future__ import annotations

import itertools
import os
import re
import shutil
import tempfile
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from tests.queue_support import (
    fitted_behind_api,
    flush_db,
    synthetic,
)
from worker.api import create_app
from worker.config import load_settings

pytestmark = pytest.mark.slow

DB = 14
TOKEN = "sec-http-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
UPLOAD_LIMIT = 2_000_000
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
HEADERS = ("content-security-policy", "x-content-type-options", "referrer-policy",
           "x-frame-options")


@dataclass
class Stack:
    base: str
    env: dict[str, str]
    assets: Path
    job: dict[str, Any]

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return httpx.get(self.base + path, timeout=60, **kw)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, redis_base_url: str) -> Iterator[Stack]:
    root = tmp_path_factory.mktemp("sechttp")
    assets, out = root / "assets", root / "out"
    assets.mkdir()
    rig = synthetic(assets, "hardened", frames=4, sides=8)
    url = f"{redis_base_url}/{DB}"
    flush_db(url)
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("CAPFIT_")},
           "CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
           "CAPFIT_ASSET_ROOTS": str(assets), "CAPFIT_API_TOKEN": TOKEN,
           "CAPFIT_QUEUE": "q-sec-http", "CAPFIT_MAX_UPLOAD_BYTES": str(UPLOAD_LIMIT),
           "CAPFIT_API_DOCS": "1"}
    with fitted_behind_api(env, "sechttp", root / "logs", rig, AUTH) as (server, job):
        yield Stack(server.url, env, assets, job)


def _problem(r: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, f"{r.status_code} {r.text[:300]}"
    doc: dict[str, Any] = r.json()
    assert doc["code"] == code, doc
    return doc


# --------------------------------------------------------------------------------------------
# Item 8: coded 4xx, never a 500
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field,raw", [
    ("input", "a/" * 5000 + "x.glb"),  # longer than PATH_MAX
    ("input", "a" * 300 + ".glb"),  # one component longer than NAME_MAX
    ("input", "sub/" + "é" * 200 + ".glb"),  # 400 bytes in 200 characters
    ("overrides", "b" * 300 + ".capfit.yaml"),
])
def test_a_path_the_file_system_cannot_take_is_a_coded_422(stack: Stack, field: str,
                                                           raw: str) -> None:
    body = {"input": "hardened.usda", field: raw}
    r = httpx.post(stack.base + "/v1/jobs", json=body, headers=AUTH, timeout=60)
    doc = _problem(r, 422, "JOB_PATH_INVALID")
    assert doc["issues"][0]["pointer"] == field
    assert len(doc["detail"]) < 400  # the path is shortened, not echoed whole


def test_an_absolute_path_with_an_overlong_name_is_a_coded_422(stack: Stack) -> None:
    r = httpx.post(stack.base + "/v1/jobs", headers=AUTH, timeout=60,
                   json={"input": str(stack.assets / ("a" * 300 + ".glb"))})
    _problem(r, 422, "JOB_PATH_INVALID")


@pytest.mark.parametrize("name", ["report.json\x00.png", "a" * 300 + ".json",
                                  "x/" * 3000 + "report.json"])
def test_a_file_name_no_file_can_have_is_404(stack: Stack, name: str) -> None:
    url = f"/qa/files/{stack.job['id']}/{urllib.parse.quote(name)}"
    _problem(stack.get(url), 401, "JOB_UNAUTHORIZED")  # the token gate comes first
    _problem(stack.get(url, headers=AUTH), 404, "JOB_NOT_FOUND")
    # With the gate off (CAPFIT_READ_TOKEN_REQUIRED=0), as the issue found it: no token.
    open_reads = replace(load_settings(stack.env), read_token_required=False)
    with TestClient(create_app(open_reads)) as client:
        _problem(client.get(url), 404, "JOB_NOT_FOUND")


@pytest.mark.parametrize("field,code", [("options", "JOB_BAD_REQUEST"),
                                        ("overrides", "OVERRIDE_SYNTAX")])
def test_deeply_nested_multipart_json_is_a_coded_422(stack: Stack, field: str,
                                                     code: str) -> None:
    rig = (stack.assets / "hardened.usda").read_bytes()
    for text in ("[" * 100_000, "{\"a\":" * 50_000):
        r = httpx.post(stack.base + "/v1/checkins", headers=AUTH, timeout=60,
                       files={"file": ("nested.usda", rig)}, data={field: text})
        doc = _problem(r, 422, code)
        assert "nested too deeply" in doc["detail"]


def test_no_get_route_answers_500_to_a_strange_path_parameter(stack: Stack) -> None:
    strange = ["%00", "a%00b", "x" * 300, "%2e%2e", "%ff%fe", ("y/" * 2500) + "z"]
    for path in _get_paths(stack):
        for param in re.findall(r"\{(\w+)", path):  # one strange value, the others real
            for value, headers in itertools.product(strange, ({}, AUTH)):
                url = _filled(stack, path, {param: value})
                r = stack.get(url, headers=headers)
                assert r.status_code < 500, f"{url[:120]}: {r.status_code} {r.text[:200]}"
                if r.status_code >= 400:
                    assert r.json().get("code"), f"{url[:120]}: no code in {r.text[:200]}"


# --------------------------------------------------------------------------------------------
# Item 9: headers, HEAD, /docs, the 413 message
# --------------------------------------------------------------------------------------------


def api_routes(app: Any) -> list[APIRoute]:
    """Every APIRoute of ``app``, those of included routers too (FastAPI 0.16x keeps an
    included router as one entry of ``app.routes``)."""
    found = []
    for route in app.routes:
        if isinstance(route, APIRoute):
            found.append(route)
        included = getattr(getattr(route, "include_context", None), "included_router", None)
        if included is not None:
            found += api_routes(included)
    return found


def _get_paths(stack: Stack) -> list[str]:
    app = create_app(load_settings(stack.env))
    paths = sorted({r.path for r in api_routes(app) if "GET" in (r.methods or ())})
    assert {"/qa/files/{job_id}/{name:path}", "/qa/asset/{asset}"} <= set(paths)
    return paths


def _filled(stack: Stack, path: str, given: dict[str, str] | None = None) -> str:
    job = stack.job
    values = {"job_id": job["id"], "asset": job["asset"], "code": "JOB_NOT_FOUND",
              "name": "report.json", "path": "build/three.module.js"}
    if path.startswith("/qa/static"):
        values["name"] = "qa.css"
    if path.startswith("/docs/assets"):
        values["name"] = "swagger-ui.css"
    values.update(given or {})
    return re.sub(r"\{(\w+)(:path)?\}", lambda m: values[m.group(1)], path)


def _assert_headers(r: httpx.Response, what: str) -> None:
    missing = [h for h in HEADERS if h not in r.headers]
    assert not missing, f"{what} ({r.status_code}) lacks {missing}"
    policy = r.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in policy and "default-src 'none'" in policy
    assert "unsafe-inline" not in policy and "unsafe-eval" not in policy
    assert r.headers["x-content-type-options"] == "nosniff"


def test_every_response_carries_the_security_headers(stack: Stack) -> None:
    job = stack.job["id"]
    answers = {
        "API JSON": stack.get(f"/v1/jobs/{job}"),
        "dashboard list": stack.get("/qa/"),
        "dashboard asset page": stack.get(f"/qa/asset/{stack.job['asset']}"),
        "dashboard script": stack.get("/qa/static/asset.js"),
        "three.js": stack.get("/qa/vendor/three/build/three.module.js"),
        "asset file": stack.get(f"/qa/files/{job}/report.json", headers=AUTH),
        "preview image": stack.get(f"/qa/files/{job}/preview_front.png", headers=AUTH),
        "glb": stack.get(f"/qa/files/{job}/{stack.job['asset']}.glb", headers=AUTH),
        "zip": stack.get(f"/qa/files/{job}/{stack.job['asset']}.zip", headers=AUTH),
        "401": stack.get(f"/qa/files/{job}/report.json"),
        "404": stack.get("/no/such/route"),
        "422": httpx.post(stack.base + "/v1/jobs", headers=AUTH, json={"input": 3}),
        "413": httpx.post(stack.base + "/v1/jobs", headers=AUTH, content=b"{" * 2_000_000),
        "metrics": stack.get("/metrics"),
        "openapi": stack.get("/openapi.json"),
        "docs": stack.get("/docs"),
    }
    for what, r in answers.items():
        if what == "three.js" and r.status_code == 404:
            continue  # npm ci not run: the 404 is checked like any other
        _assert_headers(r, what)
    assert answers["asset file"].status_code == 200 and answers["zip"].status_code == 200


def test_an_unhandled_error_carries_the_headers_too(stack: Stack) -> None:
    app = create_app(load_settings(stack.env))

    def boom() -> None:
        raise RuntimeError("a bug")

    app.add_api_route("/boom", boom)
    with TestClient(app, raise_server_exceptions=False) as client:
        r = client.get("/boom")
    doc = _problem(r, 500, "JOB_INTERNAL")
    assert "a bug" not in doc["detail"]
    _assert_headers(r, "500")


def test_head_answers_on_every_get_route(stack: Stack) -> None:
    for path in _get_paths(stack):
        url = _filled(stack, path)
        got = stack.get(url, headers=AUTH, follow_redirects=False)
        head = httpx.head(stack.base + url, headers=AUTH, timeout=60)
        assert head.status_code == got.status_code, f"HEAD {url}: {head.status_code}, " \
            f"GET {got.status_code}"
        assert head.content == b"", f"HEAD {url} sent a body"
        assert head.headers.get("content-type") == got.headers.get("content-type"), url
        if got.status_code == 200 and "content-length" in got.headers and \
                not url.endswith(".zip"):
            assert head.headers["content-length"] == got.headers["content-length"], url
    assert httpx.head(stack.base + "/v1/checkins", headers=AUTH).status_code == 405


def test_docs_are_off_by_default_and_openapi_stays(stack: Stack) -> None:
    env = {k: v for k, v in stack.env.items() if k != "CAPFIT_API_DOCS"}
    with TestClient(create_app(load_settings(env))) as client:
        for path in ("/docs", "/redoc", "/docs/oauth2-redirect", "/docs/assets/swagger-ui.css"):
            assert client.get(path).status_code == 404, path
        spec = client.get("/openapi.json")
        assert spec.status_code == 200 and "/v1/jobs" in spec.json()["paths"]


def test_docs_when_on_name_no_outside_url(stack: Stack) -> None:
    page = stack.get("/docs")
    assert page.status_code == 200, page.text
    refs = re.findall(r"""(?:src|href)=["']([^"']+)""", page.text)
    assert refs and all(ref.startswith("/") and not ref.startswith("//") for ref in refs), refs
    assert "http" not in page.text  # no absolute URL at all
    assert "<script>" not in page.text.replace(" ", "")  # no inline script either
    for ref in refs:
        assert stack.get(ref).status_code == 200, ref


def test_the_413_message_quotes_the_configured_limit(stack: Stack) -> None:
    big = b"#usda 1.0\n" + b" " * (UPLOAD_LIMIT + 100_000)  # over the limit plus the slack
    declared = httpx.post(stack.base + "/v1/checkins", headers=AUTH, timeout=60,
                          files={"file": ("big.usda", big)})
    just_over = httpx.post(stack.base + "/v1/checkins", headers=AUTH, timeout=60,
                           files={"file": ("big.usda", big[:UPLOAD_LIMIT + 10])})

    def chunks() -> Iterator[bytes]:  # no Content-Length: cut off while it streams
        boundary = b"--xyz\r\nContent-Disposition: form-data; name=\"file\"; filename=\"b.usda\""
        yield boundary + b"\r\n\r\n"
        for _ in range(30):
            yield b" " * 100_000

    streamed = httpx.post(stack.base + "/v1/checkins", headers={
        **AUTH, "Content-Type": "multipart/form-data; boundary=xyz"}, content=chunks(),
        timeout=60)
    for r in (declared, just_over, streamed):
        doc = _problem(r, 413, "JOB_UPLOAD_TOO_LARGE")
        assert f"limit of {UPLOAD_LIMIT} (CAPFIT_MAX_UPLOAD_BYTES)" in doc["detail"], doc
        assert str(UPLOAD_LIMIT + 64 * 1024) not in doc["detail"]


# --------------------------------------------------------------------------------------------
# The overrides profile: key (removed; it never chose the profile)
# --------------------------------------------------------------------------------------------


def test_the_overrides_profile_key_is_refused_with_a_reason(stack: Stack) -> None:
    from worker.contracts.overrides import overrides_schema

    assert "profile" not in overrides_schema()["properties"]
    r = httpx.post(stack.base + "/v1/jobs", headers=AUTH, timeout=60, json={
        "input": "hardened.usda", "overrides": {"schema_version": 1, "profile": "fox"}})
    doc = _problem(r, 422, "OVERRIDE_SYNTAX")
    assert "--profile" in doc["detail"] or "profile field" in doc["detail"], doc


# --------------------------------------------------------------------------------------------
# In a real browser
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    if not Path(CHROMIUM).is_file():
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    profile = tempfile.mkdtemp(prefix="capfit-chromium-", dir=tmp_path_factory.mktemp("p"))
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS,
            viewport={"width": 1300, "height": 900})
        # Injected by the browser itself, so the page's policy does not apply to it.
        context.add_init_script("window.__csp = []; document.addEventListener("
                                "'securitypolicyviolation', e => window.__csp.push("
                                "e.violatedDirective + ' ' + (e.blockedURI || 'inline')));")
        try:
            yield context
        finally:
            context.close()


def test_dashboard_and_docs_work_under_the_policy_in_a_browser(stack: Stack,
                                                               browser: Any) -> None:
    # The token as the dashboard keeps it once saved, so the 3D view may read the GLB.
    browser.add_cookies([{"name": "capfit_token", "value": TOKEN, "domain": "127.0.0.1",
                          "path": "/qa/files", "sameSite": "Strict"}])
    page = browser.new_page()
    requests: list[str] = []
    console: list[str] = []
    errors: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        first = page.goto(stack.base + "/qa/")
        assert first is not None and "content-security-policy" in first.headers
        page.wait_for_selector(f"#assets tbody tr[data-asset='{stack.job['asset']}']")
        assert page.evaluate("getComputedStyle(document.querySelector('.panel.flush'))"
                             ".paddingTop") == "0px"  # the list's panel, styled by qa.css

        page.goto(stack.base + f"/qa/asset/{stack.job['asset']}")
        page.wait_for_selector("body[data-loaded]")
        # A function, not an expression string: Playwright evaluates a string with eval(),
        # which the policy refuses ('unsafe-eval' is not allowed).
        page.wait_for_function("() => window.capfitViewer && (window.capfitViewer.ready || "
                               "window.capfitViewer.error)", timeout=30_000)
        error = page.evaluate("window.capfitViewer.error || ''")
        if error != "three.js missing":  # npm ci not run: the rest still holds
            assert not error, error
            assert page.evaluate("window.capfitViewer.ready") is True
        assert page.evaluate("window.__csp") == [], "the dashboard broke its own policy"

        # The policy is enforced: an inline script that got into the page does not run.
        page.evaluate("() => { const s = document.createElement('script'); "
                      "s.textContent = 'window.__ran = 1'; document.body.append(s); }")
        page.wait_for_timeout(100)
        assert page.evaluate("window.__ran") is None
        assert any(v.startswith("script-src") for v in page.evaluate("window.__csp"))

        page.goto(stack.base + "/docs")
        page.wait_for_selector(".swagger-ui .opblock", timeout=30_000)
        assert page.locator(".swagger-ui .opblock").count() >= 5
        assert page.evaluate("window.__csp") == [], "/docs broke the policy"
    finally:
        page.close()
    outside = [u for u in requests if not u.startswith((stack.base + "/", "data:", "blob:"))]
    assert not outside, f"requests left the server: {outside}"
    assert not errors, errors
    violations = [m for m in console if "Content Security Policy" in m
                  and "window.__ran" not in m]
    assert len(violations) <= 1, violations  # only the injected script's refusal


@pytest.mark.parametrize("raw", ["a" * 300 + ".glb", "a/" * 3000 + "x.glb"])
def test_capfit_fit_codes_a_path_the_file_system_cannot_take(tmp_path: Path, raw: str) -> None:
    from typer.testing import CliRunner

    from worker.cli.main import app

    result = CliRunner().invoke(app, ["fit", raw, "-o", str(tmp_path)])
    assert result.exit_code == 1, result.output
    assert "IMPORT_FILE_NOT_FOUND" in result.output and "JOB_INTERNAL" not in result.output
