"""Benchmark: cost of a whole ``capfit fit`` process as the work grows.

Run from the project root::

    python bench/bench_scale.py                 # the three sweeps, BENCHMARKS.md "scale" section
    python bench/bench_scale.py --quick         # fewer, smaller points (no BENCHMARKS.md update)
    python bench/bench_scale.py --sweep vertices --sizes 600000
    python bench/bench_scale.py --sampling      # QA sampling against the full computation only
    python bench/bench_scale.py --points out.json --stage-cpu   # section from saved points

The rigs are capfit's own synthetic humanoid (:func:`worker.core.synthetic.make_humanoid`)
written as GLB (:func:`worker.exchange.glb_export.build_glb`), in three sweeps:

- **vertices** (10k -> 2M): ``sides`` x ``ring_factor`` grown, 27 joints, a 2 s clip (60 frames);
- **joints** (27 -> 1,000): a tail of many small bones under the hips (a chain of equal
  segments 0.6 m long in all, one ring of 16 vertices per bone, swaying), on an 18.8k-vertex
  humanoid; the Mixamo profile is chosen (``auto``), so the tail is skinned, written, checked
  and drawn but gets no collider;
- **animation length** (1 s -> 10 min at 30 fps) on the 4.7k-vertex humanoid.

Each point is one whole ``capfit fit X.glb -o out -q`` process: wall time, peak RSS (``wait4``
of that process: the maximum over it and its loader child), and the report's per-stage
``timings``. The slope of each stage is the least-squares line through its times against the
swept quantity; ``R²`` says how well a straight line explains them, and the exponent ``k`` of a
least-squares power law ``t ~ x^k`` over the larger half of the points says whether the growth
is linear (``k`` near 1) rather than faster.

``--sampling`` compares the QA figures of the default (sampled) computation with the full one
(every member vertex skinned on every sampled frame, volume surface sampled densely) on each
shared rig and on the synthetic 600k rig: per rig, the worst relative difference over the
reported figures (see :func:`compare_qa`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from worker.core.rig import Animation, Mesh, Rig, build_skeleton  # noqa: E402
from worker.core.synthetic import make_humanoid  # noqa: E402

SHARED = ROOT.parent / "shared" / "rigs"
FPS = 30.0
STAGES = ("import_s", "profile_s", "fit_s", "qa_s", "write_s", "validate_s", "preview_s")
TARGET_600K_S = 2.5
TARGET_600K_MB = 600.0
TARGET_STAGE_S = 0.5

# (sides, ring_factor): 293 rings x ring_factor, sides vertices each.
VERTEX_POINTS = {10_000: (16, 2), 50_000: (32, 5), 150_000: (32, 16), 300_000: (32, 32),
                 600_000: (32, 64), 1_000_000: (32, 107), 2_000_000: (64, 107)}
JOINT_POINTS = (27, 100, 300, 1000)
SECONDS_POINTS = (1, 10, 60, 180, 600)


# --------------------------------------------------------------------------------------------
# Rigs
# --------------------------------------------------------------------------------------------


def with_tail(rig: Rig, bones: int, sides: int = 16, length: float = 0.6,
              radius: float = 0.025) -> Rig:
    """``rig`` (the synthetic humanoid) with a tail of ``bones`` small bones under its hips.

    The tail runs from behind the hips backwards and down, ``length`` in all; each bone gets
    one ring of ``sides`` vertices (weight 1 on the bone) joined to the next ring by quads, and
    sways about the up axis in the one clip, the phase travelling down the tail.
    """
    if bones <= 0:
        return rig
    skel = rig.skeleton
    hips = next(j for j, n in enumerate(skel.names) if n.endswith("Hips"))
    origin = skel.bind_world[hips, :3, 3] + np.array([0.0, -0.05, -0.12])
    direction = np.array([0.0, -0.5, -1.0]) / math.sqrt(1.25)
    step = length / bones
    count = skel.joint_count
    names = [*skel.names, *(f"Tail{i:04d}" for i in range(bones))]
    parents = [*skel.parents.tolist(), hips, *range(count, count + bones - 1)]
    positions = origin + np.arange(bones)[:, None] * step * direction
    rest = np.concatenate([skel.rest_local, np.tile(np.eye(4), (bones, 1, 1))])
    bind = np.concatenate([skel.bind_world, np.tile(np.eye(4), (bones, 1, 1))])
    bind[count:, :3, 3] = positions
    rest[count, :3, 3] = positions[0] - skel.bind_world[hips, :3, 3]
    rest[count + 1:, :3, 3] = step * direction
    new_skel, new_index, _ = build_skeleton(names, parents, rest, bind)

    # One ring per bone, around the tail's axis.
    u = np.array([1.0, 0.0, 0.0])
    v = np.cross(direction, u)
    theta = 2 * np.pi * np.arange(sides) / sides
    circle = radius * (np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v)
    centres = positions + 0.5 * step * direction
    ring_pts = (centres[:, None, :] + circle[None]).reshape(-1, 3)
    body = rig.meshes[0]
    offset = body.vertex_count
    ring = np.arange(sides)
    k = np.arange(bones - 1)[:, None]
    a = offset + k * sides + ring
    b = offset + k * sides + (ring + 1) % sides
    quads = np.stack([a, b, b + sides, a + sides], axis=-1).reshape(-1, 4)
    old_idx = np.concatenate([body.joint_indices,
                              np.stack([np.repeat(np.arange(count, count + bones), sides),
                                        np.repeat(np.arange(count, count + bones), sides)], 1)])
    mesh = Mesh(
        name=body.name,
        points=np.concatenate([body.points, ring_pts]),
        face_vertex_counts=np.concatenate([body.face_vertex_counts,
                                           np.full(len(quads), 4, dtype=np.int32)]),
        face_vertex_indices=np.concatenate([body.face_vertex_indices,
                                            quads.reshape(-1).astype(np.int32)]),
        joint_indices=new_index[old_idx].astype(np.int32),
        joint_weights=np.concatenate([body.joint_weights,
                                      np.tile([1.0, 0.0], (bones * sides, 1))]),
    )
    anims = []
    order = np.argsort(new_index)  # new position -> old joint
    for anim in rig.animations:
        frames = anim.frame_count
        t = np.arange(frames) / anim.fps
        phase = 2 * np.pi * t / max(t[-1], 1e-9)
        angle = 0.6 / math.sqrt(bones) * np.sin(phase[:, None] - np.arange(bones)[None] * 6.0 / bones)
        quats = np.zeros((frames, bones, 4))
        quats[..., 1] = np.sin(angle / 2)
        quats[..., 3] = np.cos(angle / 2)
        trans = np.concatenate([anim.translations,
                                np.broadcast_to(rest[count:, :3, 3], (frames, bones, 3))], axis=1)
        rots = np.concatenate([anim.rotations, quats], axis=1)
        scales = np.concatenate([anim.scales, np.ones((frames, bones, 3))], axis=1)
        anims.append(Animation(anim.name, anim.fps, anim.start_frame, trans[:, order],
                               rots[:, order], scales[:, order]))
    return replace(rig, skeleton=new_skel, meshes=[mesh], animations=anims)


@dataclass
class Point:
    sweep: str
    x: float
    """The swept quantity: vertices, joints or seconds of animation."""
    vertices: int
    joints: int
    frames: int
    wall_s: float = 0.0
    cpu_s: float = 0.0
    """User + system CPU of the process and its loader child."""
    peak_mb: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    sampling: dict[str, object] = field(default_factory=dict)


def write_rig(folder: Path, sweep: str, x: int) -> Point:
    """The GLB of one sweep point in ``folder``; the point (before it is measured)."""
    if sweep == "vertices":
        sides, factor = VERTEX_POINTS[x]
        rig = make_humanoid(sides=sides, ring_factor=factor, frames=60, fps=FPS).rig
    elif sweep == "joints":
        rig = with_tail(make_humanoid(sides=16, ring_factor=4, frames=60, fps=FPS).rig,
                        x - 27)
    else:
        rig = make_humanoid(sides=16, ring_factor=1, frames=int(x * FPS), fps=FPS).rig
    from worker.exchange.glb_export import build_glb

    (folder / "rig.glb").write_bytes(build_glb(rig, asset_name=f"{sweep}_{x}")[0])
    return Point(sweep, float(x), rig.meshes[0].vertex_count, rig.skeleton.joint_count,
                 rig.animations[0].frame_count if rig.animations else 0)


_COMPILED: set[Path] = set()


def _process_env(code_root: Path) -> dict[str, str]:
    """The timed process's environment: ``code_root`` first on ``sys.path`` and its bytecode
    cached, as an installed package has it, whatever PYTHONDONTWRITEBYTECODE this shell has
    (compiling ``worker/`` costs every process ~0.2 s of CPU otherwise)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(code_root)
    if code_root not in _COMPILED:
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(code_root / "worker")],
                       env=env, check=True, stdout=subprocess.DEVNULL)
        _COMPILED.add(code_root)
    return env


