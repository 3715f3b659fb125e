"""Animation sampling: the frame rate a clip is resampled at and glTF sampler evaluation.

LINEAR, STEP and CUBICSPLINE samplers (glTF 2.0 Appendix C) evaluated at the frames of a fixed
rate, every key on a frame where a rate in :data:`CANDIDATE_FPS` allows it. Pure numpy.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

CANDIDATE_FPS = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 90.0, 100.0, 120.0)
MIN_FPS, MAX_FPS = 24.0, 120.0


def choose_fps(times: FloatArray) -> tuple[float, float]:
    """Frame rate and start frame for resampling a clip whose keys are at ``times`` seconds.

    The lowest of :data:`CANDIDATE_FPS` whose frame grid holds every key time, the grid
    anchored at time 0 (integer start frame) or else at the first key; otherwise the finest
    key spacing rounded up, clamped to 24..120 fps, anchored at the first key.

    Parameters
    ----------
    times : (k,) float
        All key times of the clip (any order).

    Returns
    -------
    fps : float
    start_frame : float
        ``times.min() * fps`` (rounded to an integer when the grid is anchored at 0).
    """
    t = np.unique(np.asarray(times, dtype=np.float64))
    t0 = float(t[0])
    for fps in CANDIDATE_FPS:
        # Tolerance: 1e-3 frames plus float32 rounding of the stored times.
        tol = 1e-3 + fps * np.abs(t) * 4 * np.finfo(np.float32).eps
        frames = t * fps
        if (np.abs(frames - np.round(frames)) <= tol).all():
            return fps, float(round(t0 * fps))
        rel = (t - t0) * fps
        if (np.abs(rel - np.round(rel)) <= tol).all():
            # float32 times: 1/30 s is stored as 0.033333335; 1e-4 frames is far below that.
            return fps, round(t0 * fps, 4)
    spacing = float(np.diff(t).min()) if len(t) > 1 else 1.0 / 30.0
    finest = 1.0 / spacing if spacing > 1.0 / MAX_FPS else MAX_FPS
    fps = float(min(MAX_FPS, max(MIN_FPS, math.ceil(finest - 1e-6))))
    return fps, t0 * fps


def _slerp(q0: FloatArray, q1: FloatArray, s: FloatArray) -> FloatArray:
    """Shortest-path slerp of ``(m, 4)`` quaternions at fractions ``(m,)``."""
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    return _normalize_quats(w0[:, None] * q0 + w1[:, None] * q1)


def _normalize_quats(q: FloatArray) -> FloatArray:
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    return q / np.where(norm > 0, norm, 1.0)


def _key_weights(times: FloatArray, at: FloatArray
                 ) -> tuple[NDArray[np.intp], NDArray[np.bool_], NDArray[np.bool_], FloatArray,
                            FloatArray]:
    """Where sample times fall between key times (at least two keys).

    Returns
    -------
    k : (n,) int
        The key at or before each sample (clipped to the last interval).
    before, after : (n,) bool
        Samples before the first key / at or after the last one (end values held).
    s : (n,) float64
        The fraction of the interval ``k -> k + 1`` elapsed, in 0..1.
    span : (n,) float64
        The interval's length.
    """
    count = len(times)
    k = np.searchsorted(times, at, side="right") - 1
    before, after = k < 0, k >= count - 1
    k = np.clip(k, 0, count - 2)
    t0, t1 = times[k], times[k + 1]
    span = t1 - t0
    s = np.clip((at - t0) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    return k, before, after, s, span


def sample_channel(times: FloatArray, values: FloatArray, interpolation: str, path: str,
                   at: FloatArray) -> FloatArray:
    """Evaluate one glTF animation sampler at times ``at``.

    Parameters
    ----------
    times : (k,) float64
        Key times, non-decreasing.
    values : (k, c) or, for CUBICSPLINE, (3k, c) float64
        Key values (CUBICSPLINE: in-tangent, value, out-tangent per key).
    interpolation : {"LINEAR", "STEP", "CUBICSPLINE"}
    path : {"translation", "rotation", "scale"}
        Rotations are slerped (LINEAR) or renormalized (CUBICSPLINE).
    at : (n,) float64
        Sample times; before the first / after the last key the end values are held.

    Returns
    -------
    samples : (n, c) float64
    """
    count = len(times)
    if interpolation == "CUBICSPLINE":
        triples = values.reshape(count, 3, values.shape[1])
        in_tan, vals, out_tan = triples[:, 0], triples[:, 1], triples[:, 2]
    else:
        vals = values
    if path == "rotation" and interpolation != "CUBICSPLINE":
        # Cubic rotations are evaluated on the raw values and tangents, then normalized
        # (glTF 2.0 Appendix C); the others use unit keys.
        vals = _normalize_quats(vals)
    if count == 1:
        return _normalize_quats(vals[:1].repeat(len(at), axis=0)) if path == "rotation" \
            else vals[:1].repeat(len(at), axis=0)
    k, before, after, s, span = _key_weights(times, at)
    v0, v1 = vals[k], vals[k + 1]
    if interpolation == "STEP":
        out = v0.copy()
    elif interpolation == "CUBICSPLINE":
        s2, s3 = s * s, s * s * s
        h00 = (2 * s3 - 3 * s2 + 1)[:, None]
        h10 = ((s3 - 2 * s2 + s) * span)[:, None]
        h01 = (-2 * s3 + 3 * s2)[:, None]
        h11 = ((s3 - s2) * span)[:, None]
        out = h00 * v0 + h10 * out_tan[k] + h01 * v1 + h11 * in_tan[k + 1]
        if path == "rotation":
            out = _normalize_quats(out)
    elif path == "rotation":
        out = _slerp(v0, v1, s)
    else:
        out = v0 + s[:, None] * (v1 - v0)
    ends = _normalize_quats(vals[[0, -1]]) if path == "rotation" else vals[[0, -1]]
    out[before] = ends[0]
    out[after] = ends[1]
    return out


def sample_channels(channels: dict[tuple[int, str], tuple[FloatArray, FloatArray, str]],
                    at: FloatArray) -> dict[tuple[int, str], FloatArray]:
    """Evaluate every channel at times ``at``, the LINEAR ones that share key times at once.

    Exporters key every channel of a clip on one time accessor (Mixamo: 3 channels x 65
    joints), so the key search, the fractions and the interpolation run once per group of
    channels with the same key times and path instead of once per channel. Each sample is
    computed by the same row-wise operations as :func:`sample_channel`, so the results are
    the same bit for bit.

    Parameters
    ----------
    channels : dict
        ``(node, path) -> (times (k,), values (k, c), interpolation)``.
    at : (n,) float64
        Sample times.

    Returns
    -------
    dict
        ``(node, path) -> (n, c) float64`` samples.
    """
    out: dict[tuple[int, str], FloatArray] = {}
    groups: dict[tuple[int, str], list[tuple[int, str]]] = {}
    by_times: dict[int, FloatArray] = {}
    for key, (times, values, interpolation) in channels.items():
        if interpolation != "LINEAR" or len(times) < 2:
            out[key] = sample_channel(times, values, interpolation, key[1], at)
            continue
        groups.setdefault((id(times), key[1]), []).append(key)
        by_times[id(times)] = times
    for (times_id, path), keys in groups.items():
        if len(keys) == 1:
            times, values, interpolation = channels[keys[0]]
            out[keys[0]] = sample_channel(times, values, interpolation, path, at)
            continue
        times = by_times[times_id]
        vals = np.stack([channels[key][1] for key in keys])  # (m, k, c)
        if path == "rotation":
            vals = _normalize_quats(vals)
        n, m = len(at), len(keys)
        k, before, after, s, _ = _key_weights(times, at)
        width = vals.shape[2]
        v0 = vals[:, k].reshape(m * n, width)
        v1 = vals[:, k + 1].reshape(m * n, width)
        rows = np.tile(s, m)
        if path == "rotation":
            sampled = _slerp(v0, v1, rows)
        else:
            sampled = v0 + rows[:, None] * (v1 - v0)
        sampled = sampled.reshape(m, n, width)
        ends = _normalize_quats(vals[:, [0, -1]]) if path == "rotation" else vals[:, [0, -1]]
        sampled[:, before] = ends[:, :1]
        sampled[:, after] = ends[:, 1:]
        for i, key in enumerate(keys):
            out[key] = sampled[i]
    return out
