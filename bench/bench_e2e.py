"""End-to-end ``capfit fit`` wall time, interpreter start included (a subprocess per run).

Target: a 65-joint Mixamo FBX with animation (mixamo_ybot.fbx) <= 2 s. Writes the 'e2e'
section of BENCHMARKS.md.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import SHARED_RIGS, machine, table, update_section

CAPFIT = [sys.executable, "-m", "worker"]
RIGS = ["mixamo_ybot.fbx", "mixamo_Michelle.glb", "mannequiny.glb", "Fox.glb"]


def wall(args: list[str], runs: int = 5) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        done = subprocess.run(args, capture_output=True, text=True)
        times.append(time.perf_counter() - start)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(args)} failed:\n{done.stderr}")
    return statistics.median(times)


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        start_only = wall([sys.executable, "-c", "import worker.cli.main"])
        rows.append(["`import worker.cli.main` (interpreter + imports only)", "—",
                     f"{start_only:.2f}"])
        demo = wall([*CAPFIT, "demo", "-o", f"{tmp}/demo"])
        rows.append(["`capfit demo` (synthetic rig, --bake)", "—", f"{demo:.2f}"])
        for name in RIGS:
            path = SHARED_RIGS / name
            if not path.exists():
                continue
            plain = wall([*CAPFIT, "fit", str(path), "-o", f"{tmp}/a", "-q"])
            baked = wall([*CAPFIT, "fit", str(path), "-o", f"{tmp}/b", "-q", "--bake"])
            rows.append([f"`capfit fit {name}`", f"{baked:.2f}", f"{plain:.2f}"])
    text = table(["command", "with --bake s", "wall s"], rows)
    body = ("## End to end\n\n"
            f"`bench/bench_e2e.py` on {machine()}: wall time of one `capfit fit` process, "
            "interpreter start included, median of 5 (target: mixamo_ybot.fbx <= 2 s).\n\n"
            + text + "\n")
    print(body)
    update_section("e2e", body)


if __name__ == "__main__":
    main()
