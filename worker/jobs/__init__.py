"""Check-in jobs: intake, the Redis job store, submission, the runner, reindex, the sweeper and
reviews. The job contracts (``JobRequest``, ``JobStatus``, ...) are in
:mod:`worker.contracts.jobs`.

The HTTP API, ``capfit submit`` / ``capfit watch`` (straight to the broker) and the Celery task
all go through this package, and the runner calls the one pipeline function,
:func:`worker.pipeline.fit.fit_asset`. Nothing here imports Celery or FastAPI: what needs the
broker (sending a message, revoking one) is passed in by the queue layer as a callable.

Modules
-------
- :mod:`~worker.jobs.intake`: file helpers, type sniffing, path confinement, the content key,
  and :func:`~worker.jobs.intake.prepare` (every check a check-in must pass);
- :mod:`~worker.jobs.store`: the Redis store and its Lua scripts (the one place the store's
  keys are built);
- :mod:`~worker.jobs.lease`: who runs a job (leases, the heartbeat);
- :mod:`~worker.jobs.records`: the durable job record files;
- :mod:`~worker.jobs.submit`: submission and cancellation;
- :mod:`~worker.jobs.runner`: one delivery of a job, from its lease to its end record;
- :mod:`~worker.jobs.reindex`: the Redis index rebuilt from the durable records;
- :mod:`~worker.jobs.sweeper`: jobs that no message and no live process will finish, queued
  again;
- :mod:`~worker.jobs.review`: reviewer decisions.

Where things live
-----------------
- **Output**: ``<output root>/<asset>/<key16>/`` is the asset folder that ``fit_asset`` writes
  (temp folder + rename), ``key16`` the first 16 hex digits of
  :func:`~worker.jobs.intake.content_key`, a hash of the input bytes, every profile file, the
  overrides and the options. The same check-in therefore always lands in the same folder, and
  a folder that holds a ``report.json`` is a finished result: a re-submitted or redelivered
  job reuses it without refitting.
- **Job record, durable**: ``<output root>/<asset>/<key16>.<job id>.job.json`` (a
  ``JobStatus``), one per job, written atomically when the job is accepted and again when
  it ends (or is reviewed). One per job, not per content key: an identical check-in that
  makes a new job (the earlier one failed or was cancelled) must not overwrite the earlier
  job's record and its review. :func:`~worker.jobs.reindex.rebuild_index` restores the Redis
  index from these files, from records of the old per-key layout (``<key16>.job.json``, moved
  to the per-job name on the way), and from bare ``report.json`` folders.
- **Job record, live**: Redis (the result-backend URL) under ``capfit:``; updates are
  compare-and-set on a revision number, so a cancel and a worker start cannot both win.
"""
