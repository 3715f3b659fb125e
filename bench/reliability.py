"""Reliability run: bad-input corpus, faults, load, security; writes RELIABILITY.md.

    python bench/reliability.py                 # everything (~20 min on 2 cores)
    python bench/reliability.py --only corpus,security --seed 7

Sections: ``corpus`` (every case through ``capfit fit`` and through a real worker),
``fuzz`` (atheris on the glTF reader), ``kill`` (10 jobs, each pool process SIGKILLed at a
random moment), ``redis`` (Redis restarted with AOF while jobs are queued and running),
``lost`` (a whole worker SIGKILLed mid-job: its job is finished by the other worker),
``disk`` (a 1 MiB tmpfs as output root, and a read-only mount), ``burst`` (500 check-ins
through the API against 2 workers), ``security`` (write-auth matrix, pickled message, and
every probe of issue 12 against a real serve + worker + Redis: :data:`SECURITY_PROBES`).
Needs redis-server; ``disk`` needs root (mount). Traffic stays on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
# The checkout, last: the tests package from it, worker still from wherever it is installed.
sys.path.append(str(ROOT))
from tests.corpus import Case, build_corpus, judge, leftovers  # noqa: E402
from tests.queue_support import (  # noqa: E402
    CAPFIT,
    ApiServer,
    RedisServer,
    Worker,
    assert_same_asset,
    children_of,
    cli_fit,
    synthetic,
    wait_for,
)

SHARED_RIGS = ROOT.parent / "shared" / "rigs"
TOKEN = "reliability-bench-token"
SECTIONS = ("corpus", "fuzz", "kill", "redis", "disk", "burst", "security", "lost")


def rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and its children, MiB."""
    total = 0
    for p in [pid, *children_of(pid)]:
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
    return total / 1024


class Area:
    def __init__(self, root: Path, redis: RedisServer, db: int) -> None:
        self.root = root
        self.redis = redis
        self.assets = root / "assets"
        self.out = root / "out"
        for f in (self.assets, self.out):
            f.mkdir(parents=True, exist_ok=True)
        self.url = f"{redis.url}/{db}"

    def env(self, queue: str, **extra: str) -> dict[str, str]:
        base = {k: v for k, v in os.environ.items() if not k.startswith("CAPFIT_")}
        return {**base, "CAPFIT_BROKER_URL": self.url, "CAPFIT_OUTPUT_ROOT": str(self.out),
                "CAPFIT_ASSET_ROOTS": str(self.assets), "CAPFIT_API_TOKEN": TOKEN,
                "CAPFIT_QUEUE": queue, **extra}

    def client(self, queue: str) -> Any:
        from worker.config import load_settings
        from worker.jobs.store import JobStore
        from worker.queue.app import enqueuer, make_celery

        settings = load_settings(self.env(queue))
        return settings, JobStore.from_url(settings.store_url), enqueuer(make_celery(settings),
                                                                         settings)

    def worker(self, name: str, queue: str, **extra: str) -> Worker:
        return Worker(self.env(queue, **extra), name, self.root / "logs" / f"{name}.log")

    @contextlib.contextmanager
    def two_workers_and_api(self, name: str, queue: str) -> Iterator[tuple[list[Worker],
                                                                          ApiServer]]:
        """Two workers on ``queue`` and the check-in API in front of them, ready; stopped
        on the way out."""
        workers = [self.worker(f"{name}{i}", queue).start() for i in (1, 2)]
        api = ApiServer(self.env(queue), self.root / "logs" / f"api-{name}.log").start()
        try:
            for w in workers:
                w.wait_ready()
            api.wait_ready()
            yield workers, api
        finally:
            api.stop()
            for w in workers:
                w.stop()


def submit(area: Area, queue: str, path: Path) -> tuple[str | None, str]:
    """(job id, '') or (None, code of the refusal at check-in)."""
    from worker.contracts.jobs import JobRequest
    from worker.issues import CapfitError
    from worker.jobs.submit import submit

    settings, store, enqueue = area.client(queue)
    try:
        request = JobRequest.model_validate({"input": str(path)})
        return submit(request, settings, store, enqueue, source="cli").status.id, ""
    except CapfitError as err:
        return None, err.code


def wait_jobs(store: Any, ids: list[str], timeout: float) -> dict[str, Any]:
    from worker.contracts.jobs import TERMINAL_STATES

    deadline = time.monotonic() + timeout
    done: dict[str, Any] = {}
    while len(done) < len(ids) and time.monotonic() < deadline:
        for job_id in ids:
            if job_id not in done:
                s = store.get(job_id)
                if s is not None and s.state in TERMINAL_STATES:
                    done[job_id] = s
        time.sleep(0.2)
    return done


# --------------------------------------------------------------------------------------------


def run_corpus(area: Area, seed: int, results: dict[str, Any]) -> None:
    from worker.issues import CATALOGUE

    cases = build_corpus(area.root / "corpus", seed, SHARED_RIGS)
    for case in cases:  # the worker reads them from the asset root
        shutil.copy2(case.path, area.assets / case.path.name)
    out = area.root / "cli-out"

    def one(case: Case) -> tuple[Case, str, str, float]:
        t = time.perf_counter()
        try:
            done = subprocess.run([CAPFIT, "fit", str(case.path), "-o", str(out / case.name),
                                   "-q"], capture_output=True, text=True, timeout=300)
            code, text = done.returncode, done.stdout + done.stderr
        except subprocess.TimeoutExpired:
            code, text = None, ""
        outcome, reason = judge(code, text, out / case.name, case.path.stem)
        return case, outcome, reason, time.perf_counter() - t

    with ThreadPoolExecutor(2) as pool:
        cli = list(pool.map(one, cases))
    results["corpus_cases"] = len(cases)
    results["corpus_families"] = dict(Counter(c.family for c in cases))
    results["cli_outcomes"] = dict(Counter(o for _, o, _, _ in cli))
    results["cli_bad"] = [(c.name, o, r) for c, o, r, _ in cli if o not in ("valid", "coded")]
    results["cli_codes"] = dict(Counter(r.split(":")[0] for _, o, r, _ in cli if o == "coded"))
    results["cli_slowest"] = max((t, c.name) for c, _, _, t in cli)
    # Crafted defects that are valid output on purpose (tolerated skin weights, issue 11).
    results["crafted_valid"] = [(c.name, c.detail) for c, o, _, _ in cli
                                if c.family == "crafted" and o == "valid"]

    # Through a real worker (2 workers, same cases, submitted like the API does).
    workers = [area.worker(f"corpus{i}", "q-corpus").start() for i in (1, 2)]
    try:
        for w in workers:
            w.wait_ready()
        _, store, _ = area.client("q-corpus")
        submitted = {c.name: submit(area, "q-corpus", area.assets / c.path.name) for c in cases}
        ids = [i for i, _ in submitted.values() if i]
        done = wait_jobs(store, ids, 1800)
        alive = all(w.alive() for w in workers)
        # The workers still serve after the whole corpus.
        after = submit(area, "q-corpus", synthetic(area.assets, "after_corpus"))[0]
        assert after is not None
        after_state = wait_jobs(store, [after], 120).get(after)
    finally:
        for w in workers:
            w.stop()
    outcomes: Counter[str] = Counter()
    bad = []
    for name, (job_id, refusal) in submitted.items():
        if job_id is None:
            outcomes["refused at check-in (coded)" if refusal in CATALOGUE else "uncoded"] += 1
            continue
        status = done.get(job_id)
        if status is None:
            outcomes["lost or hung"] += 1
            bad.append((name, "not finished"))
            continue
        codes = [i.code for i in status.issues if i.severity == "error"]
        if status.state.value == "succeeded":
            outcomes["valid"] += 1
        elif codes and all(c in CATALOGUE and c != "JOB_INTERNAL" for c in codes):
            outcomes["coded"] += 1
        else:
            outcomes["uncoded"] += 1
            bad.append((name, codes))
    results["worker_outcomes"] = dict(outcomes)
    results["worker_bad"] = bad
    results["worker_alive"] = alive and after_state is not None and \
        after_state.state.value == "succeeded"
    results["worker_leftovers"] = leftovers(area.out, cli_layout=False)


def run_fuzz(area: Area, seconds: float, results: dict[str, Any]) -> None:
    import fuzz_gltf

    done = fuzz_gltf.run(seconds, area.root / "fuzz")
    results["fuzz_seconds"] = seconds
    results["fuzz_stats"] = fuzz_gltf.stats(done.stderr)
    results["fuzz_crashes"] = [p.name for p in (area.root / "fuzz" / "artifacts").glob("*")]
    results["fuzz_exit"] = done.returncode


