"""``/healthz`` (liveness and Redis reachability) and ``/metrics`` (Prometheus)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse

from worker import __version__
from worker.api.deps import BrokerDep, SettingsDep, StoreDep
from worker.api.metrics import render
from worker.api.problems import PROBLEM_MEDIA_TYPE, PROBLEM_RESPONSES, problem
from worker.issues import issue
from worker.jobs.store import queue_depth

router = APIRouter()


@router.get("/healthz", summary="Liveness and Redis reachability",
            responses={503: PROBLEM_RESPONSES[503]})
def healthz(settings: SettingsDep, store: StoreDep, broker: BrokerDep) -> Any:  # noqa: D103 - a docstring would become the OpenAPI description
    checks: dict[str, str] = {}
    try:
        store.ping()
        checks["store"] = "ok"
        broker.ping()
        checks["broker"] = "ok"
        depth = queue_depth(broker, settings.queue)
    except Exception as err:  # noqa: BLE001 - any failure of a check is "unavailable" (503), as before
        doc = problem(issue("JOB_UNAVAILABLE", detail=f"{type(err).__name__}: {err}"))
        body = {**doc.model_dump(mode="json", exclude_none=True), "checks": checks}
        return JSONResponse(body, status_code=503, media_type=PROBLEM_MEDIA_TYPE)
    return {"status": "ok", "version": __version__, "checks": checks, "queue_depth": depth}


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(settings: SettingsDep, store: StoreDep, broker: BrokerDep) -> Response:  # noqa: D103 - a docstring would become the OpenAPI description
    body, content_type = render(store, broker, settings.queue)
    return Response(body, media_type=content_type)
