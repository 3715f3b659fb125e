"""One ``capfit fit`` process against Blender converting the same file to USD, side by side.

Each measurement is a whole process, interpreter start included:

- capfit: ``python -m worker fit RIG -o OUT -q`` (import, profile, fit, QA, USD layers,
  validation, previews: everything it does by default);
- Blender 5.0.1 as a module (the peer venv ``.venv-blender``, ``python bench/blender_peer.py
  --setup``): this file run there with ``--blender-convert RIG OUT.usdc``: ``import bpy``, an
  empty scene, the file's own importer (FBX / glTF), the scene's frame range set to the span
  of the armature's active action (the clip the USD exporter writes), then ``wm.usd_export``
  with animation and armatures. Blender only converts.

The commands run alternately (capfit, Blender, capfit, ...) ``--runs`` times per rig, so both
see the same load on the machine; the table gives medians of wall time, CPU time (user + sys
of the process and every child it waited for: ``os.wait4``'s rusage, cross-checked against the
``RUSAGE_CHILDREN`` delta) and peak RSS (``ru_maxrss``: the largest of the process and its
children, the FBX / glTF loader child included). Target (issue 14): capfit <= 0.5 x Blender,
wall and CPU, and <= 250 MiB peak, on each rig.

``--baseline DIR`` also times another checkout of capfit (same interpreter, ``DIR`` first on
``sys.path``) in the same alternation, right before or after this one's run, the two orders
alternating: a before/after table from one run.

Rigs: mixamo_Michelle.glb, mixamo_ybot.fbx, quaternius_AnimatedHuman.fbx from ../shared/rigs,
and a synthetic FBX-sized rig with a 20 s clip: capfit's synthetic humanoid
(``make_humanoid(sides=28, ring_factor=3, frames=600)``: 27 joints, 24.6k vertices, 600 frames
at 30 fps) written as GLB (``build_glb``) and turned into a binary FBX by Blender's FBX
exporter (made once into bench/out/speed/, not part of the timing).

Usage::

    python bench/bench_speed.py [--runs 5] [--rigs NAME ...] [--baseline DIR] [--no-write]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "speed"
BLENDER_VENV = ROOT / ".venv-blender"
RIGS = ["mixamo_Michelle.glb", "mixamo_ybot.fbx", "quaternius_AnimatedHuman.fbx",
        "synthetic_humanoid_20s.fbx"]
SYNTHETIC = "synthetic_humanoid_20s.fbx"
SYNTHETIC_SHAPE = {"sides": 28, "ring_factor": 3, "frames": 600, "fps": 30.0}
WALL_TARGET, CPU_TARGET, PEAK_TARGET_MIB = 0.5, 0.5, 250.0


TECHNIQUES = """
How each part of a fit was made cheaper (nothing is dropped: previews, QA and USD validation
still run by default, and the stage, report and pictures are byte for byte what they were
before these changes, apart from timings; checked on mixamo_ybot, quaternius, Michelle,
CesiumMan.usdz, Fox and the synthetic FBX; since the fifth round report.json holds the same
values with some floats spelled as Python spells them, `1e-05` for `0.00001`):

- **Previews, QA and validation: a thread did not pay, a forked child does (fourth round).**
  QA and then the previews on a second thread while the main thread wrote and validated
  the USD layers kept every output the same but did not pay: in one process on
  mixamo_Michelle.glb, 7 alternations, wall 2.64 s threaded vs 2.70 s one after the other,
  CPU 1.43 s vs 1.30 s (the steps are many small numpy and pxr calls that hold the GIL; the
  hand-offs cost CPU), and 15 MiB more peak. What does pay is a forked child for the
  previews (see the fourth round below).
- **Half-precision clips: computed once.** `stored_animations` remembers its result for as
  long as the rig's skeleton, meshes and clips live (the rig writer, the baked collider
  transforms, QA and previews asked for it three times), and fits every clip that needs it
  in one pass along the frame axis (bitwise the same as clip by clip).
- **Profile resolution: ranked cheaply.** `--profile auto` ranks the candidate profiles
  without the closest-name suggestions for their unknown bones (fuzzy matching every unknown
  bone of every candidate was most of the step); the chosen profile is resolved again with
  them. Parsed profiles were already cached by file signature (mtime, size) in a process;
  one `capfit fit` parses the shipped profiles once, a few ms each.
- **Imports: overlapped and trimmed.** The modules a fit needs after the load (pxr above all)
  are imported while the loader child reads the file (`run_isolated(meanwhile=...)`; the child
  is forked before, so it has no USD state); PyYAML (overrides files only) and http.client
  (queue commands only) are imported when used. What remains is the interpreter, numpy, pxr,
  typer's pydantic-based argument handling and the report's pydantic models: see the
  breakdown.
- **Argument handling and the console: out of a plain fit's way.** typer built one pydantic
  `TypeAdapter` per command parameter (16 for `fit`, given or not) before the command ran,
  about 0.13-0.2 s of CPU per process; a plain well-formed `capfit fit` / `convert` call is
  now read straight from the command's own typer annotations (`worker/cli/fastpath.py`: the
  same names, defaults and types) and anything else (help, a bad or unusual value, an unknown
  or repeated option, `--name=value`, completion, `CAPFIT_DEBUG`) goes through typer as
  before, so messages and exit codes are typer's (tests/test_cli_fastpath.py compares the
  two readings). rich (~0.06 s) is imported when something is printed, not at start: a quiet
  fit with no findings imports none of it. The report's pydantic models stay built at import:
  `defer_build` only moves the cost (a fit validates every one of them), measured 0.03 s
  either way after pydantic's own first-model set-up (0.07 s).
- **glTF animation: channels sampled together.** LINEAR channels that share key times (an
  exporter keys a clip's channels on one time accessor: Michelle's 390 channels on 2) are
  interpolated as one array: one key search, one lerp or slerp per group instead of per
  channel; key times decoded once per accessor. The samples are bit for bit the same on every
  shared glTF rig; load CPU in-process (min of 5): Michelle 158 -> 86 ms, mannequiny (10
  clips) 367 -> 135 ms, Fox 25 -> 14 ms.

  These two alone (18cc897 with only them applied, against 18cc897, whole `capfit fit -q`
  processes alternating on a machine at load average 6-8, medians, CPU s; +-0.15 s between
  repeats): mixamo_ybot 2.55 -> 2.43 (7 runs), quaternius 2.71 -> 2.48 (7 runs),
  Michelle 3.15 -> 2.98 (6 runs; a first 7-run round gave 3.13 -> 3.15). The fixed cost
  from interpreter start to the command's body with the report models built: 0.53 -> 0.45 s
  (medians of 7; minima 0.51 -> 0.39).
