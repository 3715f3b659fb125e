"""Queue commands: ``capfit worker``, ``serve``, ``submit``, ``watch``, ``schemas``, ``reindex``.

Registered into the main ``capfit`` app by :func:`worker.cli._register_extensions`.
``submit`` and ``watch`` talk to the check-in API when ``--api`` / ``$CAPFIT_API_URL`` is set,
otherwise straight to the broker (the same :func:`worker.jobs.submit.submit` the API calls).
"""

from __future__ import annotations

import json
import os
import socket
import time
import urllib.parse
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from worker.cli import EXIT_ERROR, EXIT_USAGE, err_console, print_issues, run_guarded
from worker.issues import CapfitError, Issue, Severity, issue

if TYPE_CHECKING:
    import http.client

WATCH_STATE_FILE = ".capfit-watch.json"
WATCH_SCHEMA = "WatchState.1"
_TEMP_SUFFIXES = (".part", ".tmp", ".crdownload", ".partial", ".download", "~")


# ============================================================================================
# Clients: the HTTP API, or the broker directly
# ============================================================================================


class ApiError(Exception):
    def __init__(self, item: Issue, status: int) -> None:
        super().__init__(item.line())
        self.issue = item
        self.status = status


def _issue_from_problem(body: bytes, status: int) -> Issue:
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
        body = json.dumps(request).encode()
        result: dict[str, Any] = self.request("POST", "/v1/jobs", body,
                                              {"Content-Type": "application/json"}, len(body))
        return result

    def upload(self, path: Path, fields: dict[str, str]) -> dict[str, Any]:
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
        from pydantic import ValidationError

        from worker.celery_app import enqueuer
        from worker.config import load_settings
        from worker.contracts.jobs import JobRequest
        from worker.jobs.store import store_for
        from worker.jobs.submit import submit

        settings = load_settings()
        store = store_for(settings)
        try:
            req = JobRequest.model_validate({
                "input": str(path.resolve()), "profile": self.profile,
                "overrides": self.overrides, "options": self.options})
        except ValidationError as err:
            raise CapfitError("JOB_BAD_REQUEST", detail=str(err).splitlines()[0]) from None
        submission = submit(req, settings, store, enqueuer(_celery(), settings),
                            source=self.source, confine=bool(settings.asset_roots))
        return submission.status.model_dump(mode="json")

    def get(self, job_id: str) -> dict[str, Any] | None:
        if self.api is not None:
            try:
                return self.api.get(job_id)
            except ApiError as err:
                if err.status == 404:
                    return None
                raise
        from worker.config import load_settings
        from worker.jobs.store import store_for

        status = store_for(load_settings()).get(job_id)
        return status.model_dump(mode="json") if status is not None else None


_celery_app: Any = None


def _celery() -> Any:
    global _celery_app
    if _celery_app is None:
        from worker.celery_app import make_celery

        _celery_app = make_celery()
    return _celery_app


def _make_submitter(api: str | None, token: str | None, broker: bool, by_path: bool,
                    profile: str, overrides: Path | None, bake: bool, physics: str,
                    max_influences: int, source: str, clip: str | None = None) -> Submitter:
    url = None if broker else (api or os.environ.get("CAPFIT_API_URL") or None)
    client = ApiClient(url, token or os.environ.get("CAPFIT_API_TOKEN")) if url else None
    inline = None
    if overrides is not None:
        from worker.contracts.overrides import load_overrides

        inline = load_overrides(overrides).model_dump(mode="json", exclude_unset=True)
    options: dict[str, Any] = {"max_influences": max_influences, "bake": bake,
                               "physics": physics}
    if clip is not None:
        options["clip"] = clip
    return Submitter(client, by_path, profile, inline, options, source)


# ============================================================================================
# worker, serve
# ============================================================================================


def worker_command(
    concurrency: Annotated[int, typer.Option("-c", "--concurrency", help="Pool processes "
                                             "(default: number of CPUs)")] = 0,
    hostname: Annotated[str | None, typer.Option("-n", "--hostname", help="Node name, "
                        "e.g. w1@%h (default: capfit@<host>)")] = None,
    loglevel: Annotated[str, typer.Option("-l", "--loglevel")] = "INFO",
    pool: Annotated[str, typer.Option("--pool", help="prefork (default) or solo "
                                      "(debugging)")] = "prefork",
) -> None:
    """Run a queue worker (Celery) that processes check-in jobs."""

    def body() -> int:
        from worker.celery_app import app
        from worker.config import load_settings

        settings = load_settings()
        n = concurrency or os.cpu_count() or 1
        argv = ["worker", f"--concurrency={n}", f"--loglevel={loglevel}",
                f"--queues={settings.queue}", f"--pool={pool}", "--without-gossip",
                "--without-mingle", "--task-events",
                f"--hostname={hostname or 'capfit@' + socket.gethostname()}"]
        app.worker_main(argv)
        return 0

    run_guarded(body)


