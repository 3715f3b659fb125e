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
   ``np.fromiter`` and need no compensation, except ``Uint32List`` with the binding whose
   layout was checked: its C array is copied directly (:func:`_uint32_values`).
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

Speed: the binding's ``evaluate_transform`` spends 2 us per sample, 0.3 us of it in ufbx's C
function and the rest building a ``Transform`` of three tuples of Python floats. The extension
module exports ufbx's C API (``ufbx_evaluate_transform`` among it), so the sampler calls that
function through ctypes with the C pointers the binding's wrappers hold (0.9 us per sample):
see :func:`_direct_evaluator` for what is checked before a pointer is used, and the fallback to
the binding's own function when anything does not match. On x86-64 the call also passes the
result's address (:func:`_evaluator_into`), so no struct is built and copied per sample.
Baking (``ufbx.bake_anim``) is not a way round it: its keys are Python objects too (no
buffer), they sit at the curves' key times rather than at the frames, and it evaluates with
other transform flags (componentwise scale ignored), so its values are not the ones
``evaluate_transform`` gives.
"""

from __future__ import annotations

import ctypes
import platform
import sys
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from functools import cache
from itertools import chain, repeat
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
    direct = _uint32_values(lst, count) if not width else None
    if count and _has_buffer(lst):
        _incref(lst)  # bug 2: the release inside np.array drops one reference too many
        out: NDArray[Any] = np.array(lst, dtype=dtype, copy=True)
    elif direct is not None:
        out = direct.astype(dtype)  # a copy, as np.fromiter would give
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
    """Local transforms of ``nodes`` at ``times`` (seconds), as ``ufbx.evaluate_transform``
    gives them (bit for bit: the same C function, called directly when it can be).

    Returns
    -------
    trs : (frames, nodes, 10) float64
        ``[translation(3), rotation quaternion x, y, z, w (4), scale(3)]`` per node and frame.
    """
    frames = [float(t) for t in times]
    shape = (len(frames), len(nodes), 10)
    evaluate = _direct_evaluator() if frames and nodes else None
    pointers = _direct_pointers(anim, nodes) if evaluate is not None else None
    if evaluate is None or pointers is None:
        return _binding_samples(anim, nodes, frames).reshape(shape)
    anim_at, node_at = pointers
    count = len(frames) * len(nodes)
    frame_of_sample = [t for t in frames for _ in node_at]
    into = _evaluator_into()
    # map() drives the loop in C (a zero-length deque consumes it without a Python loop).
    if into is not None:  # each sample written by ufbx straight into its place in trs
        trs = np.zeros(shape)
        first = trs.ctypes.data
        deque(map(into, range(first, first + _SAMPLE_BYTES * count, _SAMPLE_BYTES),
                  repeat(anim_at, count), node_at * len(frames), frame_of_sample), maxlen=0)
    else:  # each result is an 80-byte struct, joined into one buffer
        raw = b"".join(map(bytes, map(evaluate, repeat(anim_at, count), node_at * len(frames),
                                      frame_of_sample)))
        trs = np.frombuffer(raw, dtype=np.float64).reshape(shape).copy()
    # The call itself is checked once per clip: its first sample against the binding's.
    if trs[0, 0].tobytes() != _binding_samples(anim, nodes[:1], frames[:1]).tobytes():
        _DIRECT_REFUSED.add("a sample differed from the binding's")
        _direct_evaluator.cache_clear()
        return _binding_samples(anim, nodes, frames).reshape(shape)
    return trs


def _binding_samples(anim: ufbx.Anim, nodes: Sequence[ufbx.Node], frames: Sequence[float]
                     ) -> FloatArray:
    """(frames * nodes * 10,) flat samples from the binding's ``evaluate_transform``."""
    evaluate = ufbx.evaluate_transform
    samples = (evaluate(anim, node, t) for t in frames for node in nodes)
    flat = chain.from_iterable(chain.from_iterable(samples))
    return np.fromiter(flat, dtype=np.float64, count=10 * len(frames) * len(nodes))


