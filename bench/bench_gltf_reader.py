"""Benchmark: capfit's json + numpy glTF reader against pygltflib, per shared GLB.

Both sides read the file and decode the same arrays: every skinned primitive's POSITION,
JOINTS_n and WEIGHTS_n, every skin's inverse bind matrices and every animation sampler's
input and output. pygltflib's side is ``GLTF2().load()`` plus the usual numpy decoding of
its ``binary_blob()``. The full capfit import (skeleton, meshes, resampled clips) is shown
too. Times are the median of several runs, in milliseconds.

Run: ``python bench/bench_gltf_reader.py [--rigs DIR] [--repeat N]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib

from worker.core.limits import Limits
from worker.exchange.gltf.reader import load_glb, read_glb

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RIGS = Path(os.environ.get("CAPFIT_SHARED_RIGS", ROOT.parent / "shared" / "rigs"))

DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
DIVISOR = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}


def wanted_accessors(doc: dict[str, Any]) -> list[int]:
    """Accessor indices both readers decode, from the plain JSON (same list for both)."""
    out: list[int] = []
    skinned_meshes = {n["mesh"] for n in doc.get("nodes", []) if "mesh" in n and "skin" in n}
    for m in skinned_meshes:
        for prim in doc["meshes"][m]["primitives"]:
            for name, index in prim["attributes"].items():
                if name == "POSITION" or name.startswith(("JOINTS_", "WEIGHTS_")):
                    out.append(index)
    out += [s["inverseBindMatrices"] for s in doc.get("skins", []) if "inverseBindMatrices" in s]
    for anim in doc.get("animations", []):
        for sampler in anim["samplers"]:
            out += [sampler["input"], sampler["output"]]
    return sorted(set(out))


def ours_read(path: Path, indices: list[int]) -> int:
    reader = read_glb(path.read_bytes(), path.parent, Limits())
    total = 0
    for i in indices:
        acc = reader.json["accessors"][i]
        kind = acc["type"]
        if acc["componentType"] != 5126 and not acc.get("normalized", False):
            total += reader.ints(i, "", (kind,), (5121, 5123, 5125)).size
        else:
            total += reader.floats(i, "", (kind,)).size
    return total


def pygltflib_decode(gltf: pygltflib.GLTF2, blob: bytes, index: int) -> np.ndarray:
    """The usual numpy decoding of one pygltflib accessor (byteStride, normalized)."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = np.dtype(DTYPES[acc.componentType])
    n = SIZES[acc.type]
    stride = view.byteStride or n * dtype.itemsize
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    arr = np.ndarray((acc.count, n), dtype=dtype, buffer=blob, offset=start,
                     strides=(stride, dtype.itemsize)).copy()
    if acc.normalized:
        return arr.astype(np.float64) / DIVISOR[acc.componentType]
    return arr


def pygltflib_read(path: Path, indices: list[int]) -> int:
    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    return sum(pygltflib_decode(gltf, blob, i).size for i in indices)


def pygltflib_load(path: Path) -> None:
    pygltflib.GLTF2().load(str(path))


def median_ms(func: Callable[[], Any], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        func()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=Path, default=DEFAULT_RIGS)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    files = sorted(args.rigs.glob("*.glb"))
    if not files:
        raise SystemExit(f"no .glb files in {args.rigs}")
    header = (f"{'file':<22}{'KB':>7}{'JSON KB':>9}{'arrays':>8}{'ours read':>11}"
              f"{'ours full':>11}{'pyg load':>10}{'pyg l+d':>10}{'ratio':>8}")
    print(header)
    print("-" * len(header))
    for path in files:
        reader = read_glb(path.read_bytes(), path.parent, Limits())
        json_kb = len(json_bytes(path)) / 1024
        indices = wanted_accessors(reader.json)
        ours_n = ours_read(path, indices)  # also warms caches / imports
        pyg_n = pygltflib_read(path, indices)
        assert ours_n == pyg_n, (path.name, ours_n, pyg_n)
        t_ours = median_ms(lambda p=path, i=indices: ours_read(p, i), args.repeat)
        t_full = median_ms(lambda p=path: load_glb(p, Limits()), args.repeat)
        reps = max(1, min(args.repeat, 3))
        t_pyg_load = median_ms(lambda p=path: pygltflib_load(p), reps)
        t_pyg = median_ms(lambda p=path, i=indices: pygltflib_read(p, i), reps)
        print(f"{path.name:<22}{path.stat().st_size / 1024:>7.0f}{json_kb:>9.0f}{len(indices):>8}"
              f"{t_ours:>9.1f}ms{t_full:>9.1f}ms{t_pyg_load:>8.0f}ms{t_pyg:>8.0f}ms"
              f"{t_pyg / t_ours:>7.0f}x")
    print("\nours read: capfit's reader (json + numpy) decoding the arrays; ours full: the whole "
          "import (rig + resampled clips);\npyg load: pygltflib GLTF2().load(); pyg l+d: load + "
          "numpy decode of the same arrays; ratio = pyg l+d / ours read.")


def json_bytes(path: Path) -> bytes:
    data = path.read_bytes()
    length = int.from_bytes(data[12:16], "little")
    return data[20:20 + length]


if __name__ == "__main__":
    main()
