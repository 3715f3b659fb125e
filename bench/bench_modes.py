"""Radius modes and membership rules compared on real characters; what fit QA adds to a fit.

Run from the project root::

    python bench/bench_modes.py            # writes the modes and qa sections of BENCHMARKS.md
    python bench/bench_modes.py --quick    # fewer timing repetitions
    python bench/bench_modes.py --modes    # the modes section only (and the README summary)

**Modes table** (``<!-- modes:begin -->``): every character fitted with its auto profile, all
parts switched to one membership rule (``seed``, the seed tool's; ``segment``, the default;
``dominant``) and one radius mode -- ``median`` (the seed's), ``percentile`` 90, ``cover``
(95 % of member vertices inside) -- and measured with :func:`worker.core.qa.evaluate.evaluate`.
Aggregated over the colliders of a character: the median and the minimum share of member
vertices inside; the median and the maximum p90 outside distance in radii; the median share
of capsule volume outside the mesh; the union of the capsules over the mesh volume; the
number of QA warnings/errors with the default thresholds. The summary printed after it (per
rule and mode over all characters: median share inside, median capsule share outside the
mesh, range of union / mesh) is the README's modes table.

**QA time** (``<!-- qa:begin -->``): the stages fit QA adds to ``fit_asset`` -- the metrics
(``qa_s``: bind, every clip sampled, volumes) and the PNG previews (``preview_s``) -- as
minimum wall times over several runs (the machine is shared: the minimum is the least
disturbed run), next to the rest of the fit.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import SHARED_RIGS, machine, table, update_section  # noqa: E402

from worker.core.fitting import FitOptions, Membership, fit_rig  # noqa: E402
from worker.core.precision import stored_animations  # noqa: E402
from worker.core.qa.evaluate import evaluate  # noqa: E402
from worker.core.rig import Rig  # noqa: E402
from worker.core.synthetic import make_humanoid  # noqa: E402
from worker.issues import Severity  # noqa: E402
from worker.pipeline.fit import FitRequest, fit_asset, resolve_parts  # noqa: E402
from worker.pipeline.load import load_normalized  # noqa: E402

CHARACTERS = ["mixamo_ybot.fbx", "mixamo_Michelle.glb", "mannequiny.glb",
              "quaternius_AnimatedHuman.fbx", "Fox.glb"]
MEMBERSHIPS: tuple[Membership, ...] = ("seed", "segment", "dominant")
MODES: dict[str, dict[str, Any]] = {
    "median": {"radius_mode": "median"},
    "p90": {"radius_mode": "percentile", "percentile": 90.0},
    "cover 95%": {"radius_mode": "cover", "cover_fraction": 0.95},
}
TIMED = ["mixamo_Michelle.glb", "mannequiny.glb"]


def _characters() -> list[tuple[str, Rig]]:
    out = [("synthetic humanoid", make_humanoid().rig)]
    for name in CHARACTERS:
        path = SHARED_RIGS / name
        if path.exists():
            out.append((name, load_normalized(path)))
    return out


def modes_table() -> tuple[str, str]:
    """The BENCHMARKS.md section, and the README summary table."""
    rows = []
    summary: dict[tuple[str, str], dict[str, list[float]]] = {}
    for name, rig in _characters():
        parts, _, _ = resolve_parts(rig, FitRequest(Path(name), Path("/nonexistent")))
        combos = [(m, w, c) for m in MEMBERSHIPS
                  for w in (("vertex",) if m in ("seed", "any") else ("area", "vertex"))
                  for c in MODES.items()]
        for membership, weighting, (mode, change) in combos:
            fits, _ = fit_rig(rig, [replace(p, membership=membership, **change) for p in parts],
                              FitOptions(keep_members=True,
                                         weighting=weighting))  # type: ignore[arg-type]
            result = evaluate(rig, fits, animations=[])
            inside = [p.bind.inside_fraction for p in result.parts]
            p90 = [p.bind.p90_rel for p in result.parts]
            outside = [p.outside_mesh for p in result.parts if p.outside_mesh is not None]
            flagged = sum(1 for i in result.issues if i.severity is not Severity.INFO)
            ratio = result.volume.ratio if result.volume else float("nan")
            pooled = summary.setdefault((membership, weighting, mode),
                                        {"inside": [], "outside": [], "ratio": []})
            if name != "synthetic humanoid":
                pooled["inside"] += inside
                pooled["outside"] += outside
                pooled["ratio"].append(ratio)
            first = mode == "median" and membership == MEMBERSHIPS[0]
            rows.append([name if first else "", membership if mode == "median" else "",
                         weighting if mode == "median" else "", mode,
                         str(len(fits)),
                         f"{statistics.median(inside):.0%}", f"{min(inside):.0%}",
                         f"{statistics.median(p90):.2f}", f"{max(p90):.2f}",
                         f"{statistics.median(outside):.0%}" if outside else "-",
                         f"{ratio:.2f}", str(flagged)])
    headers = ["character", "membership", "weighting", "radius mode", "colliders",
               "inside (median)", "inside (min)",
               "outside p90 / r (median)", "outside p90 / r (max)",
               "capsule outside mesh (median)", "capsule union / mesh volume", "QA issues"]
    def label(m: str, w: str) -> str:
        default = m == "segment" and w == "area"
        return f"{m}{' (default)' if default else ''}"

    short = [[label(m, w) if mode == "median" else "", w if mode == "median" else "", mode,
              f"{statistics.median(v['inside']):.0%}", f"{statistics.median(v['outside']):.0%}",
              f"{min(v['ratio']):.2f}–{max(v['ratio']):.2f}"]
             for (m, w, mode), v in summary.items() if v["inside"]]
    readme = table(["membership", "weighting", "radius mode", "inside (median)",
                    "capsule outside mesh", "capsule union / mesh volume"], short)
    section = (f"## Radius modes\n\n`bench/bench_modes.py` on {machine()}: each character's "
               "auto profile with every part switched to one membership rule and one radius "
               "mode, measured at bind pose by `worker.core.qa` at the fitting stage (no "
               "end-part or flat-part shaping; QA issues: warnings and errors with the default "
               "thresholds). With `seed` membership (the seed tool's rule) the tail bone's "
               "vertices are members too, so a limb's p90 outside distance is several radii "
               "even when it fits, and a high percentile reaches into the next bone: capsules "
               "balloon. `segment` (the default) measures each part's own segment; the "
               "membership section below compares the candidate rules. Weighting: `area` (the "
               "default) weighs each member by the surface around it times its skin weight on "
               "the part's joints, `vertex` counts each once (the seed rules always count per "
               "vertex).\n\n"
               + table(headers, rows) + "\n")
    return section, readme


def _best(func: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        func()
        times.append(time.perf_counter() - start)
    return min(times)


def qa_timings(repeat: int) -> str:
    rows = []
    for name in TIMED:
        path = SHARED_RIGS / name
        if not path.exists():
            continue
        rig = load_normalized(path)
        parts, _, _ = resolve_parts(rig, FitRequest(path, Path("/nonexistent")))
        fits, _ = fit_rig(rig, parts, FitOptions(keep_members=True))
        stored = stored_animations(rig)
        frames = sum(a.frame_count for a in rig.animations)
        metrics = _best(partial(evaluate, rig, fits, animations=stored), repeat)
        bind_only = _best(partial(evaluate, rig, fits, animations=[], volume=False), repeat)
        volume = _best(partial(evaluate, rig, fits, animations=[]), repeat) - bind_only
        result = evaluate(rig, fits, animations=stored)
        sampled = sum(len(c.sampled_frames) for c in result.clips)
        from worker.pipeline.preview import write_previews

        with tempfile.TemporaryDirectory() as tmp:
            pictures = _best(partial(write_previews, Path(tmp), rig, fits, result, path.stem,
                                     stored), repeat)
            totals = []
            for _ in range(repeat):
                report = fit_asset(FitRequest(input_path=path, output_dir=Path(tmp) / "a")).report
                totals.append(report.timings)
            best = min(totals, key=lambda t: t["total_s"])
        rest = best["total_s"] - best.get("qa_s", 0) - best.get("preview_s", 0)
        rows.append([name, f"{rig.meshes and sum(m.vertex_count for m in rig.meshes)}",
                     f"{len(rig.animations)} / {frames} / {sampled}",
                     f"{metrics * 1e3:.0f}", f"{(metrics - bind_only - volume) * 1e3:.0f}",
                     f"{volume * 1e3:.0f}", f"{pictures * 1e3:.0f}",
                     f"{best.get('qa_s', 0) * 1e3:.0f} + {best.get('preview_s', 0) * 1e3:.0f}",
                     f"{rest * 1e3:.0f}"])
    headers = ["rig", "vertices", "clips / frames / sampled", "QA metrics ms",
               "of which animation ms", "of which volumes ms", "previews ms",
               "in fit_asset: qa + preview ms", "rest of fit_asset ms"]
    return (f"## Fit QA time\n\n`bench/bench_modes.py` on {machine()}; minimum of {repeat} runs "
            "(a shared machine: other jobs ran at the same time). QA metrics: "
            "`worker.core.qa.evaluate.evaluate` with the stored clips (at most 24 samples per clip, "
            "120 over all clips); previews: two views + the contact sheet "
            "(`worker.pipeline.preview.write_previews`).\n\n" + table(headers, rows) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer timing repetitions")
    parser.add_argument("--modes", action="store_true", help="the modes section only")
    args = parser.parse_args()
    np.seterr(all="ignore")
    modes, readme = modes_table()
    print(modes)
    print("README summary (five real characters):\n\n" + readme)
    update_section("modes", modes)
    if args.modes:
        return
    timings = qa_timings(3 if args.quick else 7)
    print(timings)
    update_section("qa", timings)


if __name__ == "__main__":
    main()
