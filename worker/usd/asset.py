"""Write a fitted asset folder: root layer + rig layer + colliders layer (+ baked clips).

``<dir>/<asset>.usda`` is the root layer: stage metadata, default prim, and sublayers
``colliders.usda`` (stronger) over ``rig.usdc``, so pipelines can take the rig, the colliders
or both. ``colliders.usda`` also time-samples every collider's transform over the default clip
(the rig's first; :func:`worker.usd.colliders.author_baked_transforms`), so readers that ignore
UsdSkel rigid bindings (Blender, physics engines driving kinematic bodies) see the colliders
follow; UsdSkel-aware readers replace that transform by the skinned one, which is the same.
``--bake`` adds ``baked/<clip>.usda`` per clip and sublayers the default clip's on top.
``--physics ragdoll`` adds ``ragdoll.usda`` (dynamic bodies and joints under
``<SkelRoot>/Ragdoll``, :mod:`worker.usd.ragdoll`), sublayered over ``colliders.usda``.
The caller writes into a temporary folder and renames it into place.

The text layers written (colliders, baked clips, ragdoll) stay open under their file paths
for as long as the returned :class:`AssetLayers` lives (``AssetLayers.open_layers``): a stage
opened on the root layer meanwhile (the validation, the ragdoll's authoring stage) composes
those very layers instead of parsing the bytes just exported from them again (3 MB of
``colliders.usda`` text for a 20 s clip: tens of ms to parse).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pxr import Sdf, Usd

from worker.core.fitting import CapsuleFit
from worker.core.precision import stored_animations
from worker.core.rig import Rig
from worker.issues import CapfitError, Issue
from worker.usd import specs
from worker.usd.colliders import ColliderPrim, author_baked_transforms, author_colliders
from worker.usd.names import valid_prim_name
from worker.usd.skel import RigPrims, author_rig, export_atomically, set_layer_metadata

RIG_LAYER = "rig.usdc"
COLLIDERS_LAYER = "colliders.usda"
BAKED_FOLDER = "baked"
RAGDOLL_LAYER = "ragdoll.usda"


@dataclass
class AssetLayers:
    """The layers :func:`write_asset` wrote and the prims in them; keep it alive while stages
    opened on the root layer should reuse the open text layers (module docstring)."""

    root_layer: Path
    rig_layer: Path
    colliders_layer: Path
    baked_layers: dict[str, Path] = field(default_factory=dict)
    colliders: list[ColliderPrim] = field(default_factory=list)
    prims: RigPrims | None = None
    ragdoll_layer: Path | None = None
    issues: list[Issue] = field(default_factory=list)
    """Findings while writing (the ragdoll's summary, free bodies)."""
    open_layers: list[Sdf.Layer] = field(default_factory=list, repr=False)
    """The exported text layers, open under their files' paths while this object lives, so
    stages opened on the asset meanwhile use them rather than parse the files again."""


def _layer_for(path: Path) -> Sdf.Layer:
    """An empty in-memory layer whose identifier is ``path`` (the file it will be exported to):
    once the file exists, stages that reach ``path`` find this layer open and compose it
    without reading the file. A layer already open under that path (an earlier write into the
    same folder whose layers are still held) is emptied and reused: the file is being
    replaced, and whoever holds that layer then sees what the new file says, not the old."""
    identifier = str(path.absolute())
    layer = Sdf.Layer.Find(identifier)
    if layer is not None:
        layer.Clear()
        return layer
    return Sdf.Layer.New(Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".")), identifier)


def _text_layer(path: Path, rig: Rig, prims: RigPrims, named: bool = False) -> Sdf.Layer:
    """An in-memory layer with the stage metadata and an ``over`` of ``<SkelRoot>`` (each layer
    of the asset carries the metadata, so any one of them opened alone still has the right
    units and rate); ``named``: identified by ``path`` (:func:`_layer_for`), else anonymous."""
    layer = _layer_for(path) if named else Sdf.Layer.CreateAnonymous(path.name)
    with Sdf.ChangeBlock():
        specs.over(layer, prims.skel_root)
        set_layer_metadata(layer, rig, prims.skel_root.name)
    return layer


