"""The deploy/ stack, run: the image built from deploy/Dockerfile, the compose stack (Redis with
AOF, the API, two workers) on the host network, a rig checked in through the HTTP API and its
output stage read back with usd-core from the shared output folder.

Needs a Docker engine and Compose (the ``docker compose`` plugin or Debian's v1
``docker-compose``). Where no engine answers but ``dockerd`` is installed and we are root, the
test starts one and stops it at the end. The base image is ``$CAPFIT_DOCKER_BASE``, by default
``local/debian-python:bookworm``, made with debootstrap when missing (Docker Hub is not
reachable here). Skipped, saying why, when any of that is missing -- except in CI (CI=true),
where ``scripts/test.sh`` installs the packages and a skip would hide the stack: there it fails.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from tests.fit_checks import physics_capsules
from tests.queue_support import free_port, wait_for
from tests.support import ROOT

pytestmark = pytest.mark.slow

REPO = ROOT
DEPLOY = REPO / "deploy"
BASE_IMAGE = os.environ.get("CAPFIT_DOCKER_BASE", "local/debian-python:bookworm")
IMAGE = "capfit:test"
REDIS_IMAGE = "capfit-redis:test"
CA_BUNDLE = Path("/etc/ssl/certs/ca-certificates.crt")
TOKEN = "docker-stack-token-0123456789"
CONTAINER_OUT = Path("/data/out")


def _unavailable(reason: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"the Docker stack test cannot run in CI: {reason}")
    pytest.skip(reason)


def _run(cmd: list[str], timeout: float, env: dict[str, str] | None = None,
         check: bool = True) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})
    if check and done.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {done.returncode}:\n"
                             f"{done.stdout[-4000:]}\n{done.stderr[-4000:]}")
    return done


def _answers(docker: str) -> bool:
    return _run([docker, "info", "--format", "{{.ServerVersion}}"], 30, check=False).returncode == 0


def _build_client() -> str | None:
    """A docker CLI that builds with BuildKit (secrets, cache mounts): one with the buildx
    plugin, or Debian's docker.io 20.10 client, whose BuildKit is built in."""
    for candidate in dict.fromkeys(filter(None, [shutil.which("docker"), "/usr/bin/docker"])):
        if not Path(candidate).is_file():
            continue
        if _run([candidate, "buildx", "version"], 30, check=False).returncode == 0:
            return candidate
        version = _run([candidate, "version", "--format", "{{.Client.Version}}"], 30, check=False)
        if version.stdout.strip().split(".")[0] in {"18", "19", "20", "21", "22"}:
            return candidate
    return None