- **FBX child: measured, kept.** Fork, copy-on-write faults, the pickled rig through a pipe
  and its unpickling cost the few tens of ms the loader table shows (the pickle of a whole
  rig is a few MiB and a few ms); shared memory would save part of those ms, not the
  load itself, which is the per-frame `ufbx.evaluate_transform` sampling and the array
  pre-scan of the security checks.
- **USD write and validation: the layers just written are validated in memory, the rest
  authored at the Sdf level.** `colliders.usda` keeps its name and stays text (the README's
  layout, the dashboard's download of that file alone, the review record written into it),
  so its 3 MB of collider samples (Michelle) still cost the text writer ~50 ms; as a crate
  file it would export in 15 ms instead of 60 ms and open in 0.5 ms instead of 48 ms, but
  only as another file, which a download of `colliders.usda` would lose. What changed: the
  text layers (colliders, baked clips, ragdoll) are authored in layers identified by their
  files' paths and kept open while the job holds them, so the validation's stage (and the
  ragdoll's authoring stage) composes them instead of parsing the text just exported from
  them (the same UsdValidation findings as a stage parsing the files; a test checks both);
  SkelAnimation samples go through `Sdf.Layer.SetTimeSample` (a third of `Usd.Attribute.Set`'s
  time, `rig.usdc` byte for byte the same); the collider transforms are computed over the
  capsules' joint chains only (bitwise the same matrices on seven shared rigs); a capsule
  that holds still over the whole clip gets one sample (USD holds it for all time: the same
  value at every time; on these rigs only ybot's 2-frame default clip and still or 2-frame
  baked clips have such capsules). `python bench/bench_usd_write.py --runs 3 --rounds 7
  --baseline DIR` (DIR: `git archive` of b0c6f5e; CPU s, medians; load average 6-8 on the
  2 cores, so +-10 %), before -> after: first write | first validation in a process | warm
  write | warm validation; colliders.usda size:
  - `mixamo_Michelle.glb` (547 frames x 19 capsules): 0.248 -> 0.220 | 0.056 -> 0.016 |
    0.212 -> 0.169 | 0.060 -> 0.008; 3,008 KiB, unchanged
  - `mixamo_ybot.fbx` (2 x 19): 0.078 -> 0.073 | 0.016 -> 0.012 | 0.047 -> 0.043 |
    0.008 -> 0.005; 57 -> 51 KiB (every capsule still over the 2 frames: one sample each)
  - `quaternius_AnimatedHuman.fbx` (85 x 19): 0.129 -> 0.103 | 0.025 -> 0.016 |
    0.093 -> 0.077 | 0.022 -> 0.008; 516 KiB, unchanged
  - `synthetic_humanoid_20s.fbx` (600 x 19): 0.224 -> 0.205 | 0.070 -> 0.015 |
    0.171 -> 0.161 | 0.069 -> 0.007; 3,468 KiB, unchanged

Second round (the table's before: d397e71; every output the same, pictures pixel for pixel,
USD files byte for byte, QA figures within 1.1e-8 except the documented tie rule below):

- **One BLAS thread.** OpenBLAS's idle threads spin after each matrix product, and a fit's
  products are small: `capfit` sets `OPENBLAS_NUM_THREADS=1` unless the caller set it (and QA
  pins one thread while it runs, for library callers). `capfit fit -q`, medians of 3
  alternating: Michelle 2.96 -> 2.60 s CPU, ybot 2.37 -> 2.12 s.
- **QA: exact rewrites, no new sampling.** Members bound to their capsule's joint alone are
  measured without skinning (their distances follow from the joint's 3x3 map, exact for any
  affine map); the first pass skins blocks of 1,024 vertices (a stretch of mesh uses a few
  joints); per-clip work is vectorized (one hierarchy walk, one ranking sort per clip); the
  voxel volume's samples and capsule cells are computed without (cells, 3) grids. A part's
  worst clip is now chosen by the documented ranking (p90, max, inside share, ties within
  1e-9 radii) instead of raw p90s, which let rounding choose among tied clips (9 ybot parts,
  3 Fox, 3 mannequiny report another tied frame). CPU per QA call, medians, old and new QA
  on the same fits in one process (`bench/bench_qa_speed.py --before TREE`): Michelle 0.198
  -> 0.083 s, ybot 0.225 -> 0.072, AnimatedHuman 0.129 -> 0.053, the 600k humanoid 1.53 ->
  0.56.
- **Previews: the same pixels, less work.** Triangles rasterized in chunks of 8k with reused
  z-buffers (fresh temporaries were page faults), the contact sheet's tiles in one z-buffer
  pass, corners sorted by a compare network, capsules drawn at double size only in their
  box, PNGs written unfiltered at zlib level 1 (Pillow tried several filters per row).
  CPU per call, medians (`bench/bench_preview_qa.py --before TREE`): Michelle 0.36-0.43 ->
  0.32 s, ybot 0.47-0.49 -> 0.29-0.33, AnimatedHuman 0.27-0.31 -> 0.21-0.23, the 600k
  humanoid 0.43-0.51 -> 0.34-0.41 (two runs each, load 2.4-2.6). A coarser mesh for the
  contact sheet was measured and dropped: visibly different tiles.
- **USD write: authored into layers, not through stages.** `colliders.usda`, baked and root
  layers are written with Sdf specs directly (no stage composed over the layer while it is
  written), `rig.usdc` in one change block; byte-identical files on 8 rigs x 3 option sets.
  Write + validate CPU, cold / warm (`bench/bench_usd_write.py`): Michelle 0.165 -> 0.150 /
  0.130 -> 0.112, ybot 0.076 -> 0.058 / 0.039 -> 0.025, AnimatedHuman 0.104 -> 0.087 /
  0.065 -> 0.048, the 20 s synthetic 0.151 -> 0.156 / 0.125 -> 0.118. What remains is the
  text export of the samples (~42 ms on Michelle) and one `SetTimeSample` call per sample
  (usd-core has no bulk setter).
- **Why the ratio target is still missed.** The fixed cost of a process (interpreter,
  numpy, pxr, typer's and pydantic's set-up) is 0.75-0.95 s of CPU, which alone is 0.5 of
  Blender's whole conversion of ybot (1.6-1.8 s) and of AnimatedHuman (2.4 s): only the
  long clips (Michelle, the synthetic 20 s) leave room for the fit itself.

Third round, a process's fixed costs (the table's before: 748eee7; every output byte for byte
the same on mixamo_ybot, quaternius, Michelle, ybot with --bake --physics ragdoll, and
`capfit convert`; report.json apart from timings):

- **No interpreter teardown.** `capfit` (`worker.cli.main.run`, also `python -m worker`) runs the
  atexit handlers, flushes Python's and C's standard streams and ends with `os._exit`:
  freeing every module's objects and OpenUSD's static destructors cost ~0.1 s of CPU for
  nothing the caller sees (ybot, medians of 9 alternating: 1.19 -> 1.06 s CPU). A running
  non-daemon thread or a stream that cannot be flushed gets the usual exit.
- **No cyclic garbage collector in `fit` / `convert`** (one job per process; other commands
  keep it). The collector's passes re-traversed the objects the imports made: 120 young,
  11 middle and 1 full pass, 50-60 ms of CPU per fit on ybot and Michelle (gc callbacks). A
  fit's objects form no reference cycles (a test runs a fit with the collector off and
  finds nothing to collect; the loaders on six shared rigs neither), so memory is the same.
