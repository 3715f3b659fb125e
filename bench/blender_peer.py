"""Blender (``bpy`` 5.0.1, a reader nobody here wrote) checks what capfit makes of each shared rig.

Two halves, two environments:

1. **read** (``.venv-blender``, its own venv: ``bpy`` pins Python 3.11 and numpy 1.26 and is
   820 MB; ``--setup`` creates it): this same file is run there with ``--read SPEC.json``. No
   capfit imports. For every job in the spec it starts from an empty scene, imports one file
   (the source rig with Blender's FBX / glTF / USD importer, or capfit's root layer with the USD
   importer, guide prims included) and writes one JSON document to stdout: the scene's fps and
   frame range, the actions and which one was made active, per skinned mesh its world-space
   bind bounds (``matrix_world @ v.co``, armature modifier not applied), and per collider the
   world centre at each requested frame. Big arrays go to an ``.npz`` next to the spec: the
   bind vertices and the evaluated (armature-deformed) vertices at each requested frame.
2. **compare** (the project's venv): capfit fits the rig twice (``worker.pipeline.fit.fit_asset``
   into a temporary folder: the default output, which Blender reads, and one with
   ``bake=True`` for the reference collider transforms); its output stage is then read with usd-core alone
   (``UsdSkel.Cache`` / ``SkinningQuery`` for skinned points, ``UsdGeom.XformCache`` for the
   baked collider transforms; none of capfit's reader code), converted to metres
   (``metersPerUnit``) and Z up (``upAxis``: Y up turns ``(x, y, z)`` into ``(x, -z, y)``,
   Blender's own conversion), and compared with what Blender read.

Checks, per rig (``height``: the Z extent of capfit's bind pose in metres):

1. **bind**: capfit's skinned meshes (points x geomBindTransform x the Skeleton's world
   transform) against Blender's imported skinned meshes: each extent of the union's bounding
   box within 1 %.
2. **animation**: at 5 sample times spread over capfit's default clip (the bound SkelAnimation
   of the SkelRoot's default variant), capfit's UsdSkel-skinned points against Blender's
   evaluated meshes playing the matching action at the same time: symmetric mean
   nearest-point distance (Chamfer; vertex order may differ) <= 1 % of the height. A rig
   without animation is compared once, in its rest pose.
3. **round trip**: Blender imports capfit's root layer; its frame range equals the default
   clip's (within one frame: Blender's range is whole frames); at the same sample times every
   collider's centre is within 1 % of the height of where capfit's baked layer
   (``baked/<clip>.usda``) puts it, and every collider that moves more than 2 % of the height
   in capfit's bake moves in Blender too.

Frames, measured rather than assumed (see ``--report``'s page for the figures): capfit's time
codes are the source's frame numbers (``seconds = timeCode / timeCodesPerSecond``). Blender's
FBX importer puts source second ``s`` at frame ``anim_offset + s * fps`` (the scene fps is set
from the file; ``anim_offset`` is passed explicitly, 1.0, its default), the glTF importer at
``s * fps`` (the scene stays at 24 fps), the USD importer at frame = time code (the scene stays
at 24 fps whatever ``timeCodesPerSecond`` says). Each job also reports the active action's
first key in source seconds, so a clip that starts elsewhere in capfit than in Blender shows.

Usage::

    python bench/blender_peer.py --setup                  # create .venv-blender
    python bench/blender_peer.py [RIG ...] [--json out.json]
    python bench/blender_peer.py --report                 # all shared rigs ->
                                                          # docs/blender_peer_results.md

Exit status 0 only when every rig Blender can read passes all three checks.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv-blender"
SHARED = Path(os.environ.get("CAPFIT_SHARED_RIGS", ROOT.parent / "shared" / "rigs"))
REQUIREMENTS = ["bpy==5.0.1"]
SUFFIXES = (".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")
RESULTS_PAGE = ROOT / "docs" / "blender_peer_results.md"
TOLERANCE = 0.01
"""Every check's bound, relative (bounding-box extents; distances as a share of the height)."""
SAMPLES = 5
FBX_ANIM_OFFSET = 1.0
"""Passed to Blender's FBX importer (its default): source second 0 lands on frame 1."""
MAX_QUERIES = 4000
"""Chamfer: at most this many query points per direction (an even stride over the vertices),
each against every vertex of the other side (exact nearest point): the mean over an even
subset estimates the mean over all within a small fraction of the 1 % bound, and keeps
ybot's 27,850 x 27,850 pairs from costing seconds per frame."""


def venv_python(venv: Path | None = None) -> Path:
    """The Blender venv's interpreter (``venv`` None: :data:`VENV`, read at call time)."""
    return (VENV if venv is None else venv) / "bin" / "python"


def setup(venv: Path = VENV) -> None:
    """Create the Blender venv (``bpy`` 5.0.1 wheels exist for CPython 3.11 only)."""
    if not venv_python(venv).exists():
        python = _python311()
        subprocess.run([python, "-m", "venv", str(venv)], check=True)
    have = subprocess.run([str(venv_python(venv)), "-c", "import importlib.metadata as m; "
                           "print(m.version('bpy'))"], capture_output=True, text=True)
    if have.returncode == 0 and have.stdout.strip() == REQUIREMENTS[0].split("==")[1]:
        return
    print(f"installing {' '.join(REQUIREMENTS)} into {venv} (about 375 MB)", file=sys.stderr)
    subprocess.run([str(venv_python(venv)), "-m", "pip", "install", "-q", *REQUIREMENTS],
                   check=True)


def _python311() -> str:
    if sys.version_info[:2] == (3, 11):
        return sys.executable
    found = shutil.which("python3.11")
    if found is None:
        raise SystemExit("bpy 5.0.1 needs CPython 3.11: no python3.11 found")
    return found


