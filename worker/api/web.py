"""The dashboard's web files: the pages and scripts of ``worker/qa_web`` and the npm packages
(three.js, swagger-ui-dist) served from a ``node_modules`` folder, never from a CDN."""

from __future__ import annotations

import base64
import hashlib
import re
from pathlib import Path

from worker.config import Settings

WEB_DIR = Path(__file__).resolve().parents[1] / "qa_web"
"""The dashboard's pages, styles and scripts (no build step)."""


def vendor_root(settings: Settings) -> Path | None:
    """The ``node_modules`` folder that holds three.js, or None (the 3D view says how to get it).

    ``CAPFIT_QA_NODE_MODULES`` (:attr:`Settings.qa_node_modules`), then
    ``worker/qa_web/node_modules`` (``npm ci`` there), then ``node_modules`` at the repository
    root.
    """
    candidates = [settings.qa_node_modules, WEB_DIR / "node_modules",
                  WEB_DIR.parents[1] / "node_modules"]
    for folder in candidates:
        if folder is not None and (folder / "three" / "build" / "three.module.js").is_file():
            return folder.resolve()
    return None


_INLINE_SCRIPT = re.compile(r"<script(?![^>]*\bsrc=)[^>]*>(.*?)</script>", re.S)


def inline_script_hashes() -> tuple[str, ...]:
    """base64 sha256 of every inline ``<script>`` of the pages (the asset page's import map,
    which cannot be a file): the Content-Security-Policy allows exactly these."""
    found = []
    for page in sorted(WEB_DIR.glob("*.html")):
        for body in _INLINE_SCRIPT.findall(page.read_text(encoding="utf-8")):
            found.append(base64.b64encode(hashlib.sha256(body.encode()).digest()).decode())
    return tuple(found)
