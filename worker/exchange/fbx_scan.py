"""Pre-scan of an FBX file's declared array sizes, before ufbx inflates anything.

A binary FBX array property declares its length in a 12-byte header (item count, encoding,
stored bytes) and may be zlib-compressed: 2.3 MB of deflated zeros inflate to 300 M doubles
(2.4 GB), which ufbx allocates and inflates before capfit sees a vertex count (issue 12 item
5: 10-30 s and 3-5 GB per such upload). This module walks the record headers (7.5+: 64-bit
offsets) and reads only the array headers, never their data, and refuses declared sizes the
job's limits cannot allow, naming the record (``Objects/Geometry/Vertices ("Body")``).

What ufbx does with the bytes (its binary reader, ``ufbxi_binary_parse_node``): only the
*first* value of a record it knows as an array record is read as an array (inflated into a
buffer of the declared length); an array anywhere else is skipped unread; a pre-7000 array
record (a run of scalar properties) gets a buffer of its declared property count. So the scan
reads the first property of every record, and checks the property count of every record
against the bytes that hold its properties. Records under ``Properties70``/``Properties60``
and ``Connections`` are property and link records (never arrays), so their subtrees are
skipped: that keeps the scan at a few milliseconds on the shared rigs.

ASCII FBX: ufbx does not allocate by the ``*N`` count an array declares (it grows arrays as it
parses values), and an ASCII file holds every value it declares, so it is bounded by the file
size limit. The declared counts (and, for FBX 6 files, which declare none, the values counted
with ``bytes.count``) are still checked, so an oversized file fails fast and says where.
"""

from __future__ import annotations

import bisect
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

from worker.core.limits import Limits
from worker.issues import CapfitError

_ITEM_BYTES = {ord("f"): 4, ord("d"): 8, ord("l"): 8, ord("i"): 4, ord("b"): 1, ord("c"): 1}
_HEADER_BYTES = 27
_LEAF_NAMES = {b"Properties70", b"Properties60", b"Connections", b"Relations"}
"""Records whose children are property or link records, never arrays: not descended into."""
_WATCHED = {b"Vertices", b"PolygonVertexIndex", b"Weights", b"KeyTime"}
"""Arrays with a limit of their own (see :class:`_Budget`)."""

INDICES_PER_VERTEX = 16
"""Polygon-vertex indices allowed per allowed vertex. Control points are shared by the faces
around them: a triangle mesh has about 6 indices per vertex, a quad mesh 4 (shared rigs: 4.0
to 6.0); 16 leaves room for fans and seams."""
INFLUENCES_PER_VERTEX = 32
"""Skin cluster weights (summed over clusters) allowed per allowed vertex (shared rigs: at
most 14 influences on one vertex, 1.2 to 6.0 on average)."""
KEYS_PER_SAMPLE = 9
"""Animation curve keys allowed per allowed animation sample (frames x joints): one curve per
translation, rotation and scale axis of a joint, each with at most a key per frame."""
ARRAY_BYTES_SHARE = 4
"""The inflated arrays may take at most a quarter of the loader's memory limit (ufbx keeps
them and builds its scene beside them; the same share as glTF's decoded accessors)."""
INFLATION_PER_FILE_BYTE = 64
INFLATION_FLOOR = 64 * 1024 * 1024
"""... and at most 64 MiB + 64 x the file's size: float arrays barely compress (the shared
rigs inflate to 1.2-3.4 x their size, a synthetic regular grid to 4.9 x), deflated zeros
1000 x, so a small upload cannot make the loader inflate gigabytes."""


@dataclass
class Declared:
    """What a file's arrays declare, summed over the file."""

    vertices: int = 0
    """Control points (``Vertices`` item count / 3, blend-shape targets excluded)."""
    indices: int = 0
    """``PolygonVertexIndex`` items."""
    weights: int = 0
    """Skin cluster ``Weights`` (or ``Indexes``, whichever is longer) items."""
    keys: int = 0
    """Animation curve ``KeyTime`` (or ``KeyValueFloat``) items."""
    array_bytes: int = 0
    """Bytes of every array once inflated (ASCII: 8 bytes per value)."""
    arrays: int = 0


