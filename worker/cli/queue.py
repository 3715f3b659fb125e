"""Queue commands: ``capfit worker``, ``serve``, ``submit``, ``schemas``, ``reindex``, ``sweep``.

``submit`` talks to the check-in API when ``--api`` / ``$CAPFIT_API_URL`` is set, otherwise
straight to the broker (the same :func:`worker.jobs.submit` the API calls; see
:mod:`worker.cli.client`). Each command loads Celery, uvicorn or Redis only when it runs.
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from worker.cli.client import ApiError, Submitter, celery_app, make_submitter
from worker.cli.reporting import EXIT_ERROR, err_console, print_issues, run_guarded
from worker.config import load_settings
from worker.issues import CapfitError
from worker.logs import configure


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
        from worker.queue.main import app  # Celery: only for the worker itself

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
        # FastAPI and uvicorn: only for the server itself.
        import uvicorn

        from worker.api import create_app  # FastAPI: only for the server itself

        # A service: JSON lines; uvicorn's own loggers (errors, access) propagate to them.
        configure("json", log_level)
        app = create_app(insecure=insecure_dev)
        if insecure_dev and not app.state.settings.api_token:
            err_console.print("WARNING: --insecure-dev: writes are not authenticated",
                              style="bold yellow")
        uvicorn.run(app, host=host, port=port, log_level=log_level, log_config=None)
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
    # rich's progress display: only while waiting.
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
                except Exception:  # noqa: BLE001 - a status poll that fails is retried on the next round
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
        submitter = make_submitter(api, token, broker, by_path, profile, overrides, bake,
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
        from worker.contracts import export  # pydantic and every payload model: only here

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
        # Redis, pydantic and Celery: only for the rebuild.
        from worker.jobs.reindex import rebuild_index
        from worker.jobs.store import store_for
        from worker.queue.app import enqueuer  # Celery: only for the rebuild

        settings = load_settings()
        store = store_for(settings)
        report = rebuild_index(settings, store,
                                    enqueuer(celery_app(), settings) if requeue else None)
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
        # Redis and Celery: only for the sweep
        from worker.jobs.sweeper import sweep_once
        from worker.queue.sweeper import celery_enqueue

        settings = load_settings()
        report = sweep_once(settings, celery_enqueue(settings))
        typer.echo(report.line())
        for job_id in report.requeued:
            typer.echo(f"requeued {job_id}")
        return 0

    run_guarded(body)
