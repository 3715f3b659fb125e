"""The only code that touches ufbx 0.0.5's Python bindings; it contains their memory bugs.

Bugs reproduced by the team (see ``docs`` / shared ``dependencies.md`` section 1a), and what
this module does about each:

1. Element list getters (``scene.nodes[i]``, ``skin.clusters[i]``, ...) return the cached
   element wrapper as a *borrowed* reference: fetching an element twice and dropping it frees
   the wrapper while ufbx still caches it, and the next access crashes. :func:`load_scene`
   fetches every element of the scene once and adds ``2**30`` to its reference count, so no
   wrapper is ever freed. (Property getters such as ``node.parent`` return proper references.)
2. The typed lists' buffer protocol drops one reference too many when a buffer is released,
   so each ``np.asarray(lst)`` that is later freed takes a reference off the list.
   :func:`array` adds the missing reference before numpy takes a buffer and always copies.
   Lists without a buffer (``Uint32List``, ``SkinWeightList``, ...) are read with
   ``np.fromiter`` and need no compensation.
3. ``ufbx.transform_to_matrix`` crashes on first use: matrices are built here with numpy.

The price of (1) is that a loaded scene is never freed (about 14 MB per mid-size character).
That is why :mod:`worker.exchange` runs the FBX loader in a forked child process
(``ISOLATED_SUFFIXES``): the memory goes back to the OS when the child exits. Nothing returned
from this module references ufbx objects: results are plain numpy arrays.

Memory: ufbx's C API can cap its own allocations (``ufbx_load_opts.temp_allocator`` /
``result_allocator``, ``ufbx_allocator_opts.memory_limit``), but this binding exposes neither
(its ``LoadOpts`` has no allocator fields, and ``load_file`` silently ignores keywords it does
not know). So the loader's memory is capped from outside, by the child process's address-space
limit (:mod:`worker.exchange.sandbox`), and what a file may make ufbx allocate is checked
before the load from the arrays' declared sizes (:mod:`worker.exchange.fbx_scan`).
:data:`LOAD_OPTIONS` is checked against ``LoadOpts`` at import, since a misspelt option would
be ignored as silently.

Never call ``ufbx.evaluate_scene`` on the loaded scene in the loader: the evaluated scene is a
new scene whose elements would need pinning too (163 MB leaked over 300 frames). Animation is
sampled with ``evaluate_transform`` instead (:func:`sample_local_transforms`).
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterable, Sequence
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
import ufbx
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_incref = ctypes.pythonapi.Py_IncRef
_incref.argtypes = [ctypes.py_object]
_incref.restype = None
_decref = ctypes.pythonapi.Py_DecRef
_decref.argtypes = [ctypes.py_object]
_decref.restype = None

_PIN = 1 << 30
"""Added to an element wrapper's reference count: large enough that no drop ever frees it."""

_HAS_BUFFER: dict[type, bool] = {}
"""Per list type: does it export the buffer protocol? Probed once per type."""

LOAD_OPTIONS: dict[str, Any] = {
    # Metres, right-handed Y-up, applied to geometry and transforms (not to the root node),
    # so Mixamo/Maya bone matrices come out unit scale and every position is in metres.
    "target_unit_meters": 1.0,
    "target_axes": ufbx.axes_right_handed_y_up,
    "space_conversion": ufbx.SpaceConversion.MODIFY_GEOMETRY,
    # Maya "segment scale compensate" and Blender 6.1 componentwise scale cannot be expressed
    # by plain matrix composition; ufbx rewrites the local transforms so that it can.
    "inherit_mode_handling": ufbx.InheritModeHandling.COMPENSATE,
    # Keep clusters whose bone is missing so the importer can name them in an error instead
    # of losing their weights silently.
    "connect_broken_elements": True,
    # Only FBX: a .fbx that is really an OBJ (or anything else) must not be parsed as one.
    "file_format": ufbx.FileFormat.FBX,
    "no_format_from_content": True,
    "no_format_from_extension": True,
    # Never follow paths written in an untrusted file.
    "load_external_files": False,
    "ignore_embedded": True,
}


_UNKNOWN_OPTIONS = set(LOAD_OPTIONS) - set(ufbx.LoadOpts.__annotations__)
if _UNKNOWN_OPTIONS:  # the binding would ignore them without a word
    raise ImportError(f"ufbx.load_file does not know the options {sorted(_UNKNOWN_OPTIONS)}")


