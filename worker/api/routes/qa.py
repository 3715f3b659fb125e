"""The QA dashboard (``capfit serve`` at ``/qa``): fitted assets for a reviewer.

Pages (static files of ``worker/qa_web``, no build step):

- ``/qa/`` the asset list: latest fit per asset, its state, worst severity, issue counts, time;
  filter, sort, and live updates (the page polls ``/qa/api/assets``; an ETag makes an
  unchanged answer a 304);
- ``/qa/asset/<asset>`` one asset (``?job=<id>`` for an older fit): the preview PNGs, a 3D view
  (three.js, served from ``node_modules`` -- installed by ``npm ci`` in ``worker/qa_web``, never
  fetched from a CDN) of the GLB that ``/qa/files/<job>/<asset>.glb`` builds, the per-collider
  metrics, the issues, downloads, and approve / reject.

JSON: ``GET /qa/api/assets``, ``GET /qa/api/assets/<asset>``, ``POST
/qa/api/jobs/<id>/review`` (bearer token, like every write; :mod:`worker.jobs.review` records the
decision in the colliders layer and the job record). The JSON reads are open, as the rest of
the API's; the fitted asset's files (``/qa/files/...``) need the token too unless
``CAPFIT_READ_TOKEN_REQUIRED=0`` (``--insecure-dev``: off): the bearer header, or the
``capfit_token`` cookie the dashboard sets when a token is saved, since ``<img>`` and download
links cannot send a header.

Which fit is "the latest" of an asset: its most recent check-in that was not cancelled (a new
check-in of changed content is a new job with a new content key, so it has no decision and
the asset needs review again). A check-in of content that an earlier job still answers (v1's
bytes again after v2) is that job's latest check-in (``JobStatus.last_checkin_at``), so that
job, with its decision, is the latest again. Decisions are read from the job record only
(:mod:`worker.jobs.review`), as ``/v1/jobs`` reads them.
"""

from __future__ import annotations

import hashlib
import json
import mimetypes
import tempfile
import threading
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)
from pydantic import BaseModel, ConfigDict, Field
from starlette.background import BackgroundTask

from worker.api.deps import READ_FILE_ACCESS, WRITE_ACCESS, SettingsDep, StoreDep
from worker.api.problems import problem_response
from worker.api.web import WEB_DIR, vendor_root
from worker.config import Settings
from worker.contracts.jobs import KEY_DIGITS, JobState, JobStatus
from worker.files import SignatureCache
from worker.issues import CATALOGUE, CapfitError, issue
from worker.jobs.intake import check_path_text
from worker.jobs.review import Review, new_review, record_review, write_review
from worker.jobs.store import JobStore

STATIC_FILES = frozenset({"qa.css", "common.js", "list.js", "asset.js", "viewer.js",
                          "favicon.svg", "docs.js"})
VIEWER_MAX_FRAMES = 2000
"""Keys per clip in the dashboard's GLB (longer clips keep evenly spaced frames)."""
CACHE_DIR = ".qa-cache"
"""Under the output root: built GLBs (a hidden folder: the index rebuild skips it)."""
DOWNLOAD_SUFFIXES = frozenset({".usda", ".usdc", ".usd", ".json", ".png"})
RECENT = 10
"""Check-ins looked at per asset to find its latest non-cancelled one."""

router = APIRouter(prefix="/qa", include_in_schema=True, tags=["qa"])


# ============================================================================================
# Models
# ============================================================================================


class ReviewRequest(BaseModel):  # noqa: D101 - a docstring would become the OpenAPI description
    model_config = ConfigDict(extra="forbid")

    status: Literal["approved", "rejected"]
    reviewer: str = Field(min_length=1, max_length=120, description="Who decides")
    comment: str = Field(default="", max_length=4000)


# ============================================================================================
# Helpers
# ============================================================================================


def _read_json(path: Path) -> Any:
    """``json.load`` of ``path``; None when it cannot be read or parsed."""
    try:
        return json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None


_json_files: SignatureCache[Any] = SignatureCache(_read_json, capacity=2048)
"""The reports the list reads at every poll, parsed once per version of the file."""