def run_fit(glb: Path, out: Path, code_root: Path = ROOT
            ) -> tuple[float, float, float, dict[str, Any]]:
    """One whole ``capfit fit`` process on ``glb`` with the code under ``code_root``.

    Returns wall seconds, CPU seconds (user + system, with the children it waited for), the
    process's peak RSS in MB (``wait4``: the maximum over it and its loader child), and the
    report.
    """
    # worker.cli.program.main; in older trees worker.cli.main.main, and before worker/cli/ was
    # a package, worker.cli.main.
    cmd = [sys.executable, "-c",
           "import sys\ntry:\n    from worker.cli.program import main\n"
           "except ModuleNotFoundError:\n    try:\n        from worker.cli.main import main\n"
           "    except ImportError:\n        from worker.cli import main\n"
           "sys.argv[0] = 'capfit'; sys.exit(main())",
           "fit", str(glb), "-o", str(out), "-q"]
    env = _process_env(code_root)
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=code_root, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode not in (0, 1):  # 1: the fit has error-severity issues (still written)
        raise RuntimeError(f"capfit fit {glb} failed ({proc.returncode}): {err[-2000:]}")
    reports = list(out.rglob("report.json"))
    if not reports:
        raise RuntimeError(f"capfit fit {glb} wrote no report: {err[-2000:]}")
    cpu = usage.ru_utime + usage.ru_stime
    return wall, cpu, usage.ru_maxrss / 1024.0, json.loads(reports[0].read_text())