def _sublayer_stage(path: Path, rig: Rig, prims: RigPrims) -> tuple[Usd.Stage, Sdf.Layer]:
    """A stage on a named :func:`_text_layer`, for authoring through the Usd API."""
    layer = _text_layer(path, rig, prims, named=True)
    return Usd.Stage.Open(layer), layer


def write_asset(folder: Path, rig: Rig, fits: Sequence[CapsuleFit], asset_name: str,
                bake: bool = False, kinematic: bool = True, ragdoll: bool = False) -> AssetLayers:
    """Write the layers into ``folder`` (which must exist and be private to this call)."""
    asset = valid_prim_name(asset_name, "Asset")
    root_path = folder / f"{asset}.usda"
    rig_path = folder / RIG_LAYER
    colliders_path = folder / COLLIDERS_LAYER

    rig_stage = Usd.Stage.CreateInMemory()
    prims = author_rig(rig_stage, rig, asset)
    export_atomically(rig_stage.GetRootLayer(), rig_path)

    # The text layers are authored at the Sdf level (no stage composes them meanwhile).
    col_layer = _text_layer(colliders_path, rig, prims, named=True)
    colliders = author_colliders(col_layer, rig, prims, fits, kinematic=kinematic)
    stored = stored_animations(rig) if rig.animations and colliders else []
    if stored:
        author_baked_transforms(col_layer, rig.skeleton, prims, colliders, stored[0])
    export_atomically(col_layer, colliders_path)
    written = [col_layer]

    baked: dict[str, Path] = {}
    if bake and stored:
        for index, (clip, clip_path) in enumerate(prims.animations.items()):
            path = folder / BAKED_FOLDER / f"{clip_path.name}.usda"
            layer = _text_layer(path, rig, prims, named=True)
            author_baked_transforms(layer, rig.skeleton, prims, colliders, stored[index])
            export_atomically(layer, path)
            written.append(layer)
            baked[clip] = path

    ragdoll_path: Path | None = None
    found: list[Issue] = []
    if ragdoll and fits:
        # Only with --physics ragdoll: the body and joint planner is a large module.
        from worker.usd.ragdoll import author_ragdoll

        ragdoll_path = folder / RAGDOLL_LAYER
        rd_stage, rd_layer = _sublayer_stage(ragdoll_path, rig, prims)
        rd_layer.subLayerPaths = [str(colliders_path), str(rig_path)]
        hit_boxes = colliders[0].path.GetParentPath() if colliders else None
        found += author_ragdoll(rd_stage, rig, prims, fits, hit_boxes).issues
        rd_layer.subLayerPaths = []
        export_atomically(rd_layer, ragdoll_path)
        written.append(rd_layer)

    sublayers = [f"./{COLLIDERS_LAYER}", f"./{RIG_LAYER}"]
    if ragdoll_path is not None:
        sublayers.insert(0, f"./{RAGDOLL_LAYER}")
    if baked:
        default_clip = next(iter(baked.values()))
        sublayers.insert(0, f"./{BAKED_FOLDER}/{default_clip.name}")
    root_layer = _text_layer(root_path, rig, prims)
    root_layer.subLayerPaths = sublayers
    root_layer.documentation = (
        f"capfit asset {asset}: colliders.usda (UsdPhysics capsule colliders bound to joints) "
        f"over rig.usdc (UsdSkel rig converted from {Path(rig.source_path).name}).")
    export_atomically(root_layer, root_path)
    if not root_path.exists():
        raise CapfitError("USD_WRITE_FAILED", file=str(root_path), path=str(root_path),
                          detail="root layer missing after export")
    return AssetLayers(root_path, rig_path, colliders_path, baked, colliders, prims,
                       ragdoll_path, found, written)