def _folder(job: JobStatus, settings: Settings) -> Path:
    return job.output_dir(settings.output_root)


def _report(job: JobStatus, settings: Settings) -> dict[str, Any] | None:
    doc = _json_files.get(_folder(job, settings) / "report.json")
    return doc if isinstance(doc, dict) else None


def _colliders_layer(job: JobStatus, settings: Settings, report: dict[str, Any] | None
                     ) -> Path:
    name = "colliders.usda"
    if report:
        name = Path(str(report.get("outputs", {}).get("colliders_layer", name))).name
    return _folder(job, settings) / name


def _review(job: JobStatus, settings: Settings, report: dict[str, Any] | None
            ) -> Review | None:
    """The job's decision: its record's, the one source of truth (the same ``/v1/jobs``
    answers). The colliders layer's copy is per folder, so after an identical re-check-in it
    may name an earlier job's decision (:mod:`worker.jobs.review`)."""
    return job.review


def display_state(job: JobStatus, review: Review | None) -> str:
    """queued, running, fitted (needs review), failed, approved, rejected or cancelled."""
    if review is not None and job.state in (JobState.SUCCEEDED, JobState.FAILED):
        return review.status
    if job.state is JobState.SUCCEEDED:
        return "fitted"
    return job.state.value


def _severity_counts(job: JobStatus) -> dict[str, int]:
    counts = {"error": 0, "warning": 0, "info": 0}
    for item in job.issues:
        counts[item.severity] = counts.get(item.severity, 0) + 1
    return counts


def _worst(counts: dict[str, int], state: JobState) -> str | None:
    if counts["error"]:
        return "error"
    if counts["warning"]:
        return "warning"
    return "ok" if state in (JobState.SUCCEEDED, JobState.FAILED) else None


def _file_url(job: JobStatus, name: str) -> str:
    return f"/qa/files/{job.id}/{name}"


def asset_row(job: JobStatus, settings: Settings, fits: int = 1) -> dict[str, Any]:
    """One line of the asset list."""
    report = _report(job, settings)
    review = _review(job, settings, report)
    counts = _severity_counts(job)
    profile = job.request.profile
    qa_severity = None
    thumb = None
    if report is not None:
        profile = str(report.get("profile", {}).get("name") or profile)
        qa_severity = (report.get("qa") or {}).get("severity")
        if "front" in (report.get("outputs", {}).get("previews") or {}):
            thumb = _file_url(job, "preview_front.png")
    return {
        "asset": job.asset, "job_id": job.id, "key": job.key[:KEY_DIGITS],
        "state": display_state(job, review), "job_state": job.state.value,
        "profile": profile, "requested_profile": job.request.profile,
        "worst": _worst(counts, job.state), "qa_severity": qa_severity,
        "errors": counts["error"], "warnings": counts["warning"], "infos": counts["info"],
        "issues": counts["error"] + counts["warning"],
        "time": job.finished_at or job.started_at or job.created_at,
        "created_at": job.created_at, "finished_at": job.finished_at,
        "progress": job.progress.model_dump(), "input": Path(job.input).name,
        "review": review.model_dump() if review is not None else None,
        "has_output": report is not None, "thumb": thumb, "fits": fits,
    }


def latest_per_asset(store: JobStore) -> list[tuple[JobStatus, int]]:
    """(latest non-cancelled job, number of check-ins) of every asset in the store."""
    assets = store.recent_per_asset(RECENT)
    states = iter(store.states([job_id for ids, _ in assets for job_id in ids]))
    chosen: list[str | None] = []
    for ids, _ in assets:
        picked = [(job_id, next(states)) for job_id in ids]
        live = [j for j, s in picked if s is not None]
        chosen.append(next((j for j, s in picked if s not in (None, "cancelled")),
                           live[0] if live else None))
    records = iter(store.get_many([pick for pick in chosen if pick is not None]))
    out = []
    for pick, (_, total) in zip(chosen, assets, strict=True):
        if pick is None:
            continue
        job = next(records)
        if job is not None:
            out.append((job, total))
    return out


