"""How ``capfit submit`` and ``capfit watch`` reach the queue: the check-in API, or the broker.

With ``--api`` / ``$CAPFIT_API_URL`` the :class:`ApiClient` (standard library only) talks to
the API; otherwise :class:`Submitter` calls :func:`worker.jobs.submit` straight, as the API does.
"""

from __future__ import annotations

import json
import urllib.parse
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from worker.config import load_api_endpoint, load_settings
from worker.issues import CapfitError, Issue, Severity, issue

if TYPE_CHECKING:
    import http.client


class ApiError(Exception):
    """An error answer of the API as its coded issue, with the HTTP status (0: no answer)."""

    def __init__(self, item: Issue, status: int) -> None:
        super().__init__(item.line())
        self.issue = item
        self.status = status


def _issue_from_problem(body: bytes, status: int) -> Issue:
    """The first issue of a problem+json answer (the API's error form), else JOB_INTERNAL."""
    try:
        doc = json.loads(body)
        code = str(doc.get("code") or "JOB_INTERNAL")
        detail = str(doc.get("detail") or doc.get("title") or "")
        first = (doc.get("issues") or [{}])[0]
        return Issue(code, detail, Severity(first.get("severity", "error")),
                     str(first.get("pointer", "")), str(first.get("file", "")))
    except (ValueError, AttributeError, TypeError, IndexError):
        return issue("JOB_INTERNAL", detail=f"HTTP {status}: {body[:200]!r}")


class ApiClient:
    """A minimal client of the check-in API (standard library only; streams uploads)."""

    def __init__(self, base_url: str, token: str | None, timeout: float = 60.0) -> None:
        parsed = urllib.parse.urlsplit(base_url)
        if parsed.scheme not in ("http", "https") or not parsed.hostname:
            raise CapfitError("JOB_CONFIG", detail=f"API URL {base_url!r} is not http(s)://host")
        self.parsed = parsed
        self.token = token
        self.timeout = timeout

    def _connection(self) -> http.client.HTTPConnection:
        import http.client  # only the queue commands talk HTTP: `capfit fit` need not load it

        cls = (http.client.HTTPSConnection if self.parsed.scheme == "https"
               else http.client.HTTPConnection)
        return cls(self.parsed.hostname or "", self.parsed.port, timeout=self.timeout)

    def request(self, method: str, path: str, body: Any = None, headers: dict[str, str] | None
                = None, length: int | None = None) -> Any:
        """Send one request with the bearer token; the decoded JSON answer.

        Raises
        ------
        ApiError
            The API answered with an error status (its problem document is kept).
        """
        headers = dict(headers or {})
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        if length is not None:
            headers["Content-Length"] = str(length)
        prefix = self.parsed.path.rstrip("/")
        conn = self._connection()
        try:
            conn.request(method, prefix + path, body=body, headers=headers)
            response = conn.getresponse()
            data = response.read()
        except OSError as err:
            raise ApiError(issue("JOB_UNAVAILABLE", detail=f"{type(err).__name__}: {err}"),
                           0) from None
        finally:
            conn.close()
        if response.status >= 400:
            raise ApiError(_issue_from_problem(data, response.status), response.status)
        return json.loads(data) if data else None

    def submit_path(self, request: dict[str, Any]) -> dict[str, Any]:
        """Submit a job for a file the API can read itself (``POST /v1/jobs``)."""
        body = json.dumps(request).encode()
        result: dict[str, Any] = self.request("POST", "/v1/jobs", body,
                                              {"Content-Type": "application/json"}, len(body))
        return result

    def upload(self, path: Path, fields: dict[str, str]) -> dict[str, Any]:
        """Check ``path`` in as a multipart upload (``POST /v1/checkins``), streamed from disk."""
        boundary = uuid.uuid4().hex
        head = b"".join(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
            for k, v in fields.items())
        quoted = path.name.replace('"', "_")
        head += (f'--{boundary}\r\nContent-Disposition: form-data; name="file"; '
                 f'filename="{quoted}"\r\nContent-Type: application/octet-stream\r\n\r\n'
                 ).encode()
        tail = f"\r\n--{boundary}--\r\n".encode()
        size = path.stat().st_size

        def stream() -> Iterator[bytes]:
            yield head
            with path.open("rb") as handle:
                while chunk := handle.read(1 << 20):
                    yield chunk
            yield tail

        result: dict[str, Any] = self.request(
            "POST", "/v1/checkins", stream(),
            {"Content-Type": f"multipart/form-data; boundary={boundary}"},
            len(head) + size + len(tail))
        return result

    def get(self, job_id: str) -> dict[str, Any]:
        """The job's status document (``GET /v1/jobs/{id}``)."""
        result: dict[str, Any] = self.request("GET", f"/v1/jobs/{urllib.parse.quote(job_id)}")
        return result


