"""The animation phase of the import: every clip resampled to joint TRS at a fixed rate.

Runs last: it samples the nodes that feed the skeleton's joints (the joints and their roots'
ancestors), so it needs the node tree and the skeleton (:mod:`worker.exchange.gltf.sampling`
does the evaluation).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.rig import Animation
from worker.exchange.gltf.document import (
    FLOAT,
    GltfDocument,
    NoteLog,
    array_of,
    as_object,
    parse_error,
    pointer,
    pointer_join,
    ref_of,
    str_of,
)
from worker.exchange.gltf.sampling import choose_fps, sample_channels
from worker.exchange.gltf.skeleton import JointMap, NodeTree

FloatArray = NDArray[np.float64]
Channels = dict[tuple[int, str], tuple[FloatArray, FloatArray, str]]
"""``(node, path) -> (key times (k,), values (k, c) or (3k, c), interpolation)``."""

SAMPLE_CHUNK = 4096  # frames sampled at once


class AnimationReader:
    """Reads and resamples every animation of the file (:meth:`read`, once).

    Parameters
    ----------
    document : GltfDocument
    tree : NodeTree
    joints : JointMap
    notes : NoteLog
        Where survivable findings go.
    """

    def __init__(self, document: GltfDocument, tree: NodeTree, joints: JointMap,
                 notes: NoteLog) -> None:
        self.doc = document
        self.tree = tree
        self.joints = joints
        self.notes = notes
        self.limits = document.limits
        skeleton = joints.skeleton
        roots = [k for k in range(skeleton.joint_count) if skeleton.parents[k] < 0]
        # Nodes whose transform feeds a joint: the joints and their roots' ancestors.
        self.sampled_nodes = set(joints.nodes)
        for k in roots:
            self.sampled_nodes.update(tree.ancestors(joints.by_index[k]))

    def read(self) -> list[Animation]:
        animations: list[Animation] = []
        budget = self.limits.max_animation_samples
        used_names: set[str] = set()
        for a, value in enumerate(self.doc.items("animations")):
            anim = self._read_animation(a, as_object(value, pointer("animations", a)), budget)
            if anim is None:
                continue
            budget -= anim.frame_count * len(self.sampled_nodes)
            name, k = anim.name, 1
            while anim.name in used_names:
                anim.name = f"{name}_{k}"
                k += 1
            used_names.add(anim.name)
            animations.append(anim)
        return animations

    def _read_animation(self, a: int, anim: dict[str, Any], budget: int) -> Animation | None:
        aptr = pointer("animations", a)
        samplers = array_of(anim, "samplers", aptr, required=True)
        channels: Channels = {}
        accessors = len(self.doc.items("accessors"))
        key_times: dict[int, FloatArray] = {}
        for c, value in enumerate(array_of(anim, "channels", aptr, required=True)):
            cptr = pointer_join(aptr, "channels", c)
            channel = as_object(value, cptr)
            target = as_object(channel.get("target"), pointer_join(cptr, "target"))
            sampler_index = ref_of(channel, "sampler", cptr, len(samplers), "sampler")
            assert sampler_index is not None
            path = target.get("path")
            tptr = pointer_join(cptr, "target")
            if path == "weights":
                self.notes.note("IMPORT_GLTF_MORPH_WEIGHTS_IGNORED", "/animations")
                continue
            if path not in ("translation", "rotation", "scale"):
                self.notes.note("IMPORT_GLTF_CHANNEL_PATH_UNKNOWN", pointer_join(tptr, "path"),
                                key=f"path:{path!r:.30}", path=f"{path!r:.30}")
                continue
            node = ref_of(target, "node", tptr, self.tree.count, "node", required=False)
            if node is None or node not in self.sampled_nodes:
                continue
            sptr = pointer_join(aptr, "samplers", sampler_index)
            sampler = as_object(samplers[sampler_index], sptr)
            interpolation = sampler.get("interpolation", "LINEAR")
            if interpolation not in ("LINEAR", "STEP", "CUBICSPLINE"):
                raise parse_error(pointer_join(sptr, "interpolation"),
                                  f"interpolation {interpolation!r:.30} is unknown")
            in_index = ref_of(sampler, "input", sptr, accessors, "accessor")
            out_index = ref_of(sampler, "output", sptr, accessors, "accessor")
            assert in_index is not None and out_index is not None
            times = key_times.get(in_index)
            if times is None:  # one array per accessor: sample_channels groups by it
                times = self.doc.floats(in_index, pointer_join(sptr, "input"), ("SCALAR",),
                                        (FLOAT,))[:, 0]
                if len(times) > 1 and (np.diff(times) < 0).any():
                    raise parse_error(pointer_join(sptr, "input"),
                                      f"accessor {in_index}: key times decrease")
                key_times[in_index] = times
            kind = "VEC4" if path == "rotation" else "VEC3"
            ctypes = (FLOAT, 5120, 5121, 5122, 5123) if path == "rotation" else (FLOAT,)
            values = self.doc.floats(out_index, pointer_join(sptr, "output"), (kind,), ctypes,
                                     require_normalized=True)
            expected = len(times) * (3 if interpolation == "CUBICSPLINE" else 1)
            if len(values) != expected:
                raise parse_error(pointer_join(sptr, "output"),
                                  f"accessor {out_index} has {len(values)} values, "
                                  f"{interpolation} with {len(times)} keys needs {expected}")
            channels[(node, path)] = (times, values, interpolation)
        name = str_of(anim, "name") or f"animation_{a}"
        if not channels:
            self.notes.note("IMPORT_GLTF_ANIMATION_UNUSED", aptr, name=repr(name))
            return None
        all_times = np.concatenate([t for t, _v, _i in channels.values()])
        fps, start_frame = choose_fps(all_times)
        t_min, t_max = float(all_times.min()), float(all_times.max())
        frames = math.ceil((t_max - t_min) * fps - 1e-3) + 1
        frames = max(frames, 1)
        self.limits.check("animation samples (frames x nodes)", frames * len(self.sampled_nodes),
                          budget, pointer=aptr)
        at = start_frame / fps + np.arange(frames) / fps
        return self._sample_animation(name, fps, start_frame, at, channels)

    def _sample_animation(self, name: str, fps: float, start_frame: float, at: FloatArray,
                          channels: Channels
                          ) -> Animation:
        frames = len(at)
        count = self.joints.skeleton.joint_count
        translations = np.zeros((frames, count, 3))
        rotations = np.zeros((frames, count, 4))
        scales = np.zeros((frames, count, 3))
        # Chunks of frames bound the (frames, 4, 4) temporaries of the root folding: a tiny
        # file may declare a very long clip, up to the sample limit.
        for first in range(0, frames, SAMPLE_CHUNK):
            part = slice(first, min(frames, first + SAMPLE_CHUNK))
            self._sample_frames(at[part], channels, translations[part], rotations[part],
                                scales[part])
        rotations = tf.continuous_quaternions(rotations)
        return Animation(name=name, fps=fps, start_frame=start_frame, translations=translations,
                         rotations=rotations, scales=scales)

    def _sample_frames(self, at: FloatArray,
                       channels: Channels,
                       translations: FloatArray, rotations: FloatArray, scales: FloatArray
                       ) -> None:
        """Fill ``(len(at), j, c)`` views of one chunk of frames."""
        frames = len(at)
        animated = {node for node, _path in channels}
        sampled = sample_channels(channels, at)

        def trs(node: int) -> tuple[FloatArray, FloatArray, FloatArray]:
            out = []
            for path, base in (("translation", self.tree.base_t), ("rotation", self.tree.base_r),
                               ("scale", self.tree.base_s)):
                if (node, path) in sampled:
                    out.append(sampled[(node, path)])
                else:
                    out.append(np.broadcast_to(base[node], (frames, base.shape[1])))
            return out[0], out[1], out[2]

        for k in range(self.joints.skeleton.joint_count):
            node = self.joints.by_index[k]
            t, r, s = trs(node)
            if self.joints.skeleton.parents[k] < 0:
                # Fold the non-joint ancestors (possibly animated) into the root's local TRS.
                above = np.eye(4)
                for anc in reversed(self.tree.ancestors(node)):
                    m = tf.compose_trs(*trs(anc)) if anc in animated else self.tree.local[anc]
                    above = above @ m
                local = tf.compose_trs(t, r, s) if node in animated else self.tree.local[node]
                world = np.broadcast_to(above @ local, (frames, 4, 4))
                t, r, s = tf.decompose_trs(world)
                self._check_shear(world, node)
            elif self.tree.has_matrix[node] and node not in animated:
                self._check_shear(self.tree.local[node], node)
            translations[:, k], rotations[:, k], scales[:, k] = t, r, s

    def _check_shear(self, matrices: FloatArray, node: int) -> None:
        m = np.asarray(matrices)
        back = tf.compose_trs(*tf.decompose_trs(m))
        scale = max(1e-12, float(np.abs(m[..., :3, :3]).max()))
        if float(np.abs(back - m).max()) > 1e-5 * scale:
            self.notes.note("IMPORT_GLTF_JOINT_SHEAR", pointer("nodes", node), key="shear")