def _latest_of(store: JobStore, asset: str) -> tuple[JobStatus | None, list[JobStatus]]:
    history, _ = store.list_jobs(None, asset, 0, 200)
    latest = next((j for j in history if j.state is not JobState.CANCELLED),
                  history[0] if history else None)
    return latest, history


def _etag_response(request: Request, body: dict[str, Any]) -> Response:
    data = json.dumps(body, separators=(",", ":"), sort_keys=True).encode()
    etag = '"' + hashlib.sha256(data).hexdigest()[:32] + '"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(data, media_type="application/json", headers=headers)


def _job(store: JobStore, job_id: str) -> JobStatus:
    job = store.get(job_id)
    if job is None:
        raise CapfitError("JOB_NOT_FOUND", job_id, id=job_id)
    return job


def _confined(folder: Path, name: str) -> Path | None:
    """``folder/name`` if it is a regular file inside ``folder`` (no hidden parts); None too
    for a name no file can have (a NUL byte, too long), which the file system would answer
    with ``ValueError`` or ``OSError`` rather than "no such file"."""
    parts = Path(name).parts
    if not parts or any(p.startswith(".") or p in ("..", "/") for p in parts):
        return None
    try:
        check_path_text(name, "file")
        path = (folder / name).resolve()
        root = folder.resolve()
        if not path.is_relative_to(root) or not path.is_file():
            return None
    except (CapfitError, OSError, ValueError):
        return None
    return path


def _download_files(job: JobStatus, folder: Path) -> list[dict[str, Any]]:
    files = []
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if any(p.startswith(".") for p in rel.parts) or not path.is_file():
            continue
        if path.suffix.lower() not in DOWNLOAD_SUFFIXES:
            continue
        files.append({"name": rel.as_posix(), "size": path.stat().st_size,
                      "url": _file_url(job, rel.as_posix()) + "?download=1"})
    return files


# ============================================================================================
# Pages and static files
# ============================================================================================


def _page(name: str) -> HTMLResponse:
    text = (WEB_DIR / name).read_text(encoding="utf-8")
    return HTMLResponse(text, headers={"Cache-Control": "no-cache"})


@router.get("", include_in_schema=False)
def qa_root() -> RedirectResponse:
    """``/qa`` to ``/qa/``: the dashboard's one canonical address."""
    return RedirectResponse("/qa/", status_code=307)


@router.get("/", include_in_schema=False)
def qa_list_page() -> HTMLResponse:
    """The asset list page (its script fetches ``/qa/api/assets``)."""
    return _page("index.html")


@router.get("/asset/{asset}", include_in_schema=False)
def qa_asset_page(asset: str) -> HTMLResponse:
    """The page of one asset; always the same HTML, its script reads the asset from the URL."""
    return _page("asset.html")


@router.get("/static/{name}", include_in_schema=False)
def qa_static(name: str) -> FileResponse:
    """One of the dashboard's own files (:data:`STATIC_FILES`); any other name is a coded 404."""
    if name not in STATIC_FILES or not (WEB_DIR / name).is_file():
        raise CapfitError("JOB_NOT_FOUND", name, id=name)
    return FileResponse(WEB_DIR / name, headers={"Cache-Control": "no-cache"})


@router.get("/vendor/three/{path:path}", include_in_schema=False)
def qa_vendor(settings: SettingsDep, path: str) -> FileResponse:
    """three.js modules from ``node_modules`` (``build/`` and ``examples/jsm/`` only)."""
    root = vendor_root(settings)
    if root is None:
        raise CapfitError("JOB_NOT_FOUND", path, id="three.js (run npm ci in worker/qa_web)")
    base = root / "three"
    found = _confined(base, path)
    allowed = found is not None and found.suffix == ".js" and (
        found.is_relative_to((base / "build").resolve())
        or found.is_relative_to((base / "examples" / "jsm").resolve()))
    if not allowed or found is None:
        raise CapfitError("JOB_NOT_FOUND", path, id=path)
    return FileResponse(found, media_type="text/javascript",
                        headers={"Cache-Control": "public, max-age=3600"})