def pin(obj: object) -> None:
    """Make ``obj`` immortal (see bug 1 above)."""
    ctypes.c_ssize_t.from_address(id(obj)).value += _PIN


def load_scene(path: Path, **overrides: Any) -> ufbx.Scene:
    """Load ``path`` with :data:`LOAD_OPTIONS` and pin every element wrapper.

    Raises whatever ``ufbx.load_file`` raises (subclasses of ``ufbx.UfbxError``); the caller
    maps them to coded errors.
    """
    options = {**LOAD_OPTIONS, **overrides}
    scene = ufbx.load_file(str(path), **options)
    pin_elements(scene)
    return scene


def pin_elements(scene: ufbx.Scene) -> None:
    """Fetch and pin every element of ``scene`` (also needed for ``evaluate_scene`` results)."""
    elements = scene.elements
    for i in range(len(elements)):
        element = elements[i]  # bound to a name: a dropped temporary would be freed at once
        pin(element)
    pin(scene)


def _has_buffer(lst: object) -> bool:
    kind = type(lst)
    known = _HAS_BUFFER.get(kind)
    if known is not None:
        return known
    _incref(lst)  # pays for the extra decref of a buffer release, if there is a buffer
    try:
        memoryview(lst).release()  # type: ignore[arg-type]
    except TypeError:
        _decref(lst)  # no buffer: nothing was taken, give our reference back
        _HAS_BUFFER[kind] = False
        return False
    _HAS_BUFFER[kind] = True
    return True


def array(lst: Any, dtype: type = np.float64, width: int = 0) -> NDArray[Any]:
    """Copy a ufbx typed list into a new numpy array (never a view into ufbx memory).

    Parameters
    ----------
    lst : ufbx list (``Vec3List``, ``RealList``, ``Uint32List``, ``FaceList``, ...)
    dtype : numpy dtype of the result
    width : int
        Items per element for lists of tuples (3 for ``Vec3List``, 2 for ``FaceList``); 0 for
        lists of scalars.

    Returns
    -------
    values : (n,) or (n, width) array of ``dtype``
    """
    count = len(lst)
    if count and _has_buffer(lst):
        _incref(lst)  # bug 2: the release inside np.array drops one reference too many
        out: NDArray[Any] = np.array(lst, dtype=dtype, copy=True)
    elif width:
        flat = chain.from_iterable(lst)
        out = np.fromiter(flat, dtype=dtype, count=count * width)
    else:
        out = np.fromiter(lst, dtype=dtype, count=count)
    return out.reshape((count, width) if width else (count,))


def matrix(m: ufbx.Matrix) -> FloatArray:
    """A ufbx 4x3 column matrix as a (4, 4) column-vector affine matrix."""
    out = np.eye(4)
    out[:3, :] = np.asarray(m, dtype=np.float64).T
    return out


def matrices(ms: Iterable[ufbx.Matrix]) -> FloatArray:
    """(k, 4, 4) from ufbx matrices."""
    cols = np.asarray(list(ms), dtype=np.float64).reshape(-1, 4, 3)
    out = np.zeros((len(cols), 4, 4))
    out[:, :3, :] = cols.transpose(0, 2, 1)
    out[:, 3, 3] = 1.0
    return out


def transforms(ts: Sequence[ufbx.Transform]) -> FloatArray:
    """(k, 10) ``[tx, ty, tz, qx, qy, qz, qw, sx, sy, sz]`` from ufbx transforms."""
    flat = chain.from_iterable(chain.from_iterable(ts))
    return np.fromiter(flat, dtype=np.float64, count=10 * len(ts)).reshape(len(ts), 10)


def sample_local_transforms(anim: ufbx.Anim, nodes: Sequence[ufbx.Node], times: Sequence[float]
                            ) -> FloatArray:
    """Local transforms of ``nodes`` at ``times`` (seconds) with ``ufbx.evaluate_transform``.

    Returns
    -------
    trs : (frames, nodes, 10) float64
        ``[translation(3), rotation quaternion x, y, z, w (4), scale(3)]`` per node and frame.
    """
    evaluate = ufbx.evaluate_transform
    frames = [float(t) for t in times]
    samples = (evaluate(anim, node, t) for t in frames for node in nodes)
    flat = chain.from_iterable(chain.from_iterable(samples))
    count = 10 * len(frames) * len(nodes)
    return np.fromiter(flat, dtype=np.float64, count=count).reshape(len(frames), len(nodes), 10)
