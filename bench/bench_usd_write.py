"""CPU of writing and validating a fitted asset's USD layers, this tree against another checkout.

For each rig a child process per side (this tree, and ``--baseline DIR``: another checkout,
``DIR`` first on ``sys.path``) loads the rig in-process, fits it with the default profile,
computes the half-precision clips (untimed), then times :func:`worker.usd.asset.write_asset`
and :func:`worker.pipeline.fit.validate_asset` in CPU seconds (``time.process_time``): the first
call of each (what one ``capfit fit`` process pays: first-use costs of the schemas and
validators included), then ``--runs`` more, each into a fresh folder (what a warm worker
pays; medians); it prints those, their sums, and the size of each file written. The sides alternate
(this, baseline, this, ... ``--rounds`` times per rig) so both see the same machine load;
the table gives the medians over the rounds.

Rigs: mixamo_Michelle.glb, mixamo_ybot.fbx, quaternius_AnimatedHuman.fbx from ../shared/rigs
and bench/out/speed/synthetic_humanoid_20s.fbx (``python bench/bench_speed.py`` makes it).

Usage::

    python bench/bench_usd_write.py [--runs 5] [--rounds 3] [--baseline DIR] [--rigs NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "rigs"
RIGS = ["mixamo_Michelle.glb", "mixamo_ybot.fbx", "quaternius_AnimatedHuman.fbx",
        "synthetic_humanoid_20s.fbx"]
SYNTHETIC = ROOT / "bench" / "out" / "speed" / "synthetic_humanoid_20s.fbx"


def child(rig: str, runs: int) -> None:
    """One side's measurements of one rig (prints JSON)."""
    from dataclasses import replace

    from worker.core.precision import stored_animations
    from worker.core.rig import normalize_unit_scale
    from worker.exchange import get_loader
    from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts, validate_asset
    from worker.pipeline.load import with_default_clip
    from worker.usd.asset import write_asset

    path = Path(rig)
    work = Path(tempfile.mkdtemp(prefix="capfit-usd-write-"))
    try:
        request = FitRequest(input_path=path, output_dir=work / "unused")
        loader = get_loader(path.suffix.lstrip(".").lower(), rig)
        loaded = with_default_clip(normalize_unit_scale(loader(path, request.limits)))[0]
        parts, _, _ = resolve_parts(loaded, request)
        fits, _ = fit_parts_of(loaded, parts, replace(request.options, keep_members=True))
        stored_animations(loaded)  # computed before the write in the pipeline (QA asks first)
        first = work / "first"
        first.mkdir()
        mark = time.process_time()
        first_layers = write_asset(first, loaded, fits, path.stem)
        first_write = time.process_time() - mark
        mark = time.process_time()
        validate_asset(first_layers.root_layer)
        first_validate = time.process_time() - mark
        del first_layers
        writes, validations = [], []
        for run in range(runs):
            folder = work / f"run{run}"
            folder.mkdir()
            mark = time.process_time()
            layers = write_asset(folder, loaded, fits, path.stem)
            writes.append(time.process_time() - mark)
            mark = time.process_time()
            validate_asset(layers.root_layer)
            validations.append(time.process_time() - mark)
            del layers
        sizes = {str(p.relative_to(first)): p.stat().st_size
                 for p in sorted(first.rglob("*")) if p.is_file()}
        print(json.dumps({"first_write": first_write, "first_validate": first_validate,
                          "first_total": first_write + first_validate,
                          "write": statistics.median(writes),
                          "validate": statistics.median(validations),
                          "total": statistics.median(w + v for w, v in zip(
                              writes, validations, strict=True)), "sizes": sizes,
                          "frames": loaded.animations[0].frame_count if loaded.animations else 0,
                          "colliders": len(fits)}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run_side(rig: Path, runs: int, checkout: Path | None) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(checkout or ROOT)
    out = subprocess.run([sys.executable, __file__, "--child", str(rig), "--runs", str(runs)],
                         env=env, cwd=checkout or ROOT, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"{checkout or ROOT} on {rig.name} failed:\n{out.stderr[-2000:]}")
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--baseline", type=Path)
    parser.add_argument("--rigs", nargs="*", default=RIGS)
    parser.add_argument("--child")
    args = parser.parse_args(argv)
    if args.child:
        child(args.child, args.runs)
        return 0
    sides = ["after"] + (["before"] if args.baseline else [])
    print(f"CPU s (time.process_time), medians of {args.runs} writes x {args.rounds} rounds; "
          f"before = {args.baseline}, after = {ROOT}")
    # Totals too: first-use costs move between the write and the validation (whichever
    # composes typed prims first pays for their definitions).
    print("| rig | frames x colliders | first write before / after | first validate before / "
          "after | first total before / after | warm write before / after | warm validate "
          "before / after | warm total before / after | colliders.usda before / after "
          "| rig.usdc |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.rigs:
        rig = SYNTHETIC if name == SYNTHETIC.name else SHARED / name
        if not rig.is_file():
            print(f"| {name} | missing ({rig}) |")
            continue
        rounds: dict[str, list[dict[str, Any]]] = {side: [] for side in sides}
        for _ in range(args.rounds):
            for side in sides:
                rounds[side].append(run_side(rig, args.runs,
                                             args.baseline if side == "before" else None))

        def med(side: str, key: str, rounds: dict[str, list[dict[str, Any]]] = rounds
                ) -> float:
            return statistics.median(r[key] for r in rounds[side]) if rounds.get(side) else 0.0

        after = rounds["after"][0]
        before = rounds["before"][0] if "before" in rounds else after
        kib = {s: r["sizes"].get("colliders.usda", 0) / 1024 for s, r in
               (("before", before), ("after", after))}
        print(f"| `{name}` | {after['frames']} x {after['colliders']} "
              + "".join(f"| {med('before', key):.3f} / {med('after', key):.3f} "
                        for key in ("first_write", "first_validate", "first_total", "write",
                                    "validate", "total"))
              + f"| {kib['before']:,.0f} / {kib['after']:,.0f} KiB "
              f"| {after['sizes'].get('rig.usdc', 0) / 1024:,.0f} KiB |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
