"""Warming a queue worker's pool process before its first job.

A pool process that starts cold pays, on its first job, for importing usd-core, numpy, Pillow
and the pipeline, for OpenUSD loading its plugins and validators, for reading the profile
library and for the first loader fork. :func:`warm_pool_process` pays all of that up front by
running one real fit of a tiny synthetic rig (written as GLB, so the forked loader path runs
too) into a temporary folder, then turns on what a long-lived worker reuses between jobs:
the USD loader process (:func:`worker.exchange.sandbox.reuse_loaders`), the rigs loaded by
input content (:mod:`worker.exchange.rig_cache`) and a forked loader child kept in reserve
(:func:`worker.exchange.sandbox.reserve_forks`).

:func:`preload_parent` imports what is safe to import before the pool forks (no usd-core: a
forked child of a process that has used OpenUSD inherits its thread pool broken), so every pool
process, also one that replaces a recycled one, shares those pages and starts faster.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path

log = logging.getLogger("capfit.worker")

PARENT_MODULES = (
    "numpy",
    "PIL.Image",
    "PIL.ImageDraw",
    "PIL.PngImagePlugin",
    "worker.core.rig",
    "worker.core.fitting",
    "worker.core.qa.evaluate",
    "worker.core.precision",
    "worker.core.clips",
    "worker.contracts.report",
    "worker.profiles.library",
    "worker.profiles.matching",
    "worker.profiles.overrides",
    "worker.contracts.overrides",
    "worker.exchange.gltf.reader",
)
"""Modules without usd-core that every job uses (imported in the worker's main process)."""


def preload_parent() -> None:
    """Import :data:`PARENT_MODULES` in the worker's main process, before the pool forks."""
    import importlib

    for name in PARENT_MODULES:
        try:
            importlib.import_module(name)
        except Exception as err:  # an optional part missing must not stop the worker
            log.warning("warm-up: could not import %s: %s", name, err)


def warm_fit(folder: Path) -> float:
    """One fit of a small synthetic humanoid (GLB, one short clip, previews, QA, validation)
    into ``folder``; returns its wall seconds."""
    from worker.core.limits import Limits
    from worker.core.synthetic import make_humanoid
    from worker.exchange.glb_export import build_glb
    from worker.pipeline.fit import FitRequest, fit_asset

    source = folder / "warm_up.glb"
    source.write_bytes(build_glb(make_humanoid(sides=8, frames=4).rig, asset_name="warm_up")[0])
    began = time.perf_counter()
    fit_asset(FitRequest(input_path=source, output_dir=folder / "out", find_overrides=False,
                         limits=Limits()))
    return time.perf_counter() - began


def warm_pool_process() -> None:
    """Everything a pool process reuses, done before its first job (see the module doc)."""
    import worker.pipeline.fit
    import worker.usd.asset  # noqa: F401
    from worker.exchange import rig_cache, sandbox

    began = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory(prefix="capfit-warm-") as tmp:
            warm_fit(Path(tmp))
    except Exception as err:  # a worker that cannot warm up still takes jobs (cold)
        log.warning("warm-up fit failed: %s: %s", type(err).__name__, err)
    sandbox.reuse_loaders()  # USD loads then do not start an interpreter each
    rig_cache.enable()  # the same input bytes again: no load at all
    sandbox.reserve_forks()  # the next glTF/FBX load finds its child already forked
    log.info("pool process warmed up in %.2f s", time.perf_counter() - began)
