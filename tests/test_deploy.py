"""deploy/: the files parse and agree with each other and with the code (no Docker engine or
cluster here, so they are checked, not run)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from worker.config import ENV_VARS, load_settings

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
K8S = DEPLOY / "k8s"
EXTRA_ENV = {"REDIS_ADDRESS", "REDIS_PASSWORD", "POD_NAME"}


def _docs(path: Path) -> list[dict[str, Any]]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


@pytest.fixture(scope="module")
def k8s() -> dict[tuple[str, str], dict[str, Any]]:
    found = {}
    for path in sorted(K8S.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        for doc in _docs(path):
            found[(doc["kind"], doc["metadata"]["name"])] = doc
    return found


def _target(volume: str) -> str:
    """The container path of a compose ``source:target[:mode]`` volume (source may hold ':-')."""
    parts = volume.rsplit(":", 2)
    return parts[-2] if parts[-1] in ("ro", "rw") else parts[-1]


def _container(doc: dict[str, Any]) -> dict[str, Any]:
    containers = doc["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1
    return dict(containers[0])


def test_dockerfile() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    lines = [line.strip() for line in text.splitlines() if line.strip()
             and not line.lstrip().startswith("#")]
    # The base is an argument (a debootstrap image where Docker Hub is out of reach).
    assert lines[0].startswith("ARG BASE=python:3.11")
    assert all(line.startswith("FROM ${BASE}") for line in lines if line.startswith("FROM "))
    for needed in ("COPY worker/", "COPY profiles/", "COPY schemas/", "COPY pyproject.toml",
                   "COPY --from=wheel", "COPY --from=web"):
        assert any(line.startswith(needed) for line in lines), needed
    # The wheel is installed (its profiles and schemas inside it), never the source tree.
    assert "pip install -e" not in text and re.search(r"pip wheel .*--no-deps", text)
    assert re.search(r"pip install .*\.whl", text) and "npm ci" in text
    user = [line for line in lines if line.startswith("USER ")]
    assert user and user[-1] not in ("USER root", "USER 0")
    assert 'ENTRYPOINT ["capfit"]' in lines and 'CMD ["worker"]' in lines
    ignore = (DEPLOY / "Dockerfile.dockerignore").read_text()
    assert "!worker/**" in ignore and "!profiles/**" in ignore and "!schemas/**" in ignore


def test_hostnet_override() -> None:
    """The test override keeps every service on the host network and names what it needs."""
    base = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())
    override = yaml.safe_load((DEPLOY / "docker-compose.hostnet.yml").read_text())
    services = override["services"]
    assert {"redis", "api", "worker", "worker-2"} == set(services)
    assert all(s["network_mode"] == "host" for s in services.values())
    assert services["redis"]["command"][:3] == ["redis-server", "--appendonly", "yes"]
    worker, extra = services["worker"], services["worker-2"]
    names = {s["command"][s["command"].index("--hostname") + 1] for s in (worker, extra)}
    assert len(names) == 2 and worker["deploy"]["replicas"] == 1
    # worker-2 is defined whole here: the same environment and mounts as the base's worker.
    assert set(extra["environment"]) <= set(ENV_VARS)
    base_worker = base["services"]["worker"]
    assert {_target(m) for m in extra["volumes"]} == {_target(m) for m in base_worker["volumes"]}
    assert extra["command"][0] == base["services"]["worker"]["command"][0] == "worker"


def test_compose() -> None:
    compose = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"redis", "api", "worker", "flower"} <= set(services)
    redis = services["redis"]
    assert redis["command"][:3] == ["redis-server", "--appendonly", "yes"]
    assert "redis-data" in compose["volumes"] and redis["healthcheck"]
    api, worker = services["api"], services["worker"]
    assert api["build"]["dockerfile"] == "deploy/Dockerfile" and api["build"]["context"] == ".."
    assert api["command"][:3] == ["serve", "--host", "0.0.0.0"]
    port = api["command"][api["command"].index("--port") + 1]
    assert api["ports"] == [f"{port}:{port}"]
    assert worker["command"][0] == "worker" and worker["deploy"]["replicas"] >= 2
    assert worker["image"] == api["image"]
    assert services["flower"]["profiles"] == ["flower"]
    for name in ("api", "worker"):
        service = services[name]
        assert service["depends_on"]["redis"]["condition"] == "service_healthy"
        env = service["environment"]
        assert set(env) <= set(ENV_VARS), set(env) - set(ENV_VARS)
        assert env["CAPFIT_BROKER_URL"].startswith("redis://redis:6379")
        assert env["CAPFIT_API_TOKEN"].startswith("${CAPFIT_API_TOKEN:?")
        mounts = {_target(m) for m in service["volumes"]}
        assert {env["CAPFIT_OUTPUT_ROOT"], env["CAPFIT_ASSET_ROOTS"]} <= mounts
    settings = load_settings({k: str(v) for k, v in worker["environment"].items()})
    grace = worker["stop_grace_period"]
    assert grace.endswith("m") and int(grace[:-1]) * 60 >= settings.soft_time_limit


def test_kubernetes_manifests_fit_together(k8s: dict[tuple[str, str], dict[str, Any]]) -> None:
    kinds = {kind for kind, _ in k8s}
    assert {"Deployment", "Service", "ConfigMap", "Secret", "ScaledObject", "StatefulSet",
            "PersistentVolumeClaim", "TriggerAuthentication", "Namespace"} <= kinds
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert sorted(kustomization["resources"]) == sorted(
        p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")

    config = k8s[("ConfigMap", "capfit-config")]["data"]
    secret = k8s[("Secret", "capfit-secrets")]["stringData"]
    assert {"CAPFIT_BROKER_URL", "CAPFIT_API_TOKEN"} <= set(secret)
    assert set(config) | set(secret) <= set(ENV_VARS) | EXTRA_ENV
    settings = load_settings({**config, **secret})
    api, worker = k8s[("Deployment", "capfit-api")], k8s[("Deployment", "capfit-worker")]
    for deployment in (api, worker):
        labels = deployment["spec"]["template"]["metadata"]["labels"]
        assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
        container = _container(deployment)
        refs = {next(iter(r.values()))["name"] for r in container["envFrom"]}
        assert refs == {"capfit-config", "capfit-secrets"}
        mounts = {m["mountPath"] for m in container["volumeMounts"]}
        assert {config["CAPFIT_OUTPUT_ROOT"], config["CAPFIT_ASSET_ROOTS"]} <= mounts
        claims = {v["persistentVolumeClaim"]["claimName"]
                  for v in deployment["spec"]["template"]["spec"]["volumes"]}
        assert claims == {"capfit-data"}
        assert ("PersistentVolumeClaim", "capfit-data") in k8s
    assert k8s[("PersistentVolumeClaim", "capfit-data")]["spec"]["accessModes"] == [
        "ReadWriteMany"]

    api_container = _container(api)
    assert api_container["args"][0] == "serve"
    port = int(api_container["args"][api_container["args"].index("--port") + 1])
    named = {p["name"]: p["containerPort"] for p in api_container["ports"]}
    assert named["http"] == port
    for probe in ("readinessProbe", "livenessProbe"):
        assert api_container[probe]["httpGet"] == {"path": "/healthz", "port": "http"}
    service = k8s[("Service", "capfit-api")]
    assert service["spec"]["selector"].items() <= api["spec"]["template"]["metadata"][
        "labels"].items()
    assert service["spec"]["ports"][0]["targetPort"] == "http"

    worker_container = _container(worker)
    assert worker_container["args"][0] == "worker"
    grace = worker["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert grace >= settings.soft_time_limit

    scaled = k8s[("ScaledObject", "capfit-worker")]
    assert scaled["spec"]["scaleTargetRef"]["name"] == worker["metadata"]["name"]
    (trigger,) = scaled["spec"]["triggers"]
    assert trigger["type"] == "redis"
    assert trigger["metadata"]["listName"] == settings.queue
    assert trigger["metadata"]["addressFromEnv"] in config
    assert trigger["metadata"]["databaseIndex"] == settings.broker_url.rsplit("/", 1)[1]
    assert trigger["authenticationRef"]["name"] in {n for k, n in k8s
                                                    if k == "TriggerAuthentication"}
    assert scaled["spec"]["minReplicaCount"] >= 1

    redis = k8s[("StatefulSet", "redis")]
    args = _container(redis)["args"]
    assert args[args.index("--appendonly") + 1] == "yes"
    redis_service = k8s[("Service", "redis")]
    host_port = config["REDIS_ADDRESS"].split(":")
    assert host_port == ["redis", str(redis_service["spec"]["ports"][0]["port"])]
    assert f"@{config['REDIS_ADDRESS']}/" in secret["CAPFIT_BROKER_URL"]


def test_readme_covers_several_machines() -> None:
    text = (DEPLOY / "README.md").read_text()
    assert "## Running workers on several machines against one Redis" in text
    for name in ("CAPFIT_BROKER_URL", "CAPFIT_RESULT_BACKEND", "CAPFIT_API_TOKEN",
                 "CAPFIT_ASSET_ROOTS", "CAPFIT_OUTPUT_ROOT", "CAPFIT_PROFILE_DIRS"):
        assert f"`{name}`" in text
    for phrase in ("appendonly", "capfit reindex", "SIGTERM", "--hostname", "KEDA"):
        assert phrase in text