def serve_command(
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port")] = 8000,
    insecure_dev: Annotated[bool, typer.Option("--insecure-dev", help="Serve without "
                            "CAPFIT_API_TOKEN (writes unauthenticated): development only")]
    = False,
    log_level: Annotated[str, typer.Option("--log-level")] = "info",
) -> None:
    """Serve the check-in API (FastAPI + uvicorn)."""

    def body() -> int:
        import uvicorn

        from worker.api import create_app

        app = create_app(insecure=insecure_dev)
        if insecure_dev and not app.state.settings.api_token:
            err_console.print("WARNING: --insecure-dev: writes are not authenticated",
                              style="bold yellow")
        uvicorn.run(app, host=host, port=port, log_level=log_level)
        return 0

    run_guarded(body)


# ============================================================================================
# submit
# ============================================================================================

_FINAL = {"succeeded", "failed", "cancelled"}


def _summary(record: dict[str, Any]) -> str:
    output = record.get("output") or {}
    if record.get("state") == "succeeded":
        return str(output.get("root_layer", ""))
    codes = sorted({i["code"] for i in record.get("issues", []) if i.get("severity") == "error"})
    return ",".join(codes)


def _wait(submitter: Submitter, jobs_: dict[str, str], timeout: float) -> dict[str, dict[str, Any]]:
    """Poll until every job ended; a progress display on stderr. Returns id -> final record."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    final: dict[str, dict[str, Any]] = {}
    deadline = time.monotonic() + timeout
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[stage]}"),
                  TimeElapsedColumn(), console=err_console, transient=True) as progress:
        bars = {job_id: progress.add_task(name, total=1.0, stage="queued")
                for job_id, name in jobs_.items()}
        while len(final) < len(jobs_) and time.monotonic() < deadline:
            for job_id in jobs_:
                if job_id in final:
                    continue
                try:
                    record = submitter.get(job_id)
                except Exception:  # the API or Redis is briefly away: try again next round
                    continue
                if record is None:
                    continue
                stage = record.get("progress", {}).get("stage", "")
                fraction = float(record.get("progress", {}).get("fraction", 0.0))
                progress.update(bars[job_id], completed=fraction,
                                stage=f"{record.get('state')} {stage}")
                if record.get("state") in _FINAL:
                    final[job_id] = record
            time.sleep(0.2)
    return final


def submit_command(
    files: Annotated[list[Path], typer.Argument(help="Rig files to check in")],
    wait: Annotated[bool, typer.Option("--wait", help="Wait for each job; print its final "
                                       "state; exit 1 if any failed")] = False,
    api: Annotated[str | None, typer.Option("--api", help="API base URL (default "
                   "$CAPFIT_API_URL; without one, submit straight to the broker)")] = None,
    token: Annotated[str | None, typer.Option("--token", help="Bearer token (default "
                     "$CAPFIT_API_TOKEN)")] = None,
    broker: Annotated[bool, typer.Option("--broker", help="Submit straight to the broker even "
                                         "if an API URL is configured")] = False,
    by_path: Annotated[bool, typer.Option("--by-path", help="API mode: send the path (must be "
                                          "inside the server's asset roots) instead of "
                                          "uploading the file")] = False,
    profile: Annotated[str, typer.Option("--profile")] = "auto",
    overrides: Annotated[Path | None, typer.Option("--overrides", help="Overrides file "
                         "(JSON/YAML), sent inline")] = None,
    bake: Annotated[bool, typer.Option("--bake")] = False,
    physics: Annotated[str, typer.Option("--physics")] = "kinematic",
    max_influences: Annotated[int, typer.Option("-k", "--max-influences")] = 4,
    clip: Annotated[str | None, typer.Option("--clip", help="The default clip by name "
                    "(default: the file's active clip, else the one with the most "
                    "motion)")] = None,
    timeout: Annotated[float, typer.Option("--timeout", help="--wait gives up after this "
                                           "many seconds")] = 3600.0,
) -> None:
    """Check in rig files; prints 'job-id<TAB>state<TAB>file' per file."""

    def body() -> int:
        submitter = _make_submitter(api, token, broker, by_path, profile, overrides, bake,
                                    physics, max_influences, "cli", clip)
        failed = 0
        submitted: dict[str, str] = {}
        for path in files:
            try:
                record = submitter.submit(path)
            except (ApiError, CapfitError) as err:
                print_issues([err.issue])
                failed += 1
                continue
            submitted[record["id"]] = path.name
            typer.echo(f"{record['id']}\t{record['state']}\t{path}")
        if wait and submitted:
            final = _wait(submitter, submitted, timeout)
            for job_id, name in submitted.items():
                ended = final.get(job_id)
                state = ended["state"] if ended else "timeout"
                typer.echo(f"{job_id}\t{state}\t{name}\t{_summary(ended) if ended else ''}")
                if state != "succeeded":
                    failed += 1
        return EXIT_ERROR if failed else 0

    run_guarded(body)


# ============================================================================================
# watch: a check-in drop folder
# ============================================================================================


def _open_for_writing(path: Path) -> bool:
    """True when a process (that we may inspect) holds ``path`` open for writing (Linux)."""
    proc = Path("/proc")
    if not proc.is_dir():
        return False
    target = str(path.resolve())
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        fd_dir = pid_dir / "fd"
        try:
            fds = list(fd_dir.iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(fd) != target:
                    continue
                flags = (pid_dir / "fdinfo" / fd.name).read_text().split("flags:")[1].split()[0]
            except (OSError, IndexError):
                continue
            if int(flags, 8) & (os.O_WRONLY | os.O_RDWR):
                return True
    return False


class DropFolder:
    """Submits each new file of a folder once it is completely written, never twice.

    A file is complete when its size and mtime have not changed for ``settle`` seconds and no
    process has it open for writing. What was submitted is persisted (``state_path``, written
    atomically) *before* the submission and again after it, keyed by the file's path and
    sha256: a restart resubmits nothing it already submitted (an interrupted submission is
    repeated, which the content-keyed deduplication turns into the same job), and a file
    rewritten with new content is a new check-in.
    """

    def __init__(self, folder: Path, submit: Callable[[Path], dict[str, Any]],
                 state_path: Path | None = None, settle: float = 2.0,
                 log: Callable[[str], None] = lambda _: None) -> None:
        from worker.exchange import supported_suffixes

        self.folder = folder.resolve()
        self.submit_fn = submit
        self.state_path = state_path or self.folder / WATCH_STATE_FILE
        self.settle = settle
        self.log = log
        self.suffixes = {"." + s for s in supported_suffixes()}
        self.seen: dict[str, tuple[tuple[int, int], float]] = {}
        self.state = self._load()

    def _load(self) -> dict[str, Any]:
        try:
            doc = json.loads(self.state_path.read_text(encoding="utf-8"))
            if doc.get("schema_version") == WATCH_SCHEMA:
                return dict(doc)
        except (OSError, ValueError):
            pass
        return {"schema_version": WATCH_SCHEMA, "folder": str(self.folder), "files": {}}

    def _save(self) -> None:
        from worker.files import atomic_write

        atomic_write(self.state_path, json.dumps(self.state, indent=2, sort_keys=True) + "\n")

    def candidates(self) -> list[Path]:
        found = []
        for path in sorted(self.folder.rglob("*")):
            rel = path.relative_to(self.folder)
            if any(part.startswith(".") for part in rel.parts):
                continue
            if path.name.endswith(_TEMP_SUFFIXES) or path.suffix.lower() not in self.suffixes:
                continue
            if path.is_file():
                found.append(path)
        return found

    def poll(self, now: float | None = None) -> list[tuple[Path, dict[str, Any]]]:
        """One scan; returns the (file, job record) pairs submitted by it."""
        from worker.jobs.intake import sha256_file

        now = time.monotonic() if now is None else now
        files: dict[str, Any] = self.state["files"]
        done = []
        for rel, entry in list(files.items()):  # interrupted before the job id was saved
            if entry.get("state") == "pending" and (self.folder / rel).is_file():
                done += self._submit(self.folder / rel, rel, entry)
        for path in self.candidates():
            rel = path.relative_to(self.folder).as_posix()
            try:
                st = path.stat()
            except OSError:
                continue
            signature = (st.st_size, st.st_mtime_ns)
            previous = self.seen.get(rel)
            if previous is None or previous[0] != signature:
                self.seen[rel] = (signature, now)
                continue
            entry = files.get(rel)
            if entry and (entry.get("size"), entry.get("mtime_ns")) == signature:
                continue  # already handled in this form
            if now - previous[1] < self.settle or st.st_size == 0 or _open_for_writing(path):
                continue
            sha = sha256_file(path)
            if entry and entry.get("sha256") == sha:
                entry.update(size=st.st_size, mtime_ns=st.st_mtime_ns)  # touched, same content
                self._save()
                continue
            entry = {"sha256": sha, "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                     "state": "pending", "job_id": None}
            files[rel] = entry
            self._save()
            done += self._submit(path, rel, entry)
        return done

    def _submit(self, path: Path, rel: str, entry: dict[str, Any]
                ) -> list[tuple[Path, dict[str, Any]]]:
        try:
            record = self.submit_fn(path)
        except (ApiError, CapfitError) as err:
            item = err.issue
            transient = item.code in ("JOB_UNAVAILABLE", "JOB_STORAGE")
            entry.update(state="pending" if transient else "refused", error=item.line())
            self._save()
            self.log(f"{rel}: {item.line()}")
            return []
        entry.update(state="submitted", job_id=record["id"], error=None,
                     submitted_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        self._save()
        self.log(f"{record['id']}\t{record['state']}\t{rel}")
        return [(path, record)]


def watch_command(
    folder: Annotated[Path, typer.Argument(help="The drop folder to watch")],
    api: Annotated[str | None, typer.Option("--api")] = None,
    token: Annotated[str | None, typer.Option("--token")] = None,
    broker: Annotated[bool, typer.Option("--broker")] = False,
    by_path: Annotated[bool, typer.Option("--by-path")] = False,
    profile: Annotated[str, typer.Option("--profile")] = "auto",
    settle: Annotated[float, typer.Option("--settle", help="Seconds a file must stay unchanged "
                                          "before it counts as completely written")] = 2.0,
    interval: Annotated[float, typer.Option("--interval", help="Seconds between scans")] = 1.0,
    state_file: Annotated[Path | None, typer.Option("--state", help="Where submitted files are "
                          f"remembered (default DIR/{WATCH_STATE_FILE})")] = None,
    once: Annotated[bool, typer.Option("--once", help="Scan until nothing is settling, then "
                                       "exit")] = False,
) -> None:
    """Watch a drop folder: check in each new rig file once it is completely written.

    Uploads (with an API) leave out overrides files beside the rigs; --by-path keeps them.
    """

    def body() -> int:
        if not folder.is_dir():
            print_issues([issue("JOB_BAD_REQUEST", detail=f"{folder} is not a folder")])
            return EXIT_USAGE
        submitter = _make_submitter(api, token, broker, by_path, profile, None, False,
                                    "kinematic", 4, "watch")
        drop = DropFolder(folder, submitter.submit, state_file, settle,
                          log=lambda line: typer.echo(line))
        while True:
            drop.poll()
            if once and all(rel in drop.state["files"] for rel in drop.seen):
                return 0
            time.sleep(interval)

    run_guarded(body)


# ============================================================================================
# schemas, reindex
# ============================================================================================


def schemas_command(
    check: Annotated[bool, typer.Option("--check", help="Only compare; exit 1 if a file is "
                                        "stale")] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Folder (default: the repository's "
                   "schemas/)")] = None,
) -> None:
    """Write (or --check) schemas/*.schema.json and schemas/ISSUES.md from the code."""

    def body() -> int:
        from worker.contracts import export

        folder = out or export.SCHEMA_DIR
        if check:
            stale = export.stale_files(folder)
            for name in stale:
                err_console.print(f"stale: {folder / name} (run `capfit schemas`)", markup=False)
            return EXIT_ERROR if stale else 0
        for name in export.write_all(folder):
            typer.echo(f"wrote {folder / name}")
        return 0

    run_guarded(body)


def reindex_command(
    requeue: Annotated[bool, typer.Option("--requeue/--no-requeue", help="Queue again the jobs "
                                          "whose record says queued or running")] = True,
) -> None:
    """Rebuild the Redis job index from the records and reports under CAPFIT_OUTPUT_ROOT."""

    def body() -> int:
        from worker.celery_app import enqueuer
        from worker.config import load_settings
        from worker.jobs.reindex import rebuild_index
        from worker.jobs.store import store_for

        settings = load_settings()
        store = store_for(settings)
        report = rebuild_index(settings, store,
                               enqueuer(_celery(), settings) if requeue else None)
        typer.echo(f"restored {report.restored}, requeued {report.requeued}, synthesized "
                   f"{report.synthesized}, unchanged {report.unchanged}, migrated "
                   f"{report.migrated}, errors "
                   f"{len(report.errors)}")
        for line in report.errors:
            err_console.print(line, markup=False)
        return EXIT_ERROR if report.errors else 0

    run_guarded(body)


def sweep_command() -> None:
    """Queue again the jobs no worker will finish: ``running`` with a lapsed lease, ``queued``
    with no message (workers run this every CAPFIT_SWEEP_INTERVAL seconds by themselves)."""

    def body() -> int:
        from worker.celery_app import enqueuer, make_celery
        from worker.config import load_settings
        from worker.jobs.sweeper import sweep_once

        settings = load_settings()
        report = sweep_once(settings, enqueuer(make_celery(settings), settings))
        typer.echo(report.line())
        for job_id in report.requeued:
            typer.echo(f"requeued {job_id}")
        return 0

    run_guarded(body)


def register(app: typer.Typer) -> None:
    app.command("worker")(worker_command)
    app.command("serve")(serve_command)
    app.command("submit")(submit_command)
    app.command("watch")(watch_command)
    app.command("schemas")(schemas_command)
    app.command("reindex")(reindex_command)
    app.command("sweep")(sweep_command)