def measure(sweep: str, x: int, code_root: Path = ROOT, repeat: int = 1) -> Point:
    """One point: ``repeat`` whole processes on the same rig, each figure their median."""
    import statistics

    with tempfile.TemporaryDirectory(prefix="capfit-scale-") as tmp:
        folder = Path(tmp)
        # The rig is built in a child of its own: a process's peak RSS as wait4 reports it
        # starts from its parent's at the fork, so this process must stay small.
        made = subprocess.run([sys.executable, __file__, "--write-rig", sweep, str(x), str(folder)],
                              check=True, capture_output=True, text=True)
        point = Point(**json.loads(made.stdout.strip().splitlines()[-1]))
        runs = []
        for k in range(max(repeat, 1)):
            runs.append(run_fit(folder / "rig.glb", folder / f"out{k}", code_root))
    point.wall_s = statistics.median(r[0] for r in runs)
    point.cpu_s = statistics.median(r[1] for r in runs)
    point.peak_mb = statistics.median(r[2] for r in runs)
    timings = [r[3].get("timings", {}) for r in runs]
    point.timings = {key: statistics.median(float(t[key]) for t in timings if key in t)
                     for key in timings[0]}
    point.sampling = dict((runs[0][3].get("qa") or {}).get("sampling") or {})
    return point


