"""Queue, worker and API settings, read from the environment (one place, one dataclass).

The environment is the interface that scripts, containers and other tools rely on:

=========================== =================================================================
``CAPFIT_BROKER_URL``       Celery broker (default ``redis://127.0.0.1:6379/0``)
``CAPFIT_RESULT_BACKEND``   Celery result backend *and* the job store (default: the broker URL)
``CAPFIT_API_TOKEN``        bearer token required for every write to the API
``CAPFIT_READ_TOKEN_REQUIRED`` ``1``/``0``: the fitted asset's files (``/qa/files/...``: layers,
                            report, previews, GLB, zip) need the token too (default: on for
                            ``capfit serve``, off with ``--insecure-dev``)
``CAPFIT_API_DOCS``         ``1``: serve the interactive API page at ``/docs`` (Swagger UI from
                            the dashboard's ``node_modules``, never a CDN; default off;
                            ``/openapi.json`` is always served)
``CAPFIT_QA_NODE_MODULES``  a ``node_modules`` folder holding three.js (and ``swagger-ui-dist``)
                            for the dashboard's 3D view and ``/docs`` (default:
                            ``worker/qa_web/node_modules``, then the repository's)
``CAPFIT_API_URL``          where ``capfit submit`` / ``capfit watch`` reach the API (optional)
``CAPFIT_ASSET_ROOTS``      ``:``-separated folders that job inputs may come from
``CAPFIT_OUTPUT_ROOT``      where asset folders are written (default ``./capfit-out``)
``CAPFIT_UPLOAD_DIR``       where uploaded check-ins are kept (default ``<output root>/.uploads``)
``CAPFIT_PROFILE_DIRS``     extra profile folders (read by :mod:`worker.profiles.library` at every job)
``CAPFIT_MAX_UPLOAD_BYTES`` upload size limit (default 512 MiB)
``CAPFIT_JOB_SOFT_LIMIT``   seconds before a job is asked to stop (``JOB_TIMEOUT``; default 600)
``CAPFIT_JOB_HARD_LIMIT``   seconds before its process is killed (default soft + 60)
``CAPFIT_VISIBILITY_TIMEOUT`` seconds an unacknowledged message stays invisible (default 3600)
``CAPFIT_MAX_TASKS_PER_CHILD`` jobs per pool process before it is replaced (default 25)
``CAPFIT_MAX_RETRIES``      retries of a transient failure (default 3)
``CAPFIT_LEASE_SECONDS``    a running job's lease: renewed every quarter of it by the job's
                            process; a ``running`` job whose lease lapsed is queued again by the
                            sweeper (default 60)
``CAPFIT_SWEEP_INTERVAL``   seconds between two sweeps for orphaned jobs (default 30; 0: no
                            sweeper process beside the worker)
``CAPFIT_QUEUE``            queue name (default ``capfit``)
``CAPFIT_MAX_FILE_BYTES``   largest rig file a job reads (default 512 MiB)
``CAPFIT_MAX_VERTICES``     most vertices in one rig (default 5 000 000)
``CAPFIT_MAX_JOINTS``       most joints in one rig (default 4096)
``CAPFIT_MAX_ANIMATION_SAMPLES`` most frames x joints over all clips (default 2 000 000)
``CAPFIT_LOAD_SECONDS``     wall time of the process that reads a file (default: 80 % of the
                            soft job limit, at most 300 s)
``CAPFIT_LOAD_MEMORY_BYTES`` address space that process may add to what it maps before it
                            reads (its libraries, threads). Default: derived from the limits
                            above, 256 MiB + the file size limit + 1 KiB per allowed vertex
                            + 1 KiB per allowed animation sample (7.4 GiB with the defaults;
                            :func:`worker.core.limits.derived_load_memory`); set it to override
``CAPFIT_LOG_LEVEL``        ``DEBUG``, ``INFO``, ``WARNING`` or ``ERROR`` (default INFO for the
                            services' JSON lines, WARNING for the command line; :mod:`worker.logs`)
``CAPFIT_DEBUG``            non-empty: coded errors also print the Python traceback that led to them
=========================== =================================================================

The limit variables are read by ``capfit fit`` too (its ``--max-...`` options win); exceeding
one is the coded error ``IMPORT_LIMIT_EXCEEDED`` (time: ``IMPORT_LOADER_TIMEOUT``).

Nothing here is cached: :func:`load_settings` reads the environment each time it is called.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from worker.core.limits import Limits
from worker.issues import CapfitError

DEFAULT_BROKER_URL = "redis://127.0.0.1:6379/0"

ENV_VARS = (
    "CAPFIT_BROKER_URL",
    "CAPFIT_RESULT_BACKEND",
    "CAPFIT_API_TOKEN",
    "CAPFIT_READ_TOKEN_REQUIRED",
    "CAPFIT_API_DOCS",
    "CAPFIT_QA_NODE_MODULES",
    "CAPFIT_API_URL",
    "CAPFIT_ASSET_ROOTS",
    "CAPFIT_OUTPUT_ROOT",
    "CAPFIT_UPLOAD_DIR",
    "CAPFIT_PROFILE_DIRS",
    "CAPFIT_MAX_UPLOAD_BYTES",
    "CAPFIT_JOB_SOFT_LIMIT",
    "CAPFIT_JOB_HARD_LIMIT",
    "CAPFIT_VISIBILITY_TIMEOUT",
    "CAPFIT_MAX_TASKS_PER_CHILD",
    "CAPFIT_MAX_RETRIES",
    "CAPFIT_LEASE_SECONDS",
    "CAPFIT_SWEEP_INTERVAL",
    "CAPFIT_QUEUE",
    "CAPFIT_MAX_FILE_BYTES",
    "CAPFIT_MAX_VERTICES",
    "CAPFIT_MAX_JOINTS",
    "CAPFIT_MAX_ANIMATION_SAMPLES",
    "CAPFIT_LOAD_SECONDS",
    "CAPFIT_LOAD_MEMORY_BYTES",
    "CAPFIT_LOG_LEVEL",
    "CAPFIT_DEBUG",
)
"""Every variable this module reads (the deploy tests check the manifests against it)."""

RETRY_BACKOFF_MAX = 60.0
"""Longest wait between two retries, seconds (retries wait 2, 4, 8, ... up to this)."""


@dataclass(frozen=True)
class Settings:
    """Every setting of the queue, the worker and the API, one field per ``CAPFIT_*`` variable of
    the table above; built by :func:`load_settings`, validated by :meth:`check`."""

    broker_url: str = DEFAULT_BROKER_URL
    result_backend: str = DEFAULT_BROKER_URL
    api_token: str | None = None
    read_token_required: bool | None = None
    """Whether reads of asset files need the token; None: the server decides (on unless
    ``--insecure-dev``)."""
    api_docs: bool = False
    """Serve ``/docs`` (Swagger UI from local files)."""
    qa_node_modules: Path | None = None
    """Where the dashboard finds three.js first (``CAPFIT_QA_NODE_MODULES``; see
    :func:`worker.api.web.vendor_root`)."""
    asset_roots: tuple[Path, ...] = ()
    output_root: Path = field(default_factory=lambda: Path("capfit-out").resolve())
    upload_dir: Path = field(default_factory=lambda: Path("capfit-out/.uploads").resolve())
    max_upload_bytes: int = 512 * 1024 * 1024
    soft_time_limit: float = 600.0
    hard_time_limit: float = 660.0
    visibility_timeout: float = 3600.0
    max_tasks_per_child: int = 25
    max_retries: int = 3
    lease_seconds: float = 60.0
    """A running job's lease (renewed every quarter of it); lapsed: the sweeper requeues it."""
    sweep_interval: float = 30.0
    """Seconds between sweeps for orphaned jobs; 0 disables the worker's sweeper process."""
    max_worker_lost: int = 2
    """Deliveries whose worker process died before this job is failed (``JOB_WORKER_LOST``)."""
    queue: str = "capfit"
    key_prefix: str = "capfit"
    """Prefix of the job-store keys in Redis."""
    limits: Limits = field(default_factory=Limits)
    """Resource limits of every job (``load_seconds`` already fitted to the soft limit)."""

    @property
    def store_url(self) -> str:
        """The job store lives in the result-backend Redis."""
        return self.result_backend

    @property
    def load_seconds(self) -> float:
        """Wall time allowed to the file loader (by default well inside the soft limit)."""
        return self.limits.load_seconds

    def check(self) -> Settings:
        """Raise ``JOB_CONFIG`` for settings that would lose or duplicate jobs."""
        if self.hard_time_limit <= self.soft_time_limit:
            _bad(f"CAPFIT_JOB_HARD_LIMIT ({self.hard_time_limit:g} s) must exceed "
                 f"CAPFIT_JOB_SOFT_LIMIT ({self.soft_time_limit:g} s)")
        # A message reserved longer than visibility_timeout is handed to a second worker: the
        # timeout must cover the longest job plus the longest retry wait (ETA messages count).
        needed = self.hard_time_limit + RETRY_BACKOFF_MAX
        if self.visibility_timeout <= needed:
            _bad(f"CAPFIT_VISIBILITY_TIMEOUT ({self.visibility_timeout:g} s) must exceed the "
                 f"hard job limit plus the longest retry wait ({needed:g} s)")
        if self.max_upload_bytes <= 0:
            _bad("CAPFIT_MAX_UPLOAD_BYTES must be positive")
        if self.lease_seconds < 2:
            _bad(f"CAPFIT_LEASE_SECONDS ({self.lease_seconds:g} s) must be at least 2")
        if self.sweep_interval < 0:
            _bad("CAPFIT_SWEEP_INTERVAL must not be negative")
        if self.max_tasks_per_child < 1:
            _bad("CAPFIT_MAX_TASKS_PER_CHILD must be at least 1")
        return self


