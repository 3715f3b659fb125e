"""CPU time of the fitting core and of the pipeline's fit stage in one source tree.

Run by ``bench_fit.py --before REV`` once per tree (``python _fit_probe.py TREE RUNS RIG...``,
the tree first on ``sys.path``), so that a commit and the work tree are measured side by side
in one run; prints one JSON line: per rig, the CPU seconds of each repetition of
``fit_parts`` (Mixamo humanoid parts, as the main table) and of ``fit_parts_of`` (the auto
profile's parts, fit and shaping, members kept as QA needs them), and the colliders.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
SHARED = HERE.parents[0].parent / "shared" / "rigs"


def build(name: str) -> Any:
    from worker.core.synthetic import make_humanoid

    if name == "synthetic 1M":  # the main table's big rig
        per_factor = make_humanoid(frames=0).rig.meshes[0].vertex_count
        return make_humanoid(ring_factor=-(-1_000_000 // per_factor), blend=0.3, frames=0).rig
    if name == "synthetic 600k":  # bench_scale's 600k point
        return make_humanoid(sides=32, ring_factor=64, frames=0).rig
    from worker.exchange import load_rig

    return load_rig(SHARED / name)


def cpu_times(fn: Callable[[], Any], runs: int) -> tuple[list[float], Any]:
    result = fn()  # warm-up
    times = []
    for _ in range(runs):
        start = time.process_time()
        result = fn()
        times.append(time.process_time() - start)
    return times, result


def measure(name: str, runs: int) -> dict[str, Any]:
    """One rig's CPU seconds per call of the core and of the fit stage, and its colliders."""
    from bench_fit import mixamo_parts

    import worker.core.fitting as fitting
    from worker.core.fitting import fit_parts, rig_influences
    from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts

    rig = build(name)
    points, idx, wts = rig_influences(rig)
    parts = mixamo_parts(rig)
    # The surface areas where the tree has area weighting (given like the points).
    areas_of = getattr(fitting, "rig_vertex_areas", None)
    extra = () if areas_of is None else (None, areas_of(rig))
    core, _ = cpu_times(lambda: fit_parts(points, idx, wts, rig.skeleton, parts, *extra), runs)
    request = FitRequest(input_path=Path(name), output_dir=Path("unused"))
    profile_parts, _, _ = resolve_parts(rig, request)
    keep = replace(request.options, keep_members=True)
    stage, (fits, _) = cpu_times(lambda: fit_parts_of(rig, profile_parts, keep), runs)
    return {"vertices": len(points), "core": core, "stage": stage,
            "colliders": [[f.part, f.radius, f.spine_length, f.bind_transform.ravel().tolist()]
                          for f in fits]}


def main() -> None:
    tree, runs, names = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    sys.path.insert(0, tree)
    # The tree's worker package first: bench_fit (for its parts) puts the work tree on the
    # path, which must not shadow the tree being measured.
    import worker.core.fitting
    import worker.pipeline.fit

    here = Path(worker.core.fitting.__file__).resolve()
    assert here.is_relative_to(Path(tree).resolve()), f"measured {here}, not {tree}"
    sys.path.append(str(HERE))
    print(json.dumps({name: measure(name, runs) for name in names}))


if __name__ == "__main__":
    main()