# --------------------------------------------------------------------------------------------
# read (runs in the Blender venv: bpy and numpy only, no capfit imports)
# --------------------------------------------------------------------------------------------


def _sanitized(name: str) -> str:
    return re.sub(r"[^0-9A-Za-z]+", "_", name).strip("_").lower()


def _import(bpy: Any, path: str, kind: str) -> None:
    lower = path.lower()
    if kind == "stage" or lower.endswith((".usd", ".usda", ".usdc", ".usdz")):
        # Guide-purpose prims (capfit's colliders) are skipped unless asked for.
        bpy.ops.wm.usd_import(filepath=path, import_guide=True, set_frame_range=True)
    elif lower.endswith(".fbx"):
        bpy.ops.import_scene.fbx(filepath=path, anim_offset=FBX_ANIM_OFFSET)
    elif lower.endswith((".glb", ".gltf")):
        bpy.ops.import_scene.gltf(filepath=path)
    else:
        raise ValueError(f"no Blender importer for {path}")


def _frame_of(kind: str, path: str, seconds: float, fps: float) -> float:
    """Blender frame of source second ``seconds`` (see the module docstring: measured)."""
    lower = path.lower()
    if kind == "stage" or lower.endswith((".usd", ".usda", ".usdc", ".usdz")):
        raise ValueError("USD jobs are given time codes, not seconds")
    if lower.endswith(".fbx"):
        return FBX_ANIM_OFFSET + seconds * fps
    return seconds * fps


def _choose_action(bpy: Any, clip: str | None, clips: int = 1) -> tuple[str | None, list[str]]:
    """Make the action of ``clip`` (a capfit clip name) the only one playing.

    Blender names FBX actions ``<object>|<stack>|<layer>`` and glTF ones after the animation;
    capfit's variant names are sanitized source names. Exact match first, then an action whose
    sanitized name contains the clip's at ``_`` boundaries (the shortest), then the only action
    when capfit has only one clip too (glTF's unnamed animations: capfit says ``animation_0``,
    Blender ``Anim_0``). Every NLA track is muted (the glTF importer stashes every animation in
    one) and other objects' actions are cleared, so no second clip adds to the pose.
    """
    actions = list(bpy.data.actions)
    notes: list[str] = []
    if clip is None or not actions:
        return None, notes
    want = _sanitized(clip)
    exact = [a for a in actions if _sanitized(a.name) == want]
    inner = [a for a in actions if re.search(rf"(^|_){re.escape(want)}(_|$)", _sanitized(a.name))]
    chosen = exact or sorted(inner, key=lambda a: len(a.name))[:1]
    if not chosen and len(actions) == 1 and clips == 1:
        chosen = actions
        notes.append(f"clip {clip!r}: no action of that name; the only action "
                     f"{actions[0].name!r} is used")
    if not chosen:
        return None, notes
    action = chosen[0]
    # FBX: one action per animated object, all named after the stack.
    group = [a for a in actions if a is action or (
        "|" in a.name and a.name.split("|", 1)[1] == action.name.split("|", 1)[-1])]
    for obj in bpy.data.objects:
        data = obj.animation_data
        if data is None:
            continue
        for track in data.nla_tracks:
            track.mute = True
        target = None
        for candidate in group:
            slots = list(candidate.slots)
            by_id = [s for s in slots if s.identifier == "OB" + obj.name]
            if by_id:
                target = (candidate, by_id[0])
            elif candidate.name.split("|", 1)[0] == obj.name and slots:
                target = (candidate, slots[0])
            if target:
                break
        if target is None:
            data.action = None
            continue
        data.action = target[0]
        data.action_slot = target[1]
    return action.name, notes


def _skinned_meshes(bpy: Any) -> list[Any]:
    """Mesh objects an armature deforms (modifier or bone parent); not helpers, not colliders."""
    found = []
    for obj in bpy.data.objects:
        if obj.type != "MESH":
            continue
        if any(m.type == "ARMATURE" for m in obj.modifiers) or obj.parent_type == "BONE":
            found.append(obj)
    return sorted(found, key=lambda o: o.name)


def _world_vertices(np: Any, obj: Any, mesh: Any) -> Any:
    """(n, 3) float64 world coordinates of ``mesh``'s vertices placed by ``obj``."""
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    return co @ matrix[:3, :3].T + matrix[:3, 3]


def _colliders(bpy: Any) -> list[Any]:
    scope = [o for o in bpy.data.objects if o.name == "Colliders"]
    if not scope:
        return []
    return sorted((o for o in bpy.data.objects if o.parent == scope[0] and o.type == "MESH"),
                  key=lambda o: o.name)


