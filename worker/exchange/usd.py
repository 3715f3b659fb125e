"""USD importer (``.usd``, ``.usda``, ``.usdc``, ``.usdz``) through usd-core's UsdSkel.

What is read, in UsdSkel terms:

- one ``Skeleton`` (its ``joints`` tokens, ``jointNames`` when authored, ``bindTransforms``,
  ``restTransforms``) and the ``Mesh`` prims bound to it under a ``SkelRoot``
  (``UsdSkel.Cache`` / ``SkeletonQuery`` / ``SkinningQuery``): ``jointIndices`` /
  ``jointWeights`` of any ``elementSize``, vertex or constant (rigid) interpolation, a mesh's
  own ``skel:joints`` order, ``geomBindTransform``;
- the bound ``SkelAnimation`` (``skel:animationSource``) as the first clip, every other
  ``SkelAnimation`` prim whose joints all belong to the skeleton, and the animations selected
  by other variants of variant sets on the skeleton prim or its ancestors.

Spaces. UsdSkel skins into *skeleton space* (``bindTransforms``, ``geomBindTransform`` and the
joint transforms of ``ComputeJointSkelTransforms`` are all skeleton-space), and the skeleton
prim's local-to-world transform ``S`` then places the result in the stage. Rig space is the
stage's world space in stage units (nothing is rescaled), so ``bind_world = S @ bind``,
``geom_bind = S @ geomBind``, root ``rest_local = S @ rest`` and the animated root locals are
``S(t) @ local(t)``; the skinned world points then equal ``S(t)`` applied to UsdSkel's own
``ComputeSkinnedPoints`` result.

Several skeletons in one file: the one with the most bound mesh points is imported; the others
and their meshes are listed in ``rig.notes``. The imported skeleton's prim path and skel-root
path are recorded as ``IMPORT_USD_SKELETON`` and ``IMPORT_USD_SKEL_ROOT`` issues (pointer and
``path`` argument = the prim path).

Composition is confined: the stage is composed only from layers inside the file's own folder
(or ``.usdz`` package) or an asset root (``CAPFIT_ASSET_ROOTS``, :attr:`Limits.layer_roots`),
each found and opened by :func:`open_confined` before the stage is;
a subLayer, reference, payload or value clip naming anything else is
``IMPORT_REFERENCE_OUTSIDE_ROOTS`` and that layer is never opened.

usd-core reports problems through Tf diagnostics; everything here runs inside a
``Tf.DiagnosticTrap`` so nothing is printed: errors become coded :class:`CapfitError` s and
warnings become ``IMPORT_USD_DIAGNOSTIC`` notes.
"""

from __future__ import annotations

import math
import os
import re
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.limits import Limits
from worker.core.rig import Animation, Mesh, Rig, Skeleton, build_skeleton
from worker.exchange.context import ReaderContext
from worker.issues import CapfitError, issue

CHILD_PRELOAD = ("pxr.Tf", "pxr.Gf", "pxr.Vt", "pxr.Sdf", "pxr.Usd", "pxr.UsdGeom", "pxr.UsdSkel")
"""Imported by the loader process (:func:`worker.exchange.sandbox.run_spawned`) before its
memory limit applies: pxr is imported lazily here, and its libraries are not the file's doing."""

FloatArray = NDArray[np.float64]

# Notes built from Tf warnings: enough to diagnose, not a flood for a file that warns per prim.
_MAX_TF_WARNINGS = 5
# customLayerData keys exporters use for their name, in the order they are trusted.
_CREATOR_KEYS = ("creator", "generator", "exporter", "Exporter", "application", "tool")


def load_usd(path: Path, limits: Limits) -> Rig:
    """Read a USD file with a UsdSkel skeleton into a :class:`Rig` (not yet validated).

    Parameters
    ----------
    path : Path
        ``.usd``, ``.usda``, ``.usdc`` or ``.usdz``.
    limits : Limits

    Raises
    ------
    CapfitError
        ``IMPORT_PARSE_FAILED`` (not USD, or Sdf/Tf errors), ``IMPORT_UNSAFE_ARCHIVE``,
        ``SKIN_NO_SKELETON``, ``SKIN_NO_SKINNED_MESH``, ``SKIN_BAD_JOINT_TOPOLOGY``,
        ``SKIN_INFLUENCE_SHAPE``, ``SKIN_JOINT_INDEX_OUT_OF_RANGE``, ``IMPORT_NON_FINITE``,
        ``IMPORT_BAD_REFERENCE``, ``IMPORT_LIMIT_EXCEEDED``, ``IMPORT_REFERENCE_OUTSIDE_ROOTS``;
        the pointer is a prim path (or the layer naming an outside one).
    """
    from pxr import Tf

    file = str(path)
    if path.suffix.lower() == ".usdz":
        check_usdz_archive(path)
    with Tf.DiagnosticTrap() as trap:
        try:
            rig = _UsdReader(path, limits).read()
            # Errors posted outside a Python-wrapped call are not raised; report them too.
            warnings = [d.commentary for d in (*trap.GetErrors(), *trap.GetWarnings())]
        except Tf.ErrorException as err:
            detail = "; ".join(_tf_commentaries(err)) or str(err).strip()
            if "std::bad_alloc" in detail:  # usd-core reports a failed allocation as an error
                raise CapfitError("IMPORT_LIMIT_EXCEEDED", "", file, what="loader memory",
                                  value="more", limit=limits.load_memory_bytes) from None
            raise CapfitError("IMPORT_PARSE_FAILED", "", file, detail=detail) from None
        finally:
            # Cleared diagnostics are not re-posted (printed) when the trap closes.
            trap.Clear()
    unique = list(dict.fromkeys(warnings))
    for text in unique[:_MAX_TF_WARNINGS]:
        rig.notes.append(issue("IMPORT_USD_DIAGNOSTIC", "usd", file, detail=text))
    if len(unique) > _MAX_TF_WARNINGS:
        rig.notes.append(issue("IMPORT_USD_MORE_DIAGNOSTICS", "usd", file,
                               count=len(unique) - _MAX_TF_WARNINGS))
    return rig


