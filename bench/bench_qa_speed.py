"""QA (``worker.core.qa.evaluate.evaluate``) of an older tree against this one, on the same fits:
CPU time of each and every figure and issue compared.

Each rig is loaded and fitted once by this tree (``capfit fit``'s steps, members kept), then
both QA modules evaluate those same fits in this process: the older one is
``<before>/worker/core/qa.py`` (or its ``qa/`` package) loaded under another name (it imports
the rest of capfit from this tree, so only QA differs). The calls alternate, ``--runs`` each;
a call's CPU time (``time.process_time``, every thread) is measured up to ``--settle`` seconds
after it returns, idle, so that BLAS worker threads still spinning after the call are charged
to it and not to the next one. Medians are printed, and minimums (the least disturbed call, on
a busy machine); the first call of each is reported apart (cold: first-call imports and
caches).

Every figure of the two results is flattened (dataclass fields, recursively: clip, part and
overlap figures and frames, volumes, shares, symmetry, body, sampling counts, issues with their
arguments) and compared: numbers by relative difference ``|a - b| / max(|a|, |b|, floor)``
with a floor of 1e-9 of the body's size in rig units (the rounding of a vertex lying on its
capsule's surface, ~1e-16, is no difference), everything else for equality.

A part's worst frame over all clips is listed apart when it is another frame whose p90 ties
with the old one's (within 1e-9 radii) and which ranks at least as bad by max outside distance
and then inside share: the older tree compared raw p90s there, so rounding chose among tied
frames (a part bound rigidly to its joint has one p90 on every frame). Any other change of
that frame counts as a difference. ::

    git worktree add /tmp/qa_before <commit>
    python bench/bench_qa_speed.py --before /tmp/qa_before            # timing and comparison
    python bench/bench_qa_speed.py --before /tmp/qa_before --all      # every shared rig
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import importlib.util
import math
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RIGS = ROOT.parent / "shared" / "rigs"
DEFAULT_RIGS = ("mixamo_Michelle.glb", "mixamo_ybot.fbx", "quaternius_AnimatedHuman.fbx",
                "synthetic-600k")
SYNTHETIC = "synthetic-600k"
SUFFIXES = (".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdz")


def load_before(tree: Path) -> Any:
    """``tree``'s QA (``evaluate`` and ``QASettings``): its ``worker/core/qa.py`` imported as
    ``qa_before`` (trees before the split into a package), or its ``worker/core/qa/`` package
    imported in place of this tree's for the time of the import (its modules import one another
    as ``worker.core.qa.*``; this tree's entries are put back after, and each function keeps
    the module it was defined in)."""
    single = tree / "worker" / "core" / "qa.py"
    if single.exists():
        spec = importlib.util.spec_from_file_location("qa_before", single)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["qa_before"] = module
        spec.loader.exec_module(module)
        return module
    package = tree / "worker" / "core" / "qa"
    ours = {k: v for k, v in sys.modules.items() if k == "worker.core.qa" or k.startswith("worker.core.qa.")}
    for key in ours:
        del sys.modules[key]
    try:
        spec = importlib.util.spec_from_file_location(
            "worker.core.qa", package / "__init__.py", submodule_search_locations=[str(package)])
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["worker.core.qa"] = module
        spec.loader.exec_module(module)
        evaluate = importlib.import_module("worker.core.qa.evaluate")
        settings = importlib.import_module("worker.core.qa.settings")
        return SimpleNamespace(evaluate=evaluate.evaluate, QASettings=settings.QASettings)
    finally:
        for key in [k for k in sys.modules if k == "worker.core.qa" or k.startswith("worker.core.qa.")]:
            del sys.modules[key]
        sys.modules.update(ours)


def prepared(name: str) -> tuple[Callable[[Any], Any], int, float]:
    """A call ``qa(module) -> QAResult`` on this tree's fit of rig ``name``, its vertex
    count and the body's size (largest extent, rig units)."""
    from worker.core.precision import stored_animations
    from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts
    from worker.pipeline.load import load_normalized, with_default_clip

    if name == SYNTHETIC:
        from worker.core.synthetic import make_humanoid

        rig = make_humanoid(sides=32, ring_factor=64, frames=60).rig  # bench_scale's 600k rig
    else:
        rig, _ = with_default_clip(load_normalized(RIGS / name))
    request = FitRequest(input_path=Path(name), output_dir=Path("unused"))
    parts, info, _ = resolve_parts(rig, request)
    fits, _ = fit_parts_of(rig, parts, replace(request.options, keep_members=True))
    stored = stored_animations(rig)

    def qa(module: Any) -> Any:
        return module.evaluate(rig, fits, module.QASettings.from_pairs(info.qa_settings),
                               animations=stored, requested=info.part_names,
                               required=info.required,
                               inside_tolerance=request.options.inside_tolerance)

    points = rig.bind_points()
    size = float((points.max(axis=0) - points.min(axis=0)).max()) if len(points) else 1.0
    return qa, sum(m.vertex_count for m in rig.meshes), size