def read_job(bpy: Any, np: Any, job: dict[str, Any], arrays: dict[str, Any],
             key: str) -> dict[str, Any]:
    """One fresh scene, one import, everything the comparison needs (see the module doc)."""
    out: dict[str, Any] = {"path": job["path"], "kind": job["kind"]}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    started = time.perf_counter()
    try:
        _import(bpy, job["path"], job["kind"])
    except Exception as exc:  # noqa: BLE001 - Blender's operators raise anything; the read reports it
        # The operator's message ends with a traceback: keep its last real line, no paths.
        lines = [line.strip() for line in str(exc).strip().splitlines()
                 if line.strip() and not line.strip().startswith("Location:")]
        message = (lines[-1] if lines else type(exc).__name__).replace(
            job["path"], Path(job["path"]).name)
        out["error"] = message[:300]
        return out
    out["import_s"] = time.perf_counter() - started
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    out["fps"] = fps
    out["frame_range"] = [scene.frame_start, scene.frame_end]
    out["actions"] = {a.name: list(a.frame_range) for a in bpy.data.actions}
    active, notes = _choose_action(bpy, job.get("clip"), job.get("clips", 1))
    out["action"], out["notes"] = active, notes
    if active is not None:
        out["action_range"] = list(bpy.data.actions[active].frame_range)
    meshes = _skinned_meshes(bpy)
    # Bind: original mesh data, armature modifier not applied, before any frame change.
    bind = [_world_vertices(np, obj, obj.data) for obj in meshes]
    out["meshes"] = [{"name": obj.name, "vertices": len(obj.data.vertices),
                      "min": b.min(axis=0).tolist() if len(b) else None,
                      "max": b.max(axis=0).tolist() if len(b) else None}
                     for obj, b in zip(meshes, bind, strict=True)]
    arrays[f"{key}_bind"] = np.concatenate(bind) if bind else np.zeros((0, 3))
    if "seconds" in job:
        frames = [_frame_of(job["kind"], job["path"], s, fps) for s in job["seconds"]]
    else:
        frames = [float(f) for f in job["frames"]]
    out["frames"] = frames
    colliders = _colliders(bpy)
    centres: dict[str, list[list[float]]] = {o.name: [] for o in colliders}
    for index, frame in enumerate(frames):
        whole = math.floor(frame)
        scene.frame_set(int(whole), subframe=float(frame - whole))
        depsgraph = bpy.context.evaluated_depsgraph_get()
        posed = []
        for obj in meshes:
            evaluated = obj.evaluated_get(depsgraph)
            mesh = evaluated.to_mesh()
            posed.append(_world_vertices(np, evaluated, mesh))
            evaluated.to_mesh_clear()
        arrays[f"{key}_frame{index}"] = np.concatenate(posed) if posed else np.zeros((0, 3))
        for obj in colliders:
            evaluated = obj.evaluated_get(depsgraph)
            mesh = evaluated.to_mesh()
            points = _world_vertices(np, evaluated, mesh)
            evaluated.to_mesh_clear()
            centres[obj.name].append(((points.min(axis=0) + points.max(axis=0)) / 2).tolist())
    out["collider_centres"] = centres
    return out


def read_in_blender(spec_path: Path) -> dict[str, Any]:
    import bpy
    import numpy as np

    spec = json.loads(spec_path.read_text())
    arrays: dict[str, Any] = {}
    jobs = [read_job(bpy, np, job, arrays, f"job{i}") for i, job in enumerate(spec["jobs"])]
    np.savez(spec["npz"], **arrays)
    return {"blender": bpy.app.version_string, "jobs": jobs}


# --------------------------------------------------------------------------------------------
# compare (runs in the project's venv: capfit fits, usd-core reads its output)
# --------------------------------------------------------------------------------------------


def blender_version(venv: Path = VENV) -> str:
    done = subprocess.run([str(venv_python(venv)), "-c", "import bpy; print(bpy.app.version_string)"],
                          capture_output=True, text=True, timeout=300)
    return done.stdout.strip().splitlines()[-1] if done.returncode == 0 else "unavailable"


def fit(rig: Path, out: Path, bake: bool = False) -> Path:
    """capfit's asset for ``rig`` as ``capfit fit`` makes it (``bake``: with ``--bake``'s
    ``baked/<clip>.usda`` layers); returns the root layer."""
    sys.path.insert(0, str(ROOT))
    from worker.pipeline.fit import FitRequest, fit_asset

    result = fit_asset(FitRequest(input_path=rig, output_dir=out, find_overrides=False,
                                  previews=False, bake=bake))
    if not result.ok:
        raise RuntimeError("fit failed: " + "; ".join(i.line() for i in result.issues))
    return result.output_dir / Path(result.report.outputs.root_layer).name


def _to_metres_z_up(points: Any, stage: Any) -> Any:
    """(n, 3) stage-space points -> metres, Z up (Blender's Y-up conversion: x, -z, y)."""
    import numpy as np
    from pxr import UsdGeom

    points = np.asarray(points, dtype=np.float64) * UsdGeom.GetStageMetersPerUnit(stage)
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y:
        points = np.stack([points[:, 0], -points[:, 2], points[:, 1]], axis=1)
    return points


def _matrix(value: Any) -> Any:
    import numpy as np

    return np.array(value, dtype=np.float64)  # row-vector convention: p' = p @ M


def _apply(points: Any, matrix: Any) -> Any:
    return points @ matrix[:3, :3] + matrix[3, :3]