LOADERS = {"usd": load_usd, "usda": load_usd, "usdc": load_usd, "usdz": load_usd}

_WARM_UP_RIG = """#usda 1.0
(
    defaultPrim = "Rig"
    endTimeCode = 1
    startTimeCode = 0
)

def SkelRoot "Rig" (
    prepend apiSchemas = ["SkelBindingAPI"]
)
{
    rel skel:skeleton = </Rig/Skel>
    rel skel:animationSource = </Rig/Anim>

    def Skeleton "Skel"
    {
        uniform token[] joints = ["Hips", "Hips/Spine"]
        uniform matrix4d[] bindTransforms = [( (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0),
            (0, 0, 0, 1) ), ( (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 1, 0, 1) )]
        uniform matrix4d[] restTransforms = [( (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0),
            (0, 0, 0, 1) ), ( (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 1, 0, 1) )]
    }

    def SkelAnimation "Anim"
    {
        uniform token[] joints = ["Hips", "Hips/Spine"]
        float3[] translations.timeSamples = {0: [(0, 0, 0), (0, 1, 0)], 1: [(0, 0, 1), (0, 1, 0)]}
        quatf[] rotations = [(1, 0, 0, 0), (1, 0, 0, 0)]
        half3[] scales = [(1, 1, 1), (1, 1, 1)]
    }

    def Mesh "Body" (
        prepend apiSchemas = ["SkelBindingAPI"]
    )
    {
        int[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 1, 2]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 2, 0)]
        int[] primvars:skel:jointIndices = [0, 0, 1] (
            elementSize = 1
            interpolation = "vertex"
        )
        float[] primvars:skel:jointWeights = [1, 1, 1] (
            elementSize = 1
            interpolation = "vertex"
        )
        matrix4d primvars:skel:geomBindTransform = ( (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0),
            (0, 0, 0, 1) )
    }
}
"""


def warm_up() -> None:
    """Read a tiny rig as ``.usda`` and ``.usdc`` once, before a loader process's memory
    limit applies (``CHILD_WARM_UP``).

    usd-core registers its plugins, file formats and schemas and starts its TBB worker
    threads (stacks and malloc arenas: ~0.55 GB of address space) on the first stage opened.
    Under a tight limit that one-time set-up failed part-way (seen: SIGSEGV in plugin
    registration, SIGABRT from a thread that could not start, and once in CI a loader that hung
    until its 300 s time limit). None of it is the file's doing, so it happens here, and the
    limit counts from after it.
    """
    import tempfile

    from pxr import Sdf

    try:
        with tempfile.TemporaryDirectory(prefix="capfit-warm-") as folder:
            text = Path(folder) / "warm.usda"
            text.write_text(_WARM_UP_RIG)
            Sdf.Layer.FindOrOpen(str(text)).Export(str(Path(folder) / "warm.usdc"))
            for name in ("warm.usda", "warm.usdc"):
                load_usd(Path(folder) / name, Limits())
    except OSError:
        pass  # no room for two small files (a full temp disk): the first real load sets up


CHILD_WARM_UP = "warm_up"
"""Called by the loader process after ``CHILD_PRELOAD``, before its memory limit applies."""


def check_usdz_archive(path: Path) -> None:
    """Refuse a ``.usdz`` that is not a zip or whose member paths escape the package.

    A member named ``../x.usda`` or ``/etc/x`` could make a resolver (or a later unpacking
    step) read or write outside the package, so it is rejected before usd-core opens the file.

    Raises
    ------
    CapfitError
        ``IMPORT_PARSE_FAILED`` for a non-zip, ``IMPORT_UNSAFE_ARCHIVE`` (pointer = member name).
    """
    file = str(path)
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (zipfile.BadZipFile, OSError) as err:
        raise CapfitError("IMPORT_PARSE_FAILED", "", file,
                          detail=f"not a usdz (zip) package: {err}") from None
    if not names:
        raise CapfitError("IMPORT_PARSE_FAILED", "", file, detail="usdz package is empty")
    for name in names:
        norm = name.replace("\\", "/")
        parts = norm.split("/")
        if (norm.startswith("/") or re.match(r"^[A-Za-z]:", norm) or ".." in parts
                or "\x00" in norm):
            raise CapfitError("IMPORT_UNSAFE_ARCHIVE", name, file,
                              detail=f"member path '{name}' escapes the package")


_MAX_LAYERS = 10_000
"""Most layers one file may compose (a fan-out bomb of tiny layers stops here)."""


@dataclass
class ConfinedLayers:
    """The layers a file composes, each opened only after it was found inside the file's folder.

    ``layers`` keeps them alive, so the stage opened afterwards composes these very layers
    (Sdf's layer registry hands them back) instead of reading any file again.
    """

    root: Any  # Sdf.Layer
    context: Any  # Ar.ResolverContext
    layers: dict[str, Any]  # identifier -> Sdf.Layer
    folder: Path