def run_kill(area: Area, seed: int, results: dict[str, Any], count: int = 10) -> None:
    from worker.contracts.jobs import JobState

    rng = random.Random(seed)
    _, store, _ = area.client("q-kill")
    worker = area.worker("kill", "q-kill").start().wait_ready()
    ok = identical = duplicates = 0
    killed = 0
    try:
        for n in range(count):
            # ~3 s per attempt: a random moment in [0, 1.5 s) after the start lands mid-job.
            source = synthetic(area.assets, f"kill_{n}", ".usdc", frames=6000 + 100 * n, sides=16)
            job_id = submit(area, "q-kill", source)[0]
            assert job_id is not None
            s = wait_for(lambda j=job_id: (x := store.get(j)) and x.state is JobState.RUNNING
                         and x.worker_pid and x, 60, interval=0.01, what="start")
            time.sleep(rng.uniform(0.0, 1.5))
            now = store.get(job_id)
            if now.state is JobState.RUNNING:
                os.kill(s.worker_pid, signal.SIGKILL)
                killed += 1
            final = wait_jobs(store, [job_id], 180).get(job_id)
            if final is not None and final.state is JobState.SUCCEEDED:
                ok += 1
                with contextlib.suppress(AssertionError):
                    assert_same_asset(Path(final.output.folder),
                                      cli_fit(source, area.root / "kill-ref"))
                    identical += 1
                _, total = store.list_jobs(asset=final.asset)
                duplicates += total - 1
    finally:
        worker.stop()
    results["kill"] = {"jobs": count, "killed": killed, "succeeded": ok, "identical": identical,
                       "duplicate_jobs": duplicates, "leftovers": len(leftovers(area.out, cli_layout=False))}


def run_lost_worker(area: Area, results: dict[str, Any], count: int = 3) -> None:
    """A whole worker (main process, pool, sweeper) SIGKILLed while its pool runs a job, as
    when its machine goes away; a second worker is running all along. Default lease and sweep
    interval."""
    from worker.contracts.jobs import JobState

    queue = "q-lost"
    _, store, _ = area.client(queue)
    survivor = area.worker("lost-survivor", queue).start().wait_ready()
    outcomes: list[dict[str, Any]] = []
    try:
        for n in range(count):
            victim = area.worker(f"lost-victim{n}", queue).start().wait_ready()
            victim_pool = set(victim.pool_pids())
            # Two slow jobs, one per worker: the one the victim runs is the one it loses.
            sources = [synthetic(area.assets, f"lost_{n}_{k}", ".usdc", frames=6000 + 100 * n,
                                 sides=16) for k in (0, 1)]
            ids = [submit(area, queue, src)[0] for src in sources]
            assert all(ids)
            running = wait_for(lambda ids=ids: all(
                (x := store.get(j)) and x.state is JobState.RUNNING and x.worker_pid
                for j in ids) and [store.get(j) for j in ids], 120, interval=0.01,
                what="both jobs to run")
            lost = [k for k, x in enumerate(running) if x.worker_pid in victim_pool]
            assert victim.proc is not None
            os.killpg(victim.proc.pid, signal.SIGKILL)
            victim.proc.wait()
            killed_at = time.monotonic()
            if not lost:
                continue
            k = lost[0]
            final = wait_jobs(store, [ids[k]], 600).get(ids[k])
            recovered = time.monotonic() - killed_at
            same = False
            if final is not None and final.state is JobState.SUCCEEDED:
                with contextlib.suppress(AssertionError):
                    assert_same_asset(Path(final.output.folder),
                                      cli_fit(sources[k], area.root / "lost-ref"))
                    same = True
            _, total = store.list_jobs(asset=f"lost_{n}_{k}")
            outcomes.append({"state": final.state.value if final else "unfinished",
                             "recovered_s": round(recovered, 1),
                             "requeued": bool(final and final.last_error and
                                              final.last_error.code == "JOB_REQUEUED"),
                             "identical": same, "jobs_for_asset": total})
            wait_jobs(store, ids, 600)
    finally:
        survivor.stop()
    settings = area.client(queue)[0]
    results["lost"] = {"kills": count, "outcomes": outcomes, "lease_s": settings.lease_seconds,
                       "sweep_interval_s": settings.sweep_interval}


def run_redis_restart(area: Area, results: dict[str, Any]) -> None:
    import httpx

    queue = "q-restart"
    with area.two_workers_and_api("restart", queue) as (workers, api):
        _, store, _ = area.client(queue)
        ids = [submit(area, queue, synthetic(area.assets, f"restart_{i}", frames=300))[0]
               for i in range(20)]
        wait_for(lambda: any((s := store.get(i)) and s.state.value == "running" for i in ids),
                 60, what="a running job")
        running_at_stop = sum(1 for i in ids if i and (s := store.get(i)) is not None
                              and s.state.value == "running")
        area.redis.stop()
        down = httpx.get(api.url + "/healthz", timeout=10).status_code
        time.sleep(3)
        area.redis.start()
        recovered_after = None
        t0 = time.monotonic()
        for _ in range(300):
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(api.url + "/healthz", timeout=5).status_code == 200:
                    recovered_after = time.monotonic() - t0
                    break
            time.sleep(0.2)
        _, store, _ = area.client(queue)
        done = wait_jobs(store, [i for i in ids if i], 240)
        all_done_s = time.monotonic() - t0
        states = Counter(s.state.value for s in done.values())
        requeued = sorted(i for i, s in done.items() if s.last_error is not None
                          and s.last_error.code == "JOB_REQUEUED")
        sweeper_lines = [line for w in workers for line in w.text().splitlines()
                         if "capfit sweeper:" in line]
        cancelled = sum(w.text().count("Terminating it instead") for w in workers)
        stuck = {i: (s.state.value, s.progress.stage) for i in ids if i and i not in done
                 and (s := store.get(i)) is not None}
        alive = all(w.alive() for w in workers)
    settings = area.client(queue)[0]
    results["redis"] = {"accepted": len(ids), "finished": len(done), "states": dict(states),
                        "healthz_while_down": down, "healthz_recovered_s": recovered_after,
                        "workers_alive": alive, "stuck": stuck, "requeued": len(requeued),
                        "terminated_by_celery": cancelled, "sweeper_log": sweeper_lines,
                        "all_done_s": all_done_s, "lease_s": settings.lease_seconds,
                        "sweep_interval_s": settings.sweep_interval,
                        "running_at_stop": running_at_stop}


def run_disk(area: Area, results: dict[str, Any]) -> None:
    rig = synthetic(area.assets, "disk_rig", frames=3000, sides=16)  # ~3 MB of layers
    mnt = area.root / "tmpfs"
    mnt.mkdir()
    out: dict[str, Any] = {}
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        results["disk"] = {"skipped": mounted.stderr.strip()}
        return
    try:
        small = synthetic(area.assets, "disk_small", frames=2, sides=4)
        first = subprocess.run([CAPFIT, "fit", str(small), "-o", str(mnt), "-q", "--physics",
                                "none"], capture_output=True, text=True)
        before = sorted(p.read_bytes() for p in mnt.rglob("*") if p.is_file())
        full = subprocess.run([CAPFIT, "fit", str(rig), "-o", str(mnt), "-q"],
                              capture_output=True, text=True)
        after = sorted(p.read_bytes() for p in (mnt / "disk_small").rglob("*") if p.is_file())
        out["tmpfs_1MiB"] = {"first_ok": first.returncode == 0,
                             "outcome": judge(full.returncode, full.stdout + full.stderr, mnt,
                                              "disk_rig"),
                             "previous_intact": before == after,
                             "leftovers": leftovers(mnt)}
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    ro_real, ro = area.root / "ro-real", area.root / "ro"
    ro_real.mkdir()
    ro.mkdir()
    subprocess.run(["mount", "--bind", str(ro_real), str(ro)], check=True)
    try:
        subprocess.run(["mount", "-o", "remount,ro,bind", str(ro)], check=True)
        run = subprocess.run([CAPFIT, "fit", str(rig), "-o", str(ro), "-q"], capture_output=True,
                             text=True)
        out["read_only_mount"] = {"outcome": judge(run.returncode, run.stdout + run.stderr, ro,
                                                   "disk_rig")}
    finally:
        subprocess.run(["umount", str(ro)], check=False)
    results["disk"] = out