class CapfitStage:
    """capfit's output read with usd-core only: skinned meshes, the default clip, colliders."""

    def __init__(self, root_layer: Path) -> None:
        from pxr import Usd, UsdSkel

        self.path = root_layer
        self.stage = Usd.Stage.Open(str(root_layer))
        self.cache = UsdSkel.Cache()
        self.targets: list[tuple[Any, Any]] = []  # (SkelQuery, SkinningQuery) per mesh
        for prim in self.stage.Traverse():
            if not prim.IsA(UsdSkel.Root):
                continue
            root = UsdSkel.Root(prim)
            self.cache.Populate(root, Usd.PrimDefaultPredicate)
            for binding in self.cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
                skel_query = self.cache.GetSkelQuery(binding.GetSkeleton())
                for query in binding.GetSkinningTargets():
                    if query.GetPrim().GetTypeName() == "Mesh":
                        self.targets.append((skel_query, query))
        self.tcps = self.stage.GetTimeCodesPerSecond()

    def clip(self) -> tuple[str | None, list[float]]:
        """The default clip: the bound SkelAnimation's name and its sample time codes."""
        for skel_query, _ in self.targets:
            anim = skel_query.GetAnimQuery()
            if anim:
                times = list(anim.GetJointTransformTimeSamples())
                return anim.GetPrim().GetName(), times
        return None, []

    def clip_count(self) -> int:
        from pxr import UsdSkel

        return sum(1 for p in self.stage.Traverse() if p.IsA(UsdSkel.Animation))

    def bind_points(self) -> Any:
        """(n, 3) union of the skinned meshes at bind, world space, metres, Z up."""
        import numpy as np
        from pxr import Usd, UsdGeom

        xforms = UsdGeom.XformCache(Usd.TimeCode.Default())
        parts = []
        for skel_query, query in self.targets:
            points = np.array(UsdGeom.Mesh(query.GetPrim()).GetPointsAttr().Get(),
                              dtype=np.float64)
            # UsdSkel skins in the Skeleton's space; its world transform places the result
            # (the SkelRoot's, unless the Skeleton prim has its own xform).
            world = (_matrix(query.GetGeomBindTransform())
                     @ _matrix(xforms.GetLocalToWorldTransform(skel_query.GetPrim())))
            parts.append(_apply(points, world))
        return _to_metres_z_up(np.concatenate(parts), self.stage) if parts else np.zeros((0, 3))

    def skinned_points(self, time_code: float | None) -> Any:
        """(n, 3) UsdSkel-skinned points of every mesh at ``time_code`` (None: rest)."""
        import numpy as np
        from pxr import Usd, UsdGeom

        code = Usd.TimeCode.Default() if time_code is None else Usd.TimeCode(time_code)
        xforms = UsdGeom.XformCache(code)
        parts = []
        for skel_query, query in self.targets:
            points = UsdGeom.Mesh(query.GetPrim()).GetPointsAttr().Get(code)
            transforms = skel_query.ComputeSkinningTransforms(code)
            if not query.ComputeSkinnedPoints(transforms, points, code):
                raise RuntimeError(f"UsdSkel could not skin {query.GetPrim().GetPath()}")
            world = _matrix(xforms.GetLocalToWorldTransform(skel_query.GetPrim()))
            parts.append(_apply(np.array(points, dtype=np.float64), world))
        return _to_metres_z_up(np.concatenate(parts), self.stage) if parts else np.zeros((0, 3))

    def collider_centres(self, baked: Path | None, codes: list[float | None]
                         ) -> dict[str, Any]:
        """Per capsule under ``<SkelRoot>/Colliders``: (len(codes), 3) world centres in metres,
        Z up, from the baked layer over the root layer (or the root layer alone)."""
        import numpy as np
        from pxr import Sdf, Usd, UsdGeom

        stage = self.stage
        if baked is not None:
            layer = Sdf.Layer.CreateAnonymous("baked_over_root.usda")
            # Sublayers at another timeCodesPerSecond than their parent are retimed: keep 1:1.
            layer.timeCodesPerSecond = self.tcps
            layer.framesPerSecond = self.stage.GetFramesPerSecond()
            layer.subLayerPaths.append(str(baked))
            layer.subLayerPaths.append(str(self.path))
            stage = Usd.Stage.Open(layer)
        capsules = [p for p in stage.Traverse() if p.IsA(UsdGeom.Capsule)
                    and p.GetParent().GetName() == "Colliders"]
        found: dict[str, Any] = {}
        for prim in capsules:
            rows = []
            for code in codes:
                cache = UsdGeom.XformCache(Usd.TimeCode.Default() if code is None
                                           else Usd.TimeCode(code))
                rows.append(_matrix(cache.GetLocalToWorldTransform(prim))[3, :3])
            found[prim.GetName()] = _to_metres_z_up(np.array(rows), self.stage)
        return found


def chamfer(a: Any, b: Any, max_queries: int = MAX_QUERIES) -> float:
    """Symmetric mean nearest-point distance between point sets a (n, 3) and b (m, 3)."""
    import numpy as np

    def one_way(query: Any, target: Any) -> float:
        query = query[::max(1, math.ceil(len(query) / max_queries))]
        target_sq = (target ** 2).sum(axis=1)
        nearest = []
        for start in range(0, len(query), 256):
            chunk = query[start:start + 256]
            d2 = (chunk ** 2).sum(axis=1)[:, None] + target_sq[None, :] - 2 * chunk @ target.T
            nearest.append(np.sqrt(np.maximum(d2.min(axis=1), 0.0)))
        return float(np.concatenate(nearest).mean())

    if len(a) == 0 or len(b) == 0:
        return math.inf
    return (one_way(a, b) + one_way(b, a)) / 2


def run_blender(jobs: list[dict[str, Any]], work: Path, venv: Path = VENV,
                timeout: float = 600) -> tuple[dict[str, Any], dict[str, Any]]:
    """One Blender process for all ``jobs``: its JSON and its arrays."""
    import numpy as np

    spec = work / "blender_spec.json"
    npz = work / "blender_arrays.npz"
    spec.write_text(json.dumps({"jobs": jobs, "npz": str(npz)}))
    done = subprocess.run([str(venv_python(venv)), str(Path(__file__).resolve()), "--read",
                           str(spec)], capture_output=True, text=True, timeout=timeout, cwd=work)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = (done.stderr or done.stdout).strip().splitlines()[-8:]
        raise RuntimeError("Blender process failed: " + " | ".join(tail))
    with np.load(npz) as data:
        arrays = {k: data[k] for k in data.files}
    return json.loads(lines[-1]), arrays


