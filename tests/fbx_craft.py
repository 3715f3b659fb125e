"""Hand-written FBX files for the tests: a binary record writer with typed properties, and the
decompression bombs of issue 12 item 5 (small files whose arrays inflate to gigabytes).

A property is a Python value: ``str`` (``S``), ``int`` (``L``), ``float`` (``D``), or a
:class:`Arr` (an array property, raw or zlib-compressed, or with pre-made compressed bytes).
A record is ``(name, properties, children)``.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from typing import Any

MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
_ITEM = {"d": ("<f8", 8), "f": ("<f4", 4), "i": ("<i4", 4), "l": ("<i8", 8), "b": ("<i1", 1)}


@dataclass(frozen=True)
class Arr:
    """An array property: ``code`` in ``dfilb``, ``count`` items, stored as ``payload``.

    ``payload`` is the stored bytes (raw, or a zlib stream when ``encoding == 1``); it need not
    match ``count`` (a lying header is what the tests are about).
    """

    code: str
    count: int
    payload: bytes
    encoding: int = 1

    @classmethod
    def of(cls, code: str, values: list[Any], compress: bool = True) -> Arr:
        import numpy as np

        raw = np.asarray(values, dtype=_ITEM[code][0]).tobytes()
        return cls(code, len(values), zlib.compress(raw) if compress else raw, int(compress))


Record = tuple[str, list[Any], list[Any]]


def _prop(value: Any) -> bytes:
    if isinstance(value, Arr):
        return (value.code.encode() + struct.pack("<III", value.count, value.encoding,
                                                  len(value.payload)) + value.payload)
    if isinstance(value, str):
        raw = value.encode()
        return b"S" + struct.pack("<I", len(raw)) + raw
    if isinstance(value, bool):
        return b"C" + bytes([value])
    if isinstance(value, int):
        return b"L" + struct.pack("<q", value)
    if isinstance(value, float):
        return b"D" + struct.pack("<d", value)
    raise TypeError(type(value))


def fbx_binary(version: int, records: list[Record]) -> bytes:
    """A binary FBX file: the header, then the top-level ``records`` (32-bit record offsets
    below version 7500, 64-bit from it) and the end-of-records marker."""
    head = struct.Struct("<QQQB" if version >= 7500 else "<IIIB")

    def record(offset: int, name: str, props: list[Any], children: list[Any]) -> bytes:
        body = b"".join(_prop(p) for p in props)
        start = offset + head.size + len(name) + len(body)
        nested = b""
        for child in children:
            nested += record(start + len(nested), *child)
        if children:
            nested += b"\0" * head.size
        end = start + len(nested)
        return head.pack(end, len(props), len(body), len(name)) + name.encode() + body + nested

    out = MAGIC + struct.pack("<I", version)
    for item in records:
        out += record(len(out), *item)
    return out + b"\0" * head.size


def zeros_deflate(nbytes: int, chunk: int = 1 << 24) -> bytes:
    """A zlib stream that inflates to ``nbytes`` zero bytes (about 1/1000 of that), made without
    compressing ``nbytes``: after a full flush deflate's output for the same input repeats, so
    one compressed chunk is repeated and the stream closed with the right Adler-32."""
    nbytes = int(nbytes)
    if nbytes <= chunk:
        return zlib.compress(bytes(nbytes), 9)
    zero = bytes(chunk)
    co = zlib.compressobj(9)
    first = co.compress(zero) + co.flush(zlib.Z_FULL_FLUSH)
    again = co.compress(zero) + co.flush(zlib.Z_FULL_FLUSH)
    full, rest = divmod(nbytes, chunk)
    body = first + again * (full - 1)
    tail = co.compress(bytes(rest)) + co.flush(zlib.Z_FINISH)
    # Adler-32 of n zeros: a = 1, b = n (mod 65521).
    return body + tail[:-4] + struct.pack(">I", ((nbytes % 65521) << 16) | 1)


def bomb_records(vertices: int = 0, indices: int = 0, weights: int = 0, keys: int = 0,
                 normals: int = 0, vertices_stream: bytes = b"") -> list[Record]:
    """A small skinned scene (one joint, one triangle) whose arrays declare ``vertices``
    control points (``Vertices`` holds 3x that many doubles), ``indices`` polygon-vertex
    indices, ``weights`` cluster weights, ``keys`` curve keys and ``normals`` normals (a
    ``LayerElementNormal``), all zeros and compressed. ``vertices_stream``: the triangle's
    ``Vertices`` (9 doubles declared) stored as this zlib stream instead (a lying header)."""

    def zeros(code: str, count: int, default: list[Any]) -> Arr:
        if not count:
            return Arr.of(code, default)
        return Arr(code, count, zeros_deflate(count * _ITEM[code][1]))

    p70: list[Any] = []
    points = (Arr("d", 9, vertices_stream) if vertices_stream
              else zeros("d", 3 * vertices, [0.0, 0, 0, 1, 0, 0, 0, 1, 0]))
    layers: list[Any] = []
    if normals:
        layers.append(("LayerElementNormal", [0], [
            ("MappingInformationType", ["ByPolygonVertex"], []),
            ("ReferenceInformationType", ["Direct"], []),
            ("Normals", [zeros("d", 3 * normals, [])], [])]))
    geometry: Record = ("Geometry", [10, "Body\x00\x01Geometry", "Mesh"], [
        ("Vertices", [points], []),
        ("PolygonVertexIndex", [zeros("i", indices, [0, 1, -3])], []),
        *layers,
    ])
    mesh_model: Record = ("Model", [11, "Body\x00\x01Model", "Mesh"], [
        ("Version", [232], []), ("Properties70", [], p70)])
    bone_model: Record = ("Model", [12, "Hips\x00\x01Model", "LimbNode"], [
        ("Version", [232], []), ("Properties70", [], [])])
    bone_attr: Record = ("NodeAttribute", [13, "Hips\x00\x01NodeAttribute", "LimbNode"], [
        ("TypeFlags", ["Skeleton"], [])])
    skin: Record = ("Deformer", [14, "Skin\x00\x01Deformer", "Skin"], [("Version", [101], [])])
    identity = Arr.of("d", [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1])
    cluster: Record = ("Deformer", [15, "Cluster Hips\x00\x01SubDeformer", "Cluster"], [
        ("Version", [100], []),
        ("Indexes", [zeros("i", weights, [0, 1, 2])], []),
        ("Weights", [zeros("d", weights, [1.0, 1.0, 1.0])], []),
        ("Transform", [identity], []), ("TransformLink", [identity], []),
    ])
    stack: Record = ("AnimationStack", [16, "Take\x00\x01AnimStack", ""], [])
    layer: Record = ("AnimationLayer", [17, "Layer\x00\x01AnimLayer", ""], [])
    curve_node: Record = ("AnimationCurveNode", [18, "T\x00\x01AnimCurveNode", ""], [])
    curve: Record = ("AnimationCurve", [19, "\x00\x01AnimCurve", ""], [
        ("Default", [0.0], []),
        ("KeyTime", [zeros("l", keys, [0, 46186158000])], []),
        ("KeyValueFloat", [zeros("f", keys, [0.0, 1.0])], []),
        # ufbx refuses a curve without its key attributes (one run: cubic, auto tangents).
        ("KeyAttrFlags", [Arr.of("i", [24836])], []),
        ("KeyAttrDataFloat", [Arr.of("f", [0.0, 0.0, 0.0, 0.0])], []),
        ("KeyAttrRefCount", [Arr.of("i", [keys or 2])], []),
    ])
    objects = [geometry, mesh_model, bone_model, bone_attr, skin, cluster, stack, layer,
               curve_node, curve]
    links = [("OO", 11, 0), ("OO", 12, 0), ("OO", 10, 11), ("OO", 13, 12), ("OO", 14, 10),
             ("OO", 15, 14), ("OO", 12, 15), ("OO", 17, 16), ("OO", 18, 17),
             ("OP", 18, 12, "Lcl Translation"), ("OP", 19, 18, "d|X")]
    connections: list[Record] = [("C", list(link), []) for link in links]
    return [
        ("FBXHeaderExtension", [], [("FBXHeaderVersion", [1003], []),
                                    ("FBXVersion", [7400], [])]),
        ("Objects", [], objects),
        ("Connections", [], connections),
    ]


def bomb_binary(version: int = 7400, **counts: Any) -> bytes:
    """:func:`bomb_records` as a binary FBX."""
    return fbx_binary(version, bomb_records(**counts))


def bomb_ascii(vertices: int = 0, indices: int = 0) -> bytes:
    """An ASCII FBX 7.4 whose ``Vertices``/``PolygonVertexIndex`` declare ``*N`` counts far
    beyond the few values they hold (ASCII cannot hold gigabytes in a small file; the count
    can still claim them)."""
    nv = 3 * vertices if vertices else 9
    ni = indices or 3
    return (
        b"; FBX 7.4.0 project file\n"
        b"FBXHeaderExtension:  {\n\tFBXHeaderVersion: 1003\n\tFBXVersion: 7400\n}\n"
        b"Objects:  {\n"
        b'\tGeometry: 10, "Geometry::Body", "Mesh" {\n'
        b"\t\tVertices: *%d {\n\t\t\ta: 0,0,0,1,0,0,0,1,0\n\t\t}\n"
        b"\t\tPolygonVertexIndex: *%d {\n\t\t\ta: 0,1,-3\n\t\t}\n"
        b"\t}\n"
        b'\tModel: 11, "Model::Body", "Mesh" {\n\t\tVersion: 232\n\t}\n'
        b'\tModel: 12, "Model::Hips", "LimbNode" {\n\t\tVersion: 232\n\t}\n'
        b'\tNodeAttribute: 13, "NodeAttribute::Hips", "LimbNode" {\n'
        b'\t\tTypeFlags: "Skeleton"\n\t}\n'
        b"}\n"
        b"Connections:  {\n"
        b'\tC: "OO",11,0\n\tC: "OO",12,0\n\tC: "OO",10,11\n\tC: "OO",13,12\n'
        b"}\n" % (nv, ni))