def _compose_command(docker: str) -> list[str] | None:
    if _run([docker, "compose", "version"], 30, check=False).returncode == 0:
        return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The docker CLI to use, with an engine answering; starts dockerd when there is none."""
    docker = _build_client()
    if docker is None:
        _unavailable("no docker CLI that builds with BuildKit (docker buildx, or Debian's docker.io)")
    assert docker is not None
    started: subprocess.Popen[bytes] | None = None
    if not _answers(docker):
        dockerd = shutil.which("dockerd") or ("/usr/sbin/dockerd" if Path("/usr/sbin/dockerd").is_file()
                                              else None)
        if dockerd is None or os.geteuid() != 0:
            _unavailable("no Docker engine answers, and dockerd is not installed (or we are not root)")
        assert dockerd is not None
        log = (tmp_path_factory.mktemp("dockerd") / "dockerd.log").open("wb")
        started = subprocess.Popen([dockerd], stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while not _answers(docker):
            if started.poll() is not None or time.monotonic() > deadline:
                started.kill()
                _unavailable(f"dockerd did not start (see {log.name})")
            time.sleep(0.5)
    try:
        yield docker
    finally:
        if started is not None:
            started.terminate()
            try:
                started.wait(timeout=60)
            except subprocess.TimeoutExpired:
                started.kill()
                started.wait()


def _ensure_base(docker: str, scratch: Path) -> None:
    if _run([docker, "image", "inspect", BASE_IMAGE], 30, check=False).returncode == 0:
        return
    if BASE_IMAGE != "local/debian-python:bookworm":
        _unavailable(f"the base image {BASE_IMAGE} is missing")
    debootstrap = shutil.which("debootstrap") or "/usr/sbin/debootstrap"
    if not Path(debootstrap).is_file():
        _unavailable(f"the base image {BASE_IMAGE} is missing and debootstrap is not installed")
    # A minimal Debian with Python (about 45 s): python:3.11-slim's stand-in.
    rootfs = scratch / "rootfs"
    _run([debootstrap, "--variant=minbase", "--include=python3,python3-venv,python3-pip,ca-certificates",
          "bookworm", str(rootfs), "http://deb.debian.org/debian"], 600)
    tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
    imported = subprocess.run([docker, "import", "-", BASE_IMAGE], stdin=tar.stdout,
                              capture_output=True, timeout=300)
    assert tar.wait() == 0 and imported.returncode == 0, imported.stderr
    shutil.rmtree(rootfs, ignore_errors=True)


def _build(docker: str, dockerfile: Path, tag: str, context: Path) -> float:
    cmd = [docker, "build", "-f", str(dockerfile), "-t", tag, "--network", "host",
           "--build-arg", f"BASE={BASE_IMAGE}"]
    if CA_BUNDLE.is_file():
        cmd += ["--secret", f"id=ca,src={CA_BUNDLE}"]
    start = time.monotonic()
    _run([*cmd, str(context)], 900, env={"DOCKER_BUILDKIT": "1"})
    return time.monotonic() - start


@pytest.fixture(scope="module")
def images(engine: str, tmp_path_factory: pytest.TempPathFactory) -> str:
    _ensure_base(engine, tmp_path_factory.mktemp("base"))
    took = _build(engine, DEPLOY / "Dockerfile", IMAGE, REPO)
    took_redis = _build(engine, DEPLOY / "Dockerfile.redis", REDIS_IMAGE, DEPLOY)
    print(f"image build: capfit {took:.1f} s, redis {took_redis:.1f} s")
    return engine


def _stack_file(compose: list[str], env: dict[str, str], target: Path) -> None:
    """deploy/docker-compose.yml + the host-network override, rendered by Compose, without the
    api's published ports (the host network has none to publish) and without build sections
    (the images are built above)."""
    rendered = _run([*compose, "-f", str(DEPLOY / "docker-compose.yml"),
                     "-f", str(DEPLOY / "docker-compose.hostnet.yml"), "config"], 60, env=env).stdout
    doc: dict[str, Any] = yaml.safe_load(rendered)
    doc.pop("name", None)
    for service in doc["services"].values():
        service.pop("ports", None)
        service.pop("build", None)
        # Every service that runs by default is on the host network (optional ones, behind a
        # compose profile, are not started here).
        assert service.get("profiles") or service.get("network_mode") == "host", service
    target.write_text(yaml.safe_dump(doc, sort_keys=False))


def test_compose_stack_fits_a_checked_in_rig(images: str, tmp_path: Path,
                                             humanoid_glb: Path) -> None:
    docker = images
    compose = _compose_command(docker)
    if compose is None:
        _unavailable("no Docker Compose (the `docker compose` plugin or docker-compose)")
    assert compose is not None
    folders = {name: tmp_path / name for name in ("assets", "out", "profiles")}
    for folder in folders.values():
        folder.mkdir()
    folders["out"].chmod(0o777)  # the image runs as uid 10001
    shutil.copyfile(humanoid_glb, folders["assets"] / "humanoid.glb")
    api_port = free_port()
    env = {"CAPFIT_API_TOKEN": TOKEN, "CAPFIT_TEST_REDIS_PORT": str(free_port()),
           "CAPFIT_TEST_API_PORT": str(api_port), "CAPFIT_IMAGE": IMAGE,
           "CAPFIT_REDIS_IMAGE": REDIS_IMAGE,
           **{f"CAPFIT_HOST_{name.upper()}": str(folder) for name, folder in folders.items()}}
    stack = tmp_path / "stack.yml"
    _stack_file(compose, env, stack)
    project = [*compose, "-p", f"capfit-test-{os.getpid()}", "-f", str(stack)]
    start = time.monotonic()
    try:
        _run([*project, "up", "-d", "--no-build"], 300, env=env)
        url = f"http://127.0.0.1:{api_port}"

        def healthy() -> bool:
            try:
                return httpx.get(url + "/healthz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(healthy, 90, interval=0.5, what="the API in its container")
        r = httpx.post(url + "/v1/jobs", json={"input": "/data/assets/humanoid.glb"},
                       headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]

        def ended() -> dict[str, Any] | None:
            doc: dict[str, Any] = httpx.get(f"{url}/v1/jobs/{job_id}", timeout=10).json()
            return doc if doc["state"] in ("succeeded", "failed", "cancelled") else None

        final = wait_for(ended, 240, interval=0.5, what="the job in the containers")
        assert final["state"] == "succeeded", final["issues"]
        assert final["worker_host"].split("@")[0] in ("capfit-1", "capfit-2"), final["worker_host"]
        print(f"stack up to succeeded: {time.monotonic() - start:.1f} s")

        def on_host(container_path: str) -> Path:
            return folders["out"] / Path(container_path).relative_to(CONTAINER_OUT)

        from pxr import Usd

        report = json.loads(on_host(final["output"]["report"]).read_text())
        stage = Usd.Stage.Open(str(on_host(final["output"]["root_layer"])))
        assert stage, "the output stage does not open"
        capsules = physics_capsules(stage)
        assert capsules and len(capsules) == len(report["colliders"]), (sorted(capsules), report)
    except BaseException:
        logs = _run([*project, "logs", "--no-color", "--tail", "60"], 60, env=env, check=False)
        print(logs.stdout[-8000:], logs.stderr[-2000:])
        raise
    finally:
        _run([*project, "down", "-v", "--remove-orphans", "-t", "15"], 180, env=env, check=False)