def _spread(times: list[float], count: int = SAMPLES) -> list[float]:
    """``count`` of the clip's own sample times, evenly spread from first to last (samples,
    not in-between times: Blender's and UsdSkel's interpolation between keys differ)."""
    if len(times) <= count:
        return list(times)
    picks = sorted({round(i * (len(times) - 1) / (count - 1)) for i in range(count)})
    return [times[i] for i in picks]


def _extent_errors(capfit_points: Any, blender_points: Any) -> tuple[Any, Any, Any]:
    import numpy as np

    e_c = capfit_points.max(axis=0) - capfit_points.min(axis=0)
    e_b = blender_points.max(axis=0) - blender_points.min(axis=0)
    # A flat axis (a plane's thickness) is measured against the largest extent.
    floor = max(float(e_b.max()), 1e-12) * 1e-3
    return e_c, e_b, np.abs(e_c - e_b) / np.maximum(e_b, floor)


def check_rig(rig: Path, work: Path, venv: Path = VENV) -> dict[str, Any]:
    """Fit ``rig`` with capfit, read the rig and capfit's stage in Blender, run the 3 checks.

    Returns a JSON-able dict: ``blender_error`` (Blender cannot read the rig: checks 1 and 2
    are not run), per check ``passed`` and its figures, ``notes`` (diagnoses).
    """

    started = time.perf_counter()
    result: dict[str, Any] = {"rig": rig.name, "notes": []}
    root_layer = fit(rig, work / "capfit")
    capfit = CapfitStage(root_layer)
    clip, clip_codes = capfit.clip()
    codes: list[float | None] = list(_spread(clip_codes)) if clip_codes else [None]
    result["clip"] = clip
    result["clip_range"] = [clip_codes[0], clip_codes[-1]] if clip_codes else None
    result["clip_samples"] = len(clip_codes)
    result["tcps"] = capfit.tcps
    result["sample_codes"] = codes
    bind = capfit.bind_points()
    z_extent = float(bind[:, 2].max() - bind[:, 2].min()) if len(bind) else 0.0
    largest = float((bind.max(axis=0) - bind.min(axis=0)).max()) if len(bind) else 0.0
    height = z_extent if z_extent > 1e-3 * largest else largest
    result["height_m"] = height

    source_job: dict[str, Any] = {"kind": "rig", "path": str(rig), "clip": clip,
                                  "clips": capfit.clip_count()}
    if rig.suffix.lower() in (".usd", ".usda", ".usdc", ".usdz"):
        # Blender's USD importer: frame = the source's time code; capfit keeps them.
        source_job["frames"] = [c if c is not None else 1.0 for c in codes]
    else:
        source_job["seconds"] = [(c or 0.0) / capfit.tcps for c in codes]
    stage_job = {"kind": "stage", "path": str(root_layer), "clip": None,
                 "frames": [c if c is not None else 1.0 for c in codes]}
    read, arrays = run_blender([source_job, stage_job], work, venv)
    result["blender"] = read["blender"]
    source, stage = read["jobs"]

    if "error" in source:
        result["blender_error"] = source["error"]
    else:
        result.update(_check_bind(source, arrays, bind, capfit))
        result.update(_check_animation(source, arrays, capfit, codes, clip, height, rig))
    result.update(_check_round_trip(stage, arrays, capfit, codes, clip, clip_codes, height,
                                    baked_reference(rig, work, clip)))
    result["wall_s"] = time.perf_counter() - started
    return result


def baked_reference(rig: Path, work: Path, clip: str | None) -> tuple[Path, Path | None]:
    """A second fit with ``--bake``: its root layer and the default clip's baked layer (the
    collider transforms capfit itself computes for every frame). Blender reads the first
    fit, without ``--bake``, because that is capfit's default output."""
    root = fit(rig, work / "capfit-baked", bake=True)
    return root, (None if clip is None else root.parent / "baked" / f"{clip}.usda")


def _check_bind(source: dict[str, Any], arrays: dict[str, Any], bind: Any,
                capfit: CapfitStage) -> dict[str, Any]:
    blender_bind = arrays["job0_bind"]
    figures: dict[str, Any] = {
        "capfit_meshes": len(capfit.targets), "capfit_vertices": len(bind),
        "blender_meshes": [m["name"] for m in source["meshes"]],
        "blender_vertices": len(blender_bind)}
    if len(blender_bind) == 0 or len(bind) == 0:
        figures.update(passed=False, why="no skinned mesh on one side")
        return {"bind": figures}
    e_c, e_b, rel = _extent_errors(bind, blender_bind)
    centre = ((bind.max(axis=0) + bind.min(axis=0)) - (blender_bind.max(axis=0)
                                                       + blender_bind.min(axis=0))) / 2
    figures.update(capfit_extent_m=e_c.tolist(), blender_extent_m=e_b.tolist(),
                   max_extent_error=float(rel.max()), centre_offset_m=centre.tolist(),
                   passed=bool(rel.max() <= TOLERANCE))
    return {"bind": figures}