# ============================================================================================
# JSON
# ============================================================================================


@router.get("/api/assets", summary="QA: the latest fit of every asset")
def qa_assets(request: Request, settings: SettingsDep, store: StoreDep) -> Response:  # noqa: D103 - a docstring would become the OpenAPI description
    rows = [asset_row(job, settings, total) for job, total in latest_per_asset(store)]
    rows.sort(key=lambda r: r["time"] or "", reverse=True)
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["state"]] = counts.get(row["state"], 0) + 1
    return _etag_response(request, {"items": rows, "counts": counts, "total": len(rows)})


@router.get("/api/assets/{asset}", summary="QA: one asset's fit, report, decision and files")
def qa_asset(request: Request, settings: SettingsDep, store: StoreDep, asset: str,  # noqa: D103 - a docstring would become the OpenAPI description
             job: Annotated[str | None, Query(description="A job id of this asset (default: "
                                                "its latest fit)")] = None) -> Response:
    latest, history = _latest_of(store, asset)
    if latest is None:
        raise CapfitError("JOB_NOT_FOUND", asset, id=asset)
    chosen = latest
    if job is not None:
        chosen = next((j for j in history if j.id == job), None) or _job(store, job)
        if chosen.asset != asset:
            raise CapfitError("JOB_NOT_FOUND", job, id=job)
    folder = _folder(chosen, settings)
    report = _report(chosen, settings)
    review = _review(chosen, settings, report)
    codes = {i.code for i in chosen.issues}
    if report is not None:
        for collider in report.get("colliders", []):
            codes.update((collider.get("qa") or {}).get("codes", []))
    catalogue = {c: CATALOGUE[c].severity.value for c in sorted(codes) if c in CATALOGUE}
    previews = {}
    if report is not None:
        for view, path in (report.get("outputs", {}).get("previews") or {}).items():
            previews[view] = _file_url(chosen, Path(path).name)
    body = {
        "asset": asset,
        "row": asset_row(chosen, settings, len(history)),
        "job": chosen.model_dump(mode="json"),
        "report": report,
        "review": review.model_dump() if review is not None else None,
        "latest_job_id": latest.id,
        "is_latest": latest.id == chosen.id,
        "previews": previews,
        "files": _download_files(chosen, folder) if report is not None else [],
        "glb": _file_url(chosen, f"{asset}.glb") if report is not None else None,
        "zip": _file_url(chosen, f"{asset}.zip") if report is not None else None,
        "catalogue": catalogue,
        "three": vendor_root(settings) is not None,
        "history": [{"job_id": j.id, "key": j.key[:KEY_DIGITS], "state": j.state.value,
                     "created_at": j.created_at, "finished_at": j.finished_at,
                     "display_state": display_state(j, _review(j, settings, _report(j, settings))),
                     "input": Path(j.input).name} for j in history],
    }
    return _etag_response(request, body)


@router.post("/api/jobs/{job_id}/review", dependencies=WRITE_ACCESS,
             summary="QA: approve or reject a fit (bearer token)")
def qa_review(request: Request, settings: SettingsDep, store: StoreDep, job_id: str,  # noqa: D103 - a docstring would become the OpenAPI description
              body: ReviewRequest) -> JSONResponse:
    job = _job(store, job_id)
    report = _report(job, settings)
    layer = _colliders_layer(job, settings, report)
    if job.state not in (JobState.SUCCEEDED, JobState.FAILED) or report is None \
            or not layer.is_file():
        return problem_response(issue("JOB_NOT_REVIEWABLE", job_id, id=job_id,
                                      state=job.state.value), 409, str(request.url.path))
    review = new_review(body.status, body.reviewer, body.comment, job.id, job.key)
    if not review.reviewer:
        raise CapfitError("JOB_BAD_REQUEST", "reviewer", detail="reviewer is empty")
    write_review(layer, review)  # the asset first: it is what travels
    updated = record_review(job.id, review, settings, store)
    return JSONResponse({"review": review.model_dump(),
                         "row": asset_row(updated, settings)})


