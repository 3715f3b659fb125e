"""The write step of a fit: the USD layers written into the asset folder and validated, and
what the report needs of them as plain data (no OpenUSD objects).

Plain, so that the step can run in another process: ``capfit fit`` writes in a child forked
before the load, which imports OpenUSD while this process loads, fits and checks the rig
(:class:`worker.pipeline.beside.Ahead`); the child's answer is a :class:`WriteOutcome`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from worker.core.fitting import CapsuleFit
from worker.core.precision import keep_stored
from worker.core.rig import Animation, Rig
from worker.issues import Issue, issue

if TYPE_CHECKING:
    from worker.usd.asset import AssetLayers


@dataclass
class WrittenLayers:
    """Where :func:`worker.usd.asset.write_asset` put the asset, as the report reads it."""

    root_layer: Path
    rig_layer: Path
    colliders_layer: Path
    baked_layers: dict[str, Path] = field(default_factory=dict)
    collider_paths: list[str] = field(default_factory=list)
    """The collider prim of each fit, in the order of the fits written."""
    animation_paths: dict[str, str] = field(default_factory=dict)
    """Clip name -> SkelAnimation prim path."""


@dataclass
class WriteOutcome:
    """The write step's result: the layers, the writer's findings, the validation's errors
    and the seconds of each part."""

    layers: WrittenLayers
    write_issues: list[Issue]
    validation_issues: list[Issue]
    write_s: float
    validate_s: float


def written_layers(asset: AssetLayers, fits: Sequence[CapsuleFit]) -> WrittenLayers:
    """What the report needs of :func:`worker.usd.asset.write_asset`'s result, ``fits``
    being the fits it wrote."""
    path_of = {id(c.fit): str(c.path) for c in asset.colliders}
    prims = asset.prims
    return WrittenLayers(
        asset.root_layer, asset.rig_layer, asset.colliders_layer, dict(asset.baked_layers),
        [path_of[id(fit)] for fit in fits],
        {name: str(path) for name, path in prims.animations.items()} if prims else {})


def validate_asset(root_layer: Path) -> list[Issue]:
    """UsdValidation errors of the composed asset stage, as coded issues."""
    # pxr only here and in the writer: a process that hands the write to a child never loads it.
    from pxr import Usd

    from worker.usd.validate import validate_stage

    stage = Usd.Stage.Open(str(root_layer))
    found = []
    for finding in validate_stage(stage):
        if finding.severity == "error":
            found.append(issue("USD_VALIDATION_ERROR", ", ".join(finding.sites),
                               validator=finding.validator, detail=finding.message))
    return found


def import_writer() -> None:
    """Import what :func:`write_and_validate` needs (OpenUSD above all), ahead of the call."""
    # pxr: imported by the process (or child) that writes, never by one that only fits.
    import worker.usd.asset
    import worker.usd.validate  # noqa: F401 - imported for its cost, ahead of the call


def write_and_validate(folder: Path, rig: Rig, fits: list[CapsuleFit], asset_name: str,
                       bake: bool, kinematic: bool, ragdoll: bool,
                       stored: list[Animation] | None = None,
                       on_validate: Callable[[], object] | None = None) -> WriteOutcome:
    """Write the asset's layers into ``folder`` (:func:`worker.usd.asset.write_asset`) and
    validate the composed stage.

    ``stored``: the rig's clips as written (:func:`worker.core.precision.stored_animations`),
    when the caller has them already (a child given the rig by pickle would compute them
    again); ``on_validate``: called between the write and the validation (progress).
    """
    from worker.usd.asset import write_asset  # pxr: only where the layers are written

    if stored is not None:
        keep_stored(rig, stored)
    started = time.perf_counter()
    asset = write_asset(folder, rig, fits, asset_name, bake=bake, kinematic=kinematic,
                        ragdoll=ragdoll)
    layers = written_layers(asset, fits)
    write_s = time.perf_counter() - started
    if on_validate is not None:
        on_validate()
    started = time.perf_counter()
    # ``asset`` holds the exported text layers open: the validation's stage reuses them.
    validation = validate_asset(asset.root_layer)
    return WriteOutcome(layers, list(asset.issues), validation, write_s,
                        time.perf_counter() - started)