def _bad(detail: str) -> None:
    raise CapfitError("JOB_CONFIG", detail=detail)


def _number(env: Mapping[str, str], name: str, default: float) -> float:
    raw = env.get(name, "").strip()
    if not raw:
        return default
    try:
        return float(raw)
    except ValueError:
        raise CapfitError("JOB_CONFIG", detail=f"{name}={raw!r} is not a number") from None


def _flag(env: Mapping[str, str], name: str) -> bool | None:
    raw = env.get(name, "").strip().lower()
    if not raw:
        return None
    if raw in ("1", "true", "yes", "on"):
        return True
    if raw in ("0", "false", "no", "off"):
        return False
    raise CapfitError("JOB_CONFIG", detail=f"{name}={raw!r} is not 1/0, true/false, yes/no or on/off")


def _roots(raw: str) -> tuple[Path, ...]:
    return tuple(Path(p).expanduser().resolve() for p in raw.split(":") if p.strip())


_LIMIT_VARS = {
    "max_file_bytes": "CAPFIT_MAX_FILE_BYTES",
    "max_vertices": "CAPFIT_MAX_VERTICES",
    "max_joints": "CAPFIT_MAX_JOINTS",
    "max_animation_samples": "CAPFIT_MAX_ANIMATION_SAMPLES",
    "load_seconds": "CAPFIT_LOAD_SECONDS",
    "load_memory_bytes": "CAPFIT_LOAD_MEMORY_BYTES",
}