def stage_cpu(sides: int, factor: int, runs: int = 3) -> dict[str, float]:
    """CPU seconds (``time.process_time``, median of ``runs``) of QA (``evaluate`` on the
    stored clips) and of the previews (``write_previews``) in this process, for the humanoid
    ``sides`` x ``ring_factor`` read back from its GLB as ``capfit fit`` reads it: on a shared
    machine CPU time says more than the report's wall-clock stage timings."""
    import statistics

    from worker.core.precision import stored_animations
    from worker.core.qa.evaluate import evaluate
    from worker.core.qa.settings import QASettings
    from worker.exchange.glb_export import build_glb
    from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts
    from worker.pipeline.load import load_normalized, with_default_clip
    from worker.pipeline.preview import write_previews

    with tempfile.TemporaryDirectory(prefix="capfit-scale-") as tmp:
        glb = Path(tmp) / "rig.glb"
        glb.write_bytes(build_glb(make_humanoid(sides=sides, ring_factor=factor, frames=60,
                                                fps=FPS).rig, asset_name="stage_cpu")[0])
        rig, _ = with_default_clip(load_normalized(glb))
        request = FitRequest(input_path=glb, output_dir=Path(tmp) / "out")
        parts, info, _ = resolve_parts(rig, request)
        fits, _ = fit_parts_of(rig, parts, replace(request.options, keep_members=True))
        stored = stored_animations(rig)
        qa_cpu, preview_cpu = [], []
        for _ in range(runs):
            start = time.process_time()
            result = evaluate(rig, fits, QASettings.from_pairs(info.qa_settings),
                              animations=stored, requested=info.part_names,
                              required=info.required)
            qa_cpu.append(time.process_time() - start)
            start = time.process_time()
            write_previews(Path(tmp), rig, fits, result, "stage_cpu", stored)
            preview_cpu.append(time.process_time() - start)
    return {"qa_cpu_s": statistics.median(qa_cpu), "preview_cpu_s": statistics.median(preview_cpu)}


# --------------------------------------------------------------------------------------------
# Slopes
# --------------------------------------------------------------------------------------------