def flatten(value: Any, key: str = "", out: dict[str, Any] | None = None) -> dict[str, Any]:
    """Leaves of a result: ``path -> number, string, bool or None``."""
    out = {} if out is None else out
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            flatten(getattr(value, f.name), f"{key}.{f.name}", out)
    elif isinstance(value, enum.Enum):
        out[key] = value.value
    elif isinstance(value, dict):
        for k in sorted(value, key=str):
            flatten(value[k], f"{key}[{k}]", out)
    elif isinstance(value, (list, tuple)):
        out[f"{key}#"] = len(value)
        for n, item in enumerate(value):
            flatten(item, f"{key}[{n}]", out)
    elif hasattr(value, "tolist"):  # numpy scalars and arrays
        flatten(value.tolist(), key, out)
    else:
        out[key] = value
    return out


def _rank(o: Any) -> tuple[int, int, float]:
    """A frame's figures ranked worst-largest: p90, max, then the smallest inside share, ties
    within 1e-9 radii (the rule both versions apply within a clip)."""
    quantum = 1e-9 * o.radius if o.radius > 0 else 1e-300
    return round(o.p90 / quantum), round(o.max / quantum), -o.inside_fraction


def part_choices(before: Any, after: Any) -> tuple[list[str], list[str], set[int]]:
    """Parts whose worst clip or frame differs: those where the two picks tie on p90 and
    the new one ranks at least as bad by :func:`_rank` (the old one was chosen by rounding
    among tied p90s), the others, and the indices of all of them."""
    ties, others, where = [], [], set()
    for n, (pb, pa) in enumerate(zip(before.parts, after.parts, strict=True)):
        if pb.animation is None or pa.animation is None:
            continue
        if (pb.animation_clip, pb.animation.frame) == (pa.animation_clip, pa.animation.frame):
            continue
        ob, oa = pb.animation.outside, pa.animation.outside
        where.add(n)
        line = (f"{pa.part}: {pb.animation_clip} {pb.animation.frame:g} -> {pa.animation_clip} "
                f"{pa.animation.frame:g} (p90 {ob.p90:.6g} / {oa.p90:.6g}, max {ob.max:.6g} / "
                f"{oa.max:.6g}, inside {ob.inside_fraction:.3f} / {oa.inside_fraction:.3f})")
        (ties if _rank(oa)[0] == _rank(ob)[0] and _rank(oa) >= _rank(ob) else others).append(line)
    return ties, others, where


