"""Building the :class:`~worker.core.rig.Rig` of a parsed glTF document, phase by phase.

The phases run in this order, each taking what the earlier ones returned:

1. :func:`~worker.exchange.gltf.skeleton.read_node_tree`: hierarchy and rest transforms;
2. :func:`~worker.exchange.gltf.skeleton.read_skins`: joints and inverse bind matrices;
3. :func:`~worker.exchange.gltf.skeleton.build_joints`: the skeleton and the bind pose;
4. :class:`~worker.exchange.gltf.meshes.MeshReader`: the meshes bound to it;
5. :class:`~worker.exchange.gltf.animations.AnimationReader`: the clips, resampled.
"""

from __future__ import annotations

import numpy as np

from worker.core.rig import Rig
from worker.exchange.gltf.animations import AnimationReader
from worker.exchange.gltf.document import GltfDocument, NoteLog
from worker.exchange.gltf.meshes import MeshReader
from worker.exchange.gltf.skeleton import build_joints, read_node_tree, read_skins
from worker.issues import CapfitError


def rig_from_document(document: GltfDocument, file: str = "") -> Rig:
    """Build the (not yet validated) :class:`Rig` of a parsed document.

    No safety net: any exception that is not a :class:`CapfitError` is a bug here (the
    robustness tests call this directly).

    Parameters
    ----------
    document : GltfDocument
    file : str
        Named in the rig's notes and as its ``source_path``.
    """
    with np.errstate(all="ignore"):  # non-finite results are checked, not warned about
        notes = NoteLog(file)
        tree = read_node_tree(document)
        skins = read_skins(document, tree)
        if not skins:
            raise CapfitError("SKIN_NO_SKELETON", "/skins")
        joints = build_joints(document, tree, skins, notes)
        meshes = MeshReader(document, tree, skins, joints, notes).read()
        animations = AnimationReader(document, tree, joints, notes).read()
        return Rig(skeleton=joints.skeleton, meshes=meshes, animations=animations, up_axis="Y",
                   meters_per_unit=1.0, source_path=file,
                   source_format="glb" if document.binary else "gltf",
                   source_app=document.generator, notes=notes.issues)
