"""Queue benchmark: overhead, 1- vs 2-worker throughput, worker RSS over many jobs.

Runs a private redis-server and real ``capfit worker`` processes (nothing is mocked):

- **overhead**: jobs one at a time on one idle worker; "submit -> start" is the job's
  ``started_at - created_at`` (message hop, reservation, the worker's start record), "end ->
  visible" is when a client polling every 2 ms first sees the final state, minus the
  worker's ``finished_at``. Median and p95.
- **throughput**: the same batch of jobs on 1 worker process, then on 2 (fresh Redis database
  and output root each time, so nothing is deduplicated); wall time from the first submission
  to the last result. Target: 2 workers >= 1.7x on 2 cores.
- **RSS**: resident memory of one worker (main process + pool process, read from /proc after
  every job) over N distinct jobs, a quarter of them real FBX files. Target: flat within 10 %
  (after warm-up: the first pool process imports USD on its first job).

Writes the ``queue`` section of BENCHMARKS.md. Usage: ``python bench/bench_queue.py
[--jobs 100] [--batch 24] [--overhead 40]``.

``--warm [N]`` runs only the warm-worker turnaround instead (``warm_worker`` section): one
``capfit worker`` (concurrency 1), a few warm-up jobs, then N jobs of
``../shared/rigs/mixamo_Michelle.glb`` one at a time (previews, QA and validation on, as by
default). Each job has its own asset name, so each is a new job and a new output folder (no
result reuse). Per job: the worker's own breakdown (the ``job stages:`` line it logs, from the
task receiving the message to the status ``succeeded`` set in Redis), the hop from the
client's submission to the task, what the client sees (submission returned -> ``succeeded``
read, polling every 2 ms), and the pool process's CPU seconds (its own plus its loader
children's). ``--distinct-inputs`` makes every job's input bytes differ too (a copy of the
file with its JSON chunk padded differently), so no cache keyed by the input's content can
answer it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
# The checkout, last: tests.queue_support from it, worker still from wherever it is installed.
sys.path.append(str(Path(__file__).resolve().parents[1]))
from _report import SHARED_RIGS, machine, table, update_section

from tests.queue_support import RedisServer, Worker, flush_db, synthetic, wait_for
from worker.config import load_settings
from worker.contracts.jobs import TERMINAL_STATES, JobRequest, JobState, JobStatus
from worker.jobs.store import JobStore
from worker.jobs.submit import submit
from worker.queue.app import enqueuer, make_celery


def quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def p95(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))]


def cpu_seconds(pid: int) -> float:
    """User + system CPU of ``pid`` and of its children it has waited for (loader forks)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


class Bench:
    def __init__(self, root: Path, redis_url: str) -> None:
        self.root = root
        self.redis_url = redis_url
        self.assets = root / "assets"
        self.assets.mkdir(exist_ok=True)
        self.run = 0

    def env(self, db: int, out: Path) -> dict[str, str]:
        env = {**os.environ, "CAPFIT_BROKER_URL": f"{self.redis_url}/{db}",
               "CAPFIT_OUTPUT_ROOT": str(out), "CAPFIT_ASSET_ROOTS": f"{self.assets}:{SHARED_RIGS}",
               "CAPFIT_QUEUE": "bench"}
        for key in ("CAPFIT_RESULT_BACKEND", "CAPFIT_API_URL", "CAPFIT_PROFILE_DIRS"):
            env.pop(key, None)
        return env

    def fresh(self, workers: int) -> tuple[list[Worker], Any, JobStore, Any]:
        """Workers on a fresh database and output root."""
        self.run += 1
        db, out = self.run, self.root / f"out{self.run}"
        flush_db(f"{self.redis_url}/{db}")
        env = self.env(db, out)
        started = [Worker(env, f"bench{self.run}-{i}", self.root / "logs" / f"w{self.run}-{i}.log"
                          ).start() for i in range(workers)]
        for w in started:
            w.wait_ready()
        settings = load_settings(env)
        store = JobStore.from_url(settings.store_url)
        return started, settings, store, enqueuer(make_celery(settings), settings)

    @staticmethod
    def submit(settings: Any, store: JobStore, enqueue: Any, path: Path,
               **fields: Any) -> JobStatus:
        request = JobRequest.model_validate({"input": str(path), **fields})
        return submit(request, settings, store, enqueue, source="cli").status

    @staticmethod
    def wait(store: JobStore, job_id: str, interval: float = 0.002) -> tuple[JobStatus, float]:
        while True:
            status = store.get(job_id)
            if status is not None and status.state in TERMINAL_STATES:
                return status, time.time()
            time.sleep(interval)


