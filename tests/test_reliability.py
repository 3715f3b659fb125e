"""Hardening, CI-sized: a slice of the bad-input corpus through ``capfit fit``, a bounded
coverage-guided fuzz of the glTF reader, configurable limits, a full disk and a read-only
output root, the write-auth matrix of every API route, uploaded file names, a pickled message
sent to a real worker, and a pool process SIGKILLed three times. ``bench/reliability.py`` runs
the full-size versions and writes RELIABILITY.md."""

from __future__ import annotations

import json
import os
import random
import resource
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.corpus import Case, build_corpus, judge, leftovers
from tests.queue_support import (
    CAPFIT,
    Worker,
    assert_same_asset,
    cli_fit,
    flush_db,
    synthetic,
    wait_for,
)
from tests.support import SHARED_RIGS

ROOT = Path(__file__).resolve().parents[1]
SEED = 20240611
# Small rigs of every format: their truncations and bit flips fit in a few seconds in all.
CI_RIGS = ["quad_skin.glb", "OpenUSD_lbs.usda", "ufbx_blender_279_sausage_6100_ascii.fbx",
           "ufbx_maya_transformed_skin_6100_binary.fbx", "Fox.glb", "CesiumMan.usdz"]
CI_FRACTIONS = (0.01, 0.5, 0.999)


def run_fit(case: Case, out: Path, *args: str, env: dict[str, str] | None = None,
            timeout: float = 120, preexec: Any = None) -> tuple[str, str, str]:
    """``capfit fit`` in a subprocess; (outcome, reason, output text)."""
    try:
        done = subprocess.run([CAPFIT, "fit", str(case.path), "-o", str(out), "-q", "--physics",
                               "none", *args], capture_output=True, text=True, timeout=timeout,
                              env=env, preexec_fn=preexec)
        code: int | None = done.returncode
        text = done.stdout + done.stderr
    except subprocess.TimeoutExpired:
        code, text = None, ""
    outcome, reason = judge(code, text, out, case.path.stem)
    return outcome, reason, text


# --------------------------------------------------------------------------------------------
# The corpus
# --------------------------------------------------------------------------------------------


def test_corpus_is_reproducible_from_its_seed(tmp_path: Path) -> None:
    rigs = ["quad_skin.glb"] if (SHARED_RIGS / "quad_skin.glb").is_file() else []
    a = build_corpus(tmp_path / "a", SEED, SHARED_RIGS, rigs=rigs)
    b = build_corpus(tmp_path / "b", SEED, SHARED_RIGS, rigs=rigs)
    c = build_corpus(tmp_path / "c", SEED + 1, SHARED_RIGS, rigs=rigs)
    assert [x.name for x in a] == [x.name for x in b] == [x.name for x in c]
    same = [x.path.read_bytes() == y.path.read_bytes() for x, y in zip(a, b, strict=True)]
    assert all(same)
    differ = [x.name for x, y in zip(a, c, strict=True)
              if x.path.read_bytes() != y.path.read_bytes()]
    assert differ and all(n.startswith(("flip_", "garbage_", "gltf_not_json")) for n in differ)
    kinds = Counter(x.family for x in a)
    assert kinds["crafted"] >= 35, kinds


@pytest.fixture(scope="module")
def ci_corpus(tmp_path_factory: pytest.TempPathFactory) -> list[Case]:
    folder = tmp_path_factory.mktemp("corpus")
    return build_corpus(folder, SEED, SHARED_RIGS, rigs=CI_RIGS, flips_per_rig=3,
                        fractions=CI_FRACTIONS)