def open_confined(path: Path, roots: Sequence[str] = ()) -> ConfinedLayers:
    """Open ``path``'s root layer and, recursively, every layer it names, refusing any that
    is outside the file's own folder and the folders ``roots`` (or, in a ``.usdz``, outside
    the package) *before* opening it.

    What a stage reads on ``Usd.Stage.Open``: the layers named by ``subLayers``, references
    and payloads (also inside variants; :meth:`Sdf.Layer.GetCompositionAssetDependencies`
    lists them all), and later, when values are read, the layers of value clips
    (``clips`` metadata: ``assetPaths``, ``manifestAssetPath``, ``templateAssetPath``).
    Each is anchored to the layer that names it, as usd-core anchors it, resolved under a
    resolver context whose only search path is the file's folder, and must lie inside that
    folder or one of ``roots`` both as written (no ``..`` out of them, no absolute path
    elsewhere: so the answer does not depend on whether a file outside exists) and after
    symlinks are followed.
    Asset-valued attributes (textures) are not layers: nothing here opens them.

    Raises
    ------
    CapfitError
        ``IMPORT_REFERENCE_OUTSIDE_ROOTS`` (pointer: the prim or layer naming it),
        ``IMPORT_PARSE_FAILED``, ``IMPORT_LIMIT_EXCEEDED`` (layer count).
    """
    from pxr import Ar, Sdf

    file = str(path)
    folder = Path(os.path.realpath(path)).parent
    allowed = (folder, *(Path(os.path.realpath(r)) for r in roots))
    context = Ar.ResolverContext(Ar.DefaultResolverContext([str(folder)]))
    with Ar.ResolverContextBinder(context):
        root = Sdf.Layer.FindOrOpen(file)
        if root is None:
            raise CapfitError("IMPORT_PARSE_FAILED", "", file,
                              detail="usd-core could not open the root layer")
        layers: dict[str, Any] = {root.identifier: root}
        pending = [root]
        while pending:
            layer = pending.pop()
            for asset, pointer, opens in _named_layers(layer):
                identifier = _confine_asset(layer, asset, pointer, allowed, file)
                if not opens or not identifier or identifier in layers:
                    continue
                if len(layers) >= _MAX_LAYERS:
                    raise CapfitError("IMPORT_LIMIT_EXCEEDED", pointer, file,
                                      what="layer count", value="more", limit=_MAX_LAYERS)
                try:
                    sub = Sdf.Layer.FindOrOpen(identifier)
                except Exception:  # noqa: BLE001 - Tf.ErrorException: the stage reports it as before
                    sub = None
                if sub is not None:
                    # Under both names: as anchored here and as the stage will list it.
                    layers[identifier] = layers[sub.identifier] = sub
                    pending.append(sub)
    return ConfinedLayers(root, context, layers, folder)


def _named_layers(layer: Any) -> list[tuple[str, str, bool]]:
    """(asset path, pointer, whether it names one layer to open) for every layer ``layer``
    makes a stage read: composition arcs, then value clips (a clip template names a folder
    of layers: it is confined but not opened here)."""
    from pxr import Sdf

    found = [(str(a), layer.identifier, True) for a in layer.GetCompositionAssetDependencies()]
    clip_prims: list[Any] = []

    def visit(spec_path: Any) -> None:
        if spec_path.IsPrimPath() or spec_path.IsPrimVariantSelectionPath():
            clip_prims.append(spec_path)

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    for spec_path in clip_prims:
        spec = layer.GetObjectAtPath(spec_path)
        if spec is None:
            continue
        keys = set(spec.ListInfoKeys())
        pointer = str(spec_path)
        sets: list[dict[str, Any]] = []
        if "clips" in keys:
            sets.extend(dict(v) for v in dict(spec.GetInfo("clips")).values()
                        if hasattr(v, "items"))
        legacy = {k[4].lower() + k[5:]: spec.GetInfo(k) for k in
                  ("clipAssetPaths", "clipManifestAssetPath", "clipTemplateAssetPath")
                  if k in keys}
        if legacy:
            sets.append(legacy)
        for clip_set in sets:
            for value in clip_set.get("assetPaths") or []:
                found.append((_authored(value), pointer, True))
            if clip_set.get("manifestAssetPath"):
                found.append((_authored(clip_set["manifestAssetPath"]), pointer, True))
            if clip_set.get("templateAssetPath"):
                found.append((_authored(clip_set["templateAssetPath"]).replace("#", "0"),
                              pointer, False))
    return found


def _authored(value: Any) -> str:
    return str(getattr(value, "path", value))


def _confine_asset(layer: Any, asset: str, pointer: str, allowed: Sequence[Path], file: str
                   ) -> str:
    """The anchored identifier of ``asset`` named in ``layer`` ("" when it names no file at
    all), or the coded refusal. ``allowed``: the file's folder, then the asset roots."""
    from pxr import Ar, Sdf

    def refuse(shown: str = asset) -> CapfitError:
        return CapfitError("IMPORT_REFERENCE_OUTSIDE_ROOTS", pointer, file, asset=shown,
                           folder=" or ".join(str(f) for f in allowed))

    if not asset.strip():
        return ""  # an internal reference (``</Prim>``): the same layer
    if asset.lstrip().startswith("`") or "\x00" in asset:
        raise refuse()  # an expression's value depends on variables: not confinable here
    anchored = str(Sdf.ComputeAssetPathRelativeToLayer(layer, asset))
    path_part, _args = Sdf.Layer.SplitIdentifier(anchored)
    outer, inner = (Ar.SplitPackageRelativePathOuter(path_part)
                    if Ar.IsPackageRelativePath(path_part) else (path_part, ""))
    if inner:
        parts = inner.replace("\\", "/").split("/")
        if inner.startswith("/") or ".." in parts:
            raise refuse()  # out of the package
    if outer.startswith("anon:"):
        raise refuse()  # an in-memory layer of this process, not a file of the asset
    resolved = str(Ar.GetResolver().Resolve(outer))
    if os.path.isabs(outer):
        # As written (anchored): inside the folder, whether or not the file exists, so the
        # answer tells nothing about files elsewhere.
        if not _inside(os.path.normpath(outer), allowed):
            raise refuse()
    elif not resolved:
        return ""  # a search path (or URI) that names no file anywhere: nothing is read
    # As resolved (search paths, symlinks): still inside.
    if resolved and not _inside(os.path.realpath(resolved), allowed):
        raise refuse()
    return anchored