def load_limits(given: Mapping[str, float | None] | None = None,
                env: Mapping[str, str] | None = None,
                default_load_seconds: float | None = None) -> Limits:
    """Job limits: ``given`` values (CLI options; None = not given), then the ``CAPFIT_MAX_...``
    variables of ``env``, then :class:`Limits`' defaults.

    Raises
    ------
    CapfitError
        ``JOB_CONFIG`` for a value that is not a positive number.
    """
    env = os.environ if env is None else env
    given = given or {}
    defaults = Limits()
    values: dict[str, float] = {}
    for name, var in _LIMIT_VARS.items():
        default = getattr(defaults, name)
        if name == "load_seconds" and default_load_seconds is not None:
            default = default_load_seconds
        if name == "load_memory_bytes":
            default = 0  # derived by Limits from the limits read here
        value = given.get(name)
        source = f"--{name.replace('_', '-')}"
        if value is None:
            value, source = _number(env, var, default), var
            if name == "load_memory_bytes" and not env.get(var, "").strip():
                continue
        if not value > 0:
            _bad(f"{source} must be positive, not {value:g}")
        values[name] = value if name == "load_seconds" else int(value)
    layer_roots = tuple(str(p) for p in _roots(env.get("CAPFIT_ASSET_ROOTS", "")))
    return Limits(**values, layer_roots=layer_roots)  # type: ignore[arg-type]  # by name