def test_every_corpus_case_ends_coded_or_valid(ci_corpus: list[Case], tmp_path: Path) -> None:
    """~75 cases through the real ``capfit fit`` (subprocesses, 2 at a time): no traceback, no
    hang, no crash, no half-written folder, every error line a catalogue code."""
    from concurrent.futures import ThreadPoolExecutor

    assert len(ci_corpus) >= 60 or not SHARED_RIGS.is_dir()
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda c: (c, *run_fit(c, tmp_path / c.name, timeout=90)),
                                ci_corpus))
    bad = [(c.name, outcome, reason) for c, outcome, reason, _ in results
           if outcome not in ("valid", "coded")]
    assert not bad, bad
    by_name = {c.name: (outcome, reason) for c, outcome, reason, _ in results}
    # The crafted defects are named by their own codes (not a generic parse failure).
    expected = {
        "gltf_joint_index_out_of_range": "SKIN_JOINT_INDEX_OUT_OF_RANGE",
        "gltf_nan_positions": "IMPORT_NON_FINITE", "gltf_inf_inverse_bind": "IMPORT_NON_FINITE",
        "gltf_negative_weights": "SKIN_NEGATIVE_WEIGHT", "gltf_zero_weights": "SKIN_ZERO_WEIGHTS",
        "gltf_negative_beyond_tolerance": "SKIN_NEGATIVE_WEIGHT",
        "gltf_mostly_unweighted": "SKIN_ZERO_WEIGHTS",
        "gltf_accessor_outside_buffer": "IMPORT_BAD_REFERENCE",
        "gltf_node_cycle": "IMPORT_BAD_REFERENCE", "gltf_missing_joint_node":
        "IMPORT_BAD_REFERENCE", "gltf_millions_of_vertices": "IMPORT_LIMIT_EXCEEDED",
        "gltf_buffer_uri_escapes": "IMPORT_BAD_REFERENCE",
        "usd_joints_not_parents_first": "SKIN_BAD_JOINT_TOPOLOGY",
        "usd_element_size_mismatch": "SKIN_INFLUENCE_SHAPE",
        "usd_missing_skeleton_rel": "SKIN_NO_SKINNED_MESH",
        "usdz_member_escapes": "IMPORT_UNSAFE_ARCHIVE", "empty_fbx": "IMPORT_EMPTY_FILE",
        "png_named_fbx": "IMPORT_FORMAT_MISMATCH",
    }
    for name, code in expected.items():
        assert by_name[name][0] == "coded" and by_name[name][1].startswith(code + ":"), (
            name, by_name[name])
    # Tolerated weight defects (float-noise negatives, a minority of unweighted vertices).
    for name in ("gltf_valid_control", "gltf_tiny_negative_weight", "gltf_one_unweighted_vertex"):
        assert by_name[name][0] == "valid", (name, by_name[name])
    if (SHARED_RIGS / "ufbx_blender_279_sausage_6100_ascii.fbx").is_file():
        assert by_name["fbx_cluster_missing_bone"][1].startswith("IMPORT_BAD_REFERENCE:")
    assert not (Path("/tmp") / "capfit-absolute.usda").exists()


def test_fuzz_the_gltf_reader_for_a_bounded_time(tmp_path: Path) -> None:
    """libFuzzer (atheris) on ``read_rig_bytes`` for 15 s, seeded with the tiny glTF, the small
    shared glTF rigs and every saved regression input: no exception but ``CapfitError``."""
    pytest.importorskip("atheris")
    sys.path.insert(0, str(ROOT / "bench"))
    import fuzz_gltf

    result = fuzz_gltf.run(15, tmp_path)
    crashes = sorted((tmp_path / "artifacts").glob("*"))
    assert result.returncode == 0 and not crashes, (result.stderr[-4000:], crashes)
    stats = fuzz_gltf.stats(result.stderr)
    assert stats["number_of_executed_units"] > 2000, stats
    assert stats.get("coverage_edges", 0) > 300, stats


# --------------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------------


