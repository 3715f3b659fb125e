"""The fit a job runs, from a rig file to a published asset folder, in steps.

- :mod:`worker.pipeline.fit`: :func:`~worker.pipeline.fit.fit_asset`, the one function the CLI,
  the Celery task and the HTTP API call (import, profile, overrides, fit, QA, write, validate).
- :mod:`worker.pipeline.load`: a rig file read and normalized, its default clip first.
- :mod:`worker.pipeline.convert`: ``capfit convert`` (a rig file to a standalone UsdSkel stage).
- :mod:`worker.pipeline.report`: the ``report.json`` model of a fit.
- :mod:`worker.pipeline.preview`: the PNG previews next to the report.
- :mod:`worker.pipeline.output`: the asset folder, written privately and published whole.
"""
