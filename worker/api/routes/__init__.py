"""The API's routes, one :class:`fastapi.APIRouter` per group; :func:`worker.api.app.create_app`
includes them in this order: :mod:`~worker.api.routes.jobs` (``/v1/jobs``, ``/v1/checkins``),
:mod:`~worker.api.routes.issues` (``/v1/issues``), :mod:`~worker.api.routes.health`
(``/healthz``, ``/metrics``), :mod:`~worker.api.routes.docs` (``/docs``, when enabled) and
:mod:`~worker.api.routes.qa` (the dashboard, ``/qa``)."""