@dataclass
class Submitter:
    """Submits files and reads job states, through the API or straight to the broker."""

    api: ApiClient | None
    by_path: bool
    profile: str
    overrides: dict[str, Any] | None
    options: dict[str, Any]
    source: str

    def submit(self, path: Path) -> dict[str, Any]:
        """Returns the job record (a dict); raises ``ApiError`` / ``CapfitError``."""
        if self.api is not None:
            if self.by_path:
                request: dict[str, Any] = {"input": str(path), "profile": self.profile,
                                           "options": self.options}
                if self.overrides is not None:
                    request["overrides"] = self.overrides
                return self.api.submit_path(request)
            fields = {"profile": self.profile, "options": json.dumps(self.options)}
            if self.overrides is not None:
                fields["overrides"] = json.dumps(self.overrides)
            return self.api.upload(path, fields)
        # The broker route needs pydantic, Redis and Celery; the API route none of them.
        from pydantic import ValidationError

        # pydantic and Redis: only on the broker route
        from worker.contracts.jobs import JobRequest
        from worker.jobs.store import store_for
        from worker.jobs.submit import submit
        from worker.queue.app import enqueuer  # Celery: only on the broker route

        settings = load_settings()
        store = store_for(settings)
        try:
            req = JobRequest.model_validate({
                "input": str(path.resolve()), "profile": self.profile,
                "overrides": self.overrides, "options": self.options})
        except ValidationError as err:
            raise CapfitError("JOB_BAD_REQUEST", detail=str(err).splitlines()[0]) from None
        submission = submit(req, settings, store, enqueuer(celery_app(), settings),
                            source=self.source, confine=bool(settings.asset_roots))
        return submission.status.model_dump(mode="json")

    def get(self, job_id: str) -> dict[str, Any] | None:
        """The job's status document through the API or the store; None when it is unknown."""
        if self.api is not None:
            try:
                return self.api.get(job_id)
            except ApiError as err:
                if err.status == 404:
                    return None
                raise
        from worker.jobs.store import store_for  # Redis and pydantic: only on the broker route

        status = store_for(load_settings()).get(job_id)
        return status.model_dump(mode="json") if status is not None else None


_celery_app: Any = None


def celery_app() -> Any:
    """The Celery app the CLI enqueues with, made on first use (Celery is slow to import and
    only the broker route and ``reindex`` need it)."""
    global _celery_app
    if _celery_app is None:
        from worker.queue.app import make_celery  # Celery: only when a job is enqueued

        _celery_app = make_celery(load_settings())
    return _celery_app


def make_submitter(api: str | None, token: str | None, broker: bool, by_path: bool,
                   profile: str, overrides: Path | None, bake: bool, physics: str,
                   max_influences: int, source: str, clip: str | None = None) -> Submitter:
    """The submitter ``capfit submit`` / ``watch`` use: through the API at ``api`` (default
    ``$CAPFIT_API_URL``) unless ``broker`` is set or no URL is configured, else straight to
    the broker; ``overrides`` is read here and sent inline."""
    env_url, env_token = load_api_endpoint()
    url = None if broker else (api or env_url)
    client = ApiClient(url, token or env_token) if url else None
    inline = None
    if overrides is not None:
        from worker.contracts.overrides import load_overrides  # pydantic: only with an overrides file

        inline = load_overrides(overrides).model_dump(mode="json", exclude_unset=True)
    options: dict[str, Any] = {"max_influences": max_influences, "bake": bake,
                               "physics": physics}
    if clip is not None:
        options["clip"] = clip
    return Submitter(client, by_path, profile, inline, options, source)
