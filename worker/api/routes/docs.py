"""``/docs``: Swagger UI from local files only (no inline script, no CDN); included when
``CAPFIT_API_DOCS=1``. FastAPI's own ``/docs`` and ``/redoc`` load their scripts from a CDN and
stay off; ``/openapi.json`` is always served."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse

from worker.api.deps import SettingsDep
from worker.api.web import vendor_root
from worker.config import Settings
from worker.issues import CapfitError

DOCS_ASSETS = {"swagger-ui.css": "text/css", "swagger-ui-bundle.js": "text/javascript"}
"""Files of the npm package ``swagger-ui-dist`` that ``/docs`` serves (from the dashboard's
``node_modules``, like three.js)."""
DOCS_PAGE = """<!doctype html>
<html lang="en">
<head>
  <meta charset="utf-8">
  <title>capfit check-in API</title>
  <link rel="icon" href="/qa/static/favicon.svg" type="image/svg+xml">
  <link rel="stylesheet" href="/docs/assets/swagger-ui.css">
</head>
<body>
  <div id="swagger-ui"></div>
  <script src="/docs/assets/swagger-ui-bundle.js"></script>
  <script src="/qa/static/docs.js"></script>
</body>
</html>
"""

router = APIRouter(include_in_schema=False)


def _swagger_dir(settings: Settings) -> Path:
    root = vendor_root(settings)
    folder = root / "swagger-ui-dist" if root is not None else None
    if folder is None or not (folder / "swagger-ui-bundle.js").is_file():
        raise CapfitError("JOB_NOT_FOUND", "docs", id="swagger-ui-dist (run npm ci in "
                          "worker/qa_web)")
    return folder


@router.get("/docs")
def docs_page(settings: SettingsDep) -> HTMLResponse:
    _swagger_dir(settings)
    return HTMLResponse(DOCS_PAGE, headers={"Cache-Control": "no-cache"})


@router.get("/docs/assets/{name}")
def docs_asset(settings: SettingsDep, name: str) -> FileResponse:
    if name not in DOCS_ASSETS:
        raise CapfitError("JOB_NOT_FOUND", name, id=name)
    return FileResponse(_swagger_dir(settings) / name, media_type=DOCS_ASSETS[name],
                        headers={"Cache-Control": "public, max-age=3600"})
