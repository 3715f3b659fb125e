"""``capfit convert``: a rig file to a standalone UsdSkel stage, no fitting."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from worker.core.limits import Limits
from worker.core.rig import Rig
from worker.issues import Issue
from worker.pipeline.load import load_normalized, with_default_clip


@dataclass
class ConvertResult:
    rig: Rig
    output: Path
    issues: list[Issue] = field(default_factory=list)


def convert_file(input_path: str | Path, output: str | Path, limits: Limits | None = None,
                 clip: str | None = None) -> ConvertResult:
    """``capfit convert``: rig file -> standalone UsdSkel stage (written atomically).

    ``clip``: the default clip by name (default: :func:`worker.core.clips.choose_default_clip`).
    """
    # pxr: imported after the load, while nothing else waits for it.
    from worker.usd.skel import write_rig

    rig = load_normalized(input_path, limits)
    rig, choice = with_default_clip(rig, clip)
    write_rig(rig, output, asset_name=Path(input_path).stem)
    return ConvertResult(rig=rig, output=Path(output),
                         issues=[*rig.notes, *choice.issues(rig.source_path)])