- **Imports a plain fit does not use.** The USD writer spells schema tokens as the strings
  they are, so pxr.UsdGeom / UsdPhysics (with UsdShade, Sdr) are not imported: ~25 ms and
  12 MiB; the overrides' pydantic models only for an asset with an overrides file (~5 ms),
  no PIL.PngImagePlugin (`save_png` writes the PNGs; ~6 ms); importlib.metadata only for
  plugin loaders (a `convert` saves ~15 ms; a fit's pydantic imports it for its own plugins).
- **What remains fixed**, CPU in a fit process with the collector off (min of 5): the
  interpreter ~0.035 s, imports ~0.47 s: pxr ~0.17 (Tf/Vt/Gf/Sdf wrappers), pydantic with
  the report models ~0.13 (pydantic_core's schema module, typing_extensions, 22 models),
  numpy ~0.09, typer ~0.02, Pillow ~0.02, capfit's own modules ~0.05. Measured and left:
  regex compiles (19 ms, 3 of them capfit's), the previews' fonts (< 1 ms), typer on the
  direct route (~22 ms; dropping it needs a second reading of the command's parameters),
  PYDANTIC_DISABLE_PLUGINS (the entry-point scan is 5 ms, and it would switch off a user's
  pydantic plugins).

Fourth round (the table's before: 1823c3e; the stage, report and pictures byte for byte the
same on the shared rigs, apart from timings):

- **Previews in a forked child beside the USD write** (`worker/pipeline/beside.py`, on
  `worker.exchange.sandbox.fork_call`). The previews need QA, nothing the writer makes, and
  the writer nothing of them; a fork sees the rig, the fits and QA as they are (nothing
  pickled on the way in), and sends back only the three paths and its time. A thread could
  not overlap them (above); a process can: the preview step leaves the critical path of a
  `capfit fit` wherever the write and validation are at least as long. Only `capfit fit`
  asks for it (`FitRequest.previews_beside`): a queue worker has no idle core to give
  (`bench/bench_queue.py`: on these 2 cores a warm worker's same-file job got slower with
  it, 0.45 -> 0.52 s median, and new files gained nothing), so it draws in its own process.
  The child's CPU and memory are counted: `capfit` waits for every child before it exits
  (`sandbox.reap_children`, at exit), so `wait4` sees them; its peak is its own, not added
  to the parent's (the peak column is the larger of the two).
- **FBX animation sampled by ufbx's own C function, called directly.** The binding's
  `evaluate_transform` spends ~2 us per sample, ~0.3 us of it in ufbx and the rest building
  a `Transform` of Python tuples; `ufbx_evaluate_transform` is exported by the binding's
  extension module, and is now called through ctypes with the C pointers the binding's
  wrappers hold, checked against what the wrappers say (node ids and name length, the anim's
  time range) and against the binding's own first sample of each clip; any mismatch or
  another binding version falls back to the binding (`worker/exchange/_ufbx_safe.py`).
  Bit for bit the same rigs on every FBX in ../shared/rigs and the synthetic one; in-process
  load CPU (medians of 9 alternating rounds): AnimatedHuman 122 -> 96 ms, the synthetic 20 s
  77 -> 60, Stegosaurus 46 -> 37, ybot (nothing to sample) unchanged. `ufbx.bake_anim` was
  measured and not used: its keys are Python objects too, sit at the curves' key times, and
  it evaluates with other transform flags (not the same values).
- **Half-precision clips 1.6-1.9x cheaper** (`worker/core/precision.py`,
  `worker/core/transforms.py`): exact world transforms built level by level with the same
  arithmetic instead of the whole clip's world matrices, joint-major arrays ordered by level
  (one contiguous block per level), the rotation matrix computed once for the pivot shift and
  the rounded transform, no rounded inverse for joints without children; in transforms,
  arithmetic one matrix entry at a time (numpy ran the trailing-axis-of-3 operations as
  thousands of 3-long loops), a closed-form determinant for the mirror sign (LAPACK where it
  is near-singular), the quaternion of a rotation matrix from its chosen case only. Bitwise
  the same clips (and float64 values before rounding) on all 19 shared rigs and the test
  rigs; `stored_animations` CPU, medians of 11 alternating: Michelle 89 -> 53 ms,
  AnimatedHuman 65 -> 35, mannequiny 21 -> 13, the synthetic 20 s 38 -> 22.
- **PNG rows straight into the deflate stream** (`save_png`): no `convert()` copy of the
  picture and no rows buffer; the same PNG bytes; 0.4-13 ms per rig.
- **Measured, not done**: the preview rasterizer (a back-face occlusion cull, exact, removed
  30-40 % of the scanned triangles and was 5-15 % slower for the extra pass), other PNG
  filters and zlib levels (none faster than level 1 unfiltered), a closed-form 3x3 inverse
  in the half-precision fit (not bit for bit: thousands of stored values change), removing
  pydantic from a plain fit (its import and the report models are ~0.13-0.16 s of every
  process's CPU; the report, the issue models and the profile rows are pydantic models, the
  contract of every payload).
- **The floor** (the column above): a process that only starts the interpreter and imports
  what a fit imports. On ybot it is already ~0.4-0.5 of Blender's whole conversion (Blender
  converts its 31 frames in about 1.0-1.4 s), so no `capfit fit` that imports numpy, pxr and
  pydantic can reach 0.5 there; on the long clips (Michelle, the synthetic 20 s) the floor is
  0.14-0.3 of Blender.

Fifth round, the floor itself (the table's before: 0633139; the stage and the pictures byte
for byte the same, report.json the same values: checked on mixamo_ybot, AnimatedHuman,
Michelle and the synthetic humanoid, tests/test_plain_report.py):

- **No pydantic in a plain fit.** Importing pydantic and building the report's models was
  0.24-0.35 s of a `capfit fit` process (`-X importtime`: `worker.contracts.report`
  cumulative, two machine states). report.json is now built as plain data and conformed to
  the committed `schemas/fit_report.schema.json` (`worker.contracts.plain`: the schema read
  once into converters; the model's field order, its literal defaults, unknown fields
  refused, each value of the schema's type); `FitResult.report` validates the model on first
  use (the CLI's summary table, the queue worker's status). The profile's option columns
  load their pydantic model only when a row sets one (no shipped profile does). Conforming
  and writing AnimatedHuman's 156 KB report: 2.3 + 6.3 ms (the models' way, in a process
  that had them built: ~1 ms).
- **No typer in a plain fit.** The direct route read argv from the command's typer
  annotations, so typer and every command group (queue, watch, the HTTP client) were
  imported first: 0.12-0.22 s (`worker.cli` cumulative). It now reads a generated argument
  table (`worker/cli/direct_table.py`, `python -m worker.cli.fastpath`; a test fails when it
  differs from the annotations) and runs the typer-free bodies (`worker/cli/fit_run.py`);
  `worker.cli.program` imports the typer app only for other calls. Issue lines to a file are
  written directly where rich would write them unchanged (no tab, control code or
  `:name:`-like text), so rich (~0.06 s) is imported only for a terminal or such a line.
  `importlib.metadata` (~25 ms, for the ufbx binding's version) is replaced by its
  dist-info folder's name.
- Together, whole `capfit fit` processes, 5 alternating runs on a loaded machine: ybot
  2.19 -> 1.70 s CPU, AnimatedHuman 1.94 -> 1.78 s.
- **Previews 13-31 % cheaper, the same PNG bytes** (`write_previews` in one process, 21
  alternating rounds, CPU medians: ybot 428 -> 274 ms, Michelle 418 -> 322, AnimatedHuman
  348 -> 299, the synthetic humanoid 228 -> 194): in-place arithmetic and unchecked gathers
  in the scan (one check per pass keeps out-of-range indices an error), spans expanded per
  triangle, only the triangles that win a pixel shaded, the kept z-buffer emptied by
  resetting the cells a pass wrote, the contact sheet's tiles drawn as copies of one
  triangle list, text widths and label boxes remembered per (font, string), the side view's
  footer pasted from the front view's, PNG rows deflated 64 at a time, the sheet's blend
  matrix freed before the z-buffer pass. Tried and dropped: other scan chunk sizes, packed
  row tables, one-row and one-pixel special cases, enlarging the capsules' box in numpy
  (slower than Pillow's crop and resize), reusing Pillow images, zlib's RLE strategy.
- **FBX loads 7-20 % cheaper, the same Rig bit for bit** (child + parent CPU, fresh
  processes, 25 alternating rounds: ybot 0.187 -> 0.155 s, AnimatedHuman 0.375 -> 0.311, the
  synthetic 20 s 0.282 -> 0.179, AnimLabSimpleMale 0.153 -> 0.126): ufbx_evaluate_transform
  writes each sample into the result array (its hidden result pointer passed, x86-64),
  polygon and cluster index lists copied from the binding's C arrays (checked layout, 20-25
  -> 1-2 ms), the influence table ordered without lexsort, loader children keep the memory
  they free (`mallopt`: AnimatedHuman's child 6,200 -> 5,400 page faults). The child's own
  overhead over an in-process load is ~15 ms fixed (fork, answer, pickle, exit), not the
  0.1 s the earlier breakdown suggested (it compared a warm in-process median with a child's
  first-touch load).
- **Measured, not done**: the same `mallopt` for the whole `capfit fit` process
  (`GLIBC_TUNABLES` mmap and trim thresholds, 7 alternating runs): 10-13 % fewer page faults
  but CPU -0.06 s on ybot, +0.08 s on Michelle, +0.02 s on AnimatedHuman, peak +1-4 MiB.

Sixth round, the USD writer in a child of its own (the table's before: c374f03; the stage,
the pictures and report.json byte for byte and value for value the same, apart from
timings and paths: tests/test_writer_child.py, and mixamo_ybot checked by hand):

- **The fitting process never imports OpenUSD.** `capfit fit` forks a writer child at the
  start of the fit (`FitRequest.write_beside`, `worker.pipeline.beside.Ahead` on
  `worker.exchange.sandbox.Waiting`): it imports pxr and the writer (~0.2 s) while this
  process loads, fits and checks the rig, is then handed the rig, the fits and the stored
  clips (pickled, their arrays out of band) and writes and validates the layers while this
  process draws the previews; it answers with plain data (`worker.pipeline.write`:
  `WrittenLayers`, the issues, the seconds). Before, the pxr import overlapped only the
  loader child's read (tens of ms on these rigs), and the write came after QA. Whole
  `capfit fit` processes, medians of the rounds' own after / before ratios (13-15
  alternating pairs): wall 0.84 (ybot), 0.87 (Michelle), 0.92 (AnimatedHuman); CPU 1.00-1.06
  (the fork, the hand-over, a second process's exit). The table's last column is the same
  ratio from this run. Its failures are the write's: an unwritable folder stays
  `USD_WRITE_FAILED`, a writer that dies is `USD_WRITE_FAILED` naming the signal, and a fit
  that fails before the write kills the waiting writer. A process that has already used
  OpenUSD (a library caller) writes in-process and draws the previews beside, as before: a
  fork of it would inherit a broken TBB pool.
- **The hand-over framed like an answer**: the call's arrays travel out of band and are
  views of the child's one buffer, through a 1 MiB pipe: Michelle's 7.2 MiB request cost
  ~7 ms of page faults to pickle in band (paired, 13 rounds: CPU 0.97 on Michelle, 0.95 on
  AnimatedHuman, peak 3-7 MiB lower).
- **Tried and dropped** (paired A/B, 11-15 rounds each): the animation sheet drawn in a
  second forked child while this process drew the two views (wall 0.99-1.02, CPU +2-9 %:
  the child's copy-on-write faults cost what the overlap saved); QA run by the writer child
  and answered ahead of the write while this process shaded the previews' meshes (what
  needs no QA; the pictures were the same bytes): wall 0.96 on ybot, 0.94 on Michelle, 1.10
  on AnimatedHuman (its sheet's clips depend on QA), CPU +0-4 %, peak +5-12 MiB (the
  shading ran beside QA on the same two cores, and the request waited for the child's
  import); the write handed over
  before QA (the previews, not the write, are the longer step after it); the writer child
  at nice 10 while it imports (wall 0.97-1.01, within noise); reading the shipped profiles
  during the load (wall 1.00-1.01); `GLIBC_TUNABLES=glibc.malloc.hugetlb=1` (half the page
  faults, CPU 0.97-0.99: too little for a re-exec of every process).

Seventh round, the loader child forked ahead (the table's before: 671fa34; the rigs and the
reports the same: tests/test_early_loader.py):

- **The loader child forked as soon as numpy is imported.** `capfit fit` (and `capfit
  convert`) call `worker.exchange.start_loading` before importing the pipeline: it forks the
  FBX/glTF child at once (`sandbox.reserve_once`), the child imports the format's loader
  (FBX: ufbx, its generated enums and capfit's reader, 40-55 ms) while the command imports
  the pipeline, and `load_rig` then hands it the load, the loader by name
  (`worker.exchange.BuiltinLoader`): the command never imports ufbx. Before, the command
  imported ufbx and the reader, then forked, then imported the fit's modules while the child
  read. The profile library, the shaping and Pillow's font module, which the steps right
  after the load imported, are now imported while the child reads (the command waited for
  the child 30-45 ms there). Whole `capfit fit` processes, medians of the rounds' own after
  / before ratios on ybot: wall 0.947 and 0.957 (two runs of 31 alternating pairs), CPU
  1.00 and 0.99; the imports moved into the wait: wall 0.97 on ybot, 1.01 on AnimatedHuman
  (21 pairs). This machine swung between two speeds from one process to the next during
  these runs (the floor, interpreter + imports, 0.45 s or 0.70 s), so effects under 5 % are
  within the noise of any one run.
- **Each distinct pose drawn and measured once.** The contact sheet's tiles whose joint
  transforms are the same bits (a still clip's frames; a clip that starts at another's pose)
  are one picture: skinned, rasterized and overlaid once, then pasted
  (`worker.core.transforms.distinct_poses`; the sheet byte for byte the same on ybot,
  AnimatedHuman and Fox, 2 pixels of Michelle's differ by float32 rounding). QA's animation
  pass measures each distinct sampled pose once and gives every frame of it its figures
  (every figure and issue of the shared rigs the same). mixamo_ybot's sheet has 6 tiles of 2
  poses and QA samples 26 frames of 2 poses: previews CPU 0.114 -> 0.078 s, QA 0.047 -> 0.038
  s (`bench_preview_qa.py`, 5 processes); the whole process, paired (21 rounds): wall 0.92,
  CPU 0.96 on ybot; the clips of Michelle and AnimatedHuman move, so they gain 3-6 % of the
  previews at most.
- **What is left on ybot's critical path** (stage medians of one process, fast phase): the
  interpreter and imports ~0.15 s, the load 0.083 (the loader child), profile 0.007, fit
  0.055, QA 0.056, previews 0.098 s, while the writer child imports OpenUSD (~0.2 s, until
  about the end of the fit) and then writes and validates (0.05 s) beside the previews.
  Both cores are busy until QA ends; after it, the previews and the write are 0.15 s of work
  for two cores, so splitting them differently (the side view drawn by the writer child, the
  write handed over before QA) can save 0.01-0.025 s at most; forking the writer child as
  early as the loader child measured 0.998 wall (21 pairs).
- **Tried and dropped**: the PNGs deflated in threads while the next picture is drawn
  (zlib lets go of the GIL): wall 0.996, CPU 1.01 (21 pairs); glibc's mmap and trim
  thresholds raised for the whole process (`MALLOC_MMAP_THRESHOLD_=8 MiB`,
  `MALLOC_TRIM_THRESHOLD_=64 MiB`): a fifth fewer page faults (40k -> 32k on ybot), CPU 0.995,
  wall 1.03 (11 pairs).
- **Where the CPU goes** (`perf record` of one ybot fit, every process): the command 65 %,
  the writer child 26 %, the loader child 9 %; the writer's share is mostly loading OpenUSD
  (the dynamic linker's relocations of `libusd_ms` alone 6 % of the whole, its Python
  bindings' registration most of the rest), which no change to capfit's code reaches.
"""


# --------------------------------------------------------------------------------------------
# Blender side (runs in .venv-blender: bpy and the standard library only)
# --------------------------------------------------------------------------------------------


def blender_convert(source: str, target: str) -> None:
    """Import ``source`` with Blender's own importer and export it with ``wm.usd_export``."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    lower = source.lower()
    if lower.endswith(".fbx"):
        bpy.ops.import_scene.fbx(filepath=source)
    else:
        bpy.ops.import_scene.gltf(filepath=source)
    scene = bpy.context.scene
    actions = [ob.animation_data.action for ob in scene.objects
               if ob.type == "ARMATURE" and ob.animation_data and ob.animation_data.action]
    spans = [a.frame_range for a in (actions or list(bpy.data.actions))]
    if spans:
        scene.frame_start = int(min(s[0] for s in spans))
        scene.frame_end = int(max(s[1] for s in spans) + 0.999)
    bpy.ops.wm.usd_export(filepath=target, export_animation=True, export_armatures=True)


def blender_make_fbx(glb: str, fbx: str) -> None:
    """The synthetic GLB as a binary FBX written by Blender's FBX exporter (baked animation)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = 30  # the glTF importer keys at the scene rate: keep the 600 frames
    bpy.ops.import_scene.gltf(filepath=glb)
    actions = list(bpy.data.actions)
    if actions:
        start, end = actions[0].frame_range
        scene.frame_start, scene.frame_end = int(start), int(end + 0.999)
    bpy.ops.export_scene.fbx(filepath=fbx, bake_anim=True, bake_anim_use_all_actions=False,
                             bake_anim_use_nla_strips=False, add_leaf_bones=False)


# --------------------------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------------------------


def blender_python() -> Path:
    return BLENDER_VENV / "bin" / "python"


def synthetic_rig() -> Path:
    """bench/out/speed/synthetic_humanoid_20s.fbx (made once; see the module docstring)."""
    target = OUT / SYNTHETIC
    if target.exists():
        return target
    sys.path.insert(0, str(ROOT))
    from worker.core.synthetic import make_humanoid
    from worker.exchange.glb_export import build_glb

    OUT.mkdir(parents=True, exist_ok=True)
    rig = make_humanoid(**SYNTHETIC_SHAPE).rig  # type: ignore[arg-type]
    glb = OUT / "synthetic_humanoid_20s.glb"
    glb.write_bytes(build_glb(rig, asset_name="synthetic_humanoid_20s")[0])
    subprocess.run([str(blender_python()), str(Path(__file__).resolve()), "--blender-make-fbx",
                    str(glb), str(target)], check=True, capture_output=True)
    return target


def measure(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> dict[str, float]:
    """Wall, CPU (user + sys, children included) and peak RSS of one whole process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        err.seek(0)
        message = err.read().decode(errors="replace")
    cpu = usage.ru_utime + usage.ru_stime
    delta = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    if abs(delta - cpu) > 0.05:
        raise SystemExit(f"rusage disagrees: wait4 {cpu:.3f} s, RUSAGE_CHILDREN delta {delta:.3f} s")
    # capfit exits 1 when the fit has error issues (a QA finding on a real rig): still a run
    # (the caller checks that it wrote its report).
    if proc.returncode not in (0, 1) or "Traceback" in message:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{message[-2000:]}")
    return {"wall": wall, "cpu": cpu, "peak_mib": usage.ru_maxrss / 1024}


def capfit_cmd(rig: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "worker", "fit", str(rig), "-o", str(out), "-q"]


FLOOR_CODE = """
import os
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
try:  # the direct route of a plain fit: no typer app
    import worker.cli.program, worker.cli.fit_run
except ModuleNotFoundError:  # trees before it
    import worker.cli.main
import worker.pipeline.fit as fit
import worker.exchange.fbx, worker.exchange.gltf
fit._import_fit_modules(previews=True)
os._exit(0)
"""
"""The floor of any ``capfit fit`` process: the interpreter and the modules a fit imports
(the program and the fit command's body, the pipeline, both loaders, USD, the report writer,
Pillow), nothing else; ended as ``capfit`` ends (no teardown)."""


def floor_cmd() -> list[str]:
    return [sys.executable, "-c", FLOOR_CODE]


def stage_timings(out: Path) -> dict[str, float]:
    reports = list(out.glob("*/report.json"))
    if not reports:
        return {}
    timings: dict[str, float] = json.loads(reports[0].read_text())["timings"]
    return timings


def median_of(samples: list[dict[str, float]]) -> dict[str, float]:
    keys = samples[0].keys()
    return {k: statistics.median(s[k] for s in samples if k in s) for k in keys}


def process_env(pycache: Path, baseline: Path | None = None) -> dict[str, str]:
    """The environment of the timed processes: bytecode cached (in ``pycache``, outside the
    source tree) as an installed package has it, whatever PYTHONDONTWRITEBYTECODE this shell
    has; ``baseline`` first on ``sys.path``."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(pycache)
    if baseline is not None:
        env["PYTHONPATH"] = str(baseline)
    return env


def bench_rig(rig: Path, runs: int, work: Path, baseline: Path | None) -> dict[str, Any]:
    sides: dict[str, list[dict[str, float]]] = {"capfit": [], "blender": [], "floor": []}
    if baseline is not None:
        sides["baseline"] = []
    stages: list[dict[str, float]] = []
    usd = work / "blender.usdc"
    blender = [str(blender_python()), str(Path(__file__).resolve()), "--blender-convert",
               str(rig), str(usd)]
    env = process_env(OUT / "pycache")
    base_env = process_env(OUT / "pycache-baseline", baseline) if baseline else None

    def capfit_run(name: str, cwd: Path, environ: dict[str, str] | None) -> dict[str, float]:
        out = work / name
        shutil.rmtree(out, ignore_errors=True)
        figures = measure(capfit_cmd(rig, out), cwd, environ)
        timings = stage_timings(out)
        if not timings:
            raise SystemExit(f"capfit ({name}) wrote no report for {rig}")
        if name == "capfit":
            stages.append(timings)
        return figures

    # One untimed round first: bytecode written, files in the page cache.
    capfit_run("capfit", ROOT, env)
    stages.clear()
    measure(blender, ROOT, env)
    if baseline is not None:
        capfit_run("baseline", baseline, base_env)
    measure(floor_cmd(), ROOT, env)
    for round_index in range(runs):
        # The two capfit trees next to each other, in alternating order (a fixed order gave
        # the one after the other a position of its own: a paired ratio 1.00 where
        # alternating pairs measured 0.95), then Blender and the floor.
        pair = [("capfit", ROOT, env)]
        if baseline is not None:
            pair.append(("baseline", baseline, base_env))
        for name, cwd, environ in (pair if round_index % 2 == 0 else pair[::-1]):
            sides[name].append(capfit_run(name, cwd, environ))
        sides["blender"].append(measure(blender, ROOT, env))
        sides["floor"].append(measure(floor_cmd(), ROOT, env))
    result: dict[str, Any] = {name: median_of(s) for name, s in sides.items()}
    result["runs"] = dict(sides)
    result["stages"] = median_of(stages) if stages and stages[0] else {}
    result["shape"] = rig_shape(rig)
    return result


def rig_shape(rig: Path) -> str:
    sys.path.insert(0, str(ROOT))
    from worker.pipeline.load import load_normalized

    loaded = load_normalized(rig)
    frames = sum(a.frame_count for a in loaded.animations)
    return (f"{loaded.skeleton.joint_count} joints, "
            f"{sum(m.vertex_count for m in loaded.meshes):,} vertices, "
            f"{len(loaded.animations)} clips / {frames} frames")


def breakdown_child(rig: str) -> None:
    """Where one fit's CPU goes (run in a fresh capfit process; prints JSON): the interpreter
    and the modules a fit imports, then each step called one after the other in this process
    (the loader too, without its child), CPU seconds (``time.process_time``); and the
    functions with the most own time over those steps (cProfile). As in ``capfit fit``
    (``worker.cli.program.run``), without the cyclic garbage collector."""
    import cProfile
    import gc
    import io
    import pstats

    gc.disable()
    # As the worker.cli package does before numpy loads OpenBLAS: with its default threads, their idle
    # spinning after each product is billed to whichever step runs next (ybot's previews read
    # 0.37 s instead of 0.28 s).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    start = time.process_time()
    sys.path.insert(0, str(ROOT))
    import importlib

    for name in ("numpy", "pxr.Usd", "worker.cli.program", "worker.cli.fit_run",
                 "worker.pipeline.fit", "worker.usd.asset", "worker.usd.validate",
                 "worker.core.qa.evaluate", "worker.pipeline.report",
                 "worker.pipeline.preview", "PIL.Image", "PIL.ImageDraw"):
        importlib.import_module(name)
    from dataclasses import replace

    from worker.contracts.plain import dumps
    from worker.core.precision import stored_animations
    from worker.core.rig import normalize_unit_scale
    from worker.exchange import get_loader
    from worker.pipeline.fit import (
        FitRequest,
        fit_parts_of,
        request_reports,
        resolve_parts,
        run_qa,
        validate_asset,
    )
    from worker.pipeline.load import with_default_clip
    from worker.pipeline.preview import write_previews
    from worker.pipeline.report import build_report
    from worker.usd.asset import write_asset

    try:  # the report reads plain data of the layers since the writer child
        from worker.pipeline.write import written_layers as report_layers
    except ImportError:
        def report_layers(layers: Any, fits: Any) -> Any:
            return layers

    path = Path(rig)
    loader = get_loader(path.suffix.lstrip(".").lower(), rig)  # imports this format's loader
    figures = {"interpreter + imports": time.process_time() - start}
    request = FitRequest(input_path=path, output_dir=OUT / "breakdown" / path.stem)
    profiler = cProfile.Profile(time.process_time)

    def steps(step: Any) -> None:
        out = Path(tempfile.mkdtemp())
        loaded = step("load (in this process)", lambda: with_default_clip(
            normalize_unit_scale(loader(path, request.limits)))[0])
        parts, info, _ = step("profile", lambda: resolve_parts(loaded, request))
        fits, _ = step("fit", lambda: fit_parts_of(loaded, parts,
                                                   replace(request.options, keep_members=True)))
        stored = step("half-precision clips", lambda: stored_animations(loaded))
        qa = step("QA", lambda: run_qa(loaded, fits, info, [], request.options, stored))
        layers = step("write USD", lambda: write_asset(out, loaded, fits, path.stem))
        step("validate", lambda: validate_asset(layers.root_layer))
        step("previews", lambda: write_previews(out, loaded, fits, qa, path.stem, stored))
        step("report", lambda: dumps(build_report(loaded, path.stem, path, out,
                                                  report_layers(layers, fits), fits,
                                                  *request_reports(request, info, len(fits)),
                                                  [], {}, qa=qa)))
        shutil.rmtree(out, ignore_errors=True)

    def timed(name: str, call: Any) -> Any:
        mark = time.process_time()
        value = call()
        figures[name] = time.process_time() - mark
        return value

    def profiled(name: str, call: Any) -> Any:
        profiler.enable()
        try:
            return call()
        finally:
            profiler.disable()

    def load() -> Any:
        return with_default_clip(normalize_unit_scale(loader(path, request.limits)))[0]

    load()  # first use: what the loader imports lazily, the file in the page cache
    warm = []
    for _ in range(3):
        mark = time.process_time()
        load()
        warm.append(time.process_time() - mark)
    steps(timed)  # the figures, without the profiler's own cost
    figures["load (in this process)"] = statistics.median(warm)
    steps(profiled)  # a second pass for the functions list
    # The loader child's own cost: fork, the child's copy-on-write faults and exit, the
    # pickled rig through the pipe (parent and child CPU against the load in this process).
    import pickle
    import resource

    from worker.exchange.sandbox import run_isolated

    child: list[dict[str, float]] = []
    for _ in range(3):
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
            resource.RUSAGE_CHILDREN)
        mark = time.perf_counter()
        loaded = run_isolated(loader, path, request.limits, timeout=request.limits.load_seconds,
                              memory_bytes=request.limits.load_memory_bytes, file=rig)
        wall = time.perf_counter() - mark
        own2, kids2 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
            resource.RUSAGE_CHILDREN)
        mark = time.process_time()
        blob = pickle.dumps(loaded, protocol=pickle.HIGHEST_PROTOCOL)
        dumped = time.process_time() - mark
        pickle.loads(blob)
        child.append({"wall": wall,
                      "parent": own2.ru_utime + own2.ru_stime - own.ru_utime - own.ru_stime,
                      "child": kids2.ru_utime + kids2.ru_stime - kids.ru_utime - kids.ru_stime,
                      "pickle_mb": len(blob) / 2**20, "pickle_dump": dumped,
                      "pickle_load": time.process_time() - mark - dumped})
    text = io.StringIO()
    pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(8)
    top = [line.strip() for line in text.getvalue().splitlines()
           if line.strip()[:1].isdigit() and ("/" in line or "{" in line)]
    print(json.dumps({"cpu": figures, "top": top[:8], "child": median_of(child)}))


def breakdown(rig: Path) -> dict[str, Any]:
    done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--breakdown-child",
                           str(rig)], capture_output=True, text=True, cwd=ROOT,
                          env=process_env(OUT / "pycache"))
    if done.returncode != 0:
        raise SystemExit(f"breakdown of {rig} failed:\n{done.stderr[-2000:]}")
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b else "—"


def _paired(runs: dict[str, list[dict[str, float]]], top: str, bottom: str) -> str:
    """Median over the rounds of ``top / bottom`` (the two ran next to each other), wall and
    CPU: steadier than the ratio of the medians when the machine's speed drifts."""
    pairs = list(zip(runs.get(top, []), runs.get(bottom, []), strict=False))
    if not pairs or not all(b["wall"] and b["cpu"] for _, b in pairs):
        return "—"
    return " / ".join(f"{statistics.median(a[k] / b[k] for a, b in pairs):.2f}"
                      for k in ("wall", "cpu"))


def _where(stats_line: str) -> str:
    """The function of a pstats line, its path relative to the project or site-packages."""
    where = " ".join(stats_line.split()[5:])
    where = where.replace(str(ROOT) + "/", "")
    where = re.sub(r"\S*/site-packages/", "", where)
    where = re.sub(r"\S*/lib/python3\.\d+/", "", where)
    return re.sub(r" at 0x[0-9a-f]+", "", where)


def _head() -> str:
    done = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True, cwd=ROOT)
    return done.stdout.strip() if done.returncode == 0 else "?"


def report(results: dict[str, dict[str, Any]], runs: int, blender: str,
           baseline_label: str = "", head: str = "?") -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _report import machine, table

    has_base = any("baseline" in r for r in results.values())
    rows = []
    for name, r in results.items():
        c, b = r["capfit"], r["blender"]
        row = [f"`{name}` ({r['shape']})", f"{c['wall']:.2f} / {c['cpu']:.2f} / {c['peak_mib']:.0f}",
               f"{b['wall']:.2f} / {b['cpu']:.2f} / {b['peak_mib']:.0f}",
               f"{_ratio(c['wall'], b['wall'])} / {_ratio(c['cpu'], b['cpu'])}"]
        row.append(_paired(r.get("runs", {}), "capfit", "blender"))
        if has_base:
            a = r.get("baseline")
            row[1:1] = [f"{a['wall']:.2f} / {a['cpu']:.2f} / {a['peak_mib']:.0f}" if a else "—",
                        f"{_ratio(a['wall'], b['wall'])} / {_ratio(a['cpu'], b['cpu'])}"
                        if a else "—"]
        met = (c["wall"] <= WALL_TARGET * b["wall"] and c["cpu"] <= CPU_TARGET * b["cpu"]
               and c["peak_mib"] <= PEAK_TARGET_MIB)
        f = r.get("floor")
        row.append(f"{f['wall']:.2f} / {f['cpu']:.2f} ({_ratio(f['wall'], b['wall'])} / "
                   f"{_ratio(f['cpu'], b['cpu'])})" if f else "—")
        row.append("yes" if met else "no")
        if has_base:
            row.append(_paired(r.get("runs", {}), "capfit", "baseline"))
        rows.append(row)
    headers = ["rig", "capfit wall s / CPU s / peak MiB", "Blender wall s / CPU s / peak MiB",
               "capfit / Blender (wall / CPU)", "capfit / Blender, median of rounds",
               "floor: interpreter + a fit's imports, wall s / CPU s (/ Blender)", "target met"]
    if has_base:
        headers[1:1] = ["before: capfit wall s / CPU s / peak MiB",
                        "before / Blender (wall / CPU)"]
        headers[3] = "after: capfit wall s / CPU s / peak MiB"
        headers[5] = "after / Blender (wall / CPU)"
        headers[6] = "after / Blender, median of rounds"
        headers.append("after / before, median of rounds")
    stage_rows = []
    stage_keys = ["import_s", "profile_s", "fit_s", "qa_s", "write_s", "validate_s",
                  "preview_s", "total_s"]
    for name, r in results.items():
        s = r["stages"]
        stage_rows.append([f"`{name}`"] + [f"{s[k]:.3f}" if k in s else "—" for k in stage_keys])
    steps = ["interpreter + imports", "load (in this process)", "profile", "fit",
             "half-precision clips", "QA", "write USD", "validate", "previews", "report"]
    cpu_rows, child_rows, top_lines = [], [], []
    for name, r in results.items():
        b = r.get("breakdown")
        if not b:
            continue
        cpu = b["cpu"]
        cpu_rows.append([f"`{name}`"] + [f"{cpu.get(k, 0):.3f}" for k in steps]
                        + [f"{sum(cpu.values()):.2f}", f"{r['capfit']['cpu']:.2f}"])
        c = b["child"]
        load = cpu["load (in this process)"]
        child_rows.append([f"`{name}`", f"{load:.3f}", f"{c['child']:.3f}", f"{c['parent']:.3f}",
                           f"{c['child'] + c['parent'] - load:+.3f}", f"{c['wall']:.3f}",
                           f"{c['pickle_mb']:.1f}",
                           f"{1000 * c['pickle_dump']:.1f} / {1000 * c['pickle_load']:.1f}"])
        top_lines.append(f"- `{name}`: " + "; ".join(
            f"`{_where(line)}` {float(line.split()[1]):.3f} s" for line in b["top"][:5]))
    breakdown_text = (
        "\nWhere a fit's CPU goes (`--breakdown-child`: a fresh capfit process imports what a "
        "fit imports, then calls each step one after the other, the loader in-process; CPU "
        "seconds, `time.process_time`; the last column is the whole `capfit fit` process "
        "above, typer's argument handling and the loader child included):\n\n"
        + table(["rig", *steps, "sum", "capfit fit process"], cpu_rows) + "\n\n"
        "The loader child (`worker.exchange.sandbox.run_isolated`, medians of 3): CPU of "
        "the load in this process, of the child, of the parent (fork, reading the pipe, "
        "unpickling), the child's overhead (child + parent - in-process), the wall time, "
        "and the rig's pickle (size, dump / load ms):\n\n"
        + table(["rig", "in-process load s", "child CPU s", "parent CPU s", "overhead s",
                 "wall s", "pickle MiB", "dump / load ms"], child_rows) + "\n\n"
        "Functions with the most own CPU over those steps (cProfile, `tottime`; the "
        "profiler's own cost inflates the many-small-calls ones):\n\n"
        + "\n".join(top_lines) + "\n") if cpu_rows else ""
    return ("## One `capfit fit` process vs Blender's conversion\n\n"
            f"`python bench/bench_speed.py --runs {runs}` on {machine()}; Blender {blender} as a "
            "module (`.venv-blender`). Whole processes, interpreter start included, run "
            "alternately, medians of "
            f"{runs}: wall, CPU (user + sys, children included: `os.wait4`) and peak RSS "
            "(`ru_maxrss` of the process and its children, the loader child included); "
            "bytecode cached for both (as an installed package has it; one untimed round "
            "first). "
            "capfit: `capfit fit RIG -o OUT -q` (import, profile, fit, QA, USD layers, "
            "validation, previews). Blender: `import bpy`, FBX / glTF import, `wm.usd_export` "
            "with animation and armatures over the active action's frame range. Target: "
            f"capfit <= {WALL_TARGET} x Blender wall and CPU, peak <= {PEAK_TARGET_MIB:.0f} MiB. "
            "The floor column is a process that only starts the interpreter and imports what a "
            "fit imports (`FLOOR_CODE`), timed in the same alternation: no `capfit fit` can be "
            "cheaper."
            + (f" Before: {baseline_label or 'the --baseline checkout'}; after: the work tree "
               f"at {head} (with what was not committed yet)." if has_base else
               f" capfit: the work tree at {head}.")
            + "\n\n" + table(headers, rows) + "\n\n"
            "capfit's stages in the same runs (report `timings`, medians, seconds; "
            "`import_s` is the rig load, interpreter start and module imports come before "
            "it; `write_s` and `validate_s` are the writer child's, beside `preview_s`):\n\n"
            + table(["rig", *stage_keys], stage_rows) + "\n" + breakdown_text + TECHNIQUES)


def blender_version() -> str:
    done = subprocess.run([str(blender_python()), "-c",
                           "import bpy; print(bpy.app.version_string)"],
                          capture_output=True, text=True)
    return done.stdout.strip().splitlines()[-1] if done.returncode == 0 else "?"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--rigs", nargs="*", default=RIGS)
    parser.add_argument("--baseline", type=Path, help="another capfit checkout to time too")
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    parser.add_argument("--baseline-label", default="",
                        help="what the --baseline checkout is (e.g. its commit)")
    parser.add_argument("--json", type=Path, help="also write the raw figures here")
    parser.add_argument("--from-json", type=Path,
                        help="render the report from figures saved with --json (no runs)")
    parser.add_argument("--blender-convert", nargs=2, metavar=("RIG", "USD"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--blender-make-fbx", nargs=2, metavar=("GLB", "FBX"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--breakdown-child", metavar="RIG", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.breakdown_child:
        breakdown_child(args.breakdown_child)
        return 0
    if args.blender_convert:
        blender_convert(*args.blender_convert)
        return 0
    if args.blender_make_fbx:
        blender_make_fbx(*args.blender_make_fbx)
        return 0
    if not blender_python().exists():
        raise SystemExit("no .venv-blender: run python bench/blender_peer.py --setup")
    shared = ROOT.parent / "shared" / "rigs"
    results: dict[str, dict[str, Any]] = {}
    saved = json.loads(args.from_json.read_text()) if args.from_json else None
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.rigs if saved is None else []:
            path = synthetic_rig() if name == SYNTHETIC else shared / name
            if not path.exists():
                print(f"skipped {name}: {path} is absent", file=sys.stderr)
                continue
            work = Path(tmp) / path.stem
            work.mkdir()
            results[name] = bench_rig(path, args.runs, work, args.baseline)
            results[name]["breakdown"] = breakdown(path)
            r = results[name]
            print(f"{name}: capfit {r['capfit']}  blender {r['blender']}"
                  + (f"  baseline {r['baseline']}" if "baseline" in r else ""), file=sys.stderr)
    if saved is not None:
        results = saved["results"]
        args.runs, args.baseline_label, head = saved["runs"], saved["baseline_label"], saved["head"]
    else:
        head = _head()
    if not results:
        raise SystemExit("no rigs found")
    body = report(results, args.runs, blender_version(), args.baseline_label, head)
    print(body)
    if args.json:
        args.json.write_text(json.dumps({"results": results, "runs": args.runs, "head": head,
                                         "baseline_label": args.baseline_label}, indent=1))
    if not args.no_write:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _report import update_section

        update_section("speed", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