class _Budget:
    """Sums declared sizes; :meth:`add` says which limit the array took its sum over."""

    def __init__(self, limits: Limits, file: str, file_bytes: int) -> None:
        self.file = file
        self.found = Declared()
        max_vertices = limits.max_vertices
        self.max_vertices = max_vertices
        self.max_indices = INDICES_PER_VERTEX * max_vertices
        self.max_weights = INFLUENCES_PER_VERTEX * max_vertices
        self.max_keys = KEYS_PER_SAMPLE * limits.max_animation_samples
        self.max_bytes = min(limits.load_memory_bytes // ARRAY_BYTES_SHARE,
                             INFLATION_FLOOR + INFLATION_PER_FILE_BYTE * file_bytes)

    def add(self, name: str, items: int, item_bytes: int, subclass: Callable[[], str]
            ) -> tuple[str, int, int] | None:
        """Count one array; ``(what, value, limit)`` of the first sum it takes over a limit.
        ``subclass`` gives the owning object's subclass (only asked for when it matters)."""
        found = self.found
        found.arrays += 1
        found.array_bytes += items * item_bytes
        if name == "Vertices":
            if subclass() != "Shape":  # blend-shape targets are not control points
                found.vertices += items // 3
                if found.vertices > self.max_vertices:
                    return ("vertex count (declared by the file's Vertices arrays)",
                            found.vertices, self.max_vertices)
        elif name == "PolygonVertexIndex":
            found.indices += items
            if found.indices > self.max_indices:
                return ("polygon-vertex indices (declared)", found.indices, self.max_indices)
        elif name == "Weights":
            if subclass() == "Cluster":
                found.weights += items
                if found.weights > self.max_weights:
                    return ("skin cluster weights (declared)", found.weights, self.max_weights)
        elif name == "KeyTime":
            found.keys += items
            if found.keys > self.max_keys:
                return ("animation curve keys (declared)", found.keys, self.max_keys)
        if found.array_bytes > self.max_bytes:
            return ("array data once inflated (declared, bytes)", found.array_bytes,
                    self.max_bytes)
        return None

    def refuse(self, over: tuple[str, int, int], pointer: str) -> CapfitError:
        what, value, limit = over
        return CapfitError("IMPORT_LIMIT_EXCEEDED", pointer, self.file, what=what, value=value,
                           limit=limit)


def check_declared_arrays(data: bytes, kind: str, limits: Limits, file: str = "") -> Declared:
    """Refuse a file whose arrays declare more than ``limits`` allow, without inflating them.

    Parameters
    ----------
    data : the whole file
    kind : ``"binary"`` or ``"ascii"`` (from the importer's sniffing)

    Returns
    -------
    Declared
        The sums, for reports and benchmarks.

    Raises
    ------
    CapfitError
        ``IMPORT_LIMIT_EXCEEDED`` naming the record that took a sum over its limit (vertex
        count vs ``max_vertices``; polygon-vertex indices vs 16 x ``max_vertices``; skin
        weights vs 32 x ``max_vertices``; curve keys vs 9 x ``max_animation_samples``; all
        arrays inflated vs a quarter of ``load_memory_bytes`` and vs 64 MiB + 64 x the file's
        size); ``IMPORT_PARSE_FAILED`` for a
        record that declares more properties than its bytes can hold.
    """
    budget = _Budget(limits, file, len(data))
    if kind == "binary":
        _scan_binary(data, budget, file)
    else:
        _scan_ascii(data, budget)
    return budget.found


def _object_label(data: bytes, pos: int, end: int, nprops: int) -> tuple[str, str]:
    r"""(name, subclass) of an object record: ``L id, S "name\x00\x01Class", S "Subclass"``
    (FBX 7) or ``S "Class::name", S "Subclass"`` (FBX 6); ("", "") for anything else."""
    strings = _object_strings(data, pos, end, nprops)
    name = strings[0].split("\x00")[0]
    if "::" in name:
        name = name.split("::", 1)[1]
    return "".join(c if c.isprintable() else "?" for c in name[:48]), strings[1]


