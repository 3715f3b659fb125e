"""CPU seconds of QA (``worker.core.qa.evaluate.evaluate``) and of the previews
(``worker.pipeline.preview.write_previews``) on normal-size rigs, before and after a change, side by
side in one run.

Each rig is loaded, fitted and its clips stored as ``capfit fit`` does; then QA and the
previews run ``--runs`` times in the same process and the median CPU time
(``time.process_time``) of each is printed. With ``--before <tree>`` (a ``git worktree`` or
``git archive`` of an older commit) every measurement is made in a child process per tree,
the trees alternating, so both see the same machine load::

    git worktree add /tmp/capfit-before <commit>
    python bench/bench_preview_qa.py --before /tmp/capfit-before

``--synthetic`` adds capfit's synthetic humanoid at 600k vertices (``make_humanoid(sides=32,
ring_factor=64)``, as ``bench/bench_scale.py`` builds it), written as a GLB first.
``--profile`` prints a cProfile of one call of each instead.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RIGS = ROOT.parent / "shared" / "rigs"
DEFAULT_RIGS = ("mixamo_Michelle.glb", "mixamo_ybot.fbx")


def measure(rig_path: Path, runs: int, profile: bool = False) -> dict[str, float]:
    """Median CPU seconds of QA and the previews of one rig in this process."""
    from dataclasses import replace

    from worker.core.precision import stored_animations
    try:
        from worker.core.qa.evaluate import evaluate
        from worker.core.qa.settings import QASettings
    except ModuleNotFoundError:  # a --before tree from when worker.core.qa was one module
        from worker.core.qa import QASettings, evaluate  # type: ignore[attr-defined,no-redef]
    from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts
    from worker.pipeline.load import load_normalized, with_default_clip
    from worker.pipeline.preview import write_previews

    rig, _ = with_default_clip(load_normalized(rig_path))
    with tempfile.TemporaryDirectory(prefix="capfit-pq-") as tmp:
        request = FitRequest(input_path=rig_path, output_dir=Path(tmp) / "out")
        parts, info, _ = resolve_parts(rig, request)
        fits, _ = fit_parts_of(rig, parts, replace(request.options, keep_members=True))
        stored = stored_animations(rig)

        def qa() -> object:
            return evaluate(rig, fits, QASettings.from_pairs(info.qa_settings),
                            animations=stored, requested=info.part_names,
                            required=info.required)

        result = qa()  # warm-up (first-call imports), as a warm worker has had
        write_previews(Path(tmp), rig, fits, result, rig_path.stem, stored)  # type: ignore[arg-type]
        if profile:
            import cProfile
            import pstats

            for name, call in (("QA", qa), ("previews", lambda: write_previews(
                    Path(tmp), rig, fits, result, rig_path.stem, stored))):  # type: ignore[arg-type]
                prof = cProfile.Profile()
                prof.runcall(call)
                print(f"===== {rig_path.name}: {name}")
                stats = pstats.Stats(prof).sort_stats(os.environ.get("SORT", "tottime"))
                stats.print_stats(int(os.environ.get("TOP", "18")))
            return {}
        qa_cpu, preview_cpu = [], []
        for _ in range(runs):
            start = time.process_time()
            result = qa()
            qa_cpu.append(time.process_time() - start)
            start = time.process_time()
            write_previews(Path(tmp), rig, fits, result, rig_path.stem, stored)  # type: ignore[arg-type]
            preview_cpu.append(time.process_time() - start)
    return {"qa_cpu_s": statistics.median(qa_cpu), "preview_cpu_s": statistics.median(preview_cpu)}


def _child(tree: Path, rig: Path, runs: int) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c",
                          "import json, sys; sys.path.insert(0, sys.argv[1]); "
                          "from pathlib import Path; import importlib.util as u; "
                          "spec = u.spec_from_file_location('bpq', sys.argv[4]); "
                          "m = u.module_from_spec(spec); spec.loader.exec_module(m); "
                          "print(json.dumps(m.measure(Path(sys.argv[2]), int(sys.argv[3]))))",
                          str(tree), str(rig), str(runs), str(Path(__file__).resolve())],
                         env=env, capture_output=True, text=True, check=True, cwd=tree)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def synthetic_glb(folder: Path, sides: int = 32, ring_factor: int = 64) -> Path:
    """The synthetic humanoid (``sides`` x ``ring_factor``: 600k vertices by default, a 2 s
    clip) written as a GLB in ``folder``, read back as ``capfit fit`` reads it."""
    sys.path.insert(0, str(ROOT))
    from worker.core.synthetic import make_humanoid
    from worker.exchange.glb_export import build_glb

    rig = make_humanoid(sides=sides, ring_factor=ring_factor, frames=60, fps=30.0).rig
    vertices = sum(m.vertex_count for m in rig.meshes)
    path = folder / f"synthetic_{round(vertices / 1000)}k.glb"
    path.write_bytes(build_glb(rig, asset_name=path.stem)[0])
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rigs", nargs="*", help=f"rig files (default: {', '.join(DEFAULT_RIGS)} "
                                                "from ../shared/rigs)")
    parser.add_argument("--before", type=Path, help="an older tree to compare with")
    parser.add_argument("--runs", type=int, default=5, help="calls per process (median)")
    parser.add_argument("--rounds", type=int, default=3,
                        help="child processes per tree and rig, alternating (with --before)")
    parser.add_argument("--profile", action="store_true", help="cProfile one call of each")
    parser.add_argument("--synthetic", action="store_true",
                        help="add the 600k-vertex synthetic humanoid")
    args = parser.parse_args()
    rigs = [Path(r) for r in args.rigs] or [RIGS / name for name in DEFAULT_RIGS]
    with tempfile.TemporaryDirectory(prefix="capfit-pq-synth-") as tmp:
        if args.synthetic:
            rigs.append(synthetic_glb(Path(tmp)))
        run(args, rigs)


def run(args: argparse.Namespace, rigs: list[Path]) -> None:
    """Measure ``rigs`` as ``args`` say and print the table."""
    missing = [r for r in rigs if not r.exists()]
    if missing:
        sys.exit(f"missing rig files: {', '.join(map(str, missing))} (../shared/rigs absent?)")
    if args.profile:
        for rig in rigs:
            measure(rig, 1, profile=True)
        return
    trees = {"after": ROOT} if args.before is None else {"before": args.before, "after": ROOT}
    got: dict[tuple[str, str], list[dict[str, float]]] = {}
    for _ in range(args.rounds if args.before is not None else 1):
        for rig in rigs:
            for label, tree in trees.items():
                got.setdefault((rig.name, label), []).append(_child(tree, rig, args.runs))
    print(f"CPU s per call (median of {args.runs} calls x {len(next(iter(got.values())))} "
          f"processes), python {sys.version.split()[0]}, {os.cpu_count()} cores")
    for rig in rigs:
        cells = []
        for label in trees:
            rows = got[rig.name, label]
            qa = statistics.median(r["qa_cpu_s"] for r in rows)
            pv = statistics.median(r["preview_cpu_s"] for r in rows)
            cells.append(f"{label}: QA {qa:.3f} previews {pv:.3f}")
        if len(trees) == 2:
            pvs = [statistics.median(r["preview_cpu_s"] for r in got[rig.name, label])
                   for label in trees]
            cells.append(f"previews after/before {pvs[1] / pvs[0]:.2f}")
        print(f"{rig.name:<24} " + "  |  ".join(cells))


if __name__ == "__main__":
    main()