def line_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares ``y = a + b x``: (a, b, R²)."""
    design = np.stack([np.ones_like(x), x], axis=1)
    (a, b), *_ = np.linalg.lstsq(design, y, rcond=None)
    residual = y - (a + b * x)
    total = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float((residual ** 2).sum()) / total if total > 0 else 1.0
    return float(a), float(b), r2


def power_exponent(x: np.ndarray, y: np.ndarray) -> float:
    """Exponent ``k`` of the least-squares ``log y = c + k log x`` over the larger half of the
    points (at least three): the growth rate once fixed costs no longer dominate."""
    keep = max(3, (len(x) + 1) // 2)
    xs, ys = x[-keep:], np.maximum(y[-keep:], 1e-4)
    if len(xs) < 2 or np.ptp(np.log(xs)) == 0:
        return float("nan")
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


UNITS = {"vertices": (1e5, "per 100k vertices"), "joints": (100.0, "per 100 joints"),
         "seconds": (60.0, "per minute of animation")}


def slope_rows(points: list[Point]) -> list[list[str]]:
    x = np.array([p.x for p in points])
    unit, _ = UNITS[points[0].sweep]
    series = {"wall": [p.wall_s for p in points], "CPU": [p.cpu_s for p in points],
              "peak RSS (MB)": [p.peak_mb for p in points]}
    for stage in STAGES:
        series[stage.removesuffix("_s")] = [p.timings.get(stage, 0.0) for p in points]
    rows = []
    for name, values in series.items():
        y = np.array(values)
        a, b, r2 = line_fit(x / unit, y)
        scale = 1.0 if name.startswith("peak") else 1e3
        rows.append([name, f"{a * scale:,.0f}", f"{b * scale:,.1f}", f"{r2:.3f}",
                     f"{power_exponent(x, y):.2f}"])
    return rows


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def point_row(p: Point) -> list[str]:
    t = p.timings
    return [f"{p.vertices:,}", f"{p.joints:,}", f"{p.frames:,}", f"{p.wall_s:.2f}",
            f"{p.cpu_s:.2f}", f"{p.peak_mb:,.0f}",
            *[f"{t.get(s, 0.0) * 1e3:,.0f}" for s in STAGES]]


POINT_HEADERS = ["vertices", "joints", "frames", "wall s", "CPU s", "peak MB",
                 *[f"{s.removesuffix('_s')} ms" for s in STAGES]]
SLOPE_HEADERS = ["series", "intercept (ms; MB)", "slope (ms; MB)", "R²", "exponent k"]


def sweep_block(title: str, points: list[Point]) -> str:
    from _report import table

    _, unit_name = UNITS[points[0].sweep]
    return (f"**{title}**\n\n" + table(POINT_HEADERS, [point_row(p) for p in points])
            + f"\n\nSlopes ({unit_name}):\n\n" + table(SLOPE_HEADERS, slope_rows(points)) + "\n")


# --------------------------------------------------------------------------------------------
# Sampling error
# --------------------------------------------------------------------------------------------


def qa_figures(result: object) -> dict[str, float]:
    """The QA figures sampling can change, flattened: per clip and part the worst frame's
    inside share and outside p50 / p90 / max (relative to the radius); the mesh and union
    volumes; per part the share of its capsule outside the mesh."""
    from worker.core.qa.results import QAResult

    assert isinstance(result, QAResult)
    out: dict[str, float] = {}
    for clip in result.clips:
        for cp in clip.parts:
            o = cp.outside
            key = f"{clip.name}/{cp.part}"
            out[f"{key}/inside"] = o.inside_fraction
            out[f"{key}/p50_rel"] = o.p50_rel
            out[f"{key}/p90_rel"] = o.p90_rel
            out[f"{key}/max_rel"] = o.max_rel
    if result.volume is not None:
        out["volume/mesh"] = result.volume.mesh.volume
        out["volume/union"] = result.volume.union
    for part in result.parts:
        if part.outside_mesh is not None:
            out[f"{part.part}/outside_mesh"] = part.outside_mesh
    return out


def compare_qa(full: dict[str, float], sampled: dict[str, float]
               ) -> tuple[float, str, int, int]:
    """Worst relative difference of the sampled figures against the full ones.

    The difference of a figure is ``|s - f| / max(|f|, floor)`` with a floor of 0.01 for shares
    (inside, outside-mesh) and 0.01 radii for relative outside distances (a p50 of 1e-9 radii
    against 0 is no error); volumes are divided by the full value. Returns the worst
    difference, the figure it belongs to, how many figures differ at all, and how many there are.
    """
    worst, where, differing = 0.0, "-", 0
    for key, f in full.items():
        s = sampled.get(key, math.nan)
        diff = abs(s - f) / max(abs(f), 0.0 if key.startswith("volume/") else 0.01)
        if math.isnan(diff):
            diff = math.inf
        if diff > 1e-12:
            differing += 1
        if diff > worst:
            worst, where = diff, key
    return worst, where, differing, len(full)


def sampling_rows(rigs: list[tuple[str, Rig]]) -> list[list[str]]:
    """Per rig: the default QA against the full computation, and timings of both."""
    from worker.core.precision import stored_animations
    from worker.core.qa.evaluate import evaluate
    from worker.core.qa.settings import QASampling, QASettings
    from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts

    rows = []
    for name, rig in rigs:
        request = FitRequest(input_path=Path(name), output_dir=Path("unused"))
        parts, info, _ = resolve_parts(rig, request)
        fits, _ = fit_parts_of(rig, parts, replace(request.options, keep_members=True))
        stored = stored_animations(rig)
        timings, results = {}, {}
        for label, sampling in (("full", QASampling.full()), ("sampled", QASampling())):
            start = time.perf_counter()
            results[label] = evaluate(
                rig, fits, QASettings.from_pairs(info.qa_settings), animations=stored,
                requested=info.part_names, required=info.required,
                inside_tolerance=request.options.inside_tolerance, sampling=sampling)
            timings[label] = time.perf_counter() - start
        full_figures, sampled_figures = qa_figures(results["full"]), qa_figures(results["sampled"])
        worst, where, differing, total = compare_qa(full_figures, sampled_figures)
        values = (f"{full_figures[where]:.4g} / {sampled_figures.get(where, math.nan):.4g}"
                  if where in full_figures else "-")
        used = results["sampled"].sampling
        counts = ("-", "-") if used is None else (
            f"{used.selection_vertices:,} / {used.member_vertices:,}",
            f"{used.vertex_frames_skinned:,} / {used.vertex_frames_full:,}")
        rows.append([name, f"{sum(m.vertex_count for m in rig.meshes):,}", *counts,
                     f"{differing} / {total}", f"{worst:.2%}", where, values,
                     f"{timings['full'] * 1e3:,.0f}", f"{timings['sampled'] * 1e3:,.0f}"])
    return rows


SAMPLING_HEADERS = ["rig", "vertices", "frame-selection vertices used / members",
                    "skinned vertex-frames used / full", "figures that differ", "worst difference",
                    "worst figure", "its full / sampled value", "full QA ms", "sampled QA ms"]


def sampling_rigs(include_synthetic: bool = True) -> list[tuple[str, Rig]]:
    from worker.pipeline.load import load_normalized, with_default_clip

    rigs: list[tuple[str, Rig]] = []
    if SHARED.is_dir():
        for path in sorted(SHARED.iterdir()):
            if path.suffix.lower() not in (".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdz"):
                continue
            try:
                rig, _ = with_default_clip(load_normalized(path))
            except Exception:  # noqa: BLE001 - a rig capfit refuses has no QA to compare
                continue
            rigs.append((path.name, rig))
    if include_synthetic:
        rigs.append(("synthetic 600k", make_humanoid(sides=32, ring_factor=64, frames=60).rig))
    return rigs


# --------------------------------------------------------------------------------------------


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="small points only; BENCHMARKS.md is not updated")
    parser.add_argument("--sweep", choices=("vertices", "joints", "seconds"), action="append")
    parser.add_argument("--sizes", type=int, nargs="*", help="points of the chosen sweep")
    parser.add_argument("--sampling", action="store_true", help="only the sampling comparison")
    parser.add_argument("--repeat", type=int, default=3,
                        help="processes per point (each figure is their median)")
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    parser.add_argument("--code", type=Path, default=ROOT,
                        help="run capfit from this source tree (e.g. an earlier commit's)")
    parser.add_argument("--json", type=Path, help="also save the points here")
    parser.add_argument("--before", type=Path, nargs="*", default=[],
                        help="JSON files saved by --json from a run with --code on an earlier "
                             "tree: their points go into the section as a 'before' table")
    parser.add_argument("--baseline-code", type=Path, default=None,
                        help="another source tree measured point by point beside --code "
                             "(each of its points right before the same point of --code): "
                             "the 'before' tables from the same run")
    parser.add_argument("--before-label", default="before",
                        help="what the --before points were measured on (e.g. a commit)")
    parser.add_argument("--points", type=Path,
                        help="take the sweep points from this --json file instead of measuring")
    parser.add_argument("--before-stage-cpu", type=float, nargs=2, metavar=("QA_S", "PREVIEW_S"),
                        help="QA and preview CPU seconds at 600k of the --before tree "
                             "(stage_cpu run there), for the CPU table")
    parser.add_argument("--stage-cpu", type=int, nargs="*", default=None,
                        help="vertex points (default 600000) whose QA and preview CPU time is "
                             "also measured in-process")
    parser.add_argument("--write-rig", nargs=3, metavar=("SWEEP", "X", "FOLDER"),
                        help=argparse.SUPPRESS)  # the child measure() builds each rig in
    args = parser.parse_args()
    if args.write_rig:
        sweep, x, folder = args.write_rig
        print(json.dumps(vars(write_rig(Path(folder), sweep, int(x)))))
        return 0
    from _report import machine, table, update_section

    sweeps = args.sweep or ([] if args.sampling else ["vertices", "joints", "seconds"])
    points: dict[str, list[Point]] = {}
    interleaved: dict[str, list[Point]] = {}
    if args.points:
        points = {k: [Point(**row) for row in v]
                  for k, v in json.loads(args.points.read_text()).items()}
        sweeps = list(points)
    for sweep in [] if args.points else sweeps:
        if args.sizes:
            xs = list(args.sizes)
        elif sweep == "vertices":
            xs = [10_000, 50_000, 150_000] if args.quick else list(VERTEX_POINTS)
        elif sweep == "joints":
            xs = [27, 100] if args.quick else list(JOINT_POINTS)
        else:
            xs = [1, 10] if args.quick else list(SECONDS_POINTS)
        points[sweep] = []
        for x in xs:
            if args.baseline_code is not None:
                # The other tree's point right before this one's: the same machine state
                # for both (a whole run of one tree, then of the other, saw drift as change).
                interleaved.setdefault(sweep, []).append(
                    measure(sweep, x, args.baseline_code, args.repeat))
            p = measure(sweep, x, args.code, args.repeat)
            points[sweep].append(p)
            t = p.timings
            print(f"{sweep:8s} {x:>9,}: {p.vertices:>9,} v {p.joints:>5} j {p.frames:>6} f  "
                  f"wall {p.wall_s:6.2f} s  cpu {p.cpu_s:6.2f} s  peak {p.peak_mb:7.0f} MB  "
                  + " ".join(f"{s.removesuffix('_s')} {t.get(s, 0.0):.2f}" for s in STAGES),
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps({k: [vars(p) for p in v] for k, v in points.items()},
                                        indent=1))

    cpu_block = ""
    cpu_points = [600_000] if args.stage_cpu == [] else (args.stage_cpu or [])
    if cpu_points:
        rows = []
        for x in cpu_points:
            got = stage_cpu(*VERTEX_POINTS[x])
            print(f"stage CPU at {x:,} vertices: QA {got['qa_cpu_s']:.3f} s, previews "
                  f"{got['preview_cpu_s']:.3f} s", flush=True)
            rows.append([f"{x:,}", f"{got['qa_cpu_s'] * 1e3:,.0f}",
                         f"{got['preview_cpu_s'] * 1e3:,.0f}"])
            if args.before_stage_cpu and x == 600_000:
                rows.append([f"{x:,} ({args.before_label})",
                             f"{args.before_stage_cpu[0] * 1e3:,.0f}",
                             f"{args.before_stage_cpu[1] * 1e3:,.0f}"])
        cpu_block = ("**QA and previews, CPU time in-process** (`--stage-cpu`; "
                     "`time.process_time`, median of 3 (the earlier tree: 1 run), after the "
                     "same import and fit):\n\n"
                     + table(["vertices", "QA CPU ms", "previews CPU ms"], rows) + "\n\n")
    sampling_block = ""
    if args.sampling or not (args.quick or args.sizes or args.sweep):
        rows = sampling_rows(sampling_rigs())
        for row in rows:
            print(" | ".join(row), flush=True)
        worst = max((float(r[5].rstrip("%")) for r in rows), default=0.0)
        sampling_block = (
            "**QA sampling against the full computation** (`python bench/bench_scale.py "
            "--sampling`; in-process `evaluate` after the fit, the default `QASampling()` against "
            "`QASampling.full()`: every member vertex ranks the frames, full surface lattice; "
            "both re-measure each part's 3 worst frames in float64, which is why small rigs "
            "skin a few more vertex-frames than the ranking alone):\n\n"
            + table(SAMPLING_HEADERS, rows)
            + f"\n\nWorst relative difference over all rigs: {worst:.2f} % (target <= 1 %).\n")
        print(f"worst sampled-vs-full difference: {worst:.2f} %")

    for sweep, pts in points.items():
        for row in slope_rows(pts):
            print(f"  {sweep} slope {row[0]:>14s}: intercept {row[1]:>8s}  slope {row[2]:>8s}"
                  f"  R2 {row[3]}  k {row[4]}")
    big = [p for p in points.get("vertices", []) if p.x == 600_000]
    verdict = ""
    if big:
        p = big[0]
        ok = (p.wall_s <= TARGET_600K_S and p.peak_mb <= TARGET_600K_MB
              and p.timings.get("qa_s", 9) <= TARGET_STAGE_S
              and p.timings.get("preview_s", 9) <= TARGET_STAGE_S)
        verdict = (f"- 600k vertices: {p.wall_s:.2f} s wall, {p.cpu_s:.2f} s CPU, "
                   f"{p.peak_mb:,.0f} MB peak, QA "
                   f"{p.timings.get('qa_s', 0):.2f} s, previews {p.timings.get('preview_s', 0):.2f}"
                   f" s (targets <= {TARGET_600K_S} s, <= {TARGET_600K_MB:.0f} MB, QA and "
                   f"previews <= {TARGET_STAGE_S} s each): {'PASS' if ok else 'FAIL'}"
                   f"{'' if ok else ' (wall-clock figures of a loaded machine)'}\n")
        print(verdict, end="")
    if args.quick or args.no_write or args.sizes or set(sweeps) != {"vertices", "joints", "seconds"}:
        return 0
    before: dict[str, list[Point]] = dict(interleaved)
    for path in args.before:
        for sweep, rows in json.loads(path.read_text()).items():
            before.setdefault(sweep, []).extend(Point(**row) for row in rows)
    for sweep, x in (("vertices", 600_000), ("vertices", 1_000_000), ("joints", 1000),
                     ("seconds", 600)):
        old_p = [q for q in before.get(sweep, []) if q.x == x]
        new_p = [q for q in points.get(sweep, []) if q.x == x]
        if old_p and new_p:
            a, b = old_p[0], new_p[0]
            verdict += (f"- {sweep} = {x:,}, before -> after: wall {a.wall_s:.1f} -> "
                        f"{b.wall_s:.1f} s, CPU {a.cpu_s:.1f} -> {b.cpu_s:.1f} s, peak "
                        f"{a.peak_mb:,.0f} -> {b.peak_mb:,.0f} MB, QA {a.timings.get('qa_s', 0):.2f}"
                        f" -> {b.timings.get('qa_s', 0):.2f} s, previews "
                        f"{a.timings.get('preview_s', 0):.2f} -> {b.timings.get('preview_s', 0):.2f}"
                        " s (wall)\n")
    verdict += "\n" + cpu_block
    body = (
        "## Cost as work grows\n\n"
        f"`python bench/bench_scale.py` on {machine()}: one whole `capfit fit X.glb -o out -q` "
        "process per point on capfit's synthetic humanoid written as GLB (see the script's "
        "docstring for the rigs); wall time, peak RSS of the process and its loader child "
        "(`wait4`), and the report's stage timings; each figure the median of "
        f"{args.repeat} processes per point (a 2-core virtual machine: single runs of the "
        "same tree differ by up to 30 %).\n\n"
        "What keeps QA and previews linear and cheap (nothing is dropped; both still run by "
        "default): QA ranks each part's sampled frames on at most 2,048 of its member vertices "
        "(`QASampling`, reported as `qa.sampling`), then measures the 3 worst frames on every "
        "member in float64 (sparse one-pose skinning), so each reported figure is exact for a "
        "real frame; the voxel volume of a mesh over 200k triangles is computed from the mesh "
        "vertex-clustered at 1/16 of the voxel pitch, its grid laid where the full surface's "
        "is (the mesh's extreme vertices among the samples; the grid itself is bounded: 96 cells "
        "along the longest side, at most 4M cells); the dense skinning matrix keeps only each "
        "block's joints. Previews draw a vertex-clustered mesh at the picture's pixel (one "
        "vertex per covered pixel instead of dozens: the 600k humanoid's 1.2M triangles "
        "become about 1 per pixel), and the contact sheet skins only the cluster vertices.\n\n"
        + sweep_block("Vertices", points["vertices"]) + "\n"
        + sweep_block("Joints", points["joints"]) + "\n"
        + sweep_block("Animation length (4.7k vertices, 30 fps)", points["seconds"]) + "\n"
        + verdict + "\n" + sampling_block)
    if before:
        how = ("measured in the same run, each point right before the same point above "
               "(`--baseline-code`)" if interleaved else "same script, `--code` on that tree")
        body += (f"\n**Before** ({args.before_label}; {how}, {args.repeat} runs per point):\n\n")
        for sweep, pts in before.items():
            body += "\n" + sweep_block(f"{sweep.capitalize()}, before", pts)
    update_section("scale", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