def test_limits_come_from_cli_options_and_the_environment(tmp_path: Path) -> None:
    from worker.config import load_settings

    rig = synthetic(tmp_path, "limited", frames=30)
    case = Case("limited", rig, "crafted", "synthetic")
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPFIT_")}
    checks = [
        (["--max-vertices", "100"], {}, "IMPORT_LIMIT_EXCEEDED: vertex count"),
        ([], {"CAPFIT_MAX_JOINTS": "5"}, "IMPORT_LIMIT_EXCEEDED: joint count"),
        (["--max-file-bytes", "1000"], {"CAPFIT_MAX_FILE_BYTES": "1e9"},
         "IMPORT_LIMIT_EXCEEDED: file size"),
        ([], {"CAPFIT_MAX_ANIMATION_SAMPLES": "100"}, "IMPORT_LIMIT_EXCEEDED: animation samples"),
        ([], {"CAPFIT_MAX_VERTICES": "lots"}, "JOB_CONFIG:"),
    ]
    for i, (args, extra, line) in enumerate(checks):
        outcome, reason, text = run_fit(case, tmp_path / f"out{i}", *args, env={**env, **extra})
        assert outcome == "coded" and reason.startswith(line), (args, extra, text)
        assert not (tmp_path / f"out{i}" / "limited").exists()
    settings = load_settings({"CAPFIT_MAX_VERTICES": "123", "CAPFIT_JOB_SOFT_LIMIT": "10",
                              "CAPFIT_LOAD_MEMORY_BYTES": str(1 << 30)})
    assert settings.limits.max_vertices == 123 and settings.limits.load_seconds == 8.0
    assert settings.limits.load_memory_bytes == 1 << 30 and settings.load_seconds == 8.0


def test_the_loader_child_enforces_time_and_memory(tmp_path: Path) -> None:
    """FBX is read in a forked child: a tiny wall-time or address-space budget is a coded
    error, and the CLI process itself is unharmed."""
    fbx = SHARED_RIGS / "mixamo_ybot.fbx"
    if not fbx.is_file():
        pytest.skip("needs ../shared/rigs/mixamo_ybot.fbx")
    case = Case("mixamo_ybot", fbx, "crafted", fbx.name)
    outcome, reason, text = run_fit(case, tmp_path / "t", "--load-seconds", "0.01")
    assert outcome == "coded" and reason.startswith("IMPORT_LOADER_TIMEOUT:"), text
    outcome, reason, text = run_fit(case, tmp_path / "m", "--load-memory-bytes", str(4 << 20))
    assert outcome == "coded" and reason.split(":")[0] in (
        "IMPORT_LIMIT_EXCEEDED", "IMPORT_LOADER_CRASHED"), text


def test_usd_and_gltf_are_read_in_children_with_the_limits(tmp_path: Path) -> None:
    """USD is read in a fresh interpreter, glTF in a fork: both honour the wall-time and
    memory budgets with coded errors, give the same rig as an in-process read, and leave
    no child behind."""
    import numpy as np

    from worker.core.limits import Limits
    from worker.core.synthetic import make_humanoid
    from worker.exchange import load_rig
    from worker.exchange.glb_export import build_glb
    from worker.issues import CapfitError
    from worker.usd.skel import write_rig

    rig = make_humanoid(frames=2000).rig  # ~10 MB of animation: more than a starved child has
    usd = tmp_path / "child_rig.usda"
    write_rig(rig, usd)
    glb = tmp_path / "child_rig.glb"
    glb.write_bytes(build_glb(rig)[0])
    for path in (usd, glb):
        isolated, local = load_rig(path), load_rig(path, isolate=False)
        assert list(isolated.skeleton.names) == list(local.skeleton.names)
        assert np.array_equal(isolated.meshes[0].points, local.meshes[0].points)
        with pytest.raises(CapfitError) as timed:
            load_rig(path, Limits(load_seconds=0.001))
        assert timed.value.code == "IMPORT_LOADER_TIMEOUT" and timed.value.issue.file == str(path)
    # The budget is what a load may add to the loader's own footprint (usd-core's libraries,
    # plugins and threads: ~1.2 GB of address space, warmed up before the limit): 64 MiB
    # reads this rig, 8 MiB is refused with a coded error, soon (a starved usd-core once hung
    # until the time limit; a short one here makes a hang fail as IMPORT_LOADER_TIMEOUT).
    assert load_rig(usd, Limits(load_memory_bytes=64 << 20)).skeleton.joint_count > 0
    started = time.monotonic()
    with pytest.raises(CapfitError) as starved:
        load_rig(usd, Limits(load_memory_bytes=8 << 20, load_seconds=30))
    assert starved.value.code in ("IMPORT_LIMIT_EXCEEDED", "IMPORT_LOADER_CRASHED"), starved.value
    assert "memory limit" in str(starved.value) or starved.value.code == "IMPORT_LIMIT_EXCEEDED"
    assert time.monotonic() - started < 10
    own = os.getpid()
    assert not [c for c in Path(f"/proc/{own}/task").glob("*/children") if c.read_text().split()]
    case = Case("child_rig", usd, "crafted", usd.name)
    outcome, reason, text = run_fit(case, tmp_path / "t", "--load-seconds", "0.01")
    assert outcome == "coded" and reason.startswith("IMPORT_LOADER_TIMEOUT:"), text