def _check_animation(source: dict[str, Any], arrays: dict[str, Any], capfit: CapfitStage,
                     codes: list[float | None], clip: str | None, height: float,
                     rig: Path) -> dict[str, Any]:
    figures: dict[str, Any] = {"action": source.get("action"), "frames": source["frames"],
                               "blender_fps": source["fps"], "notes": source.get("notes", [])}
    if clip is not None and source.get("action") is None:
        figures.update(passed=False, why=f"Blender has no action for capfit's default clip "
                                         f"{clip!r} (its actions: {sorted(source['actions'])})")
        return {"animation": figures}
    if clip is not None:
        first_key = source["action_range"][0]
        if rig.suffix.lower().startswith(".usd"):  # Blender: frame = the source's time code
            blender_start_s = first_key / capfit.tcps
        else:
            offset = FBX_ANIM_OFFSET if rig.suffix.lower() == ".fbx" else 0.0
            blender_start_s = (first_key - offset) / source["fps"]
        figures["clip_start_s"] = {"capfit": codes[0] / capfit.tcps if codes[0] is not None
                                   else None, "blender_first_key": blender_start_s}
    ours = [capfit.skinned_points(code) for code in codes]
    theirs = [arrays[f"job0_frame{index}"] for index in range(len(codes))]
    distances = [chamfer(a, b) / height for a, b in zip(ours, theirs, strict=True)]
    # Sensitivity: the same comparison against Blender's samples in reverse order (what a
    # wrong frame mapping would give): large unless the clip hardly moves.
    control = [chamfer(a, b) / height for i, (a, b) in enumerate(zip(ours, theirs[::-1],
                                                                     strict=True))
               if i != len(codes) - 1 - i]
    figures.update(chamfer_rel=distances, max_chamfer_rel=max(distances),
                   reversed_chamfer_rel=max(control) if control else None,
                   passed=bool(max(distances) <= TOLERANCE))
    return {"animation": figures}


def _check_round_trip(stage: dict[str, Any], arrays: dict[str, Any], capfit: CapfitStage,
                      codes: list[float | None], clip: str | None, clip_codes: list[float],
                      height: float, reference: tuple[Path, Path | None]) -> dict[str, Any]:
    import numpy as np

    figures: dict[str, Any] = {}
    if "error" in stage:
        figures.update(passed=False, why=f"Blender cannot read capfit's stage: {stage['error']}")
        return {"round_trip": figures}
    figures["blender_frame_range"] = stage["frame_range"]
    figures["blender_fps"] = stage["fps"]
    range_ok = True
    if clip_codes:
        start, end = stage["frame_range"]
        range_ok = abs(start - clip_codes[0]) < 1 and abs(end - clip_codes[-1]) < 1
    figures["frame_range_ok"] = bool(range_ok)
    baked_root, baked = reference
    if baked is not None and not baked.exists():
        figures.update(passed=False, why=f"capfit --bake wrote no baked/{baked.name}")
        return {"round_trip": figures}
    ours = CapfitStage(baked_root).collider_centres(baked, codes)
    theirs = {name: np.array(rows) for name, rows in stage["collider_centres"].items()}
    missing = sorted(set(ours) - set(theirs))
    figures["colliders"] = len(ours)
    figures["missing_in_blender"] = missing
    errors, moving, frozen, control = {}, 0, [], 0.0
    for name, centres in ours.items():
        if name not in theirs:
            continue
        errors[name] = float(np.linalg.norm(centres - theirs[name], axis=1).max() / height)
        control = max(control, float(np.linalg.norm(centres[::-1] - theirs[name], axis=1).max()
                                     / height))
        travel = float(np.ptp(centres, axis=0).max()) / height
        if travel > 2 * TOLERANCE:
            moving += 1
            if float(np.ptp(theirs[name], axis=0).max()) / height < TOLERANCE:
                frozen.append(name)
    worst = max(errors, key=errors.__getitem__) if errors else None
    figures.update(max_centre_error_rel=errors[worst] if worst else None, worst_collider=worst,
                   moving_in_capfit=moving, frozen_in_blender=frozen,
                   reversed_centre_error_rel=control if len(codes) > 1 else None,
                   stage_tcps=capfit.tcps)
    # Blender playing capfit's own skinned meshes: the character a consumer sees must move
    # with its colliders (a scaled root joint once made Blender's mesh drift 53 % away).
    mesh_distances = [chamfer(capfit.skinned_points(code), arrays[f"job1_frame{i}"]) / height
                      for i, code in enumerate(codes)]
    mesh_error = max(mesh_distances) if mesh_distances else None
    figures["mesh_chamfer_rel"] = mesh_error
    figures["passed"] = bool(range_ok and not missing and worst is not None
                             and errors[worst] <= TOLERANCE and not frozen
                             and (mesh_error is None or mesh_error <= TOLERANCE))
    return {"round_trip": figures}


def shared_rigs() -> list[Path]:
    if not SHARED.is_dir():
        return []
    return sorted(p for p in SHARED.iterdir() if p.suffix.lower() in SUFFIXES)


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------