def load_api_endpoint(env: Mapping[str, str] | None = None) -> tuple[str | None, str | None]:
    """Where the CLI reaches the check-in API: ``CAPFIT_API_URL`` and ``CAPFIT_API_TOKEN`` of
    ``env`` (default: ``os.environ``), each None when unset or blank.

    Read on its own, without :func:`load_settings`' checks: a client of the API needs none of
    the queue's settings to be valid.
    """
    env = os.environ if env is None else env
    url = env.get("CAPFIT_API_URL", "").strip().rstrip("/") or None
    token = env.get("CAPFIT_API_TOKEN", "").strip() or None
    return url, token


def load_settings(env: Mapping[str, str] | None = None) -> Settings:
    """Settings from ``env`` (default: ``os.environ``), validated with :meth:`Settings.check`."""
    env = os.environ if env is None else env
    broker = env.get("CAPFIT_BROKER_URL", "").strip() or DEFAULT_BROKER_URL
    output_root = Path(env.get("CAPFIT_OUTPUT_ROOT", "").strip() or "capfit-out").expanduser()
    output_root = output_root.resolve()
    upload = env.get("CAPFIT_UPLOAD_DIR", "").strip()
    node_modules = env.get("CAPFIT_QA_NODE_MODULES", "").strip()
    soft = _number(env, "CAPFIT_JOB_SOFT_LIMIT", 600.0)
    hard = _number(env, "CAPFIT_JOB_HARD_LIMIT", soft + 60.0)
    # The file loader must give up well inside the job's soft limit.
    limits = load_limits(env=env, default_load_seconds=max(1.0, min(300.0, soft * 0.8)))
    _, api_token = load_api_endpoint(env)
    return Settings(
        broker_url=broker,
        result_backend=env.get("CAPFIT_RESULT_BACKEND", "").strip() or broker,
        api_token=api_token,
        read_token_required=_flag(env, "CAPFIT_READ_TOKEN_REQUIRED"),
        api_docs=bool(_flag(env, "CAPFIT_API_DOCS")),
        qa_node_modules=Path(node_modules).expanduser() if node_modules else None,
        asset_roots=_roots(env.get("CAPFIT_ASSET_ROOTS", "")),
        output_root=output_root,
        upload_dir=Path(upload).expanduser().resolve() if upload else output_root / ".uploads",
        max_upload_bytes=int(_number(env, "CAPFIT_MAX_UPLOAD_BYTES", 512 * 1024 * 1024)),
        soft_time_limit=soft,
        hard_time_limit=hard,
        visibility_timeout=_number(env, "CAPFIT_VISIBILITY_TIMEOUT",
                                   max(3600.0, 2 * hard + 2 * RETRY_BACKOFF_MAX)),
        max_tasks_per_child=int(_number(env, "CAPFIT_MAX_TASKS_PER_CHILD", 25)),
        max_retries=int(_number(env, "CAPFIT_MAX_RETRIES", 3)),
        lease_seconds=_number(env, "CAPFIT_LEASE_SECONDS", 60.0),
        sweep_interval=_number(env, "CAPFIT_SWEEP_INTERVAL", 30.0),
        queue=env.get("CAPFIT_QUEUE", "").strip() or "capfit",
        limits=limits,
    ).check()


def log_level(env: Mapping[str, str] | None = None, default: str = "INFO") -> str:
    """``CAPFIT_LOG_LEVEL`` (upper-cased), or ``default`` when it is unset or blank."""
    env = os.environ if env is None else env
    return env.get("CAPFIT_LOG_LEVEL", "").strip().upper() or default


def debug_enabled(env: Mapping[str, str] | None = None) -> bool:
    """``CAPFIT_DEBUG`` is set to anything non-empty."""
    env = os.environ if env is None else env
    return bool(env.get("CAPFIT_DEBUG"))


def profile_dirs_setting(env: Mapping[str, str] | None = None) -> list[Path]:
    """The folders of ``CAPFIT_PROFILE_DIRS`` (``os.pathsep``-separated, ``~`` expanded), in
    order; read at every call, so a studio's new folder counts from the next job on."""
    env = os.environ if env is None else env
    return [Path(p).expanduser() for p in env.get("CAPFIT_PROFILE_DIRS", "").split(os.pathsep)
            if p.strip()]