def test_workers_reuse_the_usd_loader_process_within_limits(tmp_path: Path) -> None:
    """With reuse on (queue workers), USD loads share one loader process until it has served
    MAX_LOADS_PER_PROCESS loads; a load over its time is killed with its process and the next
    load gets a fresh one; a loader that died between loads is replaced without an error."""
    from tests.rigs import write_humanoid_usd
    from worker.core.limits import Limits
    from worker.exchange import load_rig, sandbox
    from worker.issues import CapfitError

    usd = write_humanoid_usd(tmp_path / "reused_rig.usda", frames=10)
    reference = load_rig(usd, isolate=False)
    sandbox.reuse_loaders()
    try:
        first = load_rig(usd)
        loader = sandbox._loaders["worker.exchange.usd"]
        pids = {loader.proc.pid}
        for _ in range(sandbox.MAX_LOADS_PER_PROCESS + 2):
            rig = load_rig(usd)
            assert list(rig.skeleton.names) == list(reference.skeleton.names)
            if (kept := sandbox._loaders.get("worker.exchange.usd")) is not None:
                pids.add(kept.proc.pid)  # absent right after the retiring load
        assert len(pids) == 2 and loader.proc.returncode == 0  # replaced once, cleanly
        assert list(first.skeleton.names) == list(reference.skeleton.names)

        current = sandbox._loaders["worker.exchange.usd"]
        with pytest.raises(CapfitError) as timed:
            load_rig(usd, Limits(load_seconds=0.0005))
        assert timed.value.code == "IMPORT_LOADER_TIMEOUT"
        assert current.proc.returncode is not None  # killed with the load
        assert "worker.exchange.usd" not in sandbox._loaders

        load_rig(usd)
        os.kill(sandbox._loaders["worker.exchange.usd"].proc.pid, signal.SIGKILL)
        time.sleep(0.2)
        assert list(load_rig(usd).skeleton.names) == list(reference.skeleton.names)
    finally:
        sandbox.reuse_loaders(False)
    assert not sandbox._loaders


class _Interrupted(Exception):
    pass


def _children() -> list[str]:
    return [pid for c in Path(f"/proc/{os.getpid()}/task").glob("*/children")
            for pid in c.read_text().split()]


def test_a_load_interrupted_by_the_job_kills_its_child(tmp_path: Path) -> None:
    """The job's soft time limit arrives as an exception in the waiting parent: the forked or
    spawned child (reused or not) is killed then, not left loading for nobody, and a reused
    loader that still owes that answer is not handed the next load."""
    from worker.exchange import sandbox

    def interrupt(_signum: int, _frame: Any) -> None:
        raise _Interrupted

    previous = signal.signal(signal.SIGALRM, interrupt)
    try:
        for reuse in (False, True):
            sandbox.reuse_loaders(reuse)
            for call in (lambda: sandbox.run_isolated(time.sleep, 30),
                         lambda: sandbox.run_spawned("time:sleep", 30)):
                if reuse:
                    assert sandbox.run_spawned("time:monotonic") > 0  # a loader kept warm
                signal.setitimer(signal.ITIMER_REAL, 0.5)
                started = time.monotonic()
                with pytest.raises(_Interrupted):
                    call()
                assert time.monotonic() - started < 5
                kept = {str(loader.proc.pid) for loader in sandbox._loaders.values()}
                assert set(_children()) == kept, "a child outlived the interrupted call"
                assert sandbox.run_spawned("time:sleep", 0) is None  # the next call is served
                sandbox.reuse_loaders(False)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        sandbox.reuse_loaders(False)
    assert not _children()