def _pct(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{100 * value:.{digits}f} %"


def _small(value: float | None) -> str:
    """A share as a percentage that still shows 1e-7 (the float noise) apart from 0."""
    if value is None:
        return "–"
    return f"{100 * value:.2f} %" if value >= 1e-4 else f"{100 * value:.1e} %"


def _verdict(figures: dict[str, Any] | None) -> str:
    if figures is None:
        return "not run"
    return "pass" if figures.get("passed") else "**FAIL**"


def _vector(v: list[float] | None) -> str:
    return "–" if v is None else ", ".join(f"{x:.4g}" for x in v)


def _cell(text: str) -> str:
    """Table-safe: Blender's FBX action names are ``object|stack|layer``."""
    return text.replace("|", "\\|")


def _codes(codes: list[float | None]) -> str:
    return ", ".join("rest" if c is None else f"{c:g}" for c in codes)


def markdown(results: list[dict[str, Any]], version: str) -> str:
    rows = [r for r in results if "fit_error" not in r]
    lines = [
        "# Blender as an independent reader: results",
        "",
        f"Generated by `python bench/blender_peer.py --report`: Blender {version} (PyPI `bpy` in "
        "`.venv-blender`) reads every FBX, glTF/GLB and USD rig in `../shared/rigs` and "
        "capfit's output for it; `tests/test_blender_peer.py` runs the same checks. The checks "
        "and the frame mapping are described in [`bench/blender_peer.py`](../bench/blender_peer.py). "
        "Every bound is 1 %: bounding-box extents relative to Blender's, distances as a share "
        "of the rig's height (the Z extent of capfit's bind pose, metres). Tiny figures "
        "(1e-5 % and below) are float32 noise: both sides agree.",
        "",
        "| rig | height m | default clip (samples) | 1. bind | 2. animation | 3. round trip |",
        "|---|---:|---|---|---|---|",
    ]
    for r in results:
        if "fit_error" in r:
            lines.append(f"| {r['rig']} | – | – | capfit's fit failed: {r['fit_error']} | | |")
            continue
        clip = f"{r['clip']} ({len(r['sample_codes'])})" if r["clip"] else "none (rest pose)"
        if "blender_error" in r:
            first = f"skipped: Blender cannot read it ({r['blender_error']})"
            second = "skipped"
        else:
            first = f"{_verdict(r['bind'])} {_small(r['bind'].get('max_extent_error'))}"
            a = r["animation"]
            second = (f"{_verdict(a)} {_small(a.get('max_chamfer_rel'))}"
                      if "max_chamfer_rel" in a else f"{_verdict(a)}: {_cell(a['why'])}")
        t = r["round_trip"]
        third = (f"{_verdict(t)}: {t['why']}" if "why" in t
                 else f"{_verdict(t)} {_small(t.get('max_centre_error_rel'))}")
        lines.append(f"| {r['rig']} | {r['height_m']:.3g} | {clip} | {first} | {second} | "
                     f"{third} |")
    lines += [
        "",
        "## 1. Bind pose",
        "",
        "capfit: every skinned mesh's points x geomBindTransform x the Skeleton's world "
        "transform, metres, Z up; Blender: `matrix_world @ v.co` of every mesh an armature "
        "deforms (its glTF importer's bone-shape `Icosphere` and unskinned props are not "
        "counted; capfit leaves those out too). The union's bounding box.",
        "",
        "| rig | capfit meshes / vertices | Blender meshes / vertices | capfit extent m "
        "(x, y, z) | Blender extent m | worst extent error | centre offset m |",
        "|---|---|---|---|---|---:|---|",
    ]
    for r in rows:
        b = r.get("bind")
        if not b:
            continue
        lines.append(
            f"| {r['rig']} | {b['capfit_meshes']} / {b['capfit_vertices']} | "
            f"{', '.join(b['blender_meshes'])} / {b['blender_vertices']} | "
            f"{_vector(b.get('capfit_extent_m'))} | {_vector(b.get('blender_extent_m'))} | "
            f"{_small(b.get('max_extent_error'))} | {_vector(b.get('centre_offset_m'))} |")
    lines += [
        "",
        "## 2. Animation",
        "",
        "capfit's time codes are the source's frames; Blender's frame for each is computed "
        "from the source second (FBX: 1 + s x fps, glTF: s x 24, USD: the time code). "
        "*First key*: the start of the clip in source seconds, as capfit has it and as "
        "Blender's matching action has it (its first key, converted back). *Reversed*: the "
        "same Chamfer against Blender's samples in reverse order, which shows how far off a "
        "wrong frame mapping would be.",
        "",
        "| rig | capfit clip → Blender action | time codes → Blender frames | first key s "
        "(capfit, Blender) | worst Chamfer / height | reversed |",
        "|---|---|---|---|---:|---:|",
    ]
    for r in rows:
        a = r.get("animation")
        if not a:
            continue
        start = a.get("clip_start_s")
        first_key = ("–" if not start else
                     f"{start['capfit']:.4g}, {start['blender_first_key']:.4g}")
        frames = ", ".join(f"{f:g}" for f in a["frames"])
        lines.append(
            f"| {r['rig']} | {r['clip'] or 'none'} → {_cell(a.get('action') or 'none')} | "
            f"{_codes(r['sample_codes'])} → {frames} | {first_key} | "
            f"{_small(a.get('max_chamfer_rel')) if 'max_chamfer_rel' in a else _cell(a['why'])} | "
            f"{_small(a.get('reversed_chamfer_rel'))} |")
    lines += [
        "",
        "## 3. Round trip",
        "",
        "Blender imports capfit's root layer (`import_guide=True`, `set_frame_range=True`). "
        "Blender's range is whole frames, so a clip from 0.8 to 32.8 shows as 0–32. Blender's "
        "USD importer keeps the scene at 24 fps whatever the stage's timeCodesPerSecond "
        "(frame = time code), so a 30 or 120 fps clip plays slower in Blender; the figures "
        "compare the same time codes. Collider centres: capfit's baked layer "
        "(`baked/<clip>.usda` over the root layer, usd-core's XformCache) against the centre "
        "of each capsule's evaluated mesh in Blender. *Moving*: colliders that travel more "
        "than 2 % of the height in capfit's bake. *Skinning*: Blender's own evaluation of "
        "capfit's skinned meshes against UsdSkel's (Chamfer, within 1 % of the height: part of "
        "the check).",
        "",
        "| rig | clip range (tcps) | Blender range (fps) | colliders (moving) | worst centre "
        "error / height | reversed | frozen in Blender | Blender's skinning of capfit's "
        "meshes: Chamfer / height |",
        "|---|---|---|---|---:|---:|---|---:|",
    ]
    for r in rows:
        t = r["round_trip"]
        if "why" in t:
            lines.append(f"| {r['rig']} | {t['why']} | | | | | | |")
            continue
        clip_range = ("–" if r["clip_range"] is None
                      else f"{r['clip_range'][0]:g}–{r['clip_range'][1]:g} ({r['tcps']:g})")
        blender_range = (f"{t['blender_frame_range'][0]}–{t['blender_frame_range'][1]} "
                         f"({t['blender_fps']:g})" + ("" if t["frame_range_ok"] else " **wrong**"))
        lines.append(
            f"| {r['rig']} | {clip_range} | {blender_range} | {t['colliders']} "
            f"({t['moving_in_capfit']}) | {_small(t.get('max_centre_error_rel'))} | "
            f"{_small(t.get('reversed_centre_error_rel'))} | "
            f"{', '.join(t['frozen_in_blender']) or 'none'} | {_small(t.get('mesh_chamfer_rel'))} |")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rigs", nargs="*", help="rig files or names in ../shared/rigs")
    parser.add_argument("--setup", action="store_true", help="create the Blender venv first")
    parser.add_argument("--venv", type=Path, default=VENV)
    parser.add_argument("--json", type=Path, help="write all results here")
    parser.add_argument("--report", action="store_true",
                        help=f"write {RESULTS_PAGE.relative_to(ROOT)} and BENCHMARKS.md's section")
    parser.add_argument("--from-json", type=Path,
                        help="with --report: render the page from saved --json results")
    parser.add_argument("--read", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.read:
        print(json.dumps(read_in_blender(args.read)))
        return 0
    if args.setup:
        setup(args.venv)
        if not args.rigs and not args.report:
            return 0
    if not venv_python(args.venv).exists():
        print(f"no Blender venv at {args.venv}: run `python bench/blender_peer.py --setup`",
              file=sys.stderr)
        return 2
    rigs = [Path(r) if Path(r).exists() else SHARED / r for r in args.rigs] or shared_rigs()
    results = []
    if args.from_json:
        results, rigs = json.loads(args.from_json.read_text()), []
    for rig in rigs:
        with tempfile.TemporaryDirectory(prefix="capfit-blender-") as tmp:
            try:
                result = check_rig(rig, Path(tmp), args.venv)
            except RuntimeError as exc:
                result = {"rig": rig.name, "fit_error": str(exc)}
        results.append(result)
        print(summary_line(result), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2, default=float) + "\n")
    if args.report:
        version = next((r["blender"] for r in results if "blender" in r), blender_version())
        write_page(markdown(results, version))
        sys.path.insert(0, str(ROOT / "bench"))
        from _report import update_section

        update_section("blender", benchmarks_section(results, version))
    readable = [r for r in results if "blender_error" not in r]
    return 0 if all(passed(r) for r in readable) else 1


def write_page(body: str, page: Path = RESULTS_PAGE) -> None:
    """Replace the generated part of the results page; hand-written findings below it stay."""
    begin, end = "<!-- generated:begin -->", "<!-- generated:end -->"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    text = page.read_text() if page.exists() else ""
    pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _: block, text)
    else:
        text = block + "\n\n## Findings\n\n(Hand-written: what the figures mean.)\n"
    page.write_text(text)


