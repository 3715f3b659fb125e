"""Warming a queue worker's pool process before its first job.

A pool process that starts cold pays, on its first job, for importing usd-core, numpy, Pillow
and the pipeline, for OpenUSD loading its plugins and validators, for reading the profile
library and for the first loader fork. :func:`warm_pool_process` pays the imports and the
first-use costs up front by running one real fit of a tiny synthetic rig (written as GLB, so the
forked loader path runs too) into a temporary folder. What a long-lived worker then reuses
between jobs is switched on by :func:`reuse_between_jobs`: the USD loader process
(:func:`worker.exchange.sandbox.reuse_loaders`), the rigs loaded by input content
(:mod:`worker.exchange.rig_cache`) and a forked loader child kept in reserve
(:func:`worker.exchange.sandbox.reserve_forks`). Both are called by
:mod:`worker.queue.lifecycle` as each pool process starts.

:func:`preload_parent` imports what is safe to import before the pool forks (no usd-core: a
forked child of a process that has used OpenUSD inherits its thread pool broken), so every pool
process, also one that replaces a recycled one, shares those pages and starts faster.
"""

from __future__ import annotations

import importlib
import logging
import tempfile
import time
from pathlib import Path

log = logging.getLogger(__name__)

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
    "worker.exchange.fbx",  # ufbx: its generated classes are ~40 ms to import, no threads
)
"""Modules without usd-core that every job uses (imported in the worker's main process)."""


def preload_parent() -> None:
    """Import :data:`PARENT_MODULES` in the worker's main process, before the pool forks."""
    for name in PARENT_MODULES:
        try:
            importlib.import_module(name)
        except Exception as err:  # noqa: BLE001 - warm-up is an optimisation: a failure is logged, never fatal
            log.warning("warm-up: could not import %s: %s", name, err)


def warm_fit(folder: Path) -> float:
    """One fit of a small synthetic humanoid (GLB, one short clip, previews, QA, validation)
    into ``folder``; returns its wall seconds."""
    # Here, not at the top: the pipeline brings usd-core, which must not load before the fork.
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
    """Import the pipeline and usd-core and run :func:`warm_fit` once (see the module doc)."""
    # In the pool process only: usd-core loaded before the fork breaks the children.
    import worker.pipeline.fit
    import worker.usd.asset  # noqa: F401

    try:
        with tempfile.TemporaryDirectory(prefix="capfit-warm-") as tmp:
            warm_fit(Path(tmp))
    except Exception as err:  # noqa: BLE001 - warm-up is an optimisation: a failure is logged, never fatal
        log.warning("warm-up fit failed: %s: %s", type(err).__name__, err)


def reuse_between_jobs() -> None:
    """Switch on what a long-lived pool process keeps from one job to the next (a one-off
    ``capfit fit`` keeps nothing): call once in each pool process, after the warm-up fit."""
    from worker.exchange import rig_cache, sandbox  # pool process only, like the warm-up

    sandbox.reuse_loaders()  # USD loads then do not start an interpreter each
    rig_cache.enable()  # the same input bytes again: no load at all
    sandbox.reserve_forks()  # the next glTF/FBX load finds its child already forked
