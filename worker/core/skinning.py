"""Linear blend skinning (the reference the USD round trip is checked against)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.rig import Mesh, Skeleton


def skinning_matrices(skeleton: Skeleton, joint_world: NDArray[np.floating]) -> NDArray[np.float64]:
    """(j, 4, 4) ``joint_world @ inverse(bind_world)`` per joint."""
    return np.asarray(joint_world, dtype=np.float64) @ tf.invert_affine(skeleton.bind_world)


def skin_points(mesh: Mesh, skeleton: Skeleton, joint_world: NDArray[np.floating]
                ) -> NDArray[np.float64]:
    """Skinned rig-space points of ``mesh`` for one pose.

    Parameters
    ----------
    mesh : Mesh
    skeleton : Skeleton
    joint_world : (j, 4, 4) float
        Joint-to-rig-space transforms of the pose.

    Returns
    -------
    points : (n, 3) float64
    """
    skin = skinning_matrices(skeleton, joint_world)
    bind_pts = mesh.bind_points()
    homog = np.concatenate([bind_pts, np.ones((len(bind_pts), 1))], axis=1)
    # Blend the matrices first (n, 3, 4), then apply: k matmuls of (n,3,4) instead of k full skins.
    blended = np.einsum("nk,nkij->nij", mesh.joint_weights, skin[mesh.joint_indices][:, :, :3, :])
    return np.einsum("nij,nj->ni", blended, homog)
