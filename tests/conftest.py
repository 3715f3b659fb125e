"""Shared fixtures (helpers that test modules call live in ``tests/support.py``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from tests.queue_support import redis_url
from tests.rigs import write_humanoid_glb

if TYPE_CHECKING:
    from fastapi.testclient import TestClient

    from worker.config import Settings
    from worker.core.synthetic import SyntheticRig


# --------------------------------------------------------------------------------------------
# The synthetic humanoid, built once: tests only read these (a test that changes the rig makes
# its own with make_humanoid, or dataclasses.replace on this one)
# --------------------------------------------------------------------------------------------


def _freeze(value: object) -> None:
    """Every numpy array reachable through ``value``'s dataclass fields made read-only, so a
    test that writes into the shared rig fails there instead of changing the others' input."""
    import dataclasses

    import numpy as np

    if isinstance(value, np.ndarray):
        value.flags.writeable = False
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for field in dataclasses.fields(value):
            _freeze(getattr(value, field.name))
    elif isinstance(value, list | tuple):
        for item in value:
            _freeze(item)
    elif isinstance(value, dict):
        for item in value.values():
            _freeze(item)


@pytest.fixture(scope="session")
def humanoid() -> SyntheticRig:
    """``make_humanoid(frames=0)``: the standing synthetic humanoid and its true radii, no
    animation; its arrays are read-only (shared by every test that asks for it)."""
    from worker.core.synthetic import make_humanoid

    built = make_humanoid(frames=0)
    _freeze(built)
    return built


@pytest.fixture(scope="session")
def humanoid_glb(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``make_humanoid(frames=6)`` as ``humanoid.glb`` (asset name "humanoid"), written once into
    a session folder: an input file tests fit (outputs go elsewhere), never change."""
    return write_humanoid_glb(tmp_path_factory.mktemp("humanoid") / "humanoid.glb", frames=6)


# --------------------------------------------------------------------------------------------
# Redis: one server for the whole session, each module (or test) on its own database number
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def redis_base_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The test Redis base URL, no database number: ``$CAPFIT_TEST_REDIS_URL`` (what
    ``scripts/test.sh`` gives CI) or one private ``redis-server`` started on first use and
    stopped at the end of the session. Modules run one after another and each flushes its own
    database number first, so sharing the server is what CI does anyway; a test that stops or
    restarts Redis starts its own :class:`tests.queue_support.RedisServer`."""
    # Detached (daemonized): tests that count the test process's children must not see it.
    with redis_url(tmp_path_factory.mktemp("redis"), detach=True) as url:
        yield url


# --------------------------------------------------------------------------------------------
# The HTTP API on a module's test area: a module defines an ``area`` fixture whose "env" holds
# its CAPFIT_* settings (Redis URL, roots, token); these build the app on it.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def settings(area: dict[str, Any]) -> Settings:
    from worker.config import load_settings

    return load_settings(area["env"])


@pytest.fixture(scope="module")
def client(settings: Settings) -> Iterator[TestClient]:
    from fastapi.testclient import TestClient

    from worker.api.app import create_app

    with TestClient(create_app(settings)) as c:
        yield c