def _scan_binary(data: bytes, budget: _Budget, file: str) -> None:
    """Walk the records, read each first property's array header; sums kept in locals (this
    loop visits 30,000 records of a file with 2,500 animation curves, so it does per record
    only what its answer needs: a record's name is sliced only when its length is that of a
    name it is compared with, and record paths for messages are built only for a refusal)."""
    size = len(data)
    if size < _HEADER_BYTES:
        return  # the importer's structural scan reports it
    version = int.from_bytes(data[23:27], "little")
    head = struct.Struct("<QQQB" if version >= 7500 else "<IIIB")
    unpack, hsize = head.unpack_from, head.size
    count_of = struct.Struct("<I").unpack_from
    item_bytes, leaves, watched = _ITEM_BYTES, _LEAF_NAMES, _WATCHED
    watched_sizes, leaf_sizes = {len(n) for n in watched}, {len(n) for n in leaves}
    max_vertices, max_indices = budget.max_vertices, budget.max_indices
    max_weights, max_keys, max_bytes = budget.max_weights, budget.max_keys, budget.max_bytes
    vertices = indices = weights = keys = total = arrays = 0
    # Per list of sibling records: (pos, end, path, the object record's (properties start,
    # end, count) or None, state). The path is a chain (parent chain, name start, name stop)
    # or None at the top (:func:`_chain_path`); state says whether the path is "" (the top,
    # or below records without a name) and whether it is "Objects" (the records are objects).
    Owner = tuple[int, int, int] | None
    Chain = tuple[Any, int, int] | None
    stack: list[tuple[int, int, Chain, Owner, int]] = [(_HEADER_BYTES, size, None, None,
                                                        _EMPTY)]
    while stack:
        pos, end, chain, owner, state = stack.pop()
        while pos + hsize <= end:
            rec_end, nprops, plen, nlen = unpack(data, pos)
            if rec_end <= pos or rec_end > end:
                if rec_end:
                    return  # inconsistent: the importer's structural scan says where
                break  # the null record closing a child list (or the file)
            props = pos + hsize + nlen
            if nprops:
                if nprops > plen >> 1:  # every property takes at least 2 bytes
                    here = _path(_chain_path(data, chain), data, pos + hsize, props)
                    raise CapfitError("IMPORT_PARSE_FAILED", f"{here} (byte {pos})", file,
                                      detail=f"the record declares {nprops} values in {plen} "
                                      "bytes")
                width = item_bytes.get(data[props], 0) if props < size else 0
                if width:
                    items = count_of(data, props + 1)[0] if props + 5 <= size else 0
                elif nprops > 8:  # a pre-7000 array record: a run of scalar values
                    items, width = nprops, 8
                else:
                    items = 0
                if items:
                    arrays += 1
                    total += items * width
                    over: tuple[str, int, int] | None = None
                    raw = data[pos + hsize:props] if nlen in watched_sizes else b""
                    if raw in watched:
                        if raw == b"KeyTime":
                            keys += items
                            if keys > max_keys:
                                over = ("animation curve keys (declared)", keys, max_keys)
                        elif raw == b"PolygonVertexIndex":
                            indices += items
                            if indices > max_indices:
                                over = ("polygon-vertex indices (declared)", indices,
                                        max_indices)
                        elif raw == b"Vertices":
                            if _subclass(data, owner) != "Shape":  # blend-shape targets
                                vertices += items // 3
                                if vertices > max_vertices:
                                    over = ("vertex count (declared by the file's Vertices "
                                            "arrays)", vertices, max_vertices)
                        elif _subclass(data, owner) == "Cluster":  # Weights
                            weights += items
                            if weights > max_weights:
                                over = ("skin cluster weights (declared)", weights,
                                        max_weights)
                    if over is None and total > max_bytes:
                        over = ("array data once inflated (declared, bytes)", total, max_bytes)
                    if over is not None:
                        label = _object_label(data, *owner)[0] if owner else ""
                        here = _path(_chain_path(data, chain), data, pos + hsize, props)
                        raise budget.refuse(over, _pointer(here, label))
            children = props + plen
            if children < rec_end and (nlen not in leaf_sizes
                                       or data[pos + hsize:props] not in leaves):
                stack.append((rec_end, end, chain, owner, state))
                if state == _OBJECTS:  # an object: it owns the records below it
                    owner = (props, children, nprops)
                if state == _EMPTY:  # the path becomes the name itself
                    name = data[pos + hsize:props]
                    state = _EMPTY if not name else _OBJECTS if name == b"Objects" else 0
                else:
                    state = 0
                chain = (chain, pos + hsize, props)
                pos, end = children, rec_end
                continue
            pos = rec_end
    found = budget.found
    found.vertices, found.indices, found.weights, found.keys = vertices, indices, weights, keys
    found.array_bytes, found.arrays = total, arrays


_EMPTY, _OBJECTS = 1, 2
"""States of a list of sibling records in :func:`_scan_binary`: its path is "" / "Objects"."""


def _chain_path(data: bytes, chain: tuple[Any, int, int] | None) -> str:
    """The ``A/B/C`` path of a record list from :func:`_scan_binary`'s chain of names (names
    that are empty at the top add nothing, as the scan's paths always did)."""
    spans: list[tuple[int, int]] = []
    while chain is not None:
        chain, start, stop = chain
        spans.append((start, stop))
    path = ""
    for start, stop in reversed(spans):
        path = _path(path, data, start, stop)
    return path


def _subclass(data: bytes, owner: tuple[int, int, int] | None) -> str:
    return _object_strings(data, *owner)[1] if owner else ""