# -- ufbx's C evaluation, called directly ---------------------------------------------------------

_LAYOUT_KNOWN = frozenset({"0.0.5"})
"""Binding versions whose wrappers were read as below: ``PyObject_HEAD`` then the C pointer
(``typedef struct { PyObject_HEAD; ufbx_node *data; Context *ctx; ... } Node`` in the binding's
generated code; ``Anim`` likewise). Another version falls back to ``ufbx.evaluate_transform``
until it is checked and added here."""
_NAME_LENGTH_AT, _ELEMENT_ID_AT = 8, 48
"""Byte offsets in ``ufbx_element`` (64-bit): ``ufbx_string name`` (data, length), ``ufbx_props
props`` (32 bytes), then ``uint32_t element_id, typed_id``."""
_DIRECT_REFUSED: set[str] = set()
"""Why the direct call is not used in this process (empty while it is)."""
_UINT32_LIST_DATA_AT = 24
"""Byte offset, after ``PyObject_HEAD``, of ``Uint32List``'s ``ufbx_uint32_list`` (data pointer,
then count): ``typedef struct { PyObject_HEAD; Context *ctx; Py_ssize_t shape[2];
ufbx_uint32_list data; } Uint32List`` in the binding's generated code."""


@cache
def _uint32_layout_known() -> bool:
    """May a ``Uint32List``'s C array be read directly here (the binding version whose layout
    was checked, a 64-bit little-endian build, the wrapper of the expected size)?"""
    return (_binding_version() in _LAYOUT_KNOWN and ctypes.sizeof(ctypes.c_void_p) == 8
            and sys.byteorder == "little"
            and ufbx.Uint32List.__basicsize__ == object.__basicsize__ + _UINT32_LIST_DATA_AT + 16)


def _uint32_values(lst: Any, count: int) -> NDArray[np.uint32] | None:
    """A read-only copy of the C array a ``Uint32List`` wraps, or None (another type or
    layout; an empty list; a count, pointer or first and last value that is not what the
    binding itself says). The binding's item getter makes a Python int per value: 150 ns each,
    20-25 ms of mixamo_ybot's and AnimLabSimpleMale's loads (polygon and cluster indices)."""
    if type(lst) is not ufbx.Uint32List or not count or not _uint32_layout_known():
        return None
    at = id(lst) + object.__basicsize__ + _UINT32_LIST_DATA_AT
    data = ctypes.c_void_p.from_address(at).value or 0
    if not data or data % 4 or ctypes.c_size_t.from_address(at + 8).value != count:
        return None
    # (string_at copies the bytes: a ctypes array type per length would cost 27 us each)
    values = np.frombuffer(ctypes.string_at(data, 4 * count), dtype=np.uint32)
    if int(values[0]) != lst[0] or int(values[-1]) != lst[count - 1]:
        return None
    return values


class _CTransform(ctypes.Structure):
    """``ufbx_transform`` with ``ufbx_real = double``: translation, rotation, scale."""

    _fields_ = [("values", ctypes.c_double * 10)]


@cache
def _binding_version() -> str:
    """The installed ufbx binding's version, from its ``ufbx-<version>.dist-info`` folder
    beside the package ("" when there is not exactly one): ``importlib.metadata`` would cost
    every load ~25 ms of CPU for its import (email parsing) alone."""
    site = Path(ufbx.__file__).resolve().parent.parent
    found = [p.name[len("ufbx-"):-len(".dist-info")] for p in site.glob("ufbx-*.dist-info")]
    return found[0] if len(found) == 1 else ""