# --------------------------------------------------------------------------------------------
# Disk full, unwritable output
# --------------------------------------------------------------------------------------------


def _fsize_limit(limit: int) -> Any:
    def apply() -> None:
        # A write past the limit fails with EFBIG (the signal would kill the process instead).
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_disk_full_is_a_coded_failure_that_keeps_the_previous_asset(tmp_path: Path) -> None:
    """RLIMIT_FSIZE makes every write past 20 kB fail with EFBIG, the way a full disk does."""
    rig = synthetic(tmp_path, "diskfull", frames=60)
    case = Case("diskfull", rig, "crafted", "synthetic")
    out = tmp_path / "out"
    assert run_fit(case, out)[0] == "valid"
    before = _snapshot(out)
    outcome, reason, text = run_fit(case, out, preexec=_fsize_limit(20_000))
    assert outcome == "coded" and reason.startswith("USD_WRITE_FAILED:"), text
    assert not leftovers(out) and _snapshot(out) == before
    # A fresh asset under the same limit leaves nothing at all.
    outcome, reason, text = run_fit(case, tmp_path / "fresh", preexec=_fsize_limit(20_000))
    assert outcome == "coded" and not (tmp_path / "fresh" / "diskfull").exists(), text


def test_read_only_output_root_is_a_coded_failure(tmp_path: Path) -> None:
    """A read-only bind mount (root ignores permission bits, not a read-only mount)."""
    rig = synthetic(tmp_path, "readonly", frames=10)
    case = Case("readonly", rig, "crafted", "synthetic")
    real, mount = tmp_path / "real", tmp_path / "ro"
    real.mkdir()
    mount.mkdir()
    assert run_fit(case, real)[0] == "valid"
    before = _snapshot(real)
    bind = subprocess.run(["mount", "--bind", str(real), str(mount)], capture_output=True)
    if bind.returncode != 0:
        pytest.skip(f"cannot bind-mount here: {bind.stderr.decode().strip()}")
    try:
        ro = subprocess.run(["mount", "-o", "remount,ro,bind", str(mount)], capture_output=True)
        if ro.returncode != 0:
            pytest.skip(f"cannot remount read-only: {ro.stderr.decode().strip()}")
        outcome, reason, text = run_fit(case, mount)
        assert outcome == "coded" and reason.startswith("USD_WRITE_FAILED:"), text
        assert "Read-only file system" in reason
    finally:
        subprocess.run(["umount", str(mount)], check=False)
    assert _snapshot(real) == before and not leftovers(real)


# --------------------------------------------------------------------------------------------
# Security: API writes, uploads, the worker's message format
# --------------------------------------------------------------------------------------------

TOKEN = "reliability-token-0123456789"
BAD_AUTH: list[dict[str, str]] = [
    {}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Bearer {TOKEN}x"},
    {"Authorization": f"Bearer {TOKEN[:-1]}"}, {"Authorization": TOKEN},
    {"Authorization": f"Basic {TOKEN}"}, {"Authorization": "Bearer "},
    {"Authorization": f"bearer  {TOKEN.upper()}"}, {"X-Api-Token": TOKEN},
]
WRITE_METHODS = {"POST", "PUT", "PATCH", "DELETE"}


@pytest.fixture(scope="module")
def api_env(tmp_path_factory: pytest.TempPathFactory,
        redis_base_url: str) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("rel-api")
    assets, out = root / "assets", root / "out"
    assets.mkdir()
    out.mkdir()
    url = f"{redis_base_url}/7"
    flush_db(url)
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("CAPFIT_")},
           "CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
           "CAPFIT_ASSET_ROOTS": str(assets), "CAPFIT_API_TOKEN": TOKEN,
           "CAPFIT_QUEUE": "q-reliability"}
    yield {"root": root, "assets": assets, "out": out, "env": env, "url": url}