def _object_strings(data: bytes, pos: int, end: int, nprops: int) -> tuple[str, str]:
    """The first two string properties of an object record (ids skipped), each cut to 200
    bytes; ("", "") when it has fewer than two (a subclass needs no printable name)."""
    strings: list[str] = []
    for _ in range(min(nprops, 3)):
        if pos >= end:
            break
        code = data[pos]
        if code == ord("L"):
            pos += 9
            continue
        if code != ord("S") or pos + 5 > end:
            break
        length = int.from_bytes(data[pos + 1:pos + 5], "little")
        strings.append(data[pos + 5:pos + 5 + min(length, 200)].decode("utf-8", "replace"))
        pos += 5 + length
    return (strings[0], strings[1]) if len(strings) >= 2 else ("", "")


def _path(parent: str, data: bytes, start: int, stop: int) -> str:
    name = data[start:stop].decode("latin-1")
    return f"{parent}/{name}" if parent else name


def _pointer(path: str, label: str) -> str:
    return f'{path} ("{label}")' if label else path


# -- ASCII --------------------------------------------------------------------------------------

_ASCII_KEY_BEFORE = re.compile(rb"(?:^|[\n\r])[ \t]*([A-Za-z_][A-Za-z0-9_]*)[ \t]*:[ \t]*\Z")
_ASCII_COUNT = re.compile(rb"\*[ \t]*(\d+)")
# FBX 6 ASCII arrays declare no count: `Vertices: 1,2,3,` with continuation lines that start
# with a value or a comma. Only the arrays with a limit of their own are counted.
_ASCII_UNCOUNTED = (b"Vertices", b"PolygonVertexIndex", b"Weights", b"KeyTime")
_ASCII_NEXT_KEY = re.compile(rb"\n[ \t]*[A-Za-z_}]")
_ASCII_OBJECT_KEYS = (b"Geometry", b"Model", b"Deformer")
_ASCII_OBJECT_AT = re.compile(
    rb'[ \t]*:[^\n{]*?"([^"\n]*)"[ \t]*,[ \t]*"([^"\n]*)"[ \t]*\{')


def _at_line_start(data: bytes, pos: int) -> bool:
    """Only blanks between the previous line break (or the file's start) and ``pos``."""
    line = max(data.rfind(b"\n", 0, pos), data.rfind(b"\r", 0, pos)) + 1
    return not data[line:pos].strip(b" \t")


def _ascii_objects(data: bytes) -> list[tuple[int, bytes, bytes]]:
    """(position, name, subclass) of the object records that own watched arrays, in order.
    Found with ``bytes.find`` (C speed): a regex anchored at every line is ten times slower."""
    out = []
    for key in _ASCII_OBJECT_KEYS:
        pos = data.find(key)
        while pos >= 0:
            after = pos + len(key)
            match = _ASCII_OBJECT_AT.match(data, after)
            if match and data[after:after + 2] != b"::" and _at_line_start(data, pos):
                out.append((pos, match.group(1), match.group(2)))
            pos = data.find(key, after)
    out.sort()
    return out


def _scan_ascii(data: bytes, budget: _Budget) -> None:
    hits: list[tuple[int, str, int]] = []
    # Declared counts (FBX 7): `Name: *N {`. A '*' appears nowhere else outside strings.
    star = data.find(b"*")
    while star >= 0:
        count = _ASCII_COUNT.match(data, star)
        key = _ASCII_KEY_BEFORE.search(data, max(0, star - 80), star)
        if count and key:
            hits.append((key.start(1), key.group(1).decode("latin-1"), int(count.group(1))))
        star = data.find(b"*", star + 1)
    for key_name in _ASCII_UNCOUNTED:
        pos = data.find(key_name)
        while pos >= 0:
            value = data.find(b":", pos) + 1
            head = data[value:value + 16].lstrip(b" \t")
            if (value and not data[pos + len(key_name):value - 1].strip(b" \t")
                    and head[:1] in b"-+0123456789." and head[:1] and _at_line_start(data, pos)):
                stop = _ASCII_NEXT_KEY.search(data, value)
                end = stop.start() if stop else len(data)
                hits.append((pos, key_name.decode(), data.count(b",", value, end) + 1))
            pos = data.find(key_name, pos + len(key_name))
    if not hits:
        return
    objects = _ascii_objects(data)
    starts = [o[0] for o in objects]

    def owner(pos: int) -> tuple[str, str]:
        k = bisect.bisect_right(starts, pos) - 1
        if k < 0:
            return "", ""
        name = objects[k][1].decode("utf-8", "replace").split("::")[-1]
        return name[:48], objects[k][2].decode("utf-8", "replace")

    def subclass_at(pos: int) -> str:
        return owner(pos)[1]

    for pos, name, items in sorted(hits):
        over = budget.add(name, items, 8, partial(subclass_at, pos))
        if over is not None:
            line = data.count(b"\n", 0, pos) + 1
            raise budget.refuse(over, _pointer(f"{name} (line {line})", owner(pos)[0]))