def compare(before: Any, after: Any, floor: float
            ) -> tuple[float, str, list[str], list[str], int]:
    """Worst relative difference of the numbers (``floor``: the smallest magnitude divided
    by), where, the leaves that differ otherwise, the parts whose worst frame over all clips
    is another (:func:`part_choices`: their figures are another frame's, left out of the
    numbers), and how many leaves there are."""
    ties, others, moved = part_choices(before, after)
    a, b = flatten(before), flatten(after)
    skip = tuple(f".parts[{n}].animation" for n in moved)
    worst, where, unequal = 0.0, "-", list(others)
    for key in sorted(set(a) | set(b)):
        if key.startswith(skip):
            continue
        x, y = a.get(key, "<absent>"), b.get(key, "<absent>")
        numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (x, y))
        if numbers and not (isinstance(x, int) and isinstance(y, int)):
            fx, fy = float(x), float(y)
            if fx == fy or (math.isnan(fx) and math.isnan(fy)):
                continue
            diff = abs(fx - fy) / max(abs(fx), abs(fy), floor)
            if diff > worst:
                worst, where = diff, key
        elif x != y:
            unequal.append(f"{key}: {x!r} -> {y!r}")
    return worst, where, unequal, ties, len(a)


def cpu_of(call: Callable[[], Any], settle: float) -> tuple[float, Any]:
    start = time.process_time()
    result = call()
    time.sleep(settle)  # idle: only threads the call left spinning use CPU now
    return time.process_time() - start, result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rigs", nargs="*", help=f"rig file names in ../shared/rigs or "
                        f"'{SYNTHETIC}' (default: {', '.join(DEFAULT_RIGS)})")
    parser.add_argument("--before", type=Path, required=True, help="the older tree")
    parser.add_argument("--all", action="store_true", help="every shared rig, and the synthetic")
    parser.add_argument("--runs", type=int, default=7, help="calls of each version (median)")
    parser.add_argument("--settle", type=float, default=0.3,
                        help="idle seconds counted after each call (BLAS threads' spin)")
    parser.add_argument("--no-timing", action="store_true", help="only compare the results")
    args = parser.parse_args()
    names = list(args.rigs) or list(DEFAULT_RIGS)
    if args.all:
        names = [*sorted(p.name for p in RIGS.iterdir() if p.suffix.lower() in SUFFIXES), SYNTHETIC]
    from worker.core.qa.evaluate import evaluate
    from worker.core.qa.settings import QASettings

    qa_after = SimpleNamespace(evaluate=evaluate, QASettings=QASettings)

    qa_before = load_before(args.before)
    print(f"{'rig':<44} {'vertices':>9} {'before s':>9} {'after s':>9} {'ratio':>6} "
          f"{'min b/a s':>13} {'ratio':>5} {'cold b/a s':>13}  worst difference (figure); "
          "other differences")
    worst_all = 0.0
    for name in names:
        try:
            qa, vertices, size = prepared(name)
        except Exception as err:  # noqa: BLE001 - a rig capfit refuses has no QA to compare
            print(f"{name:<44} skipped: {type(err).__name__}: {err}")
            continue
        cold_b, res_b = cpu_of(lambda q=qa: q(qa_before), args.settle)
        cold_a, res_a = cpu_of(lambda q=qa: q(qa_after), args.settle)
        worst, where, unequal, choices, leaves = compare(res_b, res_a, 1e-9 * size)
        worst_all = max(worst_all, worst, math.inf if unequal else 0.0)
        times: dict[str, list[float]] = {"before": [], "after": []}
        for _ in range(0 if args.no_timing else args.runs):
            for label, module in (("before", qa_before), ("after", qa_after)):
                times[label].append(cpu_of(lambda m=module, q=qa: q(m), args.settle)[0])
        tb = statistics.median(times["before"]) if times["before"] else math.nan
        ta = statistics.median(times["after"]) if times["after"] else math.nan
        lb = min(times["before"], default=math.nan)
        la = min(times["after"], default=math.nan)
        print(f"{name:<44} {vertices:>9,} {tb:>9.3f} {ta:>9.3f} {tb / ta:>6.2f} "
              f"{lb:>6.3f}/{la:<6.3f} {lb / la:>5.2f} "
              f"{cold_b:>6.3f}/{cold_a:<6.3f}  {worst:.2e} ({where}) of {leaves} leaves; "
              f"{len(unequal)} unequal, {len(choices)} tie choices", flush=True)
        for line in unequal[:20] + choices[:20]:
            print(f"    {line}")
    print(f"worst relative difference over all rigs: {worst_all:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
