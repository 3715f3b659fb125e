"""Real services for the queue and API tests: a redis-server, ``capfit worker`` and ``capfit
serve`` subprocesses, and helpers to build inputs and compare asset folders.

Redis: ``$CAPFIT_TEST_REDIS_URL`` (``scripts/test.sh`` starts one) or a private
``redis-server`` on a free port, one for the session (the ``redis_base_url`` fixture of
``tests/conftest.py``); the tests skip with a reason only when neither is possible. Each test
module uses its own database number, queue names and folders.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import pytest

if TYPE_CHECKING:
    from worker.contracts.jobs import JobOutput, JobStatus

CAPFIT = str(Path(sys.executable).with_name("capfit"))
REDIS_SERVER = shutil.which("redis-server")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], Any], timeout: float = 30.0, interval: float = 0.05,
             what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


class RedisServer:
    """A private redis-server with AOF (``appendfsync always``) in its own folder.

    ``detach``: the server daemonizes (``--daemonize yes``), so it is no child of the test
    process: the session server must not show up in the tests that count their children.
    """

    def __init__(self, folder: Path, port: int | None = None, detach: bool = False) -> None:
        if REDIS_SERVER is None:
            pytest.skip("redis-server is not installed (apt-get install redis-server) and "
                        "CAPFIT_TEST_REDIS_URL is not set")
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self.detach = detach
        self.daemon_pid: int | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}"

    def start(self) -> RedisServer:
        log = (self.folder / "redis.log").open("ab")
        args = [str(REDIS_SERVER), "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                "--appendonly", "yes", "--appendfsync", "always", "--dir", str(self.folder),
                "--protected-mode", "no"]
        pidfile = self.folder / "redis.pid"
        if self.detach:
            args += ["--daemonize", "yes", "--pidfile", str(pidfile),
                     "--logfile", str(self.folder / "redis.log")]
        self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)
        if self.detach:
            assert self.proc.wait(15) == 0, "redis-server did not daemonize"
            self.proc = None
        import redis

        client = redis.Redis(port=self.port, socket_connect_timeout=0.5)

        def up() -> bool:
            try:
                return bool(client.ping())
            except redis.RedisError:
                assert self.detach or (self.proc is not None and self.proc.poll() is None), \
                    "redis-server died"
                return False

        wait_for(up, 15, what="redis-server")
        if self.detach:
            self.daemon_pid = int(pidfile.read_text())
        return self

    def stop(self) -> None:
        if self.daemon_pid is not None:
            try:
                os.kill(self.daemon_pid, signal.SIGTERM)  # redis flushes the AOF and exits
            except ProcessLookupError:
                pass
            wait_for(lambda: not Path(f"/proc/{self.daemon_pid}").exists(), 15,
                     what="redis-server to exit")
            self.daemon_pid = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: redis flushes the AOF and exits
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


@contextmanager
def redis_url(folder: Path, detach: bool = False) -> Iterator[str]:
    """The test Redis base URL (no database number); ``detach``: see :class:`RedisServer`."""
    given = os.environ.get("CAPFIT_TEST_REDIS_URL", "").strip()
    if given:
        yield given.rstrip("/").rsplit("/", 1)[0] if given.count("/") > 2 else given
        return
    server = RedisServer(folder, detach=detach).start()
    try:
        yield server.url
    finally:
        server.stop()


def flush_db(url: str) -> None:
    import redis

    redis.Redis.from_url(url).flushdb()


class Service:
    """A ``capfit`` subprocess (worker or API server) in its own process group."""

    def __init__(self, args: list[str], env: dict[str, str], log: Path,
                 program: list[str] | None = None) -> None:
        self.args = args
        # The installed console script, or another command (``python -m worker`` runs the
        # checkout first on PYTHONPATH, whatever entry point the script was made for).
        self.program = program or [CAPFIT]
        self.env = env
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_offset = 0

    def start(self) -> Self:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        handle = self.log.open("ab")
        self.log_offset = handle.tell()  # what this run writes comes after
        self.proc = subprocess.Popen([*self.program, *self.args], env=self.env, stdout=handle,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        return self

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 20.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.proc = None


def stop_all(services: Sequence[Service]) -> None:
    """SIGTERM every service at once, then wait for each (warm shutdowns overlap)."""
    for service in services:
        if service.alive():
            assert service.proc is not None
            service.proc.send_signal(signal.SIGTERM)
    for service in services:
        service.stop()


class Worker(Service):
    def __init__(self, env: dict[str, str], name: str, log: Path, concurrency: int = 1,
                 program: list[str] | None = None) -> None:
        super().__init__(["worker", "-c", str(concurrency), "-n", f"{name}@%h", "-l", "INFO"],
                         env, log, program)
        self.name = name

    def wait_ready(self, timeout: float = 60.0) -> Worker:
        def ready() -> bool:
            assert self.alive(), f"worker {self.name} exited:\n{self.text()[-3000:]}"
            return " ready." in self.text()[self.log_offset:]

        wait_for(ready, timeout, what=f"worker {self.name}")
        return self

    def pool_pids(self) -> list[int]:
        """The pool processes (not the sweeper, the worker's other child)."""
        assert self.proc is not None
        return [pid for pid in children_of(self.proc.pid) if not _is_sweeper(pid)]

    def sweeper_pids(self) -> list[int]:
        assert self.proc is not None
        return [pid for pid in children_of(self.proc.pid) if _is_sweeper(pid)]


def runs_module(pid: int, module: str) -> bool:
    """Whether process ``pid`` was started as ``python -m <module>``."""
    try:
        return module.encode() in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _is_sweeper(pid: int) -> bool:
    return runs_module(pid, "worker.queue.sweeper")


class ApiServer(Service):
    def __init__(self, env: dict[str, str], log: Path, port: int | None = None,
                 extra: list[str] | None = None) -> None:
        self.port = port or free_port()
        super().__init__(["serve", "--host", "127.0.0.1", "--port", str(self.port),
                          *(extra or [])], env, log)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def wait_ready(self, timeout: float = 30.0) -> ApiServer:
        import httpx

        def ready() -> bool:
            assert self.alive(), f"API server exited:\n{self.text()[-3000:]}"
            try:
                return httpx.get(self.url + "/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, timeout, what="API server")
        return self


def children_of(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        found += [int(x) for x in task.read_text().split()]
    return found


# --------------------------------------------------------------------------------------------
# Inputs and comparisons
# --------------------------------------------------------------------------------------------


def synthetic(folder: Path, name: str, suffix: str = ".usda", **kwargs: Any) -> Path:
    """``make_humanoid(**kwargs)`` as ``folder/<name><suffix>``, written unless it is there."""
    from tests.rigs import write_humanoid_usd  # pxr and the synthetic rig: only when asked

    path = folder / f"{name}{suffix}"
    if not path.exists():
        write_humanoid_usd(path, **kwargs)
    return path


def output_of(status: JobStatus) -> JobOutput:
    """The output of a job that has one (a succeeded or failed fit), failing the test if not."""
    assert status.output is not None, f"job {status.id} has no output: {status.state}"
    return status.output


VOLATILE_REPORT_KEYS = ("created_at", "timings")


def comparable_report(folder: Path) -> dict[str, Any]:
    """``report.json`` without timestamps and timings, output paths relative to the folder."""
    report = json.loads((folder / "report.json").read_text())
    for key in VOLATILE_REPORT_KEYS:
        report.pop(key, None)
    outputs = report["outputs"]
    folder = outputs["folder"]
    for key, value in list(outputs.items()):
        if isinstance(value, str):
            outputs[key] = os.path.relpath(value, folder)
        elif isinstance(value, dict):
            outputs[key] = {k: os.path.relpath(v, folder) for k, v in value.items()}
    return report


def assert_same_asset(a: Path, b: Path) -> None:
    """Two asset folders hold the same files; layers byte for byte, reports minus volatile
    fields."""
    files_a = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file())
    assert files_a == files_b, f"{a} and {b} differ in files"
    for rel in files_a:
        if rel == "report.json":
            continue
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), f"{rel} differs: {a} vs {b}"
    assert comparable_report(a) == comparable_report(b)


def cli_fit(input_path: Path, out: Path, *args: str) -> Path:
    """``capfit fit INPUT -o OUT`` through the real CLI command (in-process)."""
    from typer.testing import CliRunner

    from worker.cli.main import app

    result = CliRunner().invoke(app, ["fit", str(input_path), "-o", str(out), "-q", *args])
    assert result.exit_code in (0, 1), result.output
    return out / input_path.stem


@contextmanager
def fitted_behind_api(env: dict[str, str], name: str, logs: Path, rig: Path,
                      headers: dict[str, str]) -> Iterator[tuple[ApiServer, dict[str, Any]]]:
    """A worker and ``capfit serve`` on ``env``, one job of ``rig`` checked in through the API
    and finished: yields the server and the job's record (as the API returns it)."""
    import httpx

    worker = Worker(env, name, logs / "worker.log").start()
    server = ApiServer(env, logs / "api.log").start()
    try:
        worker.wait_ready()
        server.wait_ready()
        r = httpx.post(server.url + "/v1/jobs", json={"input": str(rig)}, headers=headers)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]

        def ended() -> dict[str, Any] | None:
            doc: dict[str, Any] = httpx.get(f"{server.url}/v1/jobs/{job_id}").json()
            return doc if doc["state"] in ("succeeded", "failed") else None

        job = wait_for(ended, 120, interval=0.2, what="the fit")
        assert job["state"] == "succeeded", job["issues"]
        yield server, job
    finally:
        stop_all([server, worker])
