"""worker.logs: one configuration, JSON lines for services and plain lines for the command line."""

from __future__ import annotations

import io
import json
import logging

import pytest

from worker.config import debug_enabled, log_level
from worker.logs import configure


@pytest.fixture(autouse=True)
def _restore_root_logger():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def test_json_lines_carry_the_extra_fields_and_the_exception() -> None:
    out = io.StringIO()
    configure("json", "INFO", stream=out)
    log = logging.getLogger("worker.jobs.store")
    log.info("job %s: %s -> %s", "abc", "queued", "running",
             extra={"job_id": "abc", "state": "running"})
    log.debug("not shown at INFO")
    try:
        raise ValueError("boom")
    except ValueError:
        log.exception("job failed", extra={"job_id": "abc"})
    lines = [json.loads(line) for line in out.getvalue().splitlines()]
    assert len(lines) == 2
    first, second = lines
    assert first["message"] == "job abc: queued -> running"
    assert (first["level"], first["logger"], first["job_id"], first["state"]) == (
        "info", "worker.jobs.store", "abc", "running")
    assert first["time"].endswith("+00:00")
    assert second["level"] == "error" and "ValueError: boom" in second["exception"]


def test_configure_twice_keeps_one_handler_and_plain_style_is_one_line() -> None:
    first, second = io.StringIO(), io.StringIO()
    configure("json", "INFO", stream=first)
    configure("plain", "WARNING", stream=second)
    log = logging.getLogger("worker.cli")
    log.info("hidden")
    log.warning("careful")
    assert first.getvalue() == ""
    assert second.getvalue() == "WARNING worker.cli: careful\n"


def test_level_comes_from_the_environment_and_bad_levels_are_refused(
        monkeypatch: pytest.MonkeyPatch) -> None:
    out = io.StringIO()
    monkeypatch.setenv("CAPFIT_LOG_LEVEL", "debug")
    configure("json", stream=out)
    assert logging.getLogger().level == logging.DEBUG
    monkeypatch.delenv("CAPFIT_LOG_LEVEL")
    configure("plain", stream=out)
    assert logging.getLogger().level == logging.WARNING
    with pytest.raises(ValueError, match="not a logging level"):
        configure("json", "LOUD", stream=out)


def test_settings_helpers_read_the_given_environment() -> None:
    assert log_level({}, default="WARNING") == "WARNING"
    assert log_level({"CAPFIT_LOG_LEVEL": " error "}) == "ERROR"
    assert debug_enabled({"CAPFIT_DEBUG": "1"}) and not debug_enabled({})
