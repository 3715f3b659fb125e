"""Coverage-guided fuzzing (atheris / libFuzzer) of the glTF reader, ``read_rig_bytes``.

The target has no safety net: anything but a :class:`CapfitError` is a bug, and libFuzzer
stops on it, writes the input to ``<artifacts>/crash-<sha1>`` and exits non-zero. Turn every
such file into a regression case in ``tests/data/fuzz_regressions/`` (the reliability tests
replay them all).

    python bench/fuzz_gltf.py --seconds 600              # a longer run (benchmark)
    python bench/fuzz_gltf.py --seconds 20 --work /tmp/f # what the CI test runs

Seeds: the tiny skinned quad of ``tests/corpus.py`` (GLB and JSON), the regression cases and
the small shared glTF rigs. The first input byte picks GLB (even) or JSON (odd) parsing.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
REGRESSIONS = ROOT / "tests" / "data" / "fuzz_regressions"
SHARED_SEEDS = ("quad_skin.glb", "Fox.glb")


def _seed(folder: Path) -> None:
    import json

    from corpus import tiny_gltf

    from worker.exchange.glb_export import pack_glb

    folder.mkdir(parents=True, exist_ok=True)
    doc, binary = tiny_gltf()
    (folder / "tiny.glb").write_bytes(b"\0" + pack_glb(doc, bytes(binary)))
    import base64

    doc["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                + base64.b64encode(bytes(binary)).decode())
    (folder / "tiny.gltf").write_bytes(b"\1" + json.dumps(doc).encode())
    for path in sorted(REGRESSIONS.glob("*")) if REGRESSIONS.is_dir() else []:
        (folder / f"regression-{path.name}").write_bytes(path.read_bytes())
    rigs = ROOT.parent / "shared" / "rigs"
    for name in SHARED_SEEDS:
        if (rigs / name).is_file():
            (folder / name).write_bytes(b"\0" + (rigs / name).read_bytes())


def fuzz_main(argv: list[str]) -> None:
    import atheris

    with atheris.instrument_imports(include=["worker"]):
        from worker.core.limits import Limits
        from worker.core.rig import validate_rig
        from worker.exchange.gltf.reader import read_rig_bytes
        from worker.issues import CapfitError

    limits = Limits(max_file_bytes=1 << 20, max_vertices=20_000, max_joints=512,
                    max_animation_samples=200_000, load_memory_bytes=256 << 20)

    def one_input(data: bytes) -> None:
        if not data:
            return
        try:
            validate_rig(read_rig_bytes(data[1:], binary=data[0] % 2 == 0, base_dir=None,
                                        limits=limits))
        except CapfitError:
            pass

    atheris.Setup(argv, one_input)
    atheris.Fuzz()


def run(seconds: float, work: Path, jobs: int = 1) -> subprocess.CompletedProcess[str]:
    """Fuzz for ``seconds`` in a child process; returns it (returncode 0: no crash found)."""
    corpus, artifacts = work / "corpus", work / "artifacts"
    _seed(corpus)
    artifacts.mkdir(parents=True, exist_ok=True)
    args = [sys.executable, __file__, "--libfuzzer", f"-max_total_time={int(seconds)}",
            "-rss_limit_mb=3072", "-timeout=20", "-max_len=200000", "-print_final_stats=1",
            f"-artifact_prefix={artifacts}/", str(corpus)]
    if jobs > 1:
        args[3:3] = [f"-fork={jobs}"]
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return subprocess.run(args, capture_output=True, text=True, env=env,
                          timeout=seconds * 3 + 120)


def stats(text: str) -> dict[str, int]:
    """libFuzzer's final stats (``stat::number_of_executed_units: N`` ...) and coverage."""
    import re

    found = {m.group(1): int(m.group(2)) for m in re.finditer(r"stat::(\w+):\s+(\d+)", text)}
    cov = re.findall(r"\bcov: (\d+)", text)
    if cov:
        found["coverage_edges"] = int(cov[-1])
    return found


def main() -> None:
    if "--libfuzzer" in sys.argv:
        fuzz_main([a for a in sys.argv if a != "--libfuzzer"])
        return
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=600)
    parser.add_argument("--work", type=Path, default=Path("/tmp/capfit-fuzz-gltf"))
    args = parser.parse_args()
    result = run(args.seconds, args.work)
    print(result.stderr[-3000:])
    print(stats(result.stderr))
    crashes = sorted((args.work / "artifacts").glob("crash-*"))
    print(f"exit {result.returncode}; crashes: {[str(c) for c in crashes]}")
    sys.exit(result.returncode)


if __name__ == "__main__":
    main()