def passed(result: dict[str, Any]) -> bool:
    return "fit_error" not in result and all(
        result.get(k, {}).get("passed", False) for k in ("bind", "animation", "round_trip"))


def summary_line(r: dict[str, Any]) -> str:
    if "fit_error" in r:
        return f"FAIL {r['rig']}: {r['fit_error']}"
    if "blender_error" in r:
        return (f"SKIP {r['rig']}: Blender cannot read it ({r['blender_error']}); round trip "
                f"{_verdict(r['round_trip'])} "
                f"{_small(r['round_trip'].get('max_centre_error_rel'))}")
    why = [f"{k}: {r[k]['why']}" for k in ("bind", "animation", "round_trip") if "why" in r[k]]
    return (f"{'PASS' if passed(r) else 'FAIL'} {r['rig']}: bind "
            f"{_small(r['bind'].get('max_extent_error'))}, animation "
            f"{_small(r['animation'].get('max_chamfer_rel'))}, round trip "
            f"{_small(r['round_trip'].get('max_centre_error_rel'))} "
            f"({r['wall_s']:.1f} s)" + "".join(f"; {w}" for w in why))


def benchmarks_section(results: list[dict[str, Any]], version: str) -> str:
    readable = [r for r in results if "blender_error" not in r and "fit_error" not in r]
    counts = {k: sum(1 for r in readable if r.get(k, {}).get("passed")) for k in
              ("bind", "animation", "round_trip")}
    unread = [r["rig"] for r in results if "blender_error" in r]
    skinning = [f"{r['rig']} ({_pct(r['round_trip']['mesh_chamfer_rel'])})" for r in results
                if (r.get("round_trip", {}).get("mesh_chamfer_rel") or 0) > TOLERANCE]
    return "\n".join([
        "## Blender as an independent reader",
        "",
        f"Blender {version} (`bpy` from PyPI, `.venv-blender`: `python bench/blender_peer.py "
        "--setup`) reads each shared rig and capfit's output for it; "
        "`python bench/blender_peer.py --report` compares them (1 % bounds). Of "
        f"{len(readable)} rigs Blender reads: bind pose {counts['bind']} pass, animation "
        f"{counts['animation']} pass, round trip {counts['round_trip']} pass. Blender cannot "
        f"read {len(unread)}: {', '.join(unread) or 'none'} (the round trip of capfit's "
        "output is checked for them too). Blender's own skinning of capfit's stage (part of the "
        "round trip) differs from UsdSkel's by more than 1 % of the height for: "
        f"{', '.join(skinning) or 'none'}. Per-rig figures: "
        "[docs/blender_peer_results.md](docs/blender_peer_results.md).",
    ])


if __name__ == "__main__":
    sys.exit(main())