@cache
def _direct_evaluator() -> Callable[[int, int, float], _CTransform] | None:
    """``ufbx_evaluate_transform`` from the extension module, or None when it cannot be
    trusted here (another binding version, not a 64-bit build, the symbol missing). Through
    ``PyDLL``: the call keeps the GIL (0.3 us of work does not pay for releasing it)."""
    version = _binding_version()
    if version not in _LAYOUT_KNOWN:
        _DIRECT_REFUSED.add(f"ufbx {version or '?'} is not a binding whose layout was checked")
        return None
    if ctypes.sizeof(ctypes.c_void_p) != 8 or sys.byteorder != "little":
        _DIRECT_REFUSED.add("not a 64-bit little-endian build")
        return None
    if _DIRECT_REFUSED:
        return None
    try:
        function = ctypes.PyDLL(ufbx._native.__file__).ufbx_evaluate_transform
    except (OSError, AttributeError) as err:
        _DIRECT_REFUSED.add(f"ufbx_evaluate_transform not found ({err})")
        return None
    function.restype = _CTransform
    function.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double]
    evaluate: Callable[[int, int, float], _CTransform] = function
    return evaluate


_SAMPLE_BYTES = ctypes.sizeof(_CTransform)

_HIDDEN_RESULT_POINTER = frozenset({"x86_64", "AMD64"})
"""Machines (``platform.machine()``) whose C calling convention returns a struct as large as
``ufbx_transform`` (80 bytes) through a pointer the caller passes as a hidden first argument
(x86-64 System V and Windows x64): ``ufbx_transform f(anim, node, time)`` is called there
exactly as ``void f(ufbx_transform *out, anim, node, time)`` would be. Elsewhere (arm64
passes that pointer in a register of its own) :func:`_evaluator_into` is None."""


@cache
def _evaluator_into() -> Callable[[int, int, int, float], None] | None:
    """``ufbx_evaluate_transform`` declared with its result pointer as the first argument
    (see :data:`_HIDDEN_RESULT_POINTER`): ufbx writes each sample where it belongs, with no
    struct object made and copied per sample (2.3 -> 1.8 us a sample here). Only used where
    :func:`_direct_evaluator` is."""
    if platform.machine() not in _HIDDEN_RESULT_POINTER:
        return None
    try:
        function = ctypes.PyDLL(ufbx._native.__file__).ufbx_evaluate_transform
    except (OSError, AttributeError):
        return None
    function.restype = None
    function.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double]
    into: Callable[[int, int, int, float], None] = function
    return into


def _wrapped_pointer(obj: object) -> int:
    """The C pointer a binding wrapper holds (the first field after ``PyObject_HEAD``)."""
    return ctypes.c_void_p.from_address(id(obj) + object.__basicsize__).value or 0


def _direct_pointers(anim: ufbx.Anim, nodes: Sequence[ufbx.Node]) -> tuple[int, list[int]] | None:
    """(``ufbx_anim *``, ``ufbx_node *`` per node), each checked against what the wrapper's
    own properties say (ids and name length for a node, time range for the anim), or None
    when one does not match: the direct call then is not made."""
    if type(anim) is not ufbx.Anim or not all(type(n) is ufbx.Node for n in nodes):
        return None
    anim_at = _wrapped_pointer(anim)
    if not anim_at or anim_at % 8:
        return None
    if list((ctypes.c_double * 2).from_address(anim_at)) != [anim.time_begin, anim.time_end]:
        return None  # (a NaN range never matches: the binding's function is used then)
    node_at = []
    for node in nodes:
        at = _wrapped_pointer(node)
        if not at or at % 8:
            return None
        ids = (ctypes.c_uint32 * 2).from_address(at + _ELEMENT_ID_AT)
        name_length = ctypes.c_size_t.from_address(at + _NAME_LENGTH_AT).value
        if ((ids[0], ids[1]) != (node.element_id, node.typed_id)
                or name_length != len(node.name.encode("utf-8"))):
            return None
        node_at.append(at)
    return anim_at, node_at


# Answered here, in the process that imports the loader: a forked loader child inherits the
# answers instead of finding them again for each load (the dist-info lookup alone is ~1 ms).
_direct_evaluator()
_evaluator_into()
_uint32_layout_known()