def write_routes(app: Any) -> list[tuple[str, str]]:
    from fastapi.routing import APIRoute

    found = []
    for route in getattr(app, "routes", ()):
        if isinstance(route, APIRoute):
            found += [(m, route.path) for m in sorted((route.methods or set()) & WRITE_METHODS)]
        # FastAPI 0.16x keeps an included router as one entry of ``app.routes``.
        included = getattr(getattr(route, "include_context", None), "included_router", None)
        if included is not None:
            found += write_routes(included)
    return found


def auth_matrix(client: Any, app: Any, sample: Path) -> list[tuple[str, str, int, str]]:
    """Every write route x every bad credential; returns (method, path, status, code)."""
    rows = []
    for method, path in write_routes(app):
        concrete = path.replace("{job_id}", "nonexistent").replace("{code}", "X")
        concrete = concrete.replace("{", "").replace("}", "")
        for headers in BAD_AUTH:
            if path == "/v1/checkins":
                with sample.open("rb") as handle:
                    r = client.request(method, concrete, headers=headers,
                                       files={"file": (sample.name, handle)})
            else:
                r = client.request(method, concrete, headers=headers,
                                   json={"input": str(sample)})
            code = r.json().get("code", "") if r.headers.get("content-type", "").startswith(
                "application/problem+json") else ""
            rows.append((method, path, r.status_code, code))
    return rows


def test_every_write_route_refuses_missing_or_wrong_tokens(api_env: dict[str, Any]) -> None:
    from fastapi.testclient import TestClient

    from worker.api import create_app
    from worker.config import load_settings
    from worker.jobs.store import JobStore

    settings = load_settings(api_env["env"])
    app = create_app(settings)
    sample = synthetic(api_env["assets"], "auth_sample")
    with TestClient(app) as client:
        rows = auth_matrix(client, app, sample)
        assert len({(m, p) for m, p, _, _ in rows}) >= 3, rows  # /v1/jobs, /v1/checkins, DELETE
        refused = [r for r in rows if r[2] == 401 and r[3] == "JOB_UNAUTHORIZED"]
        assert refused == rows, [r for r in rows if r not in refused]
        # Nothing was accepted, stored or uploaded by any of them.
        assert JobStore.from_url(settings.store_url).counts().get("queued", 0) == 0
        assert not any(settings.upload_dir.rglob("*.usda"))
        # The right token passes the same gate.
        ok = client.post("/v1/jobs", json={"input": str(sample)},
                         headers={"Authorization": f"Bearer {TOKEN}"})
        assert ok.status_code == 202, ok.text


def test_uploaded_file_names_never_become_paths(api_env: dict[str, Any]) -> None:
    from fastapi.testclient import TestClient

    from worker.api import create_app
    from worker.config import load_settings

    settings = load_settings(api_env["env"])
    data = synthetic(api_env["root"], "upload_src").read_bytes()
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(create_app(settings)) as client:
        for i, name in enumerate(["../../../../tmp/evil.usda", "/etc/cron.d/evil.usda",
                                  "..\\..\\evil.usda", "sub/dir/.hidden.usda", "a;rm -rf ~.usda",
                                  "\u202eadsu.usda"]):
            unique = data + f"\n# {i}\n".encode()
            r = client.post("/v1/checkins", headers=auth, files={"file": (name, unique)})
            assert r.status_code == 202, (name, r.text)
            stored = Path(r.json()["input"])
            assert stored.resolve().is_relative_to(settings.upload_dir.resolve()), (name, stored)
            assert stored.suffix == ".usda" and not stored.name.startswith(".")
            assert all(c.isalnum() or c in "._-" for c in stored.name), stored.name
    assert not Path("/tmp/evil.usda").exists() and not Path("/etc/cron.d/evil.usda").exists()


def test_no_shell_with_user_strings() -> None:
    """No shell anywhere in the worker package: subprocesses (if any) take argument lists."""
    import re

    offenders = []
    for path in (ROOT / "worker").rglob("*.py"):
        text = path.read_text()
        for pattern in (r"shell\s*=\s*True", r"os\.system\(", r"os\.popen\(",
                        r"subprocess\.getoutput", r"commands\.getoutput"):
            offenders += [f"{path.name}: {m.group(0)}" for m in re.finditer(pattern, text)]
    assert not offenders, offenders