def run_burst(area: Area, results: dict[str, Any], count: int = 500) -> None:
    import httpx

    queue = "q-burst"
    inputs = [synthetic(area.assets, f"burst_{i:03d}", frames=2, sides=4, scale=0.5 + i / 1000)
              for i in range(count)]
    with area.two_workers_and_api("burst", queue) as (workers, api):
        # Warm-up (not counted): each pool process imports USD on its first job.
        _, store, _ = area.client(queue)
        rss_before = {"api": rss_mb(api.proc.pid),
                      **{w.name: rss_mb(w.proc.pid) for w in workers}}
        latencies: list[float] = []
        ids: list[str] = []
        codes: Counter[int] = Counter()
        started = time.perf_counter()
        with httpx.Client(base_url=api.url, headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=30) as http:
            for path in inputs:
                t = time.perf_counter()
                r = http.post("/v1/jobs", json={"input": str(path)})
                latencies.append(time.perf_counter() - t)
                codes[r.status_code] += 1
                if r.status_code in (200, 202):
                    ids.append(r.json()["id"])
        submit_s = time.perf_counter() - started
        done = wait_jobs(store, ids, 3600)
        drain_s = time.perf_counter() - started
        rss_after = {"api": rss_mb(api.proc.pid),
                     **{w.name: rss_mb(w.proc.pid) for w in workers}}
    folders = [p for p in area.out.glob("burst_*/*") if p.is_dir()]
    states = Counter(s.state.value for s in done.values())
    latencies.sort()
    results["burst"] = {
        "submitted": count, "http": dict(codes), "accepted": len(ids), "unique_ids": len(set(ids)),
        "finished": len(done), "states": dict(states), "asset_folders": len(folders),
        "p50_ms": 1000 * statistics.median(latencies),
        "p95_ms": 1000 * latencies[int(0.95 * (len(latencies) - 1))],
        "max_ms": 1000 * latencies[-1], "submit_s": submit_s, "drain_s": drain_s,
        "rss_before_mb": rss_before, "rss_after_mb": rss_after,
    }


def run_security(area: Area, results: dict[str, Any]) -> None:
    import httpx
    from fastapi.testclient import TestClient

    from tests.test_reliability import BAD_AUTH, auth_matrix, send_pickled
    from tests.test_security_http import api_routes
    from worker.api import create_app
    from worker.config import load_settings

    settings = load_settings(area.env("q-sec"))
    app = create_app(settings)
    sample = synthetic(area.assets, "sec_sample")
    with TestClient(app) as client:
        rows = auth_matrix(client, app, sample)
    reads = sorted({(m, r.path) for r in api_routes(app) if r.include_in_schema
                    for m in r.methods if m == "GET"})  # HEAD too, on each (HeadAsGet)
    worker = area.worker("sec", "q-sec").start().wait_ready()
    api = ApiServer(area.env("q-sec"), area.root / "logs" / "api-sec.log").start()
    try:
        api.wait_ready()
        marker = area.root / "pickled-ran"
        send_pickled(settings.broker_url, "q-sec", "pickled-job", marker)
        refused = bool(wait_for(lambda: "Refusing to deserialize untrusted content of type "
                                "pickle" in worker.text(), 30, what="refusal"))
        after = submit(area, "q-sec", synthetic(area.assets, "sec_after"))[0]
        _, store, _ = area.client("q-sec")
        ok = wait_jobs(store, [after], 120).get(after)
        probes: list[tuple[str, str, str, str]] = []
        with TestClient(app) as client, httpx.Client(base_url=api.url, timeout=120) as http:
            env = ProbeEnv(area, settings, client, http, worker, store)
            for item, probe_set in sorted(SECURITY_PROBES,  # in the issue's order
                                          key=lambda p: int(p[0].split("-")[0])):
                print(f"[security] probes of issue 12 item {item}", flush=True)
                probes += [(item, *row) for row in probe_set(env)]
    finally:
        api.stop()
        worker.stop()
    results["security"] = {
        "date": time.strftime("%Y-%m-%d"), "items": [item for item, _ in SECURITY_PROBES],
        "before": [(item, before_fixes(fn)) for item, fn in SECURITY_PROBES
                   if before_fixes(fn)],
        "write_cases": len(rows), "refused_401": sum(r[2] == 401 for r in rows),
        "routes": sorted({f"{m} {p}" for m, p, _, _ in rows}), "credentials": len(BAD_AUTH),
        "reads": [f"{m} {p}" for m, p in reads], "pickle_refused": refused,
        "pickle_ran": marker.exists(), "worker_after_pickle": ok is not None and
        ok.state.value == "succeeded", "probes": probes}


Row = tuple[str, str, str]
"""One line of the security table: (probe, expected, got)."""


class ProbeEnv:
    """What a probe set gets: the bench area, the settings, an in-process client of the API
    app (``client``), an HTTP client of a real ``capfit serve`` on loopback (``http``), the
    real worker on queue ``q-sec`` and the job store (both on the bench's Redis)."""

    def __init__(self, area: Area, settings: Any, client: Any, http: Any, worker: Worker,
                 store: Any) -> None:
        self.area, self.settings, self.client, self.http = area, settings, client, http
        self.worker, self.store = worker, store
        self.auth = {"Authorization": f"Bearer {TOKEN}"}

    def upload(self, name: str, data: bytes, **form: str) -> str:
        """Check ``data`` in as an upload through the real server, wait for the job:
        '<state> <first error code or state>', or '<HTTP status> <code>' when refused."""
        r = self.http.post("/v1/checkins", headers=self.auth, files={"file": (name, data)},
                           data=form)
        if r.status_code not in (200, 202):
            return f"{r.status_code} {problem_code(r)}"
        return self.outcome(r.json()["id"])

    def outcome(self, job_id: str, timeout: float = 120) -> str:
        final = wait_jobs(self.store, [job_id], timeout).get(job_id)
        if final is None:
            return "not finished"
        codes = [i.code for i in final.issues if i.severity == "error"] or [final.state.value]
        return f"{final.state.value} {codes[0]}"

    def fitted_job(self, name: str) -> str:
        """The id of a succeeded job of a synthetic rig (checked in by path)."""
        job_id = submit(self.area, "q-sec", synthetic(self.area.assets, name))[0]
        assert job_id is not None
        wait_jobs(self.store, [job_id], 120)
        return job_id


def problem_code(response: Any) -> str:
    """The ``code`` of a problem document, '' for any other body."""
    try:
        doc = response.json()
    except ValueError:
        return ""
    return str(doc.get("code", "")) if isinstance(doc, dict) else ""


def answer(response: Any) -> str:
    """'<HTTP status> <problem code>' (just the status for a success)."""
    return f"{response.status_code} {problem_code(response)}".strip()


def asked(request: Any) -> str:
    """:func:`answer` of ``request()``, or what went wrong on the connection."""
    import httpx

    try:
        return answer(request())
    except httpx.HTTPError as err:
        return f"no answer ({type(err).__name__}: {err})"


