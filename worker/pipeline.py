"""The pipeline functions that the CLI, the Celery task and the HTTP API all call."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from worker.core.limits import Limits
from worker.core.rig import Rig, normalize_unit_scale
from worker.issues import Issue


@dataclass
class ConvertResult:
    rig: Rig
    output: Path
    issues: list[Issue] = field(default_factory=list)


def load_normalized(path: str | Path, limits: Limits | None = None) -> Rig:
    """Import a rig file and move any shared unit scale out of the joints."""
    from worker.exchange import load_rig

    return normalize_unit_scale(load_rig(path, limits))


def convert_file(input_path: str | Path, output: str | Path, limits: Limits | None = None
                 ) -> ConvertResult:
    """``capfit convert``: rig file -> standalone UsdSkel stage (written atomically)."""
    from worker.usd.skel import write_rig

    rig = load_normalized(input_path, limits)
    write_rig(rig, output, asset_name=Path(input_path).stem)
    return ConvertResult(rig=rig, output=Path(output), issues=list(rig.notes))