def _stamp(iso: str | None) -> float:
    from datetime import datetime

    assert iso is not None
    return datetime.fromisoformat(iso).timestamp()


def overhead(bench: Bench, count: int) -> dict[str, float]:
    workers, settings, store, enqueue = bench.fresh(1)
    try:
        small = [synthetic(bench.assets, f"ovh_{i:03d}", scale=1.0 + i / 1000, frames=5)
                 for i in range(count + 3)]
        for path in small[:3]:  # warm-up: the pool process imports USD on its first job
            bench.wait(store, bench.submit(settings, store, enqueue, path).id)
        to_start, to_visible, total = [], [], []
        for path in small[3:]:
            t0 = time.time()
            job = bench.submit(settings, store, enqueue, path)
            final, seen = bench.wait(store, job.id)
            assert final.state is JobState.SUCCEEDED, final.issues
            to_start.append(_stamp(final.started_at) - _stamp(final.created_at))
            to_visible.append(seen - _stamp(final.finished_at))
            total.append(seen - t0)
    finally:
        for w in workers:
            w.stop()
    return {"start_med": statistics.median(to_start), "start_p95": p95(to_start),
            "visible_med": statistics.median(to_visible), "visible_p95": p95(to_visible),
            "roundtrip_med": statistics.median(total)}


def _spin(n: int) -> float:
    start = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i
    return time.perf_counter() - start


def machine_parallelism() -> float:
    """What 2 processes get out of this machine right now: the same pure-Python loop alone and
    in 2 processes at once (other load, or vCPUs that are not whole cores, show up here)."""
    import multiprocessing

    n = 15_000_000
    alone = statistics.median(_spin(n) for _ in range(2))
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        together = max(pool.map(_spin, [n, n]))
    return 2 * alone / together


def throughput(bench: Bench, batch: int) -> dict[str, float]:
    inputs = [synthetic(bench.assets, f"tp_{i:03d}", scale=1.0 + i / 1000, ring_factor=3,
                        frames=240) for i in range(batch)]
    result = {}
    for count in (1, 2):
        workers, settings, store, enqueue = bench.fresh(count)
        try:
            warm = synthetic(bench.assets, f"tp_warm_{count}", frames=5)
            bench.wait(store, bench.submit(settings, store, enqueue, warm).id)
            if count == 2:
                warm2 = synthetic(bench.assets, "tp_warm_2b", frames=5, scale=0.9)
                bench.wait(store, bench.submit(settings, store, enqueue, warm2).id)
            t0 = time.perf_counter()
            submitted = [bench.submit(settings, store, enqueue, p) for p in inputs]
            finals = [bench.wait(store, j.id, 0.01)[0] for j in submitted]
            wall = time.perf_counter() - t0
            assert all(f.state is JobState.SUCCEEDED for f in finals)
            result[f"wall_{count}"] = wall
            result[f"fit_{count}"] = statistics.median(f.durations.pipeline_s or 0 for f in finals)
        finally:
            for w in workers:
                w.stop()
    result["ratio"] = result["wall_1"] / result["wall_2"]
    result["machine"] = machine_parallelism()
    return result