def send_pickled(url: str, queue: str, job_id: str, marker: Path) -> None:
    """Publish a task message serialized with pickle whose body would create ``marker``."""
    from kombu import Connection

    from worker.queue.app import TASK_NAME

    body: tuple[Any, ...] = ((f"{job_id}", {"id": job_id, "input": str(marker)}), {}, {})
    headers = {"lang": "py", "task": TASK_NAME, "id": job_id, "root_id": job_id,
               "parent_id": None, "group": None, "retries": 0, "argsrepr": "", "kwargsrepr": ""}
    with Connection(url) as conn:
        producer = conn.Producer(serializer="pickle")
        producer.publish(body, routing_key=queue, headers=headers, exchange="",
                         declare=[conn.SimpleQueue(queue).queue])


@pytest.mark.slow
def test_pickled_message_is_refused_and_three_kills_lose_nothing(
        api_env: dict[str, Any], tmp_path: Path) -> None:
    """One real worker: a pickled task message is refused (never runs, worker goes on); then
    the pool process is SIGKILLed in three jobs at random moments: each is redelivered and ends
    once, with an output identical to an undisturbed ``capfit fit``."""
    from worker.config import load_settings
    from worker.contracts.jobs import TERMINAL_STATES, JobRequest, JobState
    from worker.jobs.store import JobStore
    from worker.jobs.submit import submit
    from worker.queue.app import enqueuer, make_celery

    env = {**api_env["env"], "CAPFIT_QUEUE": "q-rel-kill"}
    settings = load_settings(env)
    store = JobStore.from_url(settings.store_url)
    enqueue = enqueuer(make_celery(settings), settings)
    worker = Worker(env, "relkill", tmp_path / "worker.log").start()
    try:
        worker.wait_ready()
        marker = tmp_path / "pickled-ran"
        send_pickled(settings.broker_url, settings.queue, "pickled-job", marker)
        wait_for(lambda: "Refusing to deserialize untrusted content of type pickle" in
                 worker.text(), 20, what="the worker to refuse the pickled message")
        assert worker.alive() and not marker.exists() and store.get("pickled-job") is None

        rng = random.Random(SEED)
        runs = []
        for n in range(3):
            source = synthetic(api_env["assets"], f"killed{n}", ".usdc", frames=3000 + 200 * n,
                               sides=12)
            request = JobRequest.model_validate({"input": str(source)})
            job = submit(request, settings, store, enqueue, source="cli").status

            def running(job_id: str = job.id) -> Any:
                s = store.get(job_id)
                assert s is not None and s.state not in TERMINAL_STATES, s
                return s if s.state is JobState.RUNNING and s.worker_pid else None

            s = wait_for(running, 60, interval=0.01, what="the job to start")
            time.sleep(rng.uniform(0.0, 0.8))  # a random moment of the attempt
            now = store.get(job.id)
            assert now is not None and now.state is JobState.RUNNING, "ended before the kill"
            os.kill(s.worker_pid, signal.SIGKILL)
            def ended(job_id: str = job.id) -> Any:
                x = store.get(job_id)
                return x if x is not None and x.state in TERMINAL_STATES else None

            final = wait_for(ended, 120, what="the job to end")
            runs.append((source, job, final, s.worker_pid))
        assert worker.alive()
    finally:
        worker.stop()
    for source, job, final, victim in runs:
        assert final.state is JobState.SUCCEEDED and final.attempts == 2, final.issues
        assert final.worker_pid != victim
        reference = cli_fit(source, tmp_path / "reference")
        assert_same_asset(Path(final.output.folder), reference)
        asset_dir = job.output_dir(settings.output_root).parent
        assert sorted(p.name for p in asset_dir.iterdir()) == [
            job.key[:16], f"{job.key[:16]}.{job.id}.job.json"]
        _, total = store.list_jobs(asset=job.asset)
        assert total == 1
        assert json.loads(job.record_path(settings.output_root).read_text())["id"] == job.id