def _inside(path: str, folders: Sequence[Path]) -> bool:
    return any(Path(path) == f or Path(path).is_relative_to(f) for f in folders)


def _tf_commentaries(err: BaseException) -> list[str]:
    return [str(getattr(a, "commentary", a)) for a in err.args]


def _usd_matrices(values: Any) -> FloatArray:
    """(m, 4, 4) column-vector float64 matrices from a ``VtMatrix4dArray`` (row-vector)."""
    arr = np.array(values, dtype=np.float64).reshape(-1, 4, 4)
    return np.ascontiguousarray(np.swapaxes(arr, -1, -2))


def _usd_matrix(value: Any) -> FloatArray:
    """(4, 4) column-vector matrix from a ``GfMatrix4d``."""
    return np.array(value, dtype=np.float64).reshape(4, 4).T.copy()


@dataclass
class _SkelCandidate:
    skeleton: Any  # UsdSkel.Skeleton
    root_path: str
    targets: list[Any]  # UsdSkel.SkinningQuery of Mesh prims
    points: int


class _UsdReader(ReaderContext):
    """One import: the stage, the chosen skeleton and the collected notes."""

    def __init__(self, path: Path, limits: Limits) -> None:
        super().__init__(str(path), limits)
        self.path = path

    # ---------------------------------------------------------------------------------------
    def read(self) -> Rig:
        from pxr import Usd, UsdGeom, UsdSkel

        # Every layer the stage will compose is confined and opened first, then the stage is
        # composed from those very layers under the same confined resolver context.
        confined = open_confined(self.path, self.limits.layer_roots)
        self.confined = confined
        stage = Usd.Stage.Open(confined.root, confined.context, Usd.Stage.LoadAll)
        if stage is None:  # usd-core raises for unreadable files; this is belt and braces
            raise self.fail("IMPORT_PARSE_FAILED", detail="usd-core could not open the stage")
        self.stage = stage
        self._check_used_layers()
        predicate = Usd.TraverseInstanceProxies()
        prims = list(Usd.PrimRange.Stage(stage, predicate))
        skeleton_prims = [p for p in prims if p.IsA(UsdSkel.Skeleton)]
        if not skeleton_prims:
            raise self.fail("SKIN_NO_SKELETON")
        cache = UsdSkel.Cache()
        self.cache = cache
        candidate = self._choose_skeleton(prims, skeleton_prims, cache, predicate)
        skel = candidate.skeleton
        skel_path = str(skel.GetPath())
        self.note("IMPORT_USD_SKELETON", skel_path, path=skel_path)
        self.note("IMPORT_USD_SKEL_ROOT", candidate.root_path, path=candidate.root_path)

        skeleton, new_index, tokens = self._read_skeleton(skel)
        meshes = self._read_meshes(candidate.targets, skeleton, new_index, tokens, skel_path)
        animations = self._read_animations(skel, skeleton, new_index, tokens)
        return Rig(
            skeleton=skeleton,
            meshes=meshes,
            animations=animations,
            up_axis=str(UsdGeom.GetStageUpAxis(stage)),
            meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
            source_path=self.file,
            source_format=self.path.suffix.lower().lstrip("."),
            source_app=self._source_app(),
            active_clip=self.bound_clip,
            notes=self.notes,
        )

    # ---------------------------------------------------------------------------------------
    def _check_used_layers(self) -> None:
        """Belt and braces: the stage composed no layer that :func:`open_confined` did not
        approve (it resolves as usd-core does; this catches a resolver that does not)."""
        for layer in self.stage.GetUsedLayers():
            if layer.anonymous or layer.identifier in self.confined.layers:
                continue
            raise CapfitError("IMPORT_REFERENCE_OUTSIDE_ROOTS", layer.identifier, self.file,
                              asset=layer.identifier, folder=str(self.confined.folder))

    def _source_app(self) -> str:
        layer = self.stage.GetRootLayer()
        data = dict(layer.customLayerData or {})
        for key in _CREATOR_KEYS:
            value = data.get(key)
            if isinstance(value, str) and value.strip():
                return value.strip()
        doc = (layer.documentation or "").strip()  # Blender writes "Blender v4.1.1" here
        return doc.splitlines()[0][:200] if doc else ""

    # ---------------------------------------------------------------------------------------
    def _choose_skeleton(self, prims: list[Any], skeleton_prims: list[Any], cache: Any,
                         predicate: Any) -> _SkelCandidate:
        """Populate UsdSkel for every SkelRoot and pick the skeleton with most bound points."""
        from pxr import UsdGeom, UsdSkel

        candidates: dict[str, _SkelCandidate] = {}
        bound_paths: set[str] = set()
        for prim in prims:
            if not prim.IsA(UsdSkel.Root):
                continue
            root = UsdSkel.Root(prim)
            cache.Populate(root, predicate)
            for binding in cache.ComputeSkelBindings(root, predicate):
                skel = binding.GetSkeleton()
                key = str(skel.GetPath())
                cand = candidates.setdefault(key, _SkelCandidate(skel, str(prim.GetPath()), [], 0))
                for query in binding.GetSkinningTargets():
                    target = query.GetPrim()
                    target_path = str(target.GetPath())
                    if target_path in bound_paths:
                        continue  # nested SkelRoots: the innermost binding was seen first
                    bound_paths.add(target_path)
                    if not target.IsA(UsdGeom.Mesh):
                        self.note("IMPORT_USD_SKINNED_NOT_MESH", target_path,
                                  type=str(target.GetTypeName()))
                        continue
                    cand.targets.append(query)
                    points = UsdGeom.Mesh(target).GetPointsAttr().Get()
                    cand.points += len(points) if points is not None else 0
        # Meshes UsdSkel did not bind: say why, and remember influence-carrying ones.
        no_relationship: list[str] = []
        for prim in prims:
            if not prim.IsA(UsdGeom.Mesh) or str(prim.GetPath()) in bound_paths:
                continue
            where = str(prim.GetPath())
            binding_api = UsdSkel.BindingAPI(prim)
            has_influences = binding_api.GetJointIndicesPrimvar().IsDefined()
            skel = binding_api.GetInheritedSkeleton()
            if has_influences and not skel:
                no_relationship.append(where)
                self.note("IMPORT_USD_NO_SKELETON_RELATIONSHIP", where)
            elif has_influences and not self._under_skel_root(prim):
                self.note("IMPORT_USD_NOT_UNDER_SKEL_ROOT", where)
            else:
                self.note("SKIN_UNUSED_MESH", where)
        with_meshes = [c for c in candidates.values() if c.targets]
        if not with_meshes:
            pointer = no_relationship[0] if no_relationship else str(skeleton_prims[0].GetPath())
            raise self.fail("SKIN_NO_SKINNED_MESH", pointer)
        # Stable choice: most bound points, then stage order.
        chosen = max(with_meshes, key=lambda c: c.points)
        for cand in with_meshes:
            if cand is chosen:
                continue
            other = str(cand.skeleton.GetPath())
            self.note("IMPORT_USD_SKELETON_LEFT_OUT", other, path=other, points=cand.points,
                      chosen=str(chosen.skeleton.GetPath()), chosen_points=chosen.points)
            for query in cand.targets:
                self.note("SKIN_UNUSED_MESH", str(query.GetPrim().GetPath()))
        return chosen

    @staticmethod
    def _under_skel_root(prim: Any) -> bool:
        from pxr import UsdSkel

        while prim and not prim.IsPseudoRoot():
            if prim.IsA(UsdSkel.Root):
                return True
            prim = prim.GetParent()
        return False

    # ---------------------------------------------------------------------------------------
    def _skeleton_world(self, time: Any) -> FloatArray:
        """(4, 4) skeleton prim local-to-world at ``time`` (column vectors)."""
        from pxr import UsdGeom

        value = UsdGeom.Xformable(self.skel_prim).ComputeLocalToWorldTransform(time)
        return _usd_matrix(value)

    def _read_skeleton(self, skel: Any) -> tuple[Skeleton, NDArray[np.int64], list[str]]:
        from pxr import Sdf, Usd, UsdSkel, Vt

        where = str(skel.GetPath())
        self.skel_prim = skel.GetPrim()
        earliest = Usd.TimeCode.EarliestTime()
        tokens = [str(t) for t in (skel.GetJointsAttr().Get() or [])]
        count = len(tokens)
        if count == 0:
            raise self.fail("SKIN_NO_SKELETON", where)
        self.limits.check("joint count", count, self.limits.max_joints, where, self.file)
        self._check_topology(tokens, where)
        topology = UsdSkel.Topology(Vt.TokenArray(tokens))
        parents = [int(p) for p in topology.GetParentIndices()]
        self.source_parents = np.array(parents, dtype=np.int64)

        names_attr = skel.GetJointNamesAttr()
        names = [str(n) for n in names_attr.Get()] if names_attr.HasAuthoredValue() else []
        if names and len(names) != count:
            self.note("IMPORT_USD_JOINT_NAMES_MISMATCH", where, names=len(names), count=count)
            names = []
        # Original names where authored, else the joint's own path element.
        names = [(names[j] if names and names[j] else Sdf.Path(t).name)
                 for j, t in enumerate(tokens)]

        query = self.cache.GetSkelQuery(skel)
        if not query:
            raise self.fail("SKIN_BAD_JOINT_TOPOLOGY", where,
                            detail="UsdSkel rejected the skeleton (see usd-core warnings)")
        self.skel_query = query
        skel_world = self._skeleton_world(earliest)
        self.skel_world_bind = skel_world

        bind_attr = skel.GetBindTransformsAttr().Get()
        bind: FloatArray | None = None
        if bind_attr is not None and len(bind_attr):
            if len(bind_attr) != count:
                raise self.fail("SKIN_BAD_JOINT_TOPOLOGY", where,
                                detail=f"bindTransforms has {len(bind_attr)} entries for "
                                       f"{count} joints")
            bind = skel_world @ _usd_matrices(query.GetJointWorldBindTransforms())
        rest_attr = skel.GetRestTransformsAttr().Get()
        if rest_attr is not None and len(rest_attr):
            if len(rest_attr) != count:
                raise self.fail("SKIN_BAD_JOINT_TOPOLOGY", where,
                                detail=f"restTransforms has {len(rest_attr)} entries for "
                                       f"{count} joints")
            rest = _usd_matrices(rest_attr)
        elif bind is not None:
            # No rest pose: UsdSkel itself falls back to the bind pose for unanimated joints.
            self.note("IMPORT_USD_NO_REST_TRANSFORMS", where)
            skel_bind = _usd_matrices(query.GetJointWorldBindTransforms())
            rest = skel_bind.copy()
            for j, p in enumerate(parents):
                if p >= 0:
                    rest[j] = tf.invert_affine(skel_bind[p]) @ skel_bind[j]
        else:
            raise self.fail("SKIN_BAD_BIND_TRANSFORM", where)
        roots = np.array([p < 0 for p in parents])
        self.rest_skel_local = rest.copy()  # skeleton-space locals, for animation fallback
        rest[roots] = skel_world @ rest[roots]
        if bind is None:
            self.note("SKIN_MISSING_BIND_TRANSFORM", where, count=count)
        skeleton, new_index, notes = build_skeleton(names, parents, rest, bind)
        self.notes.extend(notes)
        return skeleton, new_index, tokens

    def _check_topology(self, tokens: list[str], where: str) -> None:
        """Joints must be valid, unique paths listed parents-first with every parent listed.

        UsdSkel itself only requires parents-first: it attaches ``A/B/C`` to ``A`` when
        ``A/B`` is missing and makes ``B/C`` a root when ``B`` is missing. capfit rejects both,
        because the joint path no longer says where the joint hangs.
        """
        from pxr import Sdf

        seen: dict[str, int] = {}
        for j, token in enumerate(tokens):
            valid, why = Sdf.Path.IsValidPathString(token)
            if not valid or not Sdf.Path(token).IsPrimPath():
                raise self.fail("SKIN_BAD_JOINT_TOPOLOGY", where,
                                detail=f"joint {j} token '{token}' is not a prim path"
                                       + (f" ({why})" if why else ""))
            sdf_path = Sdf.Path(token)
            key = str(sdf_path)
            if key in seen:
                raise self.fail("SKIN_BAD_JOINT_TOPOLOGY", where,
                                detail=f"joint {j} '{token}' repeats joint {seen[key]}")
            seen[key] = j
        for j, token in enumerate(tokens):
            parent = str(Sdf.Path(token).GetParentPath())
            if parent in ("", ".", "/"):
                continue
            if parent not in seen:
                raise self.fail("SKIN_BAD_JOINT_TOPOLOGY", where,
                                detail=f"joint {j} '{token}' has no parent joint '{parent}'")
            if seen[parent] > j:
                raise self.fail("SKIN_BAD_JOINT_TOPOLOGY", where,
                                detail=f"joint {j} '{token}' comes before its parent "
                                       f"(joint {seen[parent]}); joints must be parents-first")

    # ---------------------------------------------------------------------------------------
    def _read_meshes(self, targets: list[Any], skeleton: Skeleton, new_index: NDArray[np.int64],
                     tokens: list[str], skel_path: str) -> list[Mesh]:
        from pxr import Usd, UsdGeom

        earliest = Usd.TimeCode.EarliestTime()
        token_index = {t: i for i, t in enumerate(tokens)}
        total = 0
        meshes: list[Mesh] = []
        used_names: set[str] = set()
        for query in targets:
            prim = query.GetPrim()
            where = str(prim.GetPath())
            geom = UsdGeom.Mesh(prim)
            points_value = geom.GetPointsAttr().Get(earliest)
            n = len(points_value) if points_value is not None else 0
            total += n
            self.limits.check("vertex count", total, self.limits.max_vertices, where, self.file)
            if n == 0:
                self.note("IMPORT_USD_MESH_NO_POINTS", where)
                continue
            points = np.array(points_value, dtype=np.float64).reshape(n, 3)
            if not np.isfinite(points).all():
                row = int(np.nonzero(~np.isfinite(points).all(axis=1))[0][0])
                raise self.fail("IMPORT_NON_FINITE", where, what=f"points (point {row})")
            counts = geom.GetFaceVertexCountsAttr().Get(earliest)
            indices = geom.GetFaceVertexIndicesAttr().Get(earliest)
            face_counts = np.array(counts if counts is not None else [], dtype=np.int32)
            face_indices = np.array(indices if indices is not None else [], dtype=np.int32)
            if int(face_counts.sum()) != len(face_indices) or (
                    len(face_indices) and (face_indices.min() < 0 or face_indices.max() >= n)):
                self.note("IMPORT_USD_INCONSISTENT_FACES", where)
                face_counts = np.zeros(0, dtype=np.int32)
                face_indices = np.zeros(0, dtype=np.int32)

            idx, wts, constant = self._influences(query, n, where)
            # Mesh influence indices address the mesh's skel:joints order when it has one.
            order = query.GetJointOrder() if query.GetJointMapper() is not None else None
            if order is not None:
                mesh_tokens = [str(t) for t in order]
                missing = [t for t in mesh_tokens if t not in token_index]
                if missing:
                    raise self.fail("IMPORT_BAD_REFERENCE", where,
                                    detail=f"skel:joints names '{missing[0]}', which is not a "
                                           f"joint of {skel_path}")
                to_source = np.array([token_index[t] for t in mesh_tokens], dtype=np.int64)
            else:
                to_source = np.arange(len(tokens), dtype=np.int64)
            bad = (wts != 0) & ((idx < 0) | (idx >= len(to_source)))
            if bad.any():
                v, c = (int(a[0]) for a in np.nonzero(bad))
                raise self.fail("SKIN_JOINT_INDEX_OUT_OF_RANGE", f"{where} vertex {v}",
                                index=int(idx[v, c]), count=len(to_source))
            safe = np.where((idx >= 0) & (idx < len(to_source)), idx, 0)
            joint_indices = new_index[to_source[safe]].astype(np.int32)
            joint_indices[wts == 0] = 0

            method = str(query.GetSkinningMethod())
            if method and method != "classicLinear":
                self.note("IMPORT_USD_SKINNING_METHOD", where, method=method)
            if query.HasBlendShapes():
                self.note("IMPORT_USD_BLEND_SHAPES_IGNORED", where)

            geom_bind = self.skel_world_bind @ _usd_matrix(query.GetGeomBindTransform(earliest))
            rigid_joint = None
            if constant:
                nonzero = np.unique(joint_indices[0][wts[0] != 0])
                if len(nonzero) == 1:
                    rigid_joint = int(nonzero[0])
            name = prim.GetName()
            if name in used_names:
                name = where.strip("/").replace("/", "_")
            used_names.add(name)
            meshes.append(Mesh(
                name=name,
                points=points,
                face_vertex_counts=face_counts,
                face_vertex_indices=face_indices,
                joint_indices=joint_indices,
                joint_weights=wts,
                geom_bind=geom_bind,
                rigid_joint=rigid_joint,
            ))
        if not meshes:
            raise self.fail("SKIN_NO_SKINNED_MESH", skel_path)
        return meshes

    def _influences(self, query: Any, n: int, where: str
                    ) -> tuple[NDArray[np.int64], FloatArray, bool]:
        """(n, k) source joint indices and weights of one skinning query; constant expanded."""
        from pxr import Usd

        earliest = Usd.TimeCode.EarliestTime()
        ji_pv, jw_pv = query.GetJointIndicesPrimvar(), query.GetJointWeightsPrimvar()
        if not ji_pv or not ji_pv.IsDefined() or not jw_pv or not jw_pv.IsDefined():
            raise self.fail("SKIN_INFLUENCE_SHAPE", where, shape="missing",
                            expected="primvars:skel:jointIndices and jointWeights")
        ji_value, jw_value = ji_pv.ComputeFlattened(earliest), jw_pv.ComputeFlattened(earliest)
        ji = np.array(ji_value if ji_value is not None else [], dtype=np.int64)
        jw = np.array(jw_value if jw_value is not None else [], dtype=np.float64)
        k_i, k_w = int(ji_pv.GetElementSize()), int(jw_pv.GetElementSize())
        interp_i, interp_w = str(ji_pv.GetInterpolation()), str(jw_pv.GetInterpolation())
        shape = f"jointIndices {len(ji)} (elementSize {k_i}, {interp_i}) / jointWeights " \
                f"{len(jw)} (elementSize {k_w}, {interp_w})"
        if k_i != k_w or k_i < 1:
            raise self.fail("SKIN_INFLUENCE_SHAPE", where, shape=shape,
                            expected="the same elementSize (>= 1) for both")
        if interp_i != interp_w or interp_i not in ("vertex", "constant"):
            raise self.fail("SKIN_INFLUENCE_SHAPE", where, shape=shape,
                            expected="the same interpolation, vertex or constant")
        constant = interp_i == "constant"
        rows = 1 if constant else n
        if len(ji) != rows * k_i or len(jw) != rows * k_i:
            raise self.fail("SKIN_INFLUENCE_SHAPE", where, shape=shape,
                            expected=f"{rows * k_i} values each ({rows} x elementSize {k_i})")
        if not np.isfinite(jw).all():
            raise self.fail("IMPORT_NON_FINITE", where, what="skin weights")
        idx, wts = ji.reshape(rows, k_i), jw.reshape(rows, k_i)
        if constant:
            idx, wts = np.repeat(idx, n, axis=0), np.repeat(wts, n, axis=0)
        return idx, wts, constant

    # ---------------------------------------------------------------------------------------
    def _read_animations(self, skel: Any, skeleton: Skeleton, new_index: NDArray[np.int64],
                         tokens: list[str]) -> list[Animation]:
        """The bound clip first, then other SkelAnimation prims and animation variants."""
        from pxr import Usd, UsdSkel

        self.sample_budget = self.limits.max_animation_samples
        self.bound_clip: str | None = None  # the file's active clip (Rig.active_clip)
        clips: list[Animation] = []
        sampled: set[str] = set()
        token_index = {t: i for i, t in enumerate(tokens)}
        bound = self.skel_query.GetAnimQuery()
        if bound:
            anim_prim = bound.GetPrim()
            clip = self._sample_clip(bound, anim_prim, new_index, token_index, use_skel_query=True)
            if clip is not None:
                clips.append(clip)
                self.bound_clip = clip.name
                sampled.add(str(anim_prim.GetPath()))
                self.note("IMPORT_USD_ANIMATION_SOURCE", str(anim_prim.GetPath()),
                          path=str(anim_prim.GetPath()))
        for prim in Usd.PrimRange.Stage(self.stage, Usd.TraverseInstanceProxies()):
            if not prim.IsA(UsdSkel.Animation) or str(prim.GetPath()) in sampled:
                continue
            query = self.cache.GetAnimQuery(UsdSkel.Animation(prim))
            if not query:
                continue
            clip = self._sample_clip(query, prim, new_index, token_index, use_skel_query=False)
            if clip is not None:
                sampled.add(str(prim.GetPath()))
                self._add_unique(clips, clip)
        self._variant_clips(skel, clips, new_index, token_index)
        return clips

    def _variant_clips(self, skel: Any, clips: list[Animation], new_index: NDArray[np.int64],
                       token_index: dict[str, int]) -> None:
        """Clips selected by the other variants of variant sets on the skeleton or its ancestors.

        Each variant is selected in the session layer (the file is not touched), the skeleton's
        bound animation is re-resolved and sampled; clips equal to one already read are dropped.
        Runs last: switching variants recomposes the stage under the prims read before.
        """
        from pxr import Usd, UsdSkel

        skel_path = skel.GetPath()
        owners = []
        prim = self.skel_prim
        while prim and not prim.IsPseudoRoot():
            if prim.GetVariantSets().GetNames():
                owners.append(prim.GetPath())
            prim = prim.GetParent()
        if not owners:
            return
        session = self.stage.GetSessionLayer()
        with Usd.EditContext(self.stage, session):
            for owner_path in owners:
                owner = self.stage.GetPrimAtPath(owner_path)
                for set_name in owner.GetVariantSets().GetNames():
                    vset = owner.GetVariantSets().GetVariantSet(set_name)
                    current = vset.GetVariantSelection()
                    for variant in vset.GetVariantNames():
                        if variant == current:
                            continue
                        vset.SetVariantSelection(variant)
                        skel_prim = self.stage.GetPrimAtPath(skel_path)
                        query = UsdSkel.Cache().GetSkelQuery(UsdSkel.Skeleton(skel_prim)) \
                            if skel_prim and skel_prim.IsA(UsdSkel.Skeleton) else None
                        anim = query.GetAnimQuery() if query else None
                        if anim:
                            self.skel_prim = skel_prim
                            clip = self._sample_clip(anim, anim.GetPrim(), new_index,
                                                     token_index, use_skel_query=False,
                                                     name=f"{set_name}={variant}")
                            if clip is not None:
                                self._add_unique(clips, clip)
                    # Back to the file's own selection before the next set.
                    owner = self.stage.GetPrimAtPath(owner_path)
                    owner.GetVariantSets().GetVariantSet(set_name).SetVariantSelection(current)
        session.Clear()
        self.skel_prim = self.stage.GetPrimAtPath(skel_path)

    @staticmethod
    def _add_unique(clips: list[Animation], clip: Animation) -> None:
        for other in clips:
            if (other.translations.shape == clip.translations.shape
                    and other.start_frame == clip.start_frame
                    and np.allclose(other.translations, clip.translations)
                    and np.allclose(other.rotations, clip.rotations)
                    and np.allclose(other.scales, clip.scales)):
                return
        clips.append(clip)

    def _time_codes(self, query: Any) -> list[float]:
        """Every integer time code of the animation's sampled range.

        An animation without time samples is one pose: one frame at the stage's start.
        """
        samples = [float(t) for t in query.GetJointTransformTimeSamples()]
        if samples:
            start, end = math.floor(min(samples)), math.ceil(max(samples))
        else:
            start = end = math.floor(self.stage.GetStartTimeCode()) \
                if self.stage.HasAuthoredTimeCodeRange() else 0
        return [float(t) for t in range(int(start), int(end) + 1)]

    def _sample_clip(self, query: Any, anim_prim: Any, new_index: NDArray[np.int64],
                     token_index: dict[str, int], use_skel_query: bool,
                     name: str | None = None) -> Animation | None:
        """Sample one SkelAnimation at every time code into per-joint local TRS.

        Joints the animation does not name hold their rest transform. Root joints get the
        skeleton prim's world transform at each time folded in (rig space = stage world).
        """
        from pxr import Usd

        where = str(anim_prim.GetPath())
        anim_tokens = [str(t) for t in query.GetJointOrder()]
        missing = [t for t in anim_tokens if t not in token_index]
        if not anim_tokens or missing:
            self.note("IMPORT_USD_ANIMATION_JOINTS_MISMATCH", where,
                      missing=f" ('{missing[0]}')" if missing else "")
            return None
        anim_to_source = np.array([token_index[t] for t in anim_tokens], dtype=np.int64)
        times = self._time_codes(query)
        count = len(token_index)
        samples = len(times) * count
        if samples > self.sample_budget:
            raise self.fail("IMPORT_LIMIT_EXCEEDED", where, what="animation samples",
                            value=self.limits.max_animation_samples - self.sample_budget + samples,
                            limit=self.limits.max_animation_samples)
        self.sample_budget -= samples
        local = np.zeros((len(times), count, 4, 4))
        roots = self.source_parents < 0
        for f, t in enumerate(times):
            code = Usd.TimeCode(t)
            if use_skel_query:
                # SkeletonQuery maps the animation onto skeleton order, rest pose elsewhere.
                local[f] = _usd_matrices(self.skel_query.ComputeJointLocalTransforms(code))
            else:
                local[f] = self.rest_skel_local
                local[f, anim_to_source] = _usd_matrices(query.ComputeJointLocalTransforms(code))
            local[f, roots] = self._skeleton_world(code) @ local[f, roots]
        local = local[:, np.argsort(new_index)]  # source order -> skeleton order
        translations, rotations, scales = tf.decompose_trs(local)
        error = float(np.abs(tf.compose_trs(translations, rotations, scales) - local).max())
        if error > 1e-6 * max(1.0, float(np.abs(local[..., :3, 3]).max())):
            self.note("IMPORT_USD_JOINT_SHEAR", where, error=f"{error:.3g}")
        return Animation(
            name=name or anim_prim.GetName(),
            fps=float(self.stage.GetTimeCodesPerSecond()),
            start_frame=times[0],
            translations=translations,
            rotations=rotations,
            scales=scales,
        )