def rss(bench: Bench, count: int) -> dict[str, Any]:
    workers, settings, store, enqueue = bench.fresh(1)
    (worker,) = workers
    assert worker.proc is not None
    fbx = [SHARED_RIGS / n for n in ("ufbx_maya_kenney_character_7700_binary.fbx",
                                      "quaternius_AnimatedHuman.fbx", "mixamo_ybot.fbx")
           if (SHARED_RIGS / n).exists()]
    samples: list[int] = []
    segments: list[list[int]] = [[]]  # RSS samples per pool process
    recycled = 0
    try:
        pool_before = worker.pool_pids()
        for i in range(count):
            if fbx and i % 4 == 3:  # a real FBX; options differ so that no job is a duplicate
                path, fields = fbx[i % len(fbx)], {"options": {"max_influences": 1 + i // 4}}
            else:
                path, fields = synthetic(bench.assets, f"rss_{i:03d}", scale=1.0 + i / 1000,
                                         frames=30), {}
            final, _ = bench.wait(store, bench.submit(settings, store, enqueue, path,
                                                      **fields).id)
            assert final.state is JobState.SUCCEEDED, (path, final.issues)
            pool = worker.pool_pids()
            if pool != pool_before:
                recycled += 1
                pool_before = pool
                segments.append([])
            samples.append(rss_kib(worker.proc.pid) + sum(rss_kib(p) for p in pool))
            segments[-1].append(samples[-1])
    finally:
        worker.stop()
    warm = samples[count // 10:]
    low, high = min(warm), max(warm)
    first, last = statistics.median(warm[: len(warm) // 4]), statistics.median(
        warm[-(len(warm) // 4):])
    # A pool process grows to a plateau (its allocator keeps the largest job's peak), then is
    # replaced; a leak would show as plateaus that climb from one process to the next.
    peaks = [max(seg) for seg in segments if len(seg) >= 5]
    return {"samples": samples, "min": low, "max": high, "spread": (high - low) / low,
            "drift": (last - first) / first, "recycled": recycled, "peaks": peaks,
            "peak_spread": (max(peaks) - min(peaks)) / min(peaks) if peaks else 0.0}


WARM_RIG = "mixamo_Michelle.glb"
WORKER_STAGES = ["message", "lease", "started", "staged", "pipeline", "record", "status"]
"""The worker's stages from the task receiving the message to the status set, in order."""
PIPELINE_STAGES = ["import_s", "profile_s", "fit_s", "qa_s", "write_s", "validate_s",
                   "preview_s"]
STAGE_NOTES = {
    "message": "settings, store, message parsed",
    "lease": "lease taken (one Lua call)",
    "started": "record set `running` (read + compare-and-set)",
    "staged": "input confined, size checked, sha256, profiles fingerprinted, content key",
    "pipeline": "`fit_asset`, the rows below, one after the other",
    "metrics": "fit-seconds histogram (after the status: not in the turnaround)",
    "record": "durable job record written (disk)",
    "status": "record set `succeeded` in Redis",
    "import_s": "loader child (fork, glTF read, arrays back) + unit scale + default clip",
    "profile_s": "profile chosen and resolved",
    "fit_s": "capsule fit",
    "qa_s": "QA (stored-precision clips, metrics)",
    "write_s": "USD layers written",
    "validate_s": "stage opened and validated",
    "preview_s": "3 preview PNGs",
    "report": "report built, written, folder renamed into place",
    "progress": "progress writes to Redis (inside the pipeline)",
    "released": "heartbeat stopped, lease dropped (after the status: not in the turnaround)",
}


WARM_NOTES = """What a warm worker has that a cold one pays for on its job (`worker/queue/warmup.py`,
`worker/exchange/sandbox.py`, `worker/exchange/rig_cache.py`, `worker/jobs/runner.py`):

- **Imported and warmed**: the main process imports numpy, Pillow and the pipeline's pure
  modules before the pool forks (shared pages; no usd-core there, a fork of a process that used
  OpenUSD inherits its thread pool broken); each pool process then runs one real fit of a
  small synthetic GLB (loader fork, profiles, fit, QA, USD write and validation, previews)
  before its first job.
- **A loader child in reserve**: forked between jobs, it waits on a pipe for its one call, so
  a glTF/FBX load does not wait for a fork of the whole worker (~20 ms) nor for the child's
  exit (unmapping its copy of the worker, ~20-35 ms): the answer is read as soon as it is
  whole and the child is reaped later. Each load still has a fresh child with the same time
  and memory limits and outcomes (crash, timeout, memory) as before; the USD loader process
  was already reused.
- **Rigs by content**: a pool process keeps up to 4 loaded rigs (256 MiB of arrays) keyed by
  the input's sha256, suffix and load limits (kept only when the file did not change while it
  was read), with their unit-scale-normalized form; their arrays are read-only, so no job can
  change what a later one gets. The same bytes checked in again (another profile, options,
  asset name, a retry) skip the load, and the half-precision clips (remembered by the rig
  objects' identity) are found again. Outputs are byte-identical with and without it (every
  shared rig checked, `tests/test_warm_worker.py`).
- **Fewer waits on Redis**: progress goes to Redis from a background thread (latest stage
  only), the end record does one read instead of two, the fit-seconds histogram is written
  after the end is recorded, and the input's format check no longer scans every installed
  package's entry points (~30 ms) for a built-in suffix.
- **Not dropped**: QA, previews and USD validation run on every job (each job above is
  checked for its QA block and its 3 previews), one after the other in the pool process.
  `capfit fit` draws its previews in a forked child beside the USD write and validation
  (`worker/pipeline/beside.py`); a worker does not: on these 2 cores, with the broker, the
  worker's main process and the polling client running, the fork made the same-file job
  slower (median 0.45 -> 0.52 s, CPU 0.55 -> 0.63 s per job; every-file-new: no change), and
  a worker with one pool process per core has no idle core to give it.
"""


def _padded_copy(src: Path, dst: Path, pad: int) -> Path:
    """``src`` (a GLB) with ``pad`` more spaces of JSON-chunk padding: other bytes, the same
    scene."""
    import struct

    data = src.read_bytes()
    json_len = struct.unpack_from("<I", data, 12)[0]
    extra = b" " * (4 * pad)
    body = data[20:20 + json_len] + extra
    out = (data[:8] + struct.pack("<I", len(data) + len(extra)) + struct.pack("<I", len(body))
           + data[16:20] + body + data[20 + json_len:])
    dst.write_bytes(out)
    return dst


def worker_stages(log_text: str) -> dict[str, dict[str, Any]]:
    """The ``job stages:`` documents of a worker log, by job id."""
    from worker.queue.tasks import STAGES_LOG_PREFIX

    found = {}
    for line in log_text.splitlines():
        at = line.find(STAGES_LOG_PREFIX)
        if at < 0:
            continue
        if line.startswith("{"):  # a JSON line (worker.logs): the document is its field
            doc = json.loads(line).get("stages")
            if isinstance(doc, dict):
                found[doc["id"]] = doc
            continue
        doc = json.loads(line[at + len(STAGES_LOG_PREFIX):])  # a plain line (older checkouts)
        found[doc["id"]] = doc
    return found


class WarmWorker:
    """One warm ``capfit worker -c 1`` on its own database, queue and output root; ``code``:
    another checkout of capfit to run instead of this one (first on ``PYTHONPATH``)."""

    def __init__(self, bench: Bench, label: str, code: Path | None) -> None:
        self.label = label
        bench.run += 1
        db, out = bench.run, bench.root / f"out{bench.run}"
        flush_db(f"{bench.redis_url}/{db}")
        env = bench.env(db, out)
        env["CAPFIT_QUEUE"] = f"bench-{bench.run}"
        if code is not None:
            env["PYTHONPATH"] = str(code)
        self.worker = Worker(env, f"{label}{bench.run}", bench.root / "logs" / f"{label}.log",
                             program=None if code is None else [sys.executable, "-m", "worker"])
        self.worker.start()
        self.settings = load_settings(env)
        self.store = JobStore.from_url(self.settings.store_url)
        self.enqueue = enqueuer(make_celery(self.settings), self.settings)
        self.rows: list[dict[str, Any]] = []
        self.pool_pid = 0

    def ready(self, priority: int | None = None) -> None:
        self.worker.wait_ready()
        # Just after start the sweeper may not have exec'd yet (it looks like a pool process).
        (self.pool_pid,) = wait_for(lambda: (pids := self.worker.pool_pids()) and
                                    len(pids) == 1 and pids, 30, what="one pool process")
        if priority is not None:  # the worker's process group; its later forks inherit it
            assert self.worker.proc is not None
            os.setpriority(os.PRIO_PGRP, self.worker.proc.pid, priority)

    def one(self, path: Path, asset: str, keep: bool) -> None:
        """One job of ``path``, submitted and waited for; its figures kept when ``keep``."""
        cpu0 = cpu_seconds(self.pool_pid)
        job = Bench.submit(self.settings, self.store, self.enqueue, path, asset=asset)
        submitted = time.time()
        final, seen = Bench.wait(self.store, job.id)
        assert final.state is JobState.SUCCEEDED, final.issues
        assert not final.reused
        assert self.worker.pool_pids() == [self.pool_pid], "the pool process was replaced"
        assert final.output is not None
        report_path = Path(final.output.report)
        report = json.loads(report_path.read_text())
        assert report["qa"] is not None, "QA did not run"
        assert len(list(report_path.parent.glob("preview_*.png"))) == 3, "previews missing"
        time.sleep(0.05)  # the job's tail (released stage, reaping) is in its CPU too
        doc = worker_stages(self.worker.text()).get(job.id)
        if not keep:
            return
        pipe = report["timings"]
        stages: dict[str, float] = {k: pipe.get(k, 0.0) for k in PIPELINE_STAGES}
        row: dict[str, Any] = {"client": seen - submitted, "cpu": cpu_seconds(self.pool_pid) - cpu0,
                               "pipeline_total": pipe.get("total_s", 0.0)}
        if doc is not None:  # a checkout that logs its stages
            stages.update(doc["stages"])
            stages["report"] = doc["stages"]["pipeline"] - pipe.get("total_s", 0.0)
            stages["progress"] = doc["progress_s"]
            row["hop"] = doc["received_at"] - submitted
            row["worker"] = sum(doc["stages"][k] for k in WORKER_STAGES)
        row["stages"] = stages
        self.rows.append(row)

    def stop(self) -> None:
        self.worker.stop()


def warm(bench: Bench, count: int, warmup: int, distinct: bool,
         baseline: Path | None = None, priority: int | None = None) -> list[WarmWorker]:
    """``count`` Michelle jobs one at a time on a warm worker (and, with ``baseline``, on a
    warm worker of that checkout too, the two taking turns job by job)."""
    rig = SHARED_RIGS / WARM_RIG
    if not rig.exists():
        raise SystemExit(f"{rig} is missing: the warm-worker run needs the shared rigs")
    sides = [WarmWorker(bench, "current", None)]
    if baseline is not None:
        sides.append(WarmWorker(bench, "baseline", baseline))
    try:
        for side in sides:
            side.ready(priority)
        for i in range(warmup + count):
            path = (_padded_copy(rig, bench.assets / f"michelle_{i:02d}.glb", i + 1)
                    if distinct else rig)
            for side in sides:
                side.one(path, f"michelle_{i:02d}", keep=i >= warmup)
    finally:
        for side in sides:
            side.stop()
    return sides


def _ms(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{statistics.median(values) * 1000:.1f} / {quantile(values, 0.9) * 1000:.1f}"


def warm_table(sides: list[WarmWorker]) -> str:
    """Per stage, median / p90 ms for each side (current, then baseline if any)."""

    def col(key: str, stage: bool = True) -> list[str]:
        return [_ms([r["stages"][key] for r in side.rows if key in r["stages"]] if stage else
                    [r[key] for r in side.rows if key in r]) for side in sides]

    out = [["submission returned -> task began (queue hop)", *col("hop", False),
            "broker, worker main process, pool pipe"]]
    for name in WORKER_STAGES[:5]:
        out.append([name, *col(name), STAGE_NOTES[name]])
    for name in [*PIPELINE_STAGES, "report", "progress"]:
        out.append([f"&nbsp;&nbsp;{name.removesuffix('_s')}", *col(name), STAGE_NOTES[name]])
    for name in WORKER_STAGES[5:]:
        out.append([name, *col(name), STAGE_NOTES[name]])
    out.append(["**turnaround: task began -> `succeeded` set**",
                *[f"**{v}**" for v in col("worker", False)], "the worker stages above, summed"])
    out.append(["client: submission returned -> `succeeded` read", *col("client", False),
                "polling every 2 ms"])
    out.append(["metrics", *col("metrics"), STAGE_NOTES["metrics"]])
    out.append(["released", *col("released"), STAGE_NOTES["released"]])
    out.append(["pool process CPU per job", *col("cpu", False),
                "user + system, loader children included"])
    heads = ["stage", *[f"{side.label} median / p90 ms" for side in sides], "what"]
    return table(heads, out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=100, help="jobs for the RSS run")
    parser.add_argument("--batch", type=int, default=24, help="jobs for the throughput run")
    parser.add_argument("--overhead", type=int, default=40, help="jobs for the overhead run")
    parser.add_argument("--no-write", action="store_true", help="do not touch BENCHMARKS.md")
    parser.add_argument("--warm", type=int, nargs="?", const=10, default=0, metavar="N",
                        help="only the warm-worker turnaround: N Michelle jobs (default 10)")
    parser.add_argument("--warmup", type=int, default=3, help="warm-up jobs before --warm's N")
    parser.add_argument("--distinct-inputs", action="store_true",
                        help="--warm: also a run where every job's input bytes differ")
    parser.add_argument("--priority", type=int, default=None, metavar="NICE",
                        help="--warm: run Redis and the workers at this nice value (e.g. -10: "
                        "the machine's other work yields to them, as on a worker's own host)")
    parser.add_argument("--baseline", type=Path, default=None, metavar="DIR",
                        help="--warm: also a worker running the capfit checkout in DIR, "
                        "taking turns with this one")
    args = parser.parse_args()
    if args.warm:
        return warm_main(args)

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="capfit-bench-") as tmp:
        root = Path(tmp)
        server = RedisServer(root / "redis").start()
        try:
            bench = Bench(root, server.url)
            o = overhead(bench, args.overhead)
            t = throughput(bench, args.batch)
            r = rss(bench, args.jobs)
        finally:
            server.stop()

    rows = [
        ["submit -> start (median / p95)", f"{o['start_med'] * 1000:.1f} / "
         f"{o['start_p95'] * 1000:.1f} ms", f"{args.overhead} jobs, one at a time, idle worker"],
        ["end -> status visible (median / p95)", f"{o['visible_med'] * 1000:.1f} / "
         f"{o['visible_p95'] * 1000:.1f} ms", "client polling every 2 ms"],
        ["submit -> final state seen, small rig (median)", f"{o['roundtrip_med'] * 1000:.0f} ms",
         "includes the fit"],
        ["batch wall time, 1 worker", f"{t['wall_1']:.2f} s",
         f"{args.batch} jobs, median fit {t['fit_1']:.2f} s"],
        ["batch wall time, 2 workers", f"{t['wall_2']:.2f} s",
         f"median fit {t['fit_2']:.2f} s"],
        ["throughput 2 workers / 1 worker", f"{t['ratio']:.2f}x", "target >= 1.7x on 2 cores"],
        ["the machine's own 2-process speed-up", f"{t['machine']:.2f}x",
         "a pure-Python loop alone vs. in 2 processes, measured right after: the ceiling"],
        [f"worker RSS over {args.jobs} jobs (main + pool process)",
         f"{r['min'] / 1024:.0f}-{r['max'] / 1024:.0f} MiB",
         f"pool process replaced {r['recycled']}x (CAPFIT_MAX_TASKS_PER_CHILD=25); each grows "
         f"to a plateau within ~12 jobs, then stays flat; drift first->last quarter "
         f"{r['drift']:+.1%}"],
        ["peak RSS per pool process", " / ".join(f"{p / 1024:.0f}" for p in r["peaks"]) + " MiB",
         f"spread {r['peak_spread']:.1%} (target: flat within 10 %)"],
    ]
    load = f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after"
    text = table(["measure", "value", "notes"], rows)
    print(text)
    print(load)
    if not args.no_write:
        update_section("queue", "## Queue (Celery + Redis)\n\n"
                       f"`bench/bench_queue.py` on {machine()}, a private redis-server and real "
                       "`capfit worker` processes (concurrency 1 each; synthetic rigs, a quarter "
                       f"of the RSS run real FBX files); {load} (other processes share the "
                       "cores: the 2-worker ratio is only as good as the idle CPU).\n\n"
                       + text + "\n")


def warm_main(args: argparse.Namespace) -> None:
    load_before = os.getloadavg()[0]
    results: list[tuple[bool, list[WarmWorker]]] = []
    with tempfile.TemporaryDirectory(prefix="capfit-bench-") as tmp:
        root = Path(tmp)
        server = RedisServer(root / "redis").start()
        if args.priority is not None and server.proc is not None:
            os.setpriority(os.PRIO_PROCESS, server.proc.pid, args.priority)
        try:
            bench = Bench(root, server.url)
            for distinct in ([False, True] if args.distinct_inputs else [False]):
                results.append((distinct, warm(bench, args.warm, args.warmup, distinct,
                                               args.baseline, args.priority)))
        finally:
            server.stop()
    load = f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after"
    parts = []
    for distinct, sides in results:
        what = ("every input a different file (padded copies of it)" if distinct else
                "the same input file, a new asset name each")
        text = warm_table(sides)
        print(f"\n{what}:\n{text}")
        parts.append(f"{len(sides[0].rows)} jobs, {what}:\n\n{text}\n")
        for side in sides:
            key = "worker" if side.rows and "worker" in side.rows[0] else "client"
            values = [r[key] for r in side.rows]
            cpu = [r["cpu"] for r in side.rows]
            line = (f"{side.label}: turnaround ({'task began' if key == 'worker' else 'client'}"
                    f" -> succeeded) median {statistics.median(values):.3f} s, p90 "
                    f"{quantile(values, 0.9):.3f} s; CPU per job median "
                    f"{statistics.median(cpu):.3f} s ({len(values)} jobs)")
            print(line)
            parts.append(f"- {line}")
        parts.append("")
    print(load)
    if not args.no_write:
        base = ("; `baseline` is the checkout given by `--baseline`, warm in the same way as "
                "its own code warms a worker, taking turns with `current` job by job"
                if args.baseline else "")
        name, title = (("warm_worker", "Warm worker turnaround (Michelle)")
                       if args.priority is None else
                       ("warm_worker_priority", "Warm worker turnaround (Michelle), the worker "
                        f"at nice {args.priority}"))
        update_section(name, f"## {title}\n\n"
                       f"`bench/bench_queue.py --warm {args.warm}"
                       f"{' --distinct-inputs' if args.distinct_inputs else ''}"
                       f"{' --baseline DIR' if args.baseline else ''}"
                       f"{f' --priority {args.priority}' if args.priority is not None else ''}` "
                       f"on {machine()}: a private redis-server (AOF, appendfsync always), "
                       f"`capfit worker -c 1`, {args.warmup} warm-up jobs, then "
                       f"{WARM_RIG} ({args.warm} jobs, one at a time; previews, QA and "
                       f"validation on){base}; {load}. Wall times are from a machine other work "
                       "shares; the CPU row is what a job cost the worker.\n\n"
                       + "\n".join(parts) + "\n" + (WARM_NOTES if args.priority is None else ""))


if __name__ == "__main__":
    main()