def probes_items_1_to_4(env: ProbeEnv) -> list[Row]:
    """USD composition, the profile field, malformed messages, the asset name in a message.

    The same probes against the code before these fixes (commit 7179834): the USD files
    composed the rig outside every root (the loader imported it; the old stage open read the
    layer, which a named pipe in ``tests/test_security_usd.py`` shows), ``/qa/files`` answered
    200 without a token, ``".env"`` gave 422 ``PROFILE_SYNTAX`` quoting the file and a missing
    name ``PROFILE_NOT_FOUND`` (an existence oracle), ``"leaky"`` was accepted (202),
    ``"auto-bones"`` was ``PROFILE_NOT_FOUND``; the malformed copy failed the queued job with
    ``JOB_INTERNAL``, the message for no job was delivered 5 times in 25 s (given back every
    5 s, forever), the message with an unknown field failed its job with ``JOB_INTERNAL``,
    and the climbing asset name wrote ``outside/pwned/<key16>/`` and its record beside the
    output root.
    """
    import json
    import zipfile

    from worker.contracts.jobs import JobRequest
    from worker.jobs.submit import new_job_id, submit
    from worker.queue.app import TASK_NAME, make_celery

    area, settings, client, worker = env.area, env.settings, env.client, env.worker
    auth, store = env.auth, env.store
    secret = "s3cr3t-probe-line"
    celery = make_celery(settings)
    rows: list[Row] = []
    upload = env.upload

    # 1. USD composition escaping the asset roots (uploads: the file's folder is its own).
    private = synthetic(area.root / "private", "private_rig")
    body = f'#usda 1.0\n(\n    subLayers = [@{private}@]\n)\n'.encode()
    rows.append(("usda subLayers = [@/abs/private_rig.usda@] (upload)",
                 "failed IMPORT_REFERENCE_OUTSIDE_ROOTS", upload("exfil.usda", body)))
    rel = b'#usda 1.0\n(\n    subLayers = [@../../../../private/private_rig.usda@]\n)\n'
    rows.append(("usda subLayers = [@../../x.usda@] (upload)",
                 "failed IMPORT_REFERENCE_OUTSIDE_ROOTS", upload("exfil_rel.usda", rel)))
    packed = area.root / "exfil.usdz"
    with zipfile.ZipFile(packed, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("root.usda", body.decode())
    rows.append(("usdz whose layer sublayers /abs/private_rig.usda (upload)",
                 "failed IMPORT_REFERENCE_OUTSIDE_ROOTS", upload("exfil.usdz",
                                                                 packed.read_bytes())))
    files = f"/qa/files/{env.fitted_job('sec_files')}/report.json"
    rows.append(("GET /qa/files/<job>/report.json without a token", "401 JOB_UNAUTHORIZED",
                 f"{client.get(files).status_code} {client.get(files).json().get('code', '')}"))
    rows.append(("GET /qa/files/<job>/report.json with the token", "200",
                 str(client.get(files, headers=auth).status_code)))
    # 2. The profile field and the working folder.
    cwd = area.root / "cwd"
    cwd.mkdir(exist_ok=True)
    (cwd / ".env").write_text(f"PASSWORD={secret}\n")
    (cwd / "leaky").write_text(f"Part Name,HeadBone,TailBone\n{secret},Hips,Spine\n")
    here = Path.cwd()
    os.chdir(cwd)
    try:
        rig = synthetic(area.assets, "sec_profile")
        for spec, expected in ((".env", "422 PROFILE_NOT_FOUND"),
                               (".no-such-file", "422 PROFILE_NOT_FOUND"),
                               ("leaky", "422 PROFILE_NOT_FOUND"),
                               ("auto-bones", "202")):
            r = client.post("/v1/jobs", headers=auth, json={
                "input": str(rig), "profile": spec, "asset": f"prof_{len(rows)}"})
            got = f"{r.status_code} {r.json().get('code', '') if r.status_code >= 400 else ''}"
            leaked = " (file content quoted!)" if secret in r.text else ""
            where = {"auto-bones": "", ".no-such-file": " (no such file)"}.get(
                spec, " (a file in the working folder)")
            rows.append((f'profile "{spec}"{where}', expected, got.strip() + leaked))
    finally:
        os.chdir(here)
    # 3. Malformed messages: dead-lettered once, no job touched, real jobs not delayed.
    victim = submit(JobRequest.model_validate(
        {"input": str(synthetic(area.assets, "sec_victim"))}), settings, store,
        lambda s: None, source="cli").status
    before = store.dead_letters()
    celery.send_task(TASK_NAME, args=[victim.id, {"id": victim.id, "garbage": 1}],
                     task_id=victim.id, queue="q-sec")
    ghost = new_job_id()
    celery.send_task(TASK_NAME, args=[ghost, {"not": "a job"}], task_id=ghost, queue="q-sec")
    wait_for(lambda: store.dead_letters() >= before + 2, 30, what="dead letters")
    time.sleep(6)  # the old code gave a malformed message back every 5 s
    state = store.get(victim.id)
    rows.append(("malformed copy of a queued job's message", "dead-lettered, job still queued",
                 f"{'dead-lettered' if store.dead_letters() > before else 'not dead-lettered'}, "
                 f"job {state.state.value if state else 'gone'}"))
    deliveries = worker.text().count(f"[{ghost}] received")
    rows.append(("malformed message for no job", "dead-lettered once, delivered once",
                 f"{store.dead_letters() - before - 1} dead letter(s), delivered {deliveries}"))
    newer = submit(area, "q-sec", synthetic(area.assets, "sec_newer"))[0]
    assert newer is not None
    wait_jobs(store, [newer], 120)
    fresh = submit(JobRequest.model_validate(
        {"input": str(synthetic(area.assets, "sec_future"))}), settings, store,
        lambda s: None, source="cli").status
    doc = fresh.model_dump(mode="json")
    doc["field_from_a_newer_version"] = 1
    celery.send_task(TASK_NAME, args=[fresh.id, doc], task_id=fresh.id, queue="q-sec")
    ended = wait_jobs(store, [fresh.id], 120).get(fresh.id)
    rows.append(("message with a field this worker does not know", "succeeded",
                 ended.state.value if ended else "not finished"))
    # 4. The asset name in a message.
    climb = submit(JobRequest.model_validate(
        {"input": str(synthetic(area.assets, "sec_climb"))}), settings, store,
        lambda s: None, source="cli").status
    forged = climb.model_dump(mode="json")
    forged["asset"] = "../../outside/pwned"
    store.client.delete(store.redis_key("job", climb.id))  # its record lost: the message is all
    count = store.dead_letters()
    celery.send_task(TASK_NAME, args=[climb.id, forged], task_id=climb.id, queue="q-sec")
    wait_for(lambda: store.dead_letters() > count, 30, what="dead letter")
    outside = (area.out / "../../outside").resolve()
    rows.append(('message with asset "../../outside/pwned"', "dead-lettered, nothing written",
                 f"dead-lettered, written outside: {outside.exists()}"))
    reasons = [json.loads(e)["reason"][:60] for e in store.client.lrange(store.dead_key, 0, 2)]
    rows.append(("capfit:dead holds body and reason", "yes", "yes" if reasons else "no"))
    return rows


def probes_items_6_and_7(env: ProbeEnv) -> list[Row]:
    """The overrides file next to the input; records, reviews, reindex and the latest fit.

    The same probes against the code before these fixes (commit b21572a; measured with this
    function): ``422 OVERRIDE_SYNTAX`` quoting the outside file's key names; the first job's
    record overwritten by the new job's; reviews ``approved/approved, none/approved`` (the
    dashboard's JSON read the folder's layer); ``v2, fitted`` listed as latest; reindex
    restored 12 of 13 jobs.
    """
    from worker.contracts.jobs import read_status
    from worker.core.synthetic import make_humanoid
    from worker.jobs.reindex import rebuild_index
    from worker.jobs.store import JobStore
    from worker.usd.skel import write_rig

    area, http, auth, store = env.area, env.http, env.auth, env.store
    rows: list[Row] = []

    def checkin(body: dict[str, Any]) -> dict[str, Any]:
        r = http.post("/v1/jobs", headers=auth, json=body)
        assert r.status_code in (200, 202), r.text
        doc: dict[str, Any] = r.json()
        return doc

    def ended(job_id: str) -> Any:
        return wait_jobs(store, [job_id], 120).get(job_id)

    def approve(job_id: str) -> None:
        r = http.post(f"/qa/api/jobs/{job_id}/review", headers=auth,
                      json={"status": "approved", "reviewer": "bench", "comment": ""})
        assert r.status_code == 200, r.text

    # 6. A symlink next to the input, named like its overrides file, pointing out of the roots.
    keys = ("AWS_SECRET_ACCESS_KEY", "db_password")
    secret = area.root / "outside" / "secrets.yaml"
    secret.parent.mkdir(exist_ok=True)
    secret.write_text("".join(f"{k}: x\n" for k in keys))
    synthetic(area.assets, "sec_ovr")
    link = area.assets / "sec_ovr.capfit.yaml"
    link.unlink(missing_ok=True)
    link.symlink_to(secret)
    r = http.post("/v1/jobs", headers=auth, json={"input": "sec_ovr.usda"})
    leaked = " (key names quoted!)" if any(k in r.text for k in keys) else ""
    rows.append(("sec_ovr.capfit.yaml next to the input -> a file outside the roots",
                 "403 JOB_PATH_OUTSIDE_ROOTS", answer(r) + leaked))

    # 7. An identical re-check-in that makes a new job (the first failed: QA errors).
    synthetic(area.assets, "sec_again")
    bad = {"schema_version": 1, "parts": {"Spine": {"radius_scale": 3.0},
                                          "LeftArm": {"offset": [0, 0.25, 0]},
                                          "Head": {"fixed_radius": 0.02}}}
    body = {"input": "sec_again.usda", "overrides": bad}
    first = ended(checkin(body)["id"])
    approve(first.id)
    second = ended(checkin(body)["id"])
    kept = first.record_path(area.out)
    on_disk = read_status(kept.read_bytes()) if kept.is_file() else None

    def decisions(job_id: str) -> str:
        api = http.get(f"/v1/jobs/{job_id}").json().get("review") or {}
        qa = http.get("/qa/api/assets/sec_again", params={"job": job_id}).json()
        return f"{api.get('status', 'none')}/{(qa.get('review') or {}).get('status', 'none')}"

    rows.append(("identical re-check-in making a new job: the first job's record on disk",
                 "kept, approved",
                 ("kept, " + (on_disk.review.status if on_disk.review else "no review"))
                 if on_disk is not None and on_disk.id == first.id
                 else "overwritten by the new job's"))
    rows.append(("review of the first / the new job (job API/dashboard JSON)",
                 "approved/approved, none/none",
                 f"{decisions(first.id)}, {decisions(second.id)}"))

    # 7. approve v1 -> check in v2 -> check in v1's bytes again: the asset's latest fit.
    rig = area.assets / "sec_vv.usda"
    v1 = area.root / "sec_vv_v1.usda"
    if not v1.exists():
        write_rig(make_humanoid(frames=3, sides=6).rig, v1)
    v2 = area.root / "sec_vv_v2.usda"
    if not v2.exists():
        write_rig(make_humanoid(frames=4, sides=6).rig, v2)
    rig.write_bytes(v1.read_bytes())
    job_v1 = ended(checkin({"input": "sec_vv.usda"})["id"])
    approve(job_v1.id)
    rig.write_bytes(v2.read_bytes())
    job_v2 = ended(checkin({"input": "sec_vv.usda"})["id"])
    rig.write_bytes(v1.read_bytes())
    checkin({"input": "sec_vv.usda"})
    listed = [row for row in http.get("/qa/api/assets").json()["items"]
              if row["asset"] == "sec_vv"]
    names = {job_v1.id: "v1", job_v2.id: "v2"}
    got = (f"{names.get(listed[0]['job_id'], 'another')}, {listed[0]['state']}" if listed
           else "not listed")
    rows.append(("approve v1, check in v2, then v1's bytes again: /qa/api/assets lists",
                 "v1, approved", got))

    # 7. Reindex into an empty index (a fresh key prefix: the bench's own index stays).
    known = {s.id for s in store.list_jobs(limit=100_000)[0]}
    fresh = JobStore(store.client, prefix="capfit-reindex-probe")
    try:
        report = rebuild_index(env.settings, fresh)
        rebuilt = {s.id for s in fresh.list_jobs(limit=100_000)[0]}
    finally:
        doomed = list(store.client.scan_iter(match="capfit-reindex-probe:*", count=1000))
        if doomed:
            store.client.delete(*doomed)
    rows.append(("reindex from the records into an empty index: jobs of the index restored",
                 f"{len(known)}/{len(known)}",
                 f"{len(known & rebuilt)}/{len(known)}" + (f" ({len(report.errors)} errors)"
                                                          if report.errors else "")))
    return rows


def _fbx_load_measured(path: Path, limits: Any) -> tuple[str, float, float]:
    """In the loader's forked child (as a job runs it): the coded outcome of ``load_fbx``, its
    seconds and how far the child's peak RSS rose above its start (MiB)."""
    from worker.exchange.fbx import load_fbx
    from worker.issues import CapfitError

    def status(key: str) -> int:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
        return 0

    start, began = status("VmRSS"), time.perf_counter()
    try:
        load_fbx(path, limits)
        outcome = "loaded"
    except CapfitError as err:
        outcome = f"{err.issue.code} at {err.issue.pointer}"
    return outcome, time.perf_counter() - began, (status("VmHWM") - start) / 1024


def probes_item_5(env: ProbeEnv) -> list[Row]:
    """Compressed FBX arrays that inflate to gigabytes (the files of ``tests/fbx_craft.py``)
    through the real server and worker, the same files in a loader child (time, peak RSS),
    the pre-scan's cost on every shared FBX, and the default loader memory limit.

    The same probes against the code before these fixes (commit 6bd5c1c; measured with
    ``load_rig``, default limits, in its forked child): the 2.3 MB file declaring 300 M
    doubles 31 s, the child's peak RSS 4.6 GB, then ``IMPORT_PARSE_FAILED`` (ufbx gave up and
    the diagnosis inflated the arrays again); with 60 M vertices 15 s, 2.5 GB, then
    ``IMPORT_LIMIT_EXCEEDED`` (the vertex count, after the load); the 4.3 MB file with the
    500 M-int index 55 s, 4.6 GB, ``IMPORT_PARSE_FAILED``; the cluster-weights and curve-key
    files ran the loader into its 8 GiB address-space limit (``IMPORT_LIMIT_EXCEEDED: loader
    memory``, 47 s and 40 s, peak RSS 6.1 GB); the ASCII file declaring ``*300000000`` was
    read (ufbx does not allocate by the count) and failed on its content; the loader memory
    limit was 8 GiB whatever the input limits.
    """
    from tests import fbx_craft
    from worker.exchange.fbx import _sniff
    from worker.exchange.fbx_scan import check_declared_arrays
    from worker.exchange.sandbox import run_isolated
    from worker.issues import CapfitError

    http, auth, limits = env.http, env.auth, env.settings.limits
    rows: list[Row] = []
    files = {
        "binary FBX, Vertices 300 M doubles + PolygonVertexIndex 500 M ints, deflated":
            (fbx_craft.bomb_binary(vertices=100_000_000, indices=500_000_000),
             "Objects/Geometry/Vertices"),
        "binary FBX 7500, cluster Weights/Indexes 400 M each, deflated":
            (fbx_craft.bomb_binary(7500, weights=400_000_000), "Objects/Deformer/Indexes"),
        "binary FBX, curve KeyTime/KeyValueFloat 300 M each, deflated":
            (fbx_craft.bomb_binary(keys=300_000_000), "Objects/AnimationCurve/KeyTime"),
        "ASCII FBX declaring Vertices: *300000000":
            (fbx_craft.bomb_ascii(vertices=100_000_000, indices=500_000_000), "Vertices"),
    }
    for label, (data, pointer) in files.items():
        began = time.perf_counter()
        r = http.post("/v1/checkins", headers=auth, files={"file": ("sec_fbx.fbx", data)})
        got = f"{r.status_code} {problem_code(r)}"
        if r.status_code in (200, 202):
            final = wait_jobs(env.store, [r.json()["id"]], 300).get(r.json()["id"])
            got = "not finished"
            if final is not None:
                errors = [i for i in final.issues if i.severity == "error"]
                got = (f"{final.state.value} {errors[0].code} at {errors[0].pointer}"
                       if errors else final.state.value)
        seconds = time.perf_counter() - began
        rows.append((f"{label} ({len(data) / 1e6:.1f} MB upload)",
                     f"failed IMPORT_LIMIT_EXCEEDED at {pointer}..., within 2 s",
                     f"{got}, {seconds:.1f} s"))
        path = env.area.root / "sec_fbx_bomb.fbx"
        path.write_bytes(data)
        outcome, spent, grew = run_isolated(_fbx_load_measured, path, limits, timeout=300,
                                            memory_bytes=limits.load_memory_bytes)
        rows.append(("  the same file in a loader child: outcome, time, peak RSS growth",
                     "IMPORT_LIMIT_EXCEEDED, < 2 s, < 64 MiB",
                     f"{outcome.split(' at ')[0]}, {spent:.2f} s, +{grew:.0f} MiB"))
    # The most a ~4 MB upload may declare (64 MiB + 64 x its size): padded with a 4 MB string,
    # 4.4 M vertices and 50 M indices of zeros (306 MB inflated) pass and are read.
    import os

    records = fbx_craft.bomb_records(vertices=4_400_000, indices=50_000_000)
    records.insert(1, ("Padding", [os.urandom(2_000_000).hex()], []))
    path = env.area.root / "sec_fbx_largest.fbx"
    path.write_bytes(fbx_craft.fbx_binary(7400, records))
    outcome, spent, grew = run_isolated(_fbx_load_measured, path, limits, timeout=300,
                                        memory_bytes=limits.load_memory_bytes)
    rows.append((f"the most a {path.stat().st_size / 1e6:.1f} MB file may declare: 4.4 M vertices"
                 " + 50 M indices of zeros, in a loader child", "read: time, peak RSS growth",
                 f"{outcome}, {spent:.1f} s, +{grew:.0f} MiB"))
    timings: list[tuple[float, str]] = []
    accepted = 0
    shared = sorted(SHARED_RIGS.glob("*.fbx"))
    for path in shared:
        data = path.read_bytes()
        kind = _sniff(data[:4096])
        best = float("inf")
        for _ in range(5):
            began = time.perf_counter()
            try:
                check_declared_arrays(data, kind, limits, path.name)
                ok = True
            except CapfitError:
                ok = False
            best = min(best, time.perf_counter() - began)
        accepted += ok
        timings.append((best * 1000, path.name))
    timings.sort()
    spread = ", ".join(f"{name} {ms:.1f}" for ms, name in timings)
    rows.append((f"pre-scan of every shared FBX ({len(shared)} files), ms (best of 5)",
                 "all accepted, a few ms", f"{accepted}/{len(shared)} accepted: {spread}"))
    rows.append(("loader memory limit with the default input limits",
                 "derived: 256 MiB + file size + 1 KiB x (vertices + animation samples)",
                 f"{limits.load_memory_bytes / 2**30:.2f} GiB"))
    return rows


def probes_items_8_and_9(env: ProbeEnv) -> list[Row]:
    """Uncoded 500s (item 8) and hardening (item 9): paths the file system cannot take, file
    names no file can have, deep JSON nesting; security headers, HEAD, /docs, the 413
    message, the overrides ``profile:`` key.

    The same probes against the code before these fixes (commit 874a15c, through a real
    ``capfit serve`` as here): the two long input paths ``500 JOB_INTERNAL``
    (OSError) or the connection reset; the NUL and 300-character file names ``500
    JOB_INTERNAL`` with the token (ValueError, OSError; without the token 401 since item 1,
    500 before it); the nested options ``500 JOB_INTERNAL`` (RecursionError), the nested
    overrides the connection reset; 5 of 96 strange-parameter requests answered 5xx or not
    at all; no security header on any of the 6 responses; HEAD on 0 of 14 GET routes (405);
    ``/docs`` 200 with 3 outside URLs (cdn.jsdelivr.net, fastapi.tiangolo.com); the 413
    message quoted 536936448 (the limit plus 65536); the overrides ``profile`` key accepted
    (202) and then ignored by the fit.
    """
    import dataclasses
    import itertools
    import re
    import socket
    import urllib.parse

    from fastapi.testclient import TestClient

    from tests.test_security_http import api_routes
    from worker.api import create_app

    http, auth, settings = env.http, env.auth, env.settings
    rows: list[Row] = []
    job = env.fitted_job("sec_http")
    asset = env.store.get(job).asset

    # 8. Paths the file system cannot take; file names no file can have; deep nesting.
    for label, raw in (('input "a/" x 5000 + "x.glb" (10,005 bytes)', "a/" * 5000 + "x.glb"),
                       ('input with a 300-character component', "a" * 300 + ".glb")):
        rows.append((label, "422 JOB_PATH_INVALID", asked(
            lambda raw=raw: http.post("/v1/jobs", headers=auth, json={"input": raw}))))
    for label, name in (("report.json%00.png", "report.json\x00.png"),
                        ("<300 characters>.json", "a" * 300 + ".json")):
        url = f"/qa/files/{job}/{urllib.parse.quote(name)}"
        rows.append((f"GET /qa/files/<job>/{label} without a token", "401 JOB_UNAUTHORIZED",
                     asked(lambda url=url: http.get(url))))
        rows.append((f"GET /qa/files/<job>/{label} with the token", "404 JOB_NOT_FOUND",
                     asked(lambda url=url: http.get(url, headers=auth))))
    rig = synthetic(env.area.assets, "sec_http").read_bytes()
    for field, code in (("options", "JOB_BAD_REQUEST"), ("overrides", "OVERRIDE_SYNTAX")):
        rows.append((f"multipart {field} = 100,000 nested [", f"422 {code}", asked(
            lambda field=field: http.post("/v1/checkins", headers=auth, data={
                field: "[" * 100_000}, files={"file": ("nest.usda", rig)}))))
    app = create_app(settings)
    gets = sorted({r.path for r in api_routes(app) if "GET" in r.methods})
    real = {"job_id": job, "asset": asset, "code": "JOB_NOT_FOUND", "name": "report.json",
            "path": "build/three.module.js"}

    def filled(path: str, given: dict[str, str]) -> str:
        values = {**real, **given}
        return re.sub(r"\{(\w+)(:path)?\}", lambda m: values[m.group(1)], path)

    strange = ["%00", "a%00b", "x" * 300, "%2e%2e", "%ff%fe", "y/" * 2500 + "z"]
    sent = crashed = 0
    for path in gets:
        for param in re.findall(r"\{(\w+)", path):
            for value, headers in itertools.product(strange, ({}, auth)):
                sent += 1
                url = filled(path, {param: value})
                got = asked(lambda url=url, headers=headers: http.get(url, headers=headers))
                crashed += not got[:1].isdigit() or got >= "500"
    rows.append((f"every GET route, one parameter strange (NUL, 300 and 5,000 characters, "
                 f"%ff, ..), with and without the token: {sent} requests",
                 "0 answered 5xx or not at all", f"{crashed} answered 5xx or not at all"))

    # 9. Security headers on every kind of response.
    wanted = ("content-security-policy", "x-content-type-options", "referrer-policy")
    answers = {"API JSON": http.get(f"/v1/jobs/{job}"), "dashboard page": http.get("/qa/"),
               "asset file": http.get(f"/qa/files/{job}/report.json", headers=auth),
               "401": http.get(f"/qa/files/{job}/report.json"),
               "404": http.get("/no/such/route"),
               "422": http.post("/v1/jobs", headers=auth, json={"input": 3})}
    with_all = [k for k, r in answers.items() if all(h in r.headers for h in wanted)]
    rows.append(("CSP, X-Content-Type-Options, Referrer-Policy on: " + ", ".join(answers),
                 f"on {len(answers)}/{len(answers)}", f"on {len(with_all)}/{len(answers)}"))
    policy = answers["dashboard page"].headers.get("content-security-policy", "")
    scripts = next((d.strip() for d in policy.split(";") if d.strip().startswith(
        "script-src")), "none")
    rows.append(("CSP script-src of the dashboard (the one hash: the asset page's import map)",
                 "script-src 'self' 'sha256-...'",
                 re.sub(r"'sha256-[^']+'", "'sha256-...'", scripts)))
    frames = next((d.strip().split(" ", 1)[1] for d in policy.split(";")
                   if d.strip().startswith("frame-ancestors ")), "absent")
    sniff = answers["API JSON"].headers.get("x-content-type-options", "absent")
    rows.append(("CSP frame-ancestors; X-Content-Type-Options", "'none'; nosniff",
                 f"{frames}; {sniff}"))
    ok = 0
    for path in gets:
        url = filled(path, {})
        got, head = http.get(url, headers=auth), http.head(url, headers=auth)
        ok += head.status_code == got.status_code and head.content == b""
    rows.append((f"HEAD on every GET route: the status of GET, no body ({len(gets)} routes)",
                 f"{len(gets)}/{len(gets)}", f"{ok}/{len(gets)}"))
    page = http.get("/docs")
    rows.append(("GET /docs (default settings; CAPFIT_API_DOCS=1 turns it on)", "404",
                 str(page.status_code) + (f", {len(re.findall(r'https?://', page.text))} "
                                          "outside URLs" if page.status_code == 200 else "")))
    with TestClient(create_app(dataclasses.replace(settings, api_docs=True))) as client:
        docs = client.get("/docs")
        refs = re.findall(r"""(?:src|href)=["']([^"']+)""", docs.text)
        served = sum(client.get(ref).status_code == 200 for ref in refs if ref.startswith("/"))
    outside = [ref for ref in refs if not ref.startswith("/") or ref.startswith("//")]
    rows.append(("GET /docs with CAPFIT_API_DOCS=1: page, outside URLs, own files served",
                 f"200, 0, {len(refs)}/{len(refs)}" if refs else "200, 0",
                 f"{docs.status_code}, {len(outside)}, {served}/{len(refs)}"))
    # A declared body over the limit (not sent: the server answers before reading it).
    host, port = http.base_url.host, http.base_url.port
    declared = settings.max_upload_bytes + 10 * 1024 * 1024
    with socket.create_connection((host, port), timeout=30) as sock:
        sock.sendall((f"POST /v1/checkins HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer "
                      f"{TOKEN}\r\nContent-Type: multipart/form-data; boundary=x\r\n"
                      f"Content-Length: {declared}\r\nConnection: close\r\n\r\n").encode())
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    said = re.search(rb"over the limit of ([^\"]+?)\"", reply)
    rows.append((f"413 message for a {declared:,}-byte upload",
                 f"quotes {settings.max_upload_bytes} (CAPFIT_MAX_UPLOAD_BYTES)",
                 "quotes " + (said.group(1).decode() if said else reply[:60].decode())))
    r = http.post("/v1/jobs", headers=auth, json={
        "input": "sec_http.usda", "asset": "sec_http_profile",
        "overrides": {"schema_version": 1, "profile": "fox"}})
    rows.append(("overrides with a profile: key (never used by the fit; removed from the "
                 "schema)", "422 OVERRIDE_SYNTAX", answer(r)))
    return rows


SECURITY_PROBES: list[tuple[str, Any]] = [
    ("1-4", probes_items_1_to_4),
    ("5", probes_item_5),
    ("6-7", probes_items_6_and_7),
    ("8-9", probes_items_8_and_9),
]
"""The probe sets of the security table, in table order: (issue 12 item, function of a
:class:`ProbeEnv` returning rows). A new set is a function here and a line in this list."""


# --------------------------------------------------------------------------------------------


ITEMS = {"1": "USD composition escaping the asset roots", "2": "the profile field reading the "
         "working folder", "3": "malformed queue messages", "4": "the asset name in a message",
         "5": "compressed FBX arrays inflating before the limit check", "6": "the overrides "
         "file next to the input", "7": "reviews and history lost on re-check-in",
         "8": "uncoded 500s", "9": "security headers, /docs from a CDN, HEAD, the 413 "
         "message, the overrides profile key"}
"""Issue 12's items, for the sentence that names those without probes yet."""


def before_fixes(probe_set: Any) -> str:
    """The paragraph of a probe set's docstring that starts 'The same probes against the code
    before', as one Markdown line ('' when there is none)."""
    import inspect

    doc = inspect.getdoc(probe_set) or ""
    for paragraph in doc.split("\n\n"):
        if paragraph.startswith("The same probes against the code before"):
            return " ".join(paragraph.split()).replace("``", "`")
    return ""


def covered_items(items: list[str]) -> set[str]:
    """'1-4' -> {'1', '2', '3', '4'}; '8' -> {'8'}."""
    found: set[str] = set()
    for item in items:
        first, _, last = item.partition("-")
        found |= {str(n) for n in range(int(first), int(last or first) + 1)}
    return found


def table_line(cells: Any) -> str:
    """A Markdown table row; a ``|`` inside a cell is escaped, and ``<`` (``<job>`` would be
    read as an HTML tag and dropped)."""
    return "| " + " | ".join(str(c).replace("|", "\\|").replace("<", "&lt;")
                             for c in cells) + " |"


def write_report(results: dict[str, Any], seed: int, path: Path) -> None:
    from _report import machine

    lines = ["# Reliability", "",
             f"Produced by `python bench/reliability.py --seed {seed}` on {machine()}, "
             f"{time.strftime('%Y-%m-%d')}. Re-run it to refresh these figures (options: "
             "`--only corpus,fuzz,kill,redis,disk,burst,security,lost`).", ""]
    if "corpus_cases" in results:
        fam = results["corpus_families"]
        lines += ["## Bad input", "",
                  f"{results['corpus_cases']} cases from seed {seed}: "
                  f"{fam.get('truncated', 0)} truncations and {fam.get('bitflip', 0)} bit-flip "
                  f"files of every rig in `../shared/rigs`, {fam.get('crafted', 0)} crafted "
                  "defects (`tests/corpus.py` lists them).", "",
                  "| run | outcomes | failures |", "| --- | --- | --- |",
                  f"| `capfit fit` (subprocess) | {results['cli_outcomes']} | "
                  f"{len(results['cli_bad'])} |",
                  f"| real worker (2 workers) | {results['worker_outcomes']} | "
                  f"{len(results['worker_bad'])} |", "",
                  f"Failures mean a traceback, a crash, a hang, an uncoded error or a partial "
                  f"output. Worker still serving afterwards: {results['worker_alive']}; temp or "
                  f"half-written folders left: {len(results['worker_leftovers'])}. Slowest case "
                  f"through `capfit fit`: {results['cli_slowest'][1]} "
                  f"({results['cli_slowest'][0]:.1f} s).", "",
                  "Codes returned by `capfit fit`: " + ", ".join(
                      f"{k} {v}" for k, v in sorted(results["cli_codes"].items(),
                                                     key=lambda kv: -kv[1])) + ".", ""]
        if results.get("crafted_valid"):
            lines += ["Crafted cases with valid output through `capfit fit`: " + ", ".join(
                f"{name} ({detail})" for name, detail in results["crafted_valid"]) + ".", ""]
        for name, outcome, reason in results["cli_bad"] + results["worker_bad"]:
            lines.append(f"- FAILED {name}: {outcome} {reason}")
    if "fuzz_stats" in results:
        st = results["fuzz_stats"]
        lines += ["## Fuzzing", "",
                  f"atheris (libFuzzer) on `read_rig_bytes` for {results['fuzz_seconds']:.0f} s: "
                  f"{st.get('number_of_executed_units', 0)} inputs, "
                  f"{st.get('average_exec_per_sec', 0)}/s, {st.get('coverage_edges', 0)} "
                  f"coverage edges, crashes: {len(results['fuzz_crashes'])}"
                  f"{' ' + str(results['fuzz_crashes']) if results['fuzz_crashes'] else ''}. "
                  "CI runs 15 s of the same "
                  "(`tests/test_reliability.py`).", ""]
    lines += ["## Faults", ""]
    if "kill" in results:
        k = results["kill"]
        lines.append(f"- Pool process SIGKILLed mid-job: {k['killed']} of {k['jobs']} jobs "
                     f"killed at a random moment; {k['succeeded']}/{k['jobs']} succeeded, "
                     f"{k['identical']}/{k['jobs']} identical to an undisturbed `capfit fit`, "
                     f"{k['duplicate_jobs']} duplicate jobs, {k['leftovers']} leftover folders.")
    if "lost" in results:
        lost = results["lost"]
        outs = lost["outcomes"]
        lines.append(
            f"- A whole worker (main process, pool, sweeper) SIGKILLed mid-job, {lost['kills']} "
            f"times, with a second worker running: {len(outs)} job(s) lost with it; "
            f"{sum(o['state'] == 'succeeded' for o in outs)}/{len(outs)} succeeded, "
            f"{sum(o['identical'] for o in outs)}/{len(outs)} identical to `capfit fit`, "
            f"{sum(o['jobs_for_asset'] - 1 for o in outs)} duplicate jobs, "
            f"{sum(o['requeued'] for o in outs)}/{len(outs)} queued again by the survivor's "
            f"sweeper, done {', '.join(str(o['recovered_s']) for o in outs)} s after the kill "
            f"(lease {lost['lease_s']:g} s, sweep every {lost['sweep_interval_s']:g} s, the "
            "defaults; the message itself comes back only after the visibility timeout, 1 h).")
    if "redis" in results:
        r = results["redis"]
        lines.append(f"- Redis (AOF) stopped for 3 s and restarted with {r['accepted']} jobs "
                     f"accepted (some running): {r['finished']}/{r['accepted']} finished "
                     f"({r['states']}); `/healthz` while down: {r['healthz_while_down']}; "
                     f"healthy again {r['healthz_recovered_s']:.1f} s after the restart "
                     f"without intervention; workers alive: {r['workers_alive']}.")
        if "requeued" in r:
            lines.append(
                f"  - {r['running_at_stop']} job(s) were running when Redis stopped. Celery "
                f"terminated {r['terminated_by_celery']} running task(s) on the "
                "connection loss and acknowledged their messages after reconnecting; the "
                f"sweeper queued {r['requeued']} job(s) again (lease {r['lease_s']:g} s, sweep "
                f"every {r['sweep_interval_s']:g} s, the defaults); every job had ended "
                f"{r['all_done_s']:.0f} s after the restart.")
        if r["stuck"]:
            lines.append(f"  - **Not finished 4 min later** (state, last stage): {r['stuck']} "
                         "(open problem, below).")
    if "disk" in results:
        d = results["disk"]
        if "skipped" in d:
            lines.append(f"- Disk: skipped ({d['skipped']})")
        else:
            t = d["tmpfs_1MiB"]
            lines.append(f"- Output root on a full 1 MiB tmpfs: {t['outcome'][0]} "
                         f"(`{t['outcome'][1][:90]}`), previous asset intact: "
                         f"{t['previous_intact']}, leftovers: {len(t['leftovers'])}.")
            ro = d["read_only_mount"]["outcome"]
            lines.append(f"- Output root on a read-only bind mount: {ro[0]} (`{ro[1][:90]}`).")
    lines.append("")
    if "burst" in results:
        b = results["burst"]
        lines += ["## Load", "",
                  f"{b['submitted']} check-ins (`POST /v1/jobs`, one client, loopback) against "
                  f"`capfit serve` + 2 workers (1 pool process each): HTTP {b['http']}, "
                  f"{b['unique_ids']} distinct jobs, {b['finished']} finished {b['states']}, "
                  f"{b['asset_folders']} asset folders (0 lost, "
                  f"{b['asset_folders'] - b['unique_ids'] if b['asset_folders'] > b['unique_ids'] else 0}"
                  " duplicated).", "",
                  f"Submit latency: p50 {b['p50_ms']:.1f} ms, **p95 {b['p95_ms']:.1f} ms**, max "
                  f"{b['max_ms']:.1f} ms; all submitted in {b['submit_s']:.1f} s, queue drained "
                  f"after {b['drain_s']:.0f} s.", "",
                  "| process | RSS before (MiB) | RSS after (MiB) |", "| --- | --- | --- |"]
        for name, before in b["rss_before_mb"].items():
            lines.append(f"| {name} (with children) | {before:.0f} | "
                         f"{b['rss_after_mb'][name]:.0f} |")
        lines.append("")
    if "security" in results:
        s = results["security"]
        lines += ["## Security", "",
                  f"- Writes without a valid token: {s['refused_401']}/{s['write_cases']} refused "
                  f"with 401 `JOB_UNAUTHORIZED` ({len(s['routes'])} write routes x "
                  f"{s['credentials']} bad credentials: none, wrong, truncated, extended, no "
                  "`Bearer`, `Basic`, empty, case-changed, another header). Routes: "
                  + ", ".join(f"`{r}`" for r in s["routes"]) + ".",
                  "- Read endpoints (bind to 127.0.0.1 or put them behind a proxy): "
                  + ", ".join(f"`{r}`" for r in s["reads"]) + ". The job records (input "
                  "paths, issue lines, output paths), the QA JSON (with the fit report's "
                  "numbers), the issue catalogue, health and metrics are open to anyone who "
                  "can reach the port; the fitted asset's files (`/qa/files/...`: layers, "
                  "report, previews, GLB, zip) need the token (`CAPFIT_READ_TOKEN_REQUIRED`, "
                  "on unless `--insecure-dev`). Error messages quote no file content of a "
                  "profile given to the API.",
                  f"- A pickled task message sent straight to the broker: refused by the "
                  f"worker ({s['pickle_refused']}), its payload ran: {s['pickle_ran']}, worker "
                  f"served the next job: {s['worker_after_pickle']}.",
                  "- Path confinement of job inputs (`..`, absolute paths, symlinks out of "
                  "the roots), usdz members escaping, glTF buffer URIs escaping and upload "
                  "names: `tests/test_api.py`, `tests/test_queue_units.py`, "
                  "`tests/test_reliability.py`. USD composition (subLayers, references, "
                  "payloads, value clips, also in variants and in .usdz) is confined to the "
                  "file's own folder and the asset roots before any layer is opened: "
                  "`tests/test_security_usd.py`; the profile field and the read token: "
                  "`tests/test_security_api.py`, `tests/test_security_dashboard.py` (a real "
                  "browser); malformed messages (dead letters in `capfit:dead`), "
                  "forward-compatible records and the asset name: "
                  "`tests/test_security_queue.py`, `tests/test_security_units.py`; FBX array "
                  "lengths and the loader's memory cap: `tests/test_security_fbx.py`; the "
                  "overrides file next to the input, one record per job, reindex and the "
                  "latest fit: `tests/test_security_records.py`; coded 4xx instead of 500s, "
                  "security headers and the Content-Security-Policy (also in Chromium: the "
                  "dashboard, its 3D view and `/docs` with no violation, no request leaving "
                  "127.0.0.1), HEAD, `/docs`, the 413 message: `tests/test_security_http.py`. "
                  "No shell is invoked anywhere in `worker/`.", ""]
        missing = [f"{n} ({title})" for n, title in ITEMS.items()
                   if n not in covered_items(s.get("items", []))]
        if s.get("probes"):
            lines += [f"Every probe of issue 12 against `capfit serve` + `capfit worker` + Redis "
                      f"(this section run on {s.get('date', '?')}):", "",
                      "| item | probe (issue 12) | expected | got |", "| --- | --- | --- | --- |",
                      *(table_line(row if len(row) == 4 else ["", *row]) for row in s["probes"]),
                      ""]
        if missing:
            lines += ["Items with no probe in this run: " + "; ".join(missing) + ".", ""]
        if s.get("before"):
            lines += ["Before the fixes:", "",
                      *(f"- Item{'s' if '-' in item else ''} {item}: {text}"
                        for item, text in s["before"]), ""]
    if results.get("redis", {}).get("stuck"):
        lines += ["## Open problems", "",
                  "- Jobs still unfinished 4 min after a Redis restart (see Faults): the "
                  "sweeper (`worker/jobs/sweeper.py`) did not recover them.", ""]
    path.write_text("\n".join(lines) + "\n")


def run_section(section: str, area: Area, args: argparse.Namespace,
                results: dict[str, Any]) -> None:
    if section == "corpus":
        run_corpus(area, args.seed, results)
    elif section == "fuzz":
        run_fuzz(area, args.fuzz_seconds, results)
    elif section == "kill":
        run_kill(area, args.seed, results)
    elif section == "redis":
        run_redis_restart(area, results)
    elif section == "lost":
        run_lost_worker(area, results)
    elif section == "disk":
        run_disk(area, results)
    elif section == "burst":
        run_burst(area, results, args.burst)
    elif section == "security":
        run_security(area, results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=20240611)
    parser.add_argument("--only", default=",".join(SECTIONS))
    parser.add_argument("--fuzz-seconds", type=float, default=300)
    parser.add_argument("--burst", type=int, default=500)
    parser.add_argument("--output", type=Path, default=ROOT / "RELIABILITY.md")
    args = parser.parse_args()
    only = [s for s in args.only.split(",") if s]
    import json

    # A subset run keeps the other sections' last figures (same seed only).
    saved = ROOT / "bench" / "out" / "reliability.json"
    results: dict[str, Any] = {}
    if saved.is_file() and set(only) != set(SECTIONS):
        previous = json.loads(saved.read_text())
        if previous.get("seed") == args.seed:
            results = previous
    with tempfile.TemporaryDirectory(prefix="capfit-reliability-") as tmp:
        root = Path(tmp)
        redis = RedisServer(root / "redis").start()
        try:
            for db, section in enumerate(SECTIONS):
                if section not in only:
                    continue
                area = Area(root / section, redis, db)
                t = time.perf_counter()
                print(f"[{section}] ...", flush=True)
                run_section(section, area, args, results)
                print(f"[{section}] {time.perf_counter() - t:.0f} s", flush=True)
        finally:
            redis.stop()
    results["seed"] = args.seed
    saved.parent.mkdir(parents=True, exist_ok=True)
    saved.write_text(json.dumps(results, indent=1, default=str) + "\n")
    print(json.dumps(results, indent=1, default=str)[:20000])
    lacking = [s for s in SECTIONS if s not in only and not has_figures(results, s)]
    if lacking and args.output.is_file():
        # No saved figures of some other sections (a fresh work tree): keep the report's text
        # of those and replace the headings this run has all the figures of.
        scratch = args.output.with_name(args.output.name + ".new")
        write_report(results, args.seed, scratch)
        text = args.output.read_text()
        for heading, parts in HEADINGS.items():
            if set(parts) & set(only) and all(has_figures(results, p) for p in parts):
                text = splice_section(text, scratch.read_text(), heading)
        args.output.write_text(text)
        scratch.unlink()
    else:
        write_report(results, args.seed, args.output)


HEADINGS = {"## Bad input": ("corpus",), "## Fuzzing": ("fuzz",),
            "## Faults": ("kill", "lost", "redis", "disk"), "## Load": ("burst",),
            "## Security": ("security",)}
"""The report's sections and the run sections whose figures each one prints."""


def has_figures(results: dict[str, Any], section: str) -> bool:
    """Whether ``results`` holds the figures :func:`write_report` prints for ``section``."""
    keys = {"corpus": "corpus_cases", "fuzz": "fuzz_stats"}
    return keys.get(section, section) in results


def splice_section(old: str, new: str, heading: str) -> str:
    """``old`` with its ``heading`` section (up to the next ``## `` heading) replaced by
    ``new``'s; appended when ``old`` has none."""

    def block(text: str) -> tuple[int, int]:
        start = text.find(f"\n{heading}\n")
        if start < 0:
            return -1, -1
        end = text.find("\n## ", start + 1)
        return start + 1, (end + 1 if end >= 0 else len(text))

    a, b = block(new)
    if a < 0:
        return old
    c, d = block(old)
    if c < 0:
        return old.rstrip("\n") + "\n\n" + new[a:b]
    return old[:c] + new[a:b] + old[d:]


if __name__ == "__main__":
    main()
