"""Benchmark: capfit's fitting core vs the seed's algorithm, side by side on the same rigs.

Run from the project root::

    python bench/bench_fit.py            # synthetic rigs + the real Mixamo rigs if present
    python bench/bench_fit.py --quick    # fewer repetitions
    python bench/bench_fit.py --before 7e6deb9~2   # also that commit vs the work tree

Columns:

- ``seed port``: :mod:`seed_port`, the seed's loops (4-slot pruning in bone order, per part a
  scan of every vertex's kept bones, ``nth_element`` median) in plain Python;
- ``seed numpy``: the same algorithm with each part's full scan vectorized by numpy (a fairer
  baseline for what vectorizing alone buys);
- ``capfit``: :func:`worker.core.fitting.fit_parts` (pruning included, bind points and
  influences prepared beforehand, as for the baselines).

Times are medians of several runs of CPU time (``time.process_time``: on a shared machine
wall time measures the other jobs too), in milliseconds. ``--before REV`` also measures, side
by side in the same run (alternating processes, :mod:`_fit_probe`), the fitting core and the
pipeline's fit stage (``fit_parts_of``: fit and shaping) of commit REV and of the work tree on
the 1M and 600k synthetic rigs, Michelle and ybot, and checks that the colliders are the same.
``max |dr|/r`` compares capfit in the
seed's counting convention (``count="influence", median="upper"``) with the port, and
capfit's defaults (each vertex counted once, interpolating median) with the port.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import seed_port  # noqa: E402

from worker.core.fitting import (  # noqa: E402
    FitOptions,
    PartSpec,
    fit_parts,
    rig_influences,
)
from worker.core.geometry import point_segment_distances  # noqa: E402
from worker.core.influences import keep_strongest  # noqa: E402
from worker.core.rig import Rig  # noqa: E402
from worker.core.synthetic import make_humanoid  # noqa: E402

SHARED = ROOT.parent / "shared" / "rigs"
TARGET_SPEEDUP = 20.0
TARGET_1M_MS = 150.0

# The Mixamo humanoid profile (the seed's spreadsheet, LeftHips typo fixed).
MIXAMO_PARTS = [
    ("Head", "Neck", "Head"), ("Neck", "Spine2", "Neck"), ("Spine", "Spine", "Spine2"),
    *[(f"{s}{part}", f"{s}{head}", f"{s}{tail}") for s in ("Left", "Right") for part, head, tail in (
        ("Shoulder", "Shoulder", "Arm"), ("Arm", "Arm", "ForeArm"), ("Elbow", "ForeArm", "Hand"),
        ("Hips", "UpLeg", "Leg"), ("Knee", "Leg", "Foot"), ("Foot", "Foot", "ToeBase"))],
]


def mixamo_parts(rig: Rig, prefix: str = "mixamorig:") -> list[PartSpec]:
    names = rig.skeleton.names
    return [PartSpec(name, names.index(prefix + h), names.index(prefix + t))
            for name, h, t in MIXAMO_PARTS]


def timed(fn: Callable[[], Any], runs: int) -> tuple[float, Any]:
    """Median CPU time in ms over ``runs`` calls (after one warm-up call) and the last result."""
    result = fn()
    times = []
    for _ in range(runs):
        start = time.process_time()
        result = fn()
        times.append((time.process_time() - start) * 1e3)
    return statistics.median(times), result


BEFORE_RIGS = ("synthetic 1M", "synthetic 600k", "mixamo_Michelle.glb", "mixamo_ybot.fbx")


def before_after(rev: str, rounds: int = 2, runs: int = 5) -> tuple[list[list[str]], list[str]]:
    """Commit ``rev`` against the work tree: CPU ms of ``fit_parts`` and ``fit_parts_of`` per
    rig (medians over alternating probe processes), and the colliders compared."""
    with tempfile.TemporaryDirectory(prefix="capfit-before-") as tmp:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "worker", "profiles"],
                                 check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        names = [n for n in BEFORE_RIGS if n.startswith("synthetic") or (SHARED / n).exists()]
        trees = {"before": tmp, "after": str(ROOT)}
        found: dict[str, dict[str, Any]] = {"before": {}, "after": {}}
        for r in range(rounds):
            for which in (("before", "after") if r % 2 == 0 else ("after", "before")):
                probe = subprocess.run(
                    [sys.executable, str(Path(__file__).with_name("_fit_probe.py")),
                     trees[which], str(runs), *names],
                    check=True, capture_output=True, text=True, cwd=trees[which])
                got = json.loads(probe.stdout.strip().splitlines()[-1])
                for name, item in got.items():
                    seen = found[which].setdefault(name, {**item, "core": [], "stage": []})
                    seen["core"] += item["core"]
                    seen["stage"] += item["stage"]
    rows, notes = [], []
    worst, changed = 0.0, []
    for name in names:
        b, a = found["before"][name], found["after"][name]
        cells = [name, f"{a['vertices']:,}"]
        for key in ("core", "stage"):
            tb, ta = (statistics.median(x[key]) * 1e3 for x in (b, a))
            cells += [f"{tb:.1f}", f"{ta:.1f}", f"{ta / tb:.2f}"]
        rows.append(cells)
        if [c[0] for c in b["colliders"]] != [c[0] for c in a["colliders"]]:
            changed.append(name)
            continue
        for cb, ca in zip(b["colliders"], a["colliders"], strict=True):
            for x, y in zip([cb[1], cb[2], *cb[3]], [ca[1], ca[2], *ca[3]], strict=True):
                if x != y:
                    worst = max(worst, abs(x - y) / max(abs(x), 1e-300))
    notes.append(f"before = `{rev}` (git archive), after = the work tree; {rounds} alternating "
                 f"processes each, {runs} calls per process; colliders of the fit stage: "
                 + (f"different parts on {', '.join(changed)}; " if changed else "")
                 + ("bitwise identical" if worst == 0 else f"max relative difference {worst:.1e}"))
    return rows, notes


def seed_numpy(points: np.ndarray, idx: np.ndarray, wts: np.ndarray, rig: Rig,
               parts: list[PartSpec]) -> dict[str, float]:
    """The seed's algorithm, vectorized per part: a full scan of all kept pairs per part."""
    kept_i, kept_w = keep_strongest(idx, wts, 4, renormalize=False)
    pos = rig.skeleton.bind_positions()
    out = {}
    for p in parts:
        hit = ((kept_i == p.head) | (kept_i == p.tail)) & (kept_w > 0)
        rows = np.nonzero(hit)[0]  # one row per matching kept bone, as the seed appends
        d = point_segment_distances(points[rows], pos[p.head], pos[p.tail])
        out[p.name] = float(np.partition(d, len(d) // 2)[len(d) // 2]) if len(d) else float("nan")
    return out


def bench_rig(label: str, rig: Rig, parts: list[PartSpec], runs: int, port_runs: int) -> dict:
    points, idx, wts = rig_influences(rig)
    skeleton = rig.skeleton
    names = skeleton.names
    row: dict = {"rig": label, "vertices": len(points), "k": idx.shape[1], "parts": len(parts)}
    # The surface areas are inputs like the points (the pipeline computes them beside
    # rig_influences); their cost is its own column.
    # Imported here: _fit_probe imports this module for its parts with an older tree's worker
    # first on the path, which may have no surface areas.
    from worker.core.fitting import rig_vertex_areas

    def fresh_areas() -> np.ndarray:
        for mesh in rig.meshes:  # computed anew, not the copy remembered on the mesh
            mesh._derived.clear()
        return rig_vertex_areas(rig)

    row["areas"], areas = timed(fresh_areas, max(3, runs // 3))
    core_ms, (fits, issues) = timed(
        lambda: fit_parts(points, idx, wts, skeleton, parts, None, areas), runs)
    row["capfit"] = core_ms
    row["capfit vertex"], _ = timed(lambda: fit_parts(points, idx, wts, skeleton, parts,
                                                      FitOptions(weighting="vertex")), runs)
    row["issues"] = [i.code for i in issues]
    # The seed's own rule (`any` membership: a vertex belongs to every part one of its kept
    # bones is the head or tail of), the algorithm the seed port and seed numpy run; the
    # default membership (`segment`) does more work per part.
    any_parts = [replace(p, membership="any") for p in parts]
    row["capfit any"], _ = timed(lambda: fit_parts(points, idx, wts, skeleton, any_parts), runs)
    np_ms, _ = timed(lambda: seed_numpy(points, idx, wts, rig, parts), max(3, runs // 3))
    row["seed numpy"] = np_ms
    if port_runs:
        data = seed_port.prepare(rig)
        spec = [(p.name, names[p.head], names[p.tail]) for p in parts]
        port_ms, port = timed(lambda: seed_port.fit(data, spec), port_runs)
        row["seed port"] = port_ms
        same, _ = fit_parts(points, idx, wts, skeleton,
                            [replace(p, membership="seed") for p in parts],
                            FitOptions(count="influence", median="upper"))
        seed_diff = [abs(f.radius / port[f.part][0] - 1) for f in same
                     if port[f.part][0]]
        ours_diff = [abs(f.radius / port[f.part][0] - 1) for f in fits
                     if port[f.part][0]]
        row["dr seed conv"] = max(seed_diff, default=float("nan"))
        row["dr default"] = max(ours_diff, default=float("nan"))
    return row


def load_real(name: str) -> Rig | None:
    path = SHARED / name
    if not path.exists():
        print(f"  ({name}: not found in {SHARED}, skipped)")
        return None
    try:
        from worker.exchange import load_rig

        return load_rig(path)
    except Exception as err:  # noqa: BLE001 - a missing importer is a skip, not a benchmark failure
        print(f"  ({name}: cannot load yet: {err})")
        return None


def print_table(rows: list[dict]) -> None:
    head = (f"{'rig':<28}{'verts':>9}{'k':>3}{'parts':>6}{'seed port':>11}{'seed numpy':>11}"
            f"{'capfit':>9}{'vertex':>9}{'areas':>8}{'any':>9}{'x port':>8}{'x numpy':>8}{'|dr|/r seed':>12}"
            f"{'|dr|/r dflt':>12}")
    print(head)
    print("-" * len(head))
    for r in rows:
        port = r.get("seed port")
        core = r["capfit"]
        port_s = f"{port:.1f}" if port else "-"
        x_port = f"{port / core:.0f}x" if port else "-"
        x_numpy = f"{r['seed numpy'] / core:.1f}x"
        dr_seed = f"{r['dr seed conv']:.1e}" if port else "-"
        dr_default = f"{r['dr default']:.1%}" if port else "-"
        print(f"{r['rig']:<28}{r['vertices']:>9}{r['k']:>3}{r['parts']:>6}{port_s:>11}"
              f"{r['seed numpy']:>11.2f}{core:>9.2f}{r['capfit vertex']:>9.2f}"
              f"{r['areas']:>8.2f}{r['capfit any']:>9.2f}{x_port:>8}"
              f"{x_numpy:>8}{dr_seed:>12}"
              f"{dr_default:>12}")
    print("times in ms (median); x = speedup of capfit")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--before", metavar="REV", default="",
                        help="also time commit REV against the work tree, side by side")
    parser.add_argument("--ring-factor", type=int, default=0,
                        help="make_humanoid ring_factor for the big rig (default: the smallest "
                        "giving >= 1,000,000 vertices)")
    args = parser.parse_args()
    runs = 7 if args.quick else 21
    port_runs = 1 if args.quick else 3

    rows = []
    ok = True
    print("capfit fitting benchmark (float64, one thread)")
    for label, rig in (("synthetic", make_humanoid(frames=0).rig),
                       ("synthetic blend=0.3", make_humanoid(blend=0.3, frames=0).rig)):
        rows.append(bench_rig(label, rig, mixamo_parts(rig), runs, port_runs))
    for name in ("mixamo_ybot.fbx", "mixamo_Michelle.glb"):
        real = load_real(name)
        if real is not None:
            row = bench_rig(name, real, mixamo_parts(real), runs, port_runs)
            rows.append(row)
            if name == "mixamo_ybot.fbx":
                speedup = row["seed port"] / row["capfit"]
                ok &= speedup >= TARGET_SPEEDUP
                ybot = f"ybot speedup vs seed port: {speedup:.0f}x (target >= {TARGET_SPEEDUP:.0f}x)"
    if not args.ring_factor:
        per_factor = make_humanoid(frames=0).rig.meshes[0].vertex_count
        args.ring_factor = -(-1_000_000 // per_factor)
    start = time.perf_counter()
    big = make_humanoid(ring_factor=args.ring_factor, blend=0.3, frames=0).rig
    generated = time.perf_counter() - start
    big_row = bench_rig(f"synthetic x{args.ring_factor} blend=0.3", big, mixamo_parts(big),
                        max(5, runs // 2), 0)
    rows.append(big_row)
    print()
    print_table(rows)
    print()
    if any(r["issues"] for r in rows):
        print("issues:", {r["rig"]: r["issues"] for r in rows if r["issues"]})
    if "ybot" in locals():
        print(ybot)
    within = big_row["capfit"] <= TARGET_1M_MS
    ok &= within
    big_line = (f"{big_row['vertices']:,}-vertex rig (generated in {generated:.2f} s, not timed): "
                f"fit_parts {big_row['capfit']:.1f} ms (median; target <= {TARGET_1M_MS:.0f} ms) "
                f"{'PASS' if within else 'FAIL'}")
    big_line += (f"; per vertex {big_row['capfit vertex']:.1f} ms; the surface areas "
                 f"{big_row['areas']:.1f} ms")
    big_line += (f"; with the seed's `any` membership {big_row['capfit any']:.1f} ms "
                 f"({'PASS' if big_row['capfit any'] <= TARGET_1M_MS else 'FAIL'})")
    print(big_line)
    compared: tuple[list[list[str]], list[str]] | None = None
    if args.before:
        compared = before_after(args.before, rounds=2 if args.quick else 4)
        print()
        print(table_text(BEFORE_HEADERS, compared[0]))
        print("\n".join(compared[1]))
    write_section(rows, [ybot if "ybot" in locals() else "ybot not available", big_line],
                  compared)
    return 0 if ok else 1


BEFORE_HEADERS = ["rig", "vertices", "fit_parts before ms", "after ms", "ratio",
                  "fit stage before ms", "after ms", "ratio"]


def table_text(headers: list[str], rows: list[list[str]]) -> str:
    from _report import table

    return table(headers, rows)


SPEED_NOTES = """How the core and the shaping step were made cheaper (results unchanged, bit for bit):
numpy's reductions over the short axis of an (n, k) or (m, 3) array (`max(axis=1)`,
`linalg.norm(axis=1)`, `ptp(axis=0)`, `mean(axis=0)`) run a k-long inner loop per row, 5-15x
slower than k passes over strided columns that add or compare in the same order: the row
maxima, the dominant joint, `segment`'s tie mask (now a mask, not a weight array), the rig's
height, row norms and column means (by running sums) use column passes; `pts[members]` is ~6x
slower than `np.take(pts, members, axis=0)`; a part's member union is a timsort merge of its
joints' ascending slices (numpy's hash `unique` and quicksort ignore the runs); the tail's
inside-segment projection is computed in place; shaping asks the dominant joint only of the
joints it needs (one comparison each, not a sort of every vertex), computes an end part's
member points and principal axes once for the flat check and the end shape, sorts distances
in place; the pipeline reads the rig's influences once for fit and shaping."""


def write_section(rows: list[dict], lines: list[str],
                  compared: tuple[list[list[str]], list[str]] | None = None) -> None:
    from _report import machine, table, update_section

    body_rows = []
    for r in rows:
        port = r.get("seed port")
        core = r["capfit"]
        body_rows.append([
            r["rig"], f"{r['vertices']:,}", str(r["parts"]),
            f"{port:.1f}" if port else "—", f"{r['seed numpy']:.2f}", f"{core:.2f}",
            f"{r['capfit vertex']:.2f}", f"{r['areas']:.2f}", f"{r['capfit any']:.2f}",
            f"{port / core:.0f}×" if port else "—", f"{r['seed numpy'] / core:.1f}×",
            f"{r['dr seed conv']:.1e}" if port else "—",
            f"{r['dr default']:.1%}" if port else "—"])
    text = table(["rig", "vertices", "parts", "seed port ms", "seed in numpy ms", "capfit ms",
                  "capfit per vertex ms", "surface areas ms", "capfit `any` ms", "× port",
                  "× numpy", "max |Δr|/r, seed conventions",
                  "max |Δr|/r, capfit defaults"], body_rows)
    update_section("fit", "## Fitting core\n\n"
                   f"`bench/bench_fit.py` on {machine()}: the fitting core (`fit_parts`, Mixamo "
                   "humanoid parts, K = 4) against a faithful per-part port of the seed's loops "
                   "(`bench/seed_port.py`) and the same algorithm written in numpy; medians. "
                   "`capfit ms`: the default membership (`segment`) and weighting (`area`, "
                   "the rig's surface areas given like its points; computing them is the "
                   "`surface areas ms` column); `capfit per vertex ms`: `--weighting vertex`; "
                   "`capfit any ms`: the "
                   "seed's rule (`any`), the algorithm of both baselines; seed conventions: "
                   "`membership=seed`, `count=influence`, `median=upper`. A shared machine: "
                   "other jobs ran at the same time. Times are CPU time (`time.process_time`; "
                   "wall time on a loaded machine counts the other jobs too).\n\n"
                   + text + "\n\n" + "\n".join(f"- {line}" for line in lines) + "\n"
                   + ("" if compared is None else
                      "\nBefore and after, CPU ms side by side in one run "
                      "(`python bench/bench_fit.py --before REV`): `fit_parts` as above, and "
                      "the pipeline's fit stage (`fit_parts_of`: the auto profile's parts, fit "
                      "and end/flat-part shaping, members kept for QA).\n\n"
                      + table(BEFORE_HEADERS, compared[0]) + "\n\n"
                      + "\n".join(f"- {line}" for line in compared[1]) + "\n\n"
                      + SPEED_NOTES + "\n"))


if __name__ == "__main__":
    sys.exit(main())