# ============================================================================================
# Files: the asset folder's, a GLB built from it, a zip of it
# ============================================================================================

_glb_locks: dict[str, threading.Lock] = {}
_glb_locks_guard = threading.Lock()


def glb_path(job: JobStatus, settings: Settings) -> Path:
    """The GLB of a fit, built on first use into ``<output root>/.qa-cache/<asset>/``."""
    from worker.exchange.glb_export import export_asset_folder  # reads USD: loads usd-core

    folder = _folder(job, settings)
    report_path = folder / "report.json"
    cache = settings.output_root / CACHE_DIR / job.asset / f"{job.key[:KEY_DIGITS]}.glb"

    def fresh() -> bool:
        try:
            return cache.stat().st_mtime_ns >= report_path.stat().st_mtime_ns
        except OSError:
            return False

    if fresh():
        return cache
    with _glb_locks_guard:
        lock = _glb_locks.setdefault(str(cache), threading.Lock())
    with lock:
        if not fresh():
            try:
                export_asset_folder(folder, cache, VIEWER_MAX_FRAMES)
            except OSError as err:
                raise CapfitError("JOB_STORAGE", file=str(cache),
                                  detail=f"{type(err).__name__}: {err}") from None
    return cache


def _zip_stream(folder: Path, prefix: str) -> tuple[Iterator[bytes], Any]:
    spool = tempfile.SpooledTemporaryFile(max_size=32 * 1024 * 1024)
    with zipfile.ZipFile(spool, "w", zipfile.ZIP_DEFLATED, compresslevel=6) as archive:
        for path in sorted(folder.rglob("*")):
            rel = path.relative_to(folder)
            if any(p.startswith(".") for p in rel.parts) or not path.is_file():
                continue
            archive.write(path, f"{prefix}/{rel.as_posix()}")
    spool.seek(0)

    def chunks() -> Iterator[bytes]:
        while data := spool.read(1 << 20):
            yield data

    return chunks(), spool


@router.get("/files/{job_id}/{name:path}", summary="QA: a file of a fit (USD layers, report, "
            "previews), its GLB (<asset>.glb) or a zip of its folder (<asset>.zip); the "
            "bearer token (or the dashboard's cookie) unless CAPFIT_READ_TOKEN_REQUIRED=0",
            dependencies=READ_FILE_ACCESS)
def qa_file(settings: SettingsDep, store: StoreDep, job_id: str, name: str,  # noqa: D103 - a docstring would become the OpenAPI description
            download: Annotated[bool, Query()] = False) -> Response:
    job = _job(store, job_id)
    folder = _folder(job, settings)
    if not (folder / "report.json").is_file():
        raise CapfitError("JOB_NOT_FOUND", name, id=f"{job_id}/{name}")
    disposition = "attachment" if download else "inline"
    if name == f"{job.asset}.glb":
        path = glb_path(job, settings)
        return FileResponse(path, media_type="model/gltf-binary", filename=name,
                            content_disposition_type=disposition,
                            headers={"Cache-Control": "no-cache"})
    if name == f"{job.asset}.zip":
        chunks, spool = _zip_stream(folder, job.asset)
        zip_name = f"{job.asset}-{job.key[:KEY_DIGITS]}.zip"
        return StreamingResponse(chunks, media_type="application/zip",
                                 headers={"Content-Disposition":
                                          f'attachment; filename="{zip_name}"'},
                                 background=BackgroundTask(spool.close))
    found = _confined(folder, name)
    if found is None or found.suffix.lower() not in DOWNLOAD_SUFFIXES:
        raise CapfitError("JOB_NOT_FOUND", name, id=f"{job_id}/{name}")
    path = found
    media = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
    if path.suffix.lower() in (".usda",):
        media = "text/plain; charset=utf-8"
    elif path.suffix.lower() in (".usdc", ".usd"):
        media = "application/octet-stream"
    return FileResponse(path, media_type=media, filename=path.name,
                        content_disposition_type=disposition,
                        headers={"Cache-Control": "no-cache"})
