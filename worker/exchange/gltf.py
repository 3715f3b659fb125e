"""glTF 2.0 importer (``.glb`` and ``.gltf``): plain ``json`` plus numpy accessor decoding.

Why not pygltflib: its ``GLTF2().load()`` builds a dataclass per JSON object and takes
0.35-1.4 s on the 2-3 MB shared GLBs (100-310 KB JSON chunks); ``json.loads`` plus numpy views
of the same accessors take 12-30 ms, 30-90x less (``bench/bench_gltf_reader.py`` measures
both). pygltflib also does not decode sparse accessors. The tests cross-check every decoded
array against pygltflib's parse.

What becomes of the file:

- **Skeleton**: every joint of every skin, plus nodes that sit between skin joints in the
  node tree, in one :class:`~worker.core.rig.Skeleton` (several roots allowed). Names are the
  node names, ``joint_<node index>`` for unnamed nodes. Root joints' rest transforms include
  the world transform of their non-joint ancestors (Blender's ``Armature`` with scale 0.01).
- **Bind transforms**: ``X @ inverse(inverseBindMatrices)`` -- from the IBMs, not the node rest
  pose, which can differ. The IBMs map mesh space to joint space but do not say where the
  bind pose stands in the scene: some files make them from the joints' world transforms
  (Blender's exporter: mannequiny, Michelle; ``X`` is identity), others relative to the skeleton's parent,
  leaving out the nodes above it (COLLADA2GLTF's Z-up -> Y-up ``matrix`` node in CesiumMan,
  an ``Armature`` at -90 degrees X and scale 0.01 or 100). ``X`` is the spec's skinning matrix
  ``world(r) @ IBM(r)`` of the skin's root joint ``r`` in the rest pose (every ancestor
  included; the root with the most joints when there are several, with a note if they
  disagree), which is how Blender's importer places the bind pose: the bind pose then stands
  where the file's rest pose does, upright and at the file's size (a uniform scale there goes
  to ``meters_per_unit`` in :func:`~worker.core.rig.normalize_unit_scale`). Any ``X`` skins
  exactly as the spec does (``world(j, t) @ inverse(bind(j)) @ X == world(j, t) @ IBM(j)``);
  ``X`` only decides where capsules are fitted and what ``Mesh.bind_points`` returns. A joint
  listed by several skins keeps the first skin's bind; a later skin whose bind matrices differ
  from the kept ones by one common transform gets that transform as its meshes' ``geom_bind``
  (exact); otherwise a warning says so.
- **Meshes**: each primitive of a skinned mesh node (primitives sharing one vertex buffer are
  merged) becomes a :class:`~worker.core.rig.Mesh` in the space the inverse bind matrices
  expect, ``geom_bind`` = the skin's ``X``; the skinned node's own transform and its ancestors
  play no part (the glTF spec ignores them).
  All ``JOINTS_n`` / ``WEIGHTS_n`` sets are kept (non-zero influences first, columns that
  are zero everywhere dropped). An unskinned mesh under a joint is bound rigidly to the
  nearest joint with ``geom_bind = bind(joint) @ (joint -> node, rest pose)``, which is the
  node's world transform when bind and rest agree and keeps the mesh on its joint when they
  do not; other unskinned meshes are left out with ``SKIN_UNUSED_MESH``. Morph targets are
  ignored; POINTS / LINES primitives are left out with a warning; strips and fans become
  triangles.
- **Animations**: translation / rotation / scale channels (LINEAR, STEP, CUBICSPLINE) are
  resampled to a fixed rate: the lowest of 24, 25, 30, 48, 50, 60, 90, 100, 120 fps whose frame
  grid (anchored at time 0, else at the clip's first key) holds every key time, so every key
  is sampled exactly; otherwise the finest key spacing rounded up, clamped to 24-120 fps.
  STEP keys therefore become one-frame ramps; CUBICSPLINE curves are evaluated at every frame.
  ``start_frame`` is fractional when the grid is anchored at a first key off the time-0 grid
  (Blender clips starting at 1/30 s with 24 fps keys: 0.8). Root joints' samples include their
  non-joint ancestors, animated or not (``decompose(A(t) @ L(t))``). Morph-target
  ``weights`` channels are ignored (a note says so).

Only the default scene's mesh nodes are read (all nodes if the file has no scenes); joints are
taken from every skin. Everything read from the file is validated; any problem raises
:class:`CapfitError` with an ``IMPORT_...`` or ``SKIN_...`` code and a JSON pointer
(``/accessors/3``, ``/meshes/0/primitives/0/attributes/JOINTS_0``).
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.limits import Limits
from worker.core.rig import Animation, Mesh, Rig, build_skeleton, check_negative_weights
from worker.issues import CapfitError, Issue, issue

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942

COMPONENT_DTYPES: dict[int, np.dtype[Any]] = {
    5120: np.dtype("<i1"), 5121: np.dtype("<u1"), 5122: np.dtype("<i2"),
    5123: np.dtype("<u2"), 5125: np.dtype("<u4"), 5126: np.dtype("<f4"),
}
TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Normalized integers map to [0, 1] (unsigned) or [-1, 1] (signed, clamped): glTF 2.0 3.11.
NORMALIZE_DIVISOR = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
FLOAT = 5126
UNSIGNED_INDEX_TYPES = (5121, 5123, 5125)
JOINT_INDEX_TYPES = (5121, 5123)
# Extensions that replace the vertex data: without a decoder the accessors are empty or zeros.
UNSUPPORTED_REQUIRED = {"KHR_draco_mesh_compression", "EXT_meshopt_compression",
                        "KHR_meshopt_compression"}
CANDIDATE_FPS = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 90.0, 100.0, 120.0)
MIN_FPS, MAX_FPS = 24.0, 120.0
SAMPLE_CHUNK = 4096  # frames sampled at once
MODE_NAMES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP", 4: "TRIANGLES",
              5: "TRIANGLE_STRIP", 6: "TRIANGLE_FAN"}
_SET_ATTRIBUTE = re.compile(r"^(JOINTS|WEIGHTS)_(\d+)$")


# --------------------------------------------------------------------------------------------
# JSON access with validation
# --------------------------------------------------------------------------------------------


def pointer(*parts: object) -> str:
    """A JSON pointer (RFC 6901) from path parts: ``pointer("meshes", 0) == "/meshes/0"``."""
    text = "/" + "/".join(map(str, parts))
    if "~" not in text and text.count("/") == len(parts):
        return text
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in parts)


def _parse_error(ptr: str, detail: str) -> CapfitError:
    return CapfitError("IMPORT_PARSE_FAILED", ptr, detail=detail)


def _bad_ref(ptr: str, detail: str) -> CapfitError:
    return CapfitError("IMPORT_BAD_REFERENCE", ptr, detail=detail)


def _obj(value: Any, ptr: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _parse_error(ptr, f"expected a JSON object at '{ptr or '/'}', "
                                f"got {type(value).__name__}")
    return value


def _list(obj: dict[str, Any], key: str, ptr: str, required: bool = False) -> list[Any]:
    if key not in obj:
        if required:
            raise _parse_error(pointer_join(ptr, key), f"required property '{key}' is missing")
        return []
    value = obj[key]
    if not isinstance(value, list):
        raise _parse_error(pointer_join(ptr, key), f"'{key}' must be an array")
    return value


def pointer_join(ptr: str, *parts: object) -> str:
    return ptr + pointer(*parts)


def _int(obj: dict[str, Any], key: str, ptr: str, default: int | None = None,
         minimum: int = 0, maximum: int | None = None) -> int:
    # Pointers are built only on failure: this runs for every property read.
    if key not in obj:
        if default is None:
            raise _parse_error(pointer_join(ptr, key), f"required property '{key}' is missing")
        return default
    value = obj[key]
    # bool is an int subclass in Python; JSON true is not an integer.
    if type(value) is not int:
        raise _parse_error(pointer_join(ptr, key), f"'{key}' must be an integer, "
                                                   f"got {value!r:.40}")
    if value < minimum or (maximum is not None and value > maximum):
        span = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
        raise _parse_error(pointer_join(ptr, key), f"'{key}' is {value}, must be {span}")
    return value


def _ref(obj: dict[str, Any], key: str, ptr: str, count: int, what: str,
         required: bool = True) -> int | None:
    """An index into a top-level array, or None when optional and absent."""
    if key not in obj and not required:
        return None
    index = _int(obj, key, ptr)
    if index >= count:
        raise _bad_ref(pointer_join(ptr, key), f"'{key}' refers to {what} {index}, "
                                                f"but the file has {count}")
    return index


def _str(obj: dict[str, Any], key: str) -> str:
    """A lenient string read (names, generator): non-strings count as absent."""
    value = obj.get(key)
    return value if isinstance(value, str) else ""


def _numbers(obj: dict[str, Any], key: str, ptr: str, length: int) -> FloatArray | None:
    if key not in obj:
        return None
    where = pointer_join(ptr, key)
    value = obj[key]
    if (not isinstance(value, list) or len(value) != length
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise _parse_error(where, f"'{key}' must be an array of {length} numbers")
    try:
        arr = np.array([float(v) for v in value], dtype=np.float64)
    except OverflowError:  # a JSON integer beyond float range
        raise CapfitError("IMPORT_NON_FINITE", where, what=f"'{key}'") from None
    if not np.isfinite(arr).all():
        raise CapfitError("IMPORT_NON_FINITE", where, what=f"'{key}'")
    return arr


def _sniff(data: bytes) -> str:
    """What a file that is not glTF looks like, for the mismatch message."""
    head = bytes(data[:16])
    known = [(b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"),
             (b"PK\x03\x04", "a ZIP archive (USDZ?)"), (b"Kaydara FBX", "a binary FBX file"),
             (b"; FBX", "an ASCII FBX file"), (b"PXR-USDC", "a USD crate file"),
             (b"#usda", "a USDA text file"), (b"glTF", "a binary GLB file"),
             (b"\x00\x00\x00\x00", "zero bytes")]
    for magic, what in known:
        if head.startswith(magic):
            return what
    if head.lstrip()[:1] == b"{":
        return "JSON text (a .gltf file?)"
    return f"starts with bytes {head[:8].hex()}"


# --------------------------------------------------------------------------------------------
# The reader: container, buffers, accessors
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AccessorInfo:
    """The validated header of one accessor (nothing decoded yet)."""

    index: int
    count: int
    component_type: int
    type: str
    components: int
    normalized: bool


class GltfReader:
    """A validated glTF document: the JSON, lazily loaded buffers and numpy accessor decoding.

    Build one with :meth:`from_glb` or :meth:`from_gltf`. Decoded accessors are cached, so
    samplers sharing one time accessor (common) decode it once.

    Parameters
    ----------
    document : dict
        The parsed JSON root.
    bin_chunk : bytes-like or None
        The GLB ``BIN`` chunk (buffer 0 of a GLB without ``uri``).
    base_dir : Path or None
        Folder that external buffer URIs are resolved in (and confined to).
    limits : Limits
    binary : bool
        True for GLB (buffer 0 may omit its ``uri``).
    """

    def __init__(self, document: dict[str, Any], bin_chunk: bytes | memoryview | None,
                 base_dir: Path | None, limits: Limits, binary: bool) -> None:
        self.json = document
        self.limits = limits
        self.base_dir = base_dir
        self.binary = binary
        self._bin = bin_chunk
        self._buffers: dict[int, memoryview] = {}
        self._raw: dict[int, NDArray[Any]] = {}
        self._info: dict[int, AccessorInfo] = {}
        self._decoded_bytes = 0
        self._check_asset()

    # -- construction ---------------------------------------------------------------------

    @classmethod
    def from_glb(cls, data: bytes, base_dir: Path | None = None,
                 limits: Limits | None = None) -> GltfReader:
        """Split a GLB container into its JSON and BIN chunks and parse the JSON."""
        limits = limits or Limits()
        if len(data) < 12:
            if GLB_MAGIC.startswith(bytes(data[:4])) and data:
                raise CapfitError("IMPORT_TRUNCATED", "GLB header",
                                  detail=f"{len(data)} bytes, a GLB header needs 12")
            raise CapfitError("IMPORT_FORMAT_MISMATCH", "GLB header", expected="binary glTF (GLB)",
                              detail=_sniff(data))
        if bytes(data[:4]) != GLB_MAGIC:
            raise CapfitError("IMPORT_FORMAT_MISMATCH", "GLB header", expected="binary glTF (GLB)",
                              detail=_sniff(data))
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", "GLB header",
                              detail=f"GLB container version {version} (only glTF 2.0 is read)")
        if length > len(data):
            raise CapfitError("IMPORT_TRUNCATED", "GLB header",
                              detail=f"header says {length} bytes, the file has {len(data)}")
        if length < len(data):
            raise _parse_error("GLB header", f"header says {length} bytes, "
                                             f"the file has {len(data)}")
        view = memoryview(data)
        offset, chunk_index = 12, 0
        json_chunk: memoryview | None = None
        bin_chunk: memoryview | None = None
        while offset < length:
            where = f"GLB chunk {chunk_index}"
            if offset + 8 > length:
                raise _parse_error(where, f"chunk header at byte {offset} runs past the end")
            chunk_length, chunk_type = struct.unpack_from("<II", data, offset)
            start, end = offset + 8, offset + 8 + chunk_length
            if end > length:
                raise _parse_error(where, f"chunk length {chunk_length} at byte {offset} runs "
                                          f"past the end of the {length}-byte file")
            if chunk_index == 0:
                if chunk_type != CHUNK_JSON:
                    raise _parse_error(where, f"first chunk must be JSON, got type "
                                              f"0x{chunk_type:08x}")
                json_chunk = view[start:end]
            elif chunk_type == CHUNK_JSON:
                raise _parse_error(where, "a second JSON chunk")
            elif chunk_type == CHUNK_BIN:
                if bin_chunk is not None:
                    raise _parse_error(where, "a second BIN chunk")
                bin_chunk = view[start:end]
            # Other chunk types are extension data: skipped, as the spec asks. chunkLength
            # includes the padding to 4 bytes, so the next chunk starts right at ``end``.
            offset = end
            chunk_index += 1
        if json_chunk is None:
            raise CapfitError("IMPORT_TRUNCATED", "GLB chunk 0", detail="the GLB has no JSON chunk")
        document = _parse_json(bytes(json_chunk), "GLB JSON chunk")
        return cls(document, bin_chunk, base_dir, limits, binary=True)

    @classmethod
    def from_gltf(cls, data: bytes, base_dir: Path | None = None,
                  limits: Limits | None = None) -> GltfReader:
        """Parse a ``.gltf`` JSON document (buffers by URI)."""
        limits = limits or Limits()
        stripped = bytes(data[:64]).lstrip(b"\xef\xbb\xbf \t\r\n")
        if not stripped.startswith(b"{"):
            raise CapfitError("IMPORT_FORMAT_MISMATCH", "", expected="glTF JSON",
                              detail=_sniff(data))
        return cls(_parse_json(bytes(data), ""), None, base_dir, limits, binary=False)

    def _check_asset(self) -> None:
        asset = _obj(self.json.get("asset"), "/asset")
        version = asset.get("version")
        if not isinstance(version, str):
            raise _parse_error("/asset/version", "asset.version is missing or not a string")
        if not re.fullmatch(r"2\.\d+", version):
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", "/asset/version",
                              detail=f"glTF version {version!r:.20} (only 2.x is read)")
        min_version = asset.get("minVersion")
        if isinstance(min_version, str) and min_version not in ("2.0",):
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", "/asset/minVersion",
                              detail=f"the file needs glTF {min_version!r:.20}")
        for i, name in enumerate(_list(self.json, "extensionsRequired", "")):
            if name in UNSUPPORTED_REQUIRED:
                raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", pointer("extensionsRequired", i),
                                  detail=f"required extension {name} (compressed geometry); "
                                         "decompress the file first (gltf-transform)")

    # -- JSON helpers ---------------------------------------------------------------------

    def items(self, key: str) -> list[Any]:
        """A top-level array (``nodes``, ``meshes``...), ``[]`` when absent."""
        return _list(self.json, key, "")

    def item(self, key: str, index: int) -> dict[str, Any]:
        return _obj(self.items(key)[index], pointer(key, index))

    @property
    def generator(self) -> str:
        return _str(_obj(self.json.get("asset"), "/asset"), "generator")

    # -- buffers --------------------------------------------------------------------------

    def buffer(self, index: int) -> memoryview:
        """The bytes of buffer ``index``, exactly ``byteLength`` long."""
        if index in self._buffers:
            return self._buffers[index]
        ptr = pointer("buffers", index)
        buf = self.item("buffers", index)
        length = _int(buf, "byteLength", ptr, minimum=1)
        uri = buf.get("uri")
        if uri is None:
            if not self.binary or index != 0:
                raise _parse_error(ptr, "buffer has no uri (only buffer 0 of a GLB may omit it)")
            if self._bin is None:
                raise CapfitError("IMPORT_TRUNCATED", ptr,
                                  detail="buffer 0 refers to the GLB BIN chunk, which is missing")
            data = memoryview(self._bin)
            where = "the GLB BIN chunk"
        elif isinstance(uri, str):
            data = memoryview(self._read_uri(uri, length, pointer_join(ptr, "uri")))
            where = "its data"
        else:
            raise _parse_error(pointer_join(ptr, "uri"), "uri must be a string")
        if len(data) < length:
            raise CapfitError("IMPORT_TRUNCATED", ptr,
                              detail=f"byteLength is {length} but {where} has {len(data)} bytes")
        self._buffers[index] = data[:length]
        return self._buffers[index]

    def _read_uri(self, uri: str, length: int, ptr: str) -> bytes:
        if uri.startswith("data:"):
            header, comma, payload = uri.partition(",")
            if not comma:
                raise _parse_error(ptr, "data URI without ','")
            if not header.endswith(";base64"):
                raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", ptr,
                                  detail="data URI that is not base64")
            try:
                return base64.b64decode(payload, validate=True)
            except (binascii.Error, ValueError) as err:
                raise _parse_error(ptr, f"bad base64 in data URI: {err}") from None
        return self._read_external(uri, length, ptr)

    def _read_external(self, uri: str, length: int, ptr: str) -> bytes:
        from urllib.parse import unquote, urlsplit

        parts = urlsplit(uri)
        if parts.scheme or parts.netloc:
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", ptr,
                              detail=f"buffer URI {uri!r:.60} is not a relative file path")
        rel = unquote(parts.path)
        if not rel or "\x00" in rel or rel.startswith(("/", "\\")):
            raise _bad_ref(ptr, f"buffer URI {uri!r:.60} is not a relative file path")
        if self.base_dir is None:
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", ptr,
                              detail="external buffer, but the document was read without a folder")
        try:
            base = self.base_dir.resolve()
            target = (base / rel).resolve()
            if not target.is_relative_to(base):
                raise _bad_ref(ptr, f"buffer URI {uri!r:.60} points outside the file's folder")
            if not target.is_file():
                raise CapfitError("IMPORT_FILE_NOT_FOUND", ptr, path=rel)
            size = target.stat().st_size
            self.limits.check("external buffer size (bytes)", size, self.limits.max_file_bytes,
                              pointer=ptr)
            with target.open("rb") as fh:
                return fh.read(length)
        except (OSError, ValueError) as err:
            raise _bad_ref(ptr, f"cannot read buffer {uri!r:.60}: {err}") from None

    def buffer_view(self, index: int) -> tuple[memoryview, int | None]:
        """The bytes of one bufferView and its ``byteStride`` (None when tightly packed)."""
        ptr = pointer("bufferViews", index)
        bv = self.item("bufferViews", index)
        buffer_index = _ref(bv, "buffer", ptr, len(self.items("buffers")), "buffer")
        assert buffer_index is not None
        offset = _int(bv, "byteOffset", ptr, default=0)
        length = _int(bv, "byteLength", ptr, minimum=1)
        stride = _int(bv, "byteStride", ptr, minimum=4, maximum=252) if "byteStride" in bv else None
        if stride is not None and stride % 4:
            raise _parse_error(pointer_join(ptr, "byteStride"),
                               f"byteStride {stride} is not a multiple of 4")
        data = self.buffer(buffer_index)
        if offset + length > len(data):
            raise _bad_ref(ptr, f"bytes {offset}..{offset + length} are outside buffer "
                                f"{buffer_index} ({len(data)} bytes)")
        return data[offset:offset + length], stride

    # -- accessors ------------------------------------------------------------------------

    def accessor_info(self, index: int) -> AccessorInfo:
        """The validated header of accessor ``index`` (the caller checked the index)."""
        if index in self._info:
            return self._info[index]
        ptr = pointer("accessors", index)
        acc = self.item("accessors", index)
        count = _int(acc, "count", ptr, minimum=1)
        ctype = _int(acc, "componentType", ptr, minimum=0)
        if ctype not in COMPONENT_DTYPES:
            raise _parse_error(pointer_join(ptr, "componentType"),
                               f"componentType {ctype} is not a glTF 2.0 component type")
        kind = acc.get("type")
        if not isinstance(kind, str) or kind not in TYPE_COMPONENTS:
            raise _parse_error(pointer_join(ptr, "type"), f"accessor type {kind!r:.20} is unknown")
        normalized = acc.get("normalized", False)
        if not isinstance(normalized, bool):
            raise _parse_error(pointer_join(ptr, "normalized"), "normalized must be a boolean")
        if normalized and ctype not in NORMALIZE_DIVISOR:
            raise _parse_error(pointer_join(ptr, "normalized"),
                               f"componentType {ctype} cannot be normalized")
        info = AccessorInfo(index, count, ctype, kind, TYPE_COMPONENTS[kind], normalized)
        self._info[index] = info
        return info

    def raw(self, index: int) -> NDArray[Any]:
        """Accessor ``index`` as stored: ``(count, components)`` in its component dtype.

        Applies ``byteStride`` and sparse substitution; bounds are checked before any view
        is made, so a declared count larger than the data is a coded error, not a crash.
        """
        if index in self._raw:
            return self._raw[index]
        info = self.accessor_info(index)
        ptr = pointer("accessors", index)
        acc = self.item("accessors", index)
        dtype = COMPONENT_DTYPES[info.component_type]
        if info.type in ("MAT2", "MAT3") and dtype.itemsize < 4:
            # Column padding of small matrices: nothing capfit reads uses them.
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", ptr,
                              detail=f"{info.type} accessor of {dtype.itemsize}-byte components")
        element = info.components * dtype.itemsize
        out_bytes = info.count * info.components * 8  # decoded later as float64 / int64
        self._decoded_bytes += out_bytes
        self.limits.check("decoded accessor data (bytes)", self._decoded_bytes,
                          self.limits.load_memory_bytes // 4, pointer=ptr)
        if "bufferView" in acc:
            bv_index = _ref(acc, "bufferView", ptr, len(self.items("bufferViews")), "bufferView")
            assert bv_index is not None
            data, stride = self.buffer_view(bv_index)
            stride = stride or element
            if stride < element:
                raise _parse_error(pointer("bufferViews", bv_index, "byteStride"),
                                   f"byteStride {stride} is smaller than the {element}-byte "
                                   f"elements of accessor {index}")
            offset = _int(acc, "byteOffset", ptr, default=0)
            end = offset + stride * (info.count - 1) + element
            if end > len(data):
                raise _bad_ref(ptr, f"{info.count} elements of {element} bytes (stride {stride}) "
                                    f"from offset {offset} need {end} bytes, bufferView "
                                    f"{bv_index} has {len(data)}")
            arr = np.ndarray((info.count, info.components), dtype=dtype, buffer=data,
                             offset=offset, strides=(stride, dtype.itemsize)).copy()
        else:
            # No data: zeros (then usually sparse). Bound the allocation by the file limit.
            self.limits.check("accessor without data (bytes)", info.count * element,
                              self.limits.max_file_bytes, pointer=ptr)
            arr = np.zeros((info.count, info.components), dtype=dtype)
        if "sparse" in acc:
            self._apply_sparse(arr, _obj(acc["sparse"], pointer_join(ptr, "sparse")), info,
                               pointer_join(ptr, "sparse"))
        self._raw[index] = arr
        return arr

    def _apply_sparse(self, arr: NDArray[Any], sparse: dict[str, Any], info: AccessorInfo,
                      ptr: str) -> None:
        count = _int(sparse, "count", ptr, minimum=1, maximum=info.count)
        ind = _obj(sparse.get("indices"), pointer_join(ptr, "indices"))
        val = _obj(sparse.get("values"), pointer_join(ptr, "values"))
        ind_type = _int(ind, "componentType", pointer_join(ptr, "indices"))
        if ind_type not in UNSIGNED_INDEX_TYPES:
            raise _parse_error(pointer_join(ptr, "indices", "componentType"),
                               f"sparse index componentType {ind_type} is not unsigned")
        idx = self._packed(ind, COMPONENT_DTYPES[ind_type], count, 1,
                           pointer_join(ptr, "indices"))[:, 0].astype(np.int64)
        if (idx >= info.count).any():
            raise _bad_ref(pointer_join(ptr, "indices"),
                           f"sparse index {int(idx.max())} >= accessor count {info.count}")
        if count > 1 and (np.diff(idx) <= 0).any():
            raise _parse_error(pointer_join(ptr, "indices"),
                               "sparse indices are not strictly increasing")
        values = self._packed(val, arr.dtype, count, info.components, pointer_join(ptr, "values"))
        arr[idx] = values

    def _packed(self, obj: dict[str, Any], dtype: np.dtype[Any], count: int, components: int,
                ptr: str) -> NDArray[Any]:
        """Tightly packed sparse indices or values."""
        bv_index = _ref(obj, "bufferView", ptr, len(self.items("bufferViews")), "bufferView")
        assert bv_index is not None
        data, _stride = self.buffer_view(bv_index)
        offset = _int(obj, "byteOffset", ptr, default=0)
        need = offset + count * components * dtype.itemsize
        if need > len(data):
            raise _bad_ref(ptr, f"{count} sparse elements need {need} bytes, bufferView "
                                f"{bv_index} has {len(data)}")
        return np.frombuffer(data, dtype=dtype, count=count * components,
                             offset=offset).reshape(count, components).copy()

    def floats(self, index: int, use: str, types: tuple[str, ...],
               component_types: tuple[int, ...] | None = None,
               require_normalized: bool = False) -> FloatArray:
        """A float accessor as ``(count, components)`` float64, normalization applied.

        Parameters
        ----------
        index : int
        use : str
            JSON pointer of the referencing property (named in errors).
        types : tuple of str
            Allowed accessor types (``"VEC3"``...).
        component_types : tuple of int, optional
            Allowed component types (default: any).
        require_normalized : bool
            Integer component types must be ``normalized`` (weights, rotations).
        """
        info = self.check_use(index, use, types, component_types)
        if require_normalized and info.component_type != FLOAT and not info.normalized:
            raise _parse_error(use, f"accessor {index} has integer components but is not "
                                    "normalized")
        raw = self.raw(index)
        out = raw.astype(np.float64)
        if info.normalized:
            out /= NORMALIZE_DIVISOR[info.component_type]
            if info.component_type in (5120, 5122):
                np.maximum(out, -1.0, out=out)
        if info.component_type == FLOAT and not np.isfinite(out).all():
            raise CapfitError("IMPORT_NON_FINITE", pointer("accessors", index),
                              what=f"accessor {index} (used by {use})")
        return out

    def ints(self, index: int, use: str, types: tuple[str, ...],
             component_types: tuple[int, ...], stored: bool = False) -> NDArray[np.integer]:
        """An integer accessor (indices, joints) as ``(count, components)`` int64, or with
        ``stored`` in its own component dtype (the decoded array itself: not to be written)."""
        info = self.check_use(index, use, types, component_types)
        if info.normalized:
            raise _parse_error(use, f"accessor {index} must not be normalized")
        raw = self.raw(index)
        return raw if stored else raw.astype(np.int64)

    def check_use(self, index: int, use: str, types: tuple[str, ...],
                  component_types: tuple[int, ...] | None) -> AccessorInfo:
        """Validate that accessor ``index`` exists and has an allowed type for ``use``."""
        if isinstance(index, bool) or not isinstance(index, int):
            raise _parse_error(use, f"accessor index must be an integer, got {index!r:.20}")
        if not 0 <= index < len(self.items("accessors")):
            raise _bad_ref(use, f"refers to accessor {index}, but the file has "
                                f"{len(self.items('accessors'))}")
        info = self.accessor_info(index)
        if info.type not in types:
            raise _parse_error(use, f"accessor {index} has type {info.type}, expected "
                                    + " or ".join(types))
        if component_types is not None and info.component_type not in component_types:
            raise _parse_error(use, f"accessor {index} has componentType {info.component_type}, "
                                    f"expected one of {list(component_types)}")
        return info


def _parse_json(data: bytes, where: str) -> dict[str, Any]:
    try:
        text = data.decode("utf-8-sig")
        document = json.loads(text)
    except UnicodeDecodeError as err:
        raise _parse_error(where, f"JSON is not UTF-8: {err}") from None
    except RecursionError:
        raise _parse_error(where, "JSON is nested too deeply") from None
    except ValueError as err:  # JSONDecodeError, and int-string-length limits
        raise _parse_error(where, f"invalid JSON: {err}") from None
    if not isinstance(document, dict):
        raise _parse_error(where, "the JSON root is not an object")
    return document


# --------------------------------------------------------------------------------------------
# Animation sampling
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Building the rig
# --------------------------------------------------------------------------------------------


@dataclass
class _Skin:
    index: int
    joints: list[int]
    """Node index of each skin joint."""
    inverse_binds: FloatArray
    """(len(joints), 4, 4)."""
    geom_bind: FloatArray
    """(4, 4) mesh-space to rig-space transform of this skin's meshes (identity unless the
    skin's bind matrices differ from an earlier skin's by one common transform)."""


class _RigBuilder:
    def __init__(self, reader: GltfReader, file: str) -> None:
        self.r = reader
        self.file = file
        self.limits = reader.limits
        self.notes: list[Issue] = []
        self._note_keys: set[str] = set()

    def note(self, code: str, ptr: str = "", key: str | None = None, **args: Any) -> None:
        """Add a note once per ``key`` (repeated findings are reported once)."""
        key = key or f"{code}:{ptr}"
        if key not in self._note_keys:
            self._note_keys.add(key)
            self.notes.append(issue(code, ptr, self.file, **args))

    # -- node tree ------------------------------------------------------------------------

    def read_nodes(self) -> None:
        nodes = self.r.items("nodes")
        count = len(nodes)
        self.node_count = count
        self.parent = np.full(count, -1, dtype=np.int64)
        self.children: list[list[int]] = [[] for _ in range(count)]
        self.local = np.zeros((count, 4, 4))
        self.base_t = np.zeros((count, 3))
        self.base_r = np.zeros((count, 4))
        self.base_s = np.ones((count, 3))
        self.has_matrix = np.zeros(count, dtype=bool)
        for i in range(count):
            ptr = pointer("nodes", i)
            node = _obj(nodes[i], ptr)
            for c, child in enumerate(_list(node, "children", ptr)):
                where = pointer_join(ptr, "children", c)
                if isinstance(child, bool) or not isinstance(child, int):
                    raise _parse_error(where, "child index must be an integer")
                if not 0 <= child < count:
                    raise _bad_ref(where, f"child {child} is not a node (the file has {count})")
                if child == i:
                    raise _bad_ref(where, f"node {i} lists itself as a child")
                if self.parent[child] >= 0:
                    raise _bad_ref(where, f"node {child} has two parents "
                                          f"({int(self.parent[child])} and {i})")
                self.parent[child] = i
                self.children[i].append(child)
            self._read_transform(i, node, ptr)
        # Parents-first order of every node; nodes never reached sit on a cycle.
        order: list[int] = []
        stack = [i for i in range(count - 1, -1, -1) if self.parent[i] < 0]
        while stack:
            i = stack.pop()
            order.append(i)
            stack.extend(reversed(self.children[i]))
        if len(order) != count:
            seen = np.zeros(count, dtype=bool)
            seen[order] = True
            first = int(np.nonzero(~seen)[0][0])
            raise _bad_ref(pointer("nodes", first, "children"),
                           f"the node hierarchy has a cycle through node {first}")
        self.order = order
        self.world = self.local.copy()
        for i in order:
            p = self.parent[i]
            if p >= 0:
                self.world[i] = self.world[p] @ self.local[i]

    def _read_transform(self, i: int, node: dict[str, Any], ptr: str) -> None:
        matrix = _numbers(node, "matrix", ptr, 16)
        t = _numbers(node, "translation", ptr, 3)
        r = _numbers(node, "rotation", ptr, 4)
        s = _numbers(node, "scale", ptr, 3)
        if matrix is not None:
            m = matrix.reshape(4, 4).T  # glTF stores column-major
            if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
                raise _parse_error(pointer_join(ptr, "matrix"), "node matrix is not affine")
            m[3] = [0, 0, 0, 1]
            self.local[i] = m
            self.has_matrix[i] = True
            bt, br, bs = tf.decompose_trs(m)
            self.base_t[i], self.base_r[i], self.base_s[i] = bt, br, bs
            return
        if r is not None:
            norm = float(np.linalg.norm(r))
            if norm < 1e-6:
                raise _parse_error(pointer_join(ptr, "rotation"), "rotation quaternion is zero")
            r = r / norm
        self.base_t[i] = t if t is not None else 0.0
        self.base_r[i] = r if r is not None else (0.0, 0.0, 0.0, 1.0)
        self.base_s[i] = s if s is not None else 1.0
        self.local[i] = tf.compose_trs(self.base_t[i], self.base_r[i], self.base_s[i])

    def ancestors(self, node: int) -> list[int]:
        """From ``node``'s parent up to its root (cycles are excluded by :meth:`read_nodes`)."""
        chain = []
        p = int(self.parent[node])
        while p >= 0:
            chain.append(p)
            p = int(self.parent[p])
        return chain

    # -- skins and the skeleton -----------------------------------------------------------

    def read_skins(self) -> None:
        skins = self.r.items("skins")
        self.skins: list[_Skin] = []
        for s in range(len(skins)):
            ptr = pointer("skins", s)
            skin = _obj(skins[s], ptr)
            joints = []
            for k, node in enumerate(_list(skin, "joints", ptr, required=True)):
                where = pointer_join(ptr, "joints", k)
                if isinstance(node, bool) or not isinstance(node, int):
                    raise _parse_error(where, "joint must be a node index")
                if not 0 <= node < self.node_count:
                    raise _bad_ref(where, f"joint {node} is not a node (the file has "
                                          f"{self.node_count})")
                joints.append(node)
            if not joints:
                raise _parse_error(pointer_join(ptr, "joints"), "skin has no joints")
            if len(set(joints)) != len(joints):
                raise _bad_ref(pointer_join(ptr, "joints"), "skin lists a joint twice")
            _ref(skin, "skeleton", ptr, self.node_count, "node", required=False)
            ibm_index = _ref(skin, "inverseBindMatrices", ptr, len(self.r.items("accessors")),
                             "accessor", required=False)
            if ibm_index is None:
                ibms = np.tile(np.eye(4), (len(joints), 1, 1))  # the spec's default
            else:
                use = pointer_join(ptr, "inverseBindMatrices")
                flat = self.r.floats(ibm_index, use, ("MAT4",), (FLOAT,))
                if len(flat) < len(joints):
                    raise _bad_ref(use, f"accessor {ibm_index} has {len(flat)} matrices for "
                                        f"{len(joints)} joints")
                # Column-major 16 floats -> (4, 4) column-vector matrices.
                ibms = flat[:len(joints)].reshape(-1, 4, 4).transpose(0, 2, 1).copy()
                if not np.allclose(ibms[:, 3], [0, 0, 0, 1], atol=1e-5):
                    raise CapfitError("SKIN_BAD_BIND_TRANSFORM", use)
                ibms[:, 3] = [0, 0, 0, 1]
                det = np.linalg.det(ibms[:, :3, :3])
                if (np.abs(det) < 1e-18).any():
                    bad = int(np.nonzero(np.abs(det) < 1e-18)[0][0])
                    raise CapfitError("SKIN_BAD_BIND_TRANSFORM", pointer_join(use, bad))
            self.skins.append(_Skin(s, joints, ibms, np.eye(4)))

    def build_skeleton(self) -> None:
        skin_joints: set[int] = set()
        for skin in self.skins:
            skin_joints.update(skin.joints)
        # Nodes between two skin joints join the skeleton (derived bind).
        in_skeleton = set(skin_joints)
        for j in skin_joints:
            path: list[int] = []
            for p in self.ancestors(j):
                if p in skin_joints:
                    in_skeleton.update(path)
                    break
                path.append(p)
        self.limits.check("joint count", len(in_skeleton), self.limits.max_joints,
                          pointer="/skins")
        joint_nodes = [n for n in self.order if n in in_skeleton]  # file hierarchy order
        slot = {n: k for k, n in enumerate(joint_nodes)}
        parents = [slot[int(self.parent[n])] if self.parent[n] >= 0
                   and int(self.parent[n]) in slot else -1 for n in joint_nodes]
        nodes_json = self.r.items("nodes")
        names = []
        for n in joint_nodes:
            name = _str(nodes_json[n], "name")
            names.append(name if name else f"joint_{n}")
        # Roots carry their non-joint ancestors' transform: rest_local = world.
        rest = np.stack([self.world[n] if parents[k] < 0 else self.local[n]
                         for k, n in enumerate(joint_nodes)])
        bind, has_bind = self._binds(joint_nodes, slot)
        skeleton, new_index, notes = build_skeleton(names, parents, rest, bind, has_bind)
        if any(n.code == "SKIN_MISSING_BIND_TRANSFORM" for n in notes):
            # Expected for in-between nodes; say which kind of joints they are.
            self.note("IMPORT_NOTE", "/skins", detail=f"{int((~has_bind).sum())} joint nodes are "
                      "not listed by any skin but sit between skin joints; their bind "
                      "transform is derived from the rest pose")
        else:
            self.notes.extend(notes)
        self.skeleton = skeleton
        self.joint_nodes = joint_nodes
        self.joint_of_node = {n: int(new_index[slot[n]]) for n in joint_nodes}
        self.joint_node_set = set(joint_nodes)
        dupes = len(names) - len(set(skeleton.names))
        if dupes:
            self.note("IMPORT_NOTE", "/nodes", detail=f"{dupes} joint names are used more than "
                      "once; joint paths are made unique")

    def _binds(self, joint_nodes: list[int], slot: dict[int, int]
               ) -> tuple[FloatArray, NDArray[np.bool_]]:
        bind = np.tile(np.eye(4), (len(joint_nodes), 1, 1))
        has_bind = np.zeros(len(joint_nodes), dtype=bool)
        for skin in self.skins:
            binds = tf.invert_affine(skin.inverse_binds)
            shared = [k for k, n in enumerate(skin.joints) if has_bind[slot[n]]]
            if shared:
                # bind_kept(j) @ IBM_s(j) is the mesh transform this skin needs; exact when it
                # is the same for every shared joint.
                first = shared[0]
                geom = bind[slot[skin.joints[first]]] @ skin.inverse_binds[first]
                scale = max(1.0, float(np.abs(geom).max()))
                worst = max(float(np.abs(bind[slot[skin.joints[k]]] @ skin.inverse_binds[k]
                                         - geom).max()) for k in shared)
                ptr = pointer("skins", skin.index, "inverseBindMatrices")
                if worst > 1e-5 * scale:
                    self.note("IMPORT_WARNING", ptr, detail=(
                        f"skin {skin.index} shares joints with an earlier skin but has other "
                        "inverse bind matrices; the earlier skin's bind transforms are kept, so "
                        f"this skin's meshes deform approximately (mismatch {worst:.3g})"))
                elif not np.allclose(geom, np.eye(4), atol=1e-6 * scale):
                    self.note("IMPORT_NOTE", ptr, detail=(
                        f"skin {skin.index}'s bind matrices differ from an earlier skin's by one "
                        "transform; it is used as the mesh bind transform"))
                skin.geom_bind = geom
                binds = geom @ binds
            else:
                # Where the bind pose stands: the IBMs map mesh space to joint space, but
                # say nothing of the nodes above the skeleton (a Z-up -> Y-up matrix, an
                # Armature at -90 degrees X and scale 0.01), which the file's rest pose
                # includes. Anchored at a root joint, as Blender's importer does.
                anchor = self._bind_anchor(skin)
                skin.geom_bind = anchor
                binds = anchor @ binds
            for k, node in enumerate(skin.joints):
                if not has_bind[slot[node]]:
                    bind[slot[node]] = binds[k]
                    has_bind[slot[node]] = True
        return bind, has_bind

    def _bind_anchor(self, skin: _Skin) -> FloatArray:
        """(4, 4) mesh space -> scene at bind: ``world_rest(r) @ IBM(r)`` for a root joint ``r``.

        This is the spec's skinning matrix of ``r`` in the file's rest pose (node TRS, every
        ancestor included): where the skinned mesh stands when nothing is animated, and, for
        every joint, when the rest pose is the bind pose. Blender's importer does the same
        (``vnode.py``: the armature object at the world transform of the joints' common parent
        node, the root bone at its rest translation and rotation -- Blender drops a root joint's
        own scale --, the mesh skinned into that bind pose). With several roots, the one
        with the most skin joints below it decides (a rest pose that strays from the bind pose
        at one root then moves only that root's part, not the whole character).
        """
        position = {node: k for k, node in enumerate(skin.joints)}
        size: dict[int, int] = {}  # skin index of each root -> skin joints at or below it
        for node in skin.joints:
            top = [a for a in (node, *self.ancestors(node)) if a in position][-1]
            size[position[top]] = size.get(position[top], 0) + 1
        # Most joints first; dict order (the skin's order of first appearance) breaks ties.
        roots = sorted(size, key=lambda k: -size[k])
        anchors = [(k, self.world[skin.joints[k]] @ skin.inverse_binds[k]) for k in roots]
        usable = [(k, m) for k, m in anchors if abs(float(np.linalg.det(m[:3, :3]))) > 1e-12]
        if not usable:  # roots hidden by zero scale in the rest pose: no placement to take
            return np.eye(4)
        chosen, anchor = usable[0]
        anchor[3] = [0.0, 0.0, 0.0, 1.0]
        scale = max(1.0, float(np.abs(anchor).max()))
        if any(float(np.abs(m - anchor).max()) > 1e-4 * scale for _k, m in usable[1:]):
            self.note("IMPORT_NOTE", pointer("skins", skin.index, "inverseBindMatrices"),
                      detail=(f"the root joints of skin {skin.index} do not all stand at their "
                              "bind pose in the rest pose; the bind pose is placed by root node "
                              f"{skin.joints[chosen]}"))
        if float(np.abs(anchor - np.eye(4)).max()) <= 1e-5:
            # IBMs made from world transforms (Blender's exporter): float32 noise only.
            return np.eye(4)
        return anchor

    # -- meshes ---------------------------------------------------------------------------

    def mesh_nodes(self) -> list[int]:
        """Nodes with a mesh, in the default scene (all nodes when the file has no scene)."""
        scenes = self.r.items("scenes")
        if not scenes:
            reachable = list(self.order)
        else:
            scene_index = _ref(self.r.json, "scene", "", len(scenes), "scene", required=False)
            ptr = pointer("scenes", scene_index or 0)
            scene = _obj(scenes[scene_index or 0], ptr)
            reachable = []
            stack = []
            for k, root in enumerate(_list(scene, "nodes", ptr)):
                where = pointer_join(ptr, "nodes", k)
                if isinstance(root, bool) or not isinstance(root, int) or \
                        not 0 <= root < self.node_count:
                    raise _bad_ref(where, f"scene root {root!r:.20} is not a node")
                stack.append(root)
            stack.reverse()  # visit the scene roots in their order
            seen: set[int] = set()
            while stack:
                n = stack.pop()
                if n in seen:
                    continue
                seen.add(n)
                reachable.append(n)
                stack.extend(reversed(self.children[n]))
        nodes = self.r.items("nodes")
        return [n for n in reachable if "mesh" in nodes[n]]

    def read_meshes(self) -> list[Mesh]:
        meshes: list[Mesh] = []
        self._vertex_total = 0
        self._mesh_names: set[str] = set()
        nodes = self.r.items("nodes")
        mesh_count = len(self.r.items("meshes"))
        for n in self.mesh_nodes():
            node_ptr = pointer("nodes", n)
            node = nodes[n]
            mesh_index = _ref(node, "mesh", node_ptr, mesh_count, "mesh")
            assert mesh_index is not None
            skin_index = _ref(node, "skin", node_ptr, len(self.skins), "skin", required=False)
            skin = self.skins[skin_index] if skin_index is not None else None
            meshes.extend(self._node_meshes(n, mesh_index, skin))
        return meshes

    def _node_meshes(self, n: int, mesh_index: int, skin: _Skin | None) -> list[Mesh]:
        mptr = pointer("meshes", mesh_index)
        mesh = self.r.item("meshes", mesh_index)
        primitives = _list(mesh, "primitives", mptr, required=True)
        groups: dict[tuple[Any, ...], list[int]] = {}
        prims: list[dict[str, Any]] = []
        for p, prim_value in enumerate(primitives):
            pptr = pointer_join(mptr, "primitives", p)
            prim = _obj(prim_value, pptr)
            prims.append(prim)
            attrs = _obj(prim.get("attributes"), pointer_join(pptr, "attributes"))
            mode = _int(prim, "mode", pptr, default=4, maximum=6)
            if mode < 4:
                self.note("IMPORT_WARNING", pptr, detail=f"primitive mode {MODE_NAMES[mode]} has "
                          "no triangles; left out")
                continue
            if "POSITION" not in attrs:
                self.note("IMPORT_WARNING", pptr, detail="primitive has no POSITION; left out")
                continue
            pos_use = pointer_join(pptr, "attributes", "POSITION")
            self.r.check_use(attrs["POSITION"], pos_use, ("VEC3",), None)
            extensions = _obj(prim.get("extensions", {}), pointer_join(pptr, "extensions"))
            if "KHR_draco_mesh_compression" in extensions and \
                    "bufferView" not in self.r.item("accessors", attrs["POSITION"]):
                # Without the (optional) uncompressed fallback the accessors hold no data.
                raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", pptr,
                                  detail="Draco-compressed primitive without uncompressed data")
            if _list(prim, "targets", pptr):
                self.note("IMPORT_NOTE", "/meshes", key="morph", detail="morph targets are "
                          "ignored; the base shape is used")
            sets = self._influence_sets(attrs, pointer_join(pptr, "attributes"))
            skinned = skin is not None and bool(sets)
            key = (attrs["POSITION"], tuple(sets) if skinned else ())
            groups.setdefault(key, []).append(p)
        out = []
        for (_pos, sets), members in groups.items():
            mesh_obj = self._group_mesh(n, mesh_index, mesh, prims, members, skin if sets else None,
                                        list(sets), multi=len(groups) > 1)
            if mesh_obj is not None:
                out.append(mesh_obj)
        return out

    def _influence_sets(self, attrs: dict[str, Any], ptr: str) -> list[tuple[int, int, int]]:
        """``(set number, JOINTS accessor, WEIGHTS accessor)`` for every influence set."""
        found: dict[str, dict[int, int]] = {"JOINTS": {}, "WEIGHTS": {}}
        for name, value in attrs.items():
            m = _SET_ATTRIBUTE.match(name)
            if m:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise _parse_error(pointer_join(ptr, name), "attribute must be an accessor index")
                found[m.group(1)][int(m.group(2))] = value
        if found["JOINTS"].keys() != found["WEIGHTS"].keys():
            odd = sorted(found["JOINTS"].keys() ^ found["WEIGHTS"].keys())[0]
            raise _parse_error(ptr, f"JOINTS_{odd} and WEIGHTS_{odd} must come in pairs")
        return [(k, found["JOINTS"][k], found["WEIGHTS"][k]) for k in sorted(found["JOINTS"])]

    def _group_mesh(self, n: int, mesh_index: int, mesh: dict[str, Any],
                    prims: list[dict[str, Any]], members: list[int], skin: _Skin | None,
                    sets: list[tuple[int, int, int]], multi: bool) -> Mesh | None:
        first_ptr = pointer("meshes", mesh_index, "primitives", members[0])
        attr_ptr = pointer_join(first_ptr, "attributes")
        pos_index = prims[members[0]]["attributes"]["POSITION"]
        pos_use = pointer_join(attr_ptr, "POSITION")
        self.r.check_use(pos_index, pos_use, ("VEC3",), None)
        vcount = self.r.accessor_info(pos_index).count
        rigid_joint = None
        if skin is None:
            rigid_joint = next((self.joint_of_node[a] for a in [n, *self.ancestors(n)]
                                if a in self.joint_node_set), None)
            if rigid_joint is None:
                self.note("SKIN_UNUSED_MESH", pointer("nodes", n))
                return None
        self._vertex_total += vcount
        self.limits.check("vertex count", self._vertex_total, self.limits.max_vertices,
                          pointer=pos_use)
        points = self.r.floats(pos_index, pos_use, ("VEC3",))
        faces = [self._triangles(prims[p], pointer("meshes", mesh_index, "primitives", p), vcount)
                 for p in members]
        tri = (faces[0] if len(faces) == 1 else np.concatenate(faces) if faces
               else np.zeros((0, 3), dtype=np.int32))
        if skin is not None:
            indices, weights = self._influences(skin, sets, attr_ptr, vcount)
            geom_bind = skin.geom_bind.copy()
        else:
            assert rigid_joint is not None
            indices = np.full((vcount, 1), rigid_joint, dtype=np.int32)
            weights = np.ones((vcount, 1))
            geom_bind = self._rigid_bind(n, rigid_joint)
        base = (_str(self.r.items("nodes")[n], "name") or _str(mesh, "name")
                or f"mesh_{mesh_index}")
        name = f"{base}_{members[0]}" if multi else base
        unique, k = name, 1
        while unique in self._mesh_names:
            unique = f"{name}_{k}"
            k += 1
        self._mesh_names.add(unique)
        # Vertices a skin leaves without weight follow the joint the mesh node hangs under.
        parent_joint = rigid_joint if skin is None else next(
            (self.joint_of_node[a] for a in [n, *self.ancestors(n)] if a in self.joint_node_set),
            None)
        return Mesh(
            name=unique,
            points=points,
            face_vertex_counts=np.full(len(tri), 3, dtype=np.int32),
            face_vertex_indices=tri.reshape(-1).astype(np.int32, copy=False),
            joint_indices=indices,
            joint_weights=weights,
            geom_bind=geom_bind,
            rigid_joint=rigid_joint,
            parent_joint=parent_joint,
        )

    def _rigid_bind(self, n: int, joint: int) -> FloatArray:
        """Mesh-to-rig transform at bind for a mesh rigidly following ``joint``.

        ``bind(joint) @ (joint -> mesh node in the rest pose)``: equal to the node's world
        transform when bind and rest agree, and keeps the mesh on the joint when they do not.
        """
        joint_node = self.joint_nodes_by_index[joint]
        rel = np.eye(4)
        a = n
        while a != joint_node:
            rel = self.local[a] @ rel
            a = int(self.parent[a])
        return self.skeleton.bind_world[joint] @ rel

    def _triangles(self, prim: dict[str, Any], pptr: str, vcount: int) -> NDArray[np.integer]:
        """(f, 3) triangle vertex indices of one primitive (strips and fans converted), int32
        or int64."""
        mode = _int(prim, "mode", pptr, default=4, maximum=6)
        if "indices" in prim:
            index = _ref(prim, "indices", pptr, len(self.r.items("accessors")), "accessor")
            assert index is not None
            use = pointer_join(pptr, "indices")
            # Checked as stored (unsigned) and then narrowed: every index is below the vertex
            # count, so int32 holds it, and no int64 copy of a large index array is made.
            stored = self.r.ints(index, use, ("SCALAR",), UNSIGNED_INDEX_TYPES, stored=True)[:, 0]
            if len(stored) and int(stored.max()) >= vcount:
                raise _bad_ref(use, f"vertex index {int(stored.max())} >= vertex count {vcount}")
            idx = stored.astype(np.int32)
        else:
            idx = np.arange(vcount, dtype=np.int32)
        if mode == 4:
            if len(idx) % 3:
                raise _parse_error(pptr, f"{len(idx)} triangle indices is not a multiple of 3")
            return idx.reshape(-1, 3)
        if len(idx) < 3:
            return np.zeros((0, 3), dtype=np.int64)
        i = np.arange(len(idx) - 2)
        if mode == 5:  # strip: every other triangle flips to keep the winding
            odd = (i % 2).astype(bool)
            tri = np.stack([idx[i], idx[i + 1 + odd], idx[i + 2 - odd]], axis=1)
            degenerate = ((tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2])
                          | (tri[:, 0] == tri[:, 2]))
            return tri[~degenerate]  # strip restarts are encoded as degenerate triangles
        return np.stack([idx[i + 1], idx[i + 2], np.full_like(i, idx[0])], axis=1)  # fan

    def _influences(self, skin: _Skin, sets: list[tuple[int, int, int]], attr_ptr: str,
                    vcount: int) -> tuple[NDArray[np.int32], FloatArray]:
        joint_cols, weight_cols = [], []
        for k, j_acc, w_acc in sets:
            j_use = pointer_join(attr_ptr, f"JOINTS_{k}")
            w_use = pointer_join(attr_ptr, f"WEIGHTS_{k}")
            for use, acc in ((j_use, j_acc), (w_use, w_acc)):
                self.r.check_use(acc, use, ("VEC4",), None)
                if self.r.accessor_info(acc).count != vcount:
                    raise _bad_ref(use, f"has {self.r.accessor_info(acc).count} elements, "
                                        f"POSITION has {vcount}")
            joints = self.r.ints(j_acc, j_use, ("VEC4",), JOINT_INDEX_TYPES)
            weights = self.r.floats(w_acc, w_use, ("VEC4",), (FLOAT, 5121, 5123),
                                    require_normalized=True)
            # The shared rule: float noise down to -1e-3 is clamped by validate_rig.
            check_negative_weights(weights, w_use)
            used = weights != 0
            bad = used & (joints >= len(skin.joints))
            if bad.any():
                v, c = (int(a[0]) for a in np.nonzero(bad))
                raise CapfitError("SKIN_JOINT_INDEX_OUT_OF_RANGE", j_use, index=int(joints[v, c]),
                                  count=len(skin.joints), vertex=v)
            joints[~used] = 0  # a fresh array; unused slots may hold any index
            joint_cols.append(joints)
            weight_cols.append(weights)
        joints = joint_cols[0] if len(joint_cols) == 1 else np.concatenate(joint_cols, axis=1)
        weights = (weight_cols[0] if len(weight_cols) == 1
                   else np.concatenate(weight_cols, axis=1))
        to_skeleton = np.array([self.joint_of_node[node] for node in skin.joints], dtype=np.int32)
        # Compact: non-zero influences first (stable), drop columns that are zero everywhere.
        # Exporters mostly write rows that are compact already: then the stable order is the
        # identity and the reordering is skipped (the same arrays either way).
        zero = weights == 0
        if (zero[:, :-1] & ~zero[:, 1:]).any():
            order = np.argsort(zero, axis=1, kind="stable")
            weights = np.take_along_axis(weights, order, axis=1)
            joints = np.take_along_axis(joints, order, axis=1)
            zero = np.take_along_axis(zero, order, axis=1)
        # Compact rows: the columns with any non-zero weight are a prefix.
        width = max(1, int((~zero).any(axis=0).sum()))
        mapped = to_skeleton[joints[:, :width]]
        mapped[zero[:, :width]] = 0
        weights = weights if width == weights.shape[1] else weights[:, :width].copy()
        return mapped, weights

    # -- animations -----------------------------------------------------------------------

    def read_animations(self) -> list[Animation]:
        roots = [k for k in range(self.skeleton.joint_count) if self.skeleton.parents[k] < 0]
        # Nodes whose transform feeds a joint: the joints and their roots' ancestors.
        self.sampled_nodes = set(self.joint_nodes)
        for k in roots:
            self.sampled_nodes.update(self.ancestors(self.joint_nodes_by_index[k]))
        animations: list[Animation] = []
        budget = self.limits.max_animation_samples
        used_names: set[str] = set()
        for a, value in enumerate(self.r.items("animations")):
            anim = self._read_animation(a, _obj(value, pointer("animations", a)), budget)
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
        samplers = _list(anim, "samplers", aptr, required=True)
        channels: dict[tuple[int, str], tuple[FloatArray, FloatArray, str]] = {}
        accessors = len(self.r.items("accessors"))
        key_times: dict[int, FloatArray] = {}
        for c, value in enumerate(_list(anim, "channels", aptr, required=True)):
            cptr = pointer_join(aptr, "channels", c)
            channel = _obj(value, cptr)
            target = _obj(channel.get("target"), pointer_join(cptr, "target"))
            sampler_index = _ref(channel, "sampler", cptr, len(samplers), "sampler")
            assert sampler_index is not None
            path = target.get("path")
            tptr = pointer_join(cptr, "target")
            if path == "weights":
                self.note("IMPORT_NOTE", "/animations", key="weights", detail="morph target "
                          "weight channels are ignored")
                continue
            if path not in ("translation", "rotation", "scale"):
                self.note("IMPORT_NOTE", pointer_join(tptr, "path"), key=f"path:{path!r:.30}",
                          detail=f"animation channel path {path!r:.30} is not read")
                continue
            node = _ref(target, "node", tptr, self.node_count, "node", required=False)
            if node is None or node not in self.sampled_nodes:
                continue
            sptr = pointer_join(aptr, "samplers", sampler_index)
            sampler = _obj(samplers[sampler_index], sptr)
            interpolation = sampler.get("interpolation", "LINEAR")
            if interpolation not in ("LINEAR", "STEP", "CUBICSPLINE"):
                raise _parse_error(pointer_join(sptr, "interpolation"),
                                   f"interpolation {interpolation!r:.30} is unknown")
            in_index = _ref(sampler, "input", sptr, accessors, "accessor")
            out_index = _ref(sampler, "output", sptr, accessors, "accessor")
            assert in_index is not None and out_index is not None
            times = key_times.get(in_index)
            if times is None:  # one array per accessor: sample_channels groups by it
                times = self.r.floats(in_index, pointer_join(sptr, "input"), ("SCALAR",),
                                      (FLOAT,))[:, 0]
                if len(times) > 1 and (np.diff(times) < 0).any():
                    raise _parse_error(pointer_join(sptr, "input"),
                                       f"accessor {in_index}: key times decrease")
                key_times[in_index] = times
            kind = "VEC4" if path == "rotation" else "VEC3"
            ctypes = (FLOAT, 5120, 5121, 5122, 5123) if path == "rotation" else (FLOAT,)
            values = self.r.floats(out_index, pointer_join(sptr, "output"), (kind,), ctypes,
                                   require_normalized=True)
            expected = len(times) * (3 if interpolation == "CUBICSPLINE" else 1)
            if len(values) != expected:
                raise _parse_error(pointer_join(sptr, "output"),
                                   f"accessor {out_index} has {len(values)} values, "
                                   f"{interpolation} with {len(times)} keys needs {expected}")
            channels[(node, path)] = (times, values, interpolation)
        name = _str(anim, "name") or f"animation_{a}"
        if not channels:
            self.note("IMPORT_NOTE", aptr, detail=f"animation {name!r} moves no joint; left out")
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
                          channels: dict[tuple[int, str], tuple[FloatArray, FloatArray, str]]
                          ) -> Animation:
        frames = len(at)
        count = self.skeleton.joint_count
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
                       channels: dict[tuple[int, str], tuple[FloatArray, FloatArray, str]],
                       translations: FloatArray, rotations: FloatArray, scales: FloatArray
                       ) -> None:
        """Fill ``(len(at), j, c)`` views of one chunk of frames."""
        frames = len(at)
        animated = {node for node, _path in channels}
        sampled = sample_channels(channels, at)

        def trs(node: int) -> tuple[FloatArray, FloatArray, FloatArray]:
            out = []
            for path, base in (("translation", self.base_t), ("rotation", self.base_r),
                               ("scale", self.base_s)):
                if (node, path) in sampled:
                    out.append(sampled[(node, path)])
                else:
                    out.append(np.broadcast_to(base[node], (frames, base.shape[1])))
            return out[0], out[1], out[2]

        for k in range(self.skeleton.joint_count):
            node = self.joint_nodes_by_index[k]
            t, r, s = trs(node)
            if self.skeleton.parents[k] < 0:
                # Fold the non-joint ancestors (possibly animated) into the root's local TRS.
                above = np.eye(4)
                for anc in reversed(self.ancestors(node)):
                    m = tf.compose_trs(*trs(anc)) if anc in animated else self.local[anc]
                    above = above @ m
                local = tf.compose_trs(t, r, s) if node in animated else self.local[node]
                world = np.broadcast_to(above @ local, (frames, 4, 4))
                t, r, s = tf.decompose_trs(world)
                self._check_shear(world, node)
            elif self.has_matrix[node] and node not in animated:
                self._check_shear(self.local[node], node)
            translations[:, k], rotations[:, k], scales[:, k] = t, r, s

    def _check_shear(self, matrices: FloatArray, node: int) -> None:
        m = np.asarray(matrices)
        back = tf.compose_trs(*tf.decompose_trs(m))
        scale = max(1e-12, float(np.abs(m[..., :3, :3]).max()))
        if float(np.abs(back - m).max()) > 1e-5 * scale:
            self.note("IMPORT_WARNING", pointer("nodes", node), key="shear", detail=(
                "a joint transform has shear (non-uniform scale under rotation), which joint "
                "TRS animation cannot hold; animated joints lose the shear"))

    # -- all of it ------------------------------------------------------------------------

    def build(self) -> Rig:
        self.read_nodes()
        self.read_skins()
        if not self.skins:
            raise CapfitError("SKIN_NO_SKELETON", "/skins")
        self.build_skeleton()
        self.joint_nodes_by_index = [0] * self.skeleton.joint_count
        for node, k in self.joint_of_node.items():
            self.joint_nodes_by_index[k] = node
        meshes = self.read_meshes()
        animations = self.read_animations()
        return Rig(skeleton=self.skeleton, meshes=meshes, animations=animations, up_axis="Y",
                   meters_per_unit=1.0, source_path=self.file,
                   source_format="glb" if self.r.binary else "gltf",
                   source_app=self.r.generator, notes=self.notes)


# --------------------------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------------------------


def rig_from_reader(reader: GltfReader, file: str = "") -> Rig:
    """Build the (not yet validated) :class:`Rig` of a parsed document.

    No safety net: any exception that is not a :class:`CapfitError` is a bug here (the
    robustness tests call this directly).
    """
    with np.errstate(all="ignore"):  # non-finite results are checked, not warned about
        return _RigBuilder(reader, file).build()


def read_rig_bytes(data: bytes, binary: bool, base_dir: Path | None = None,
                   limits: Limits | None = None, file: str = "") -> Rig:
    """Parse GLB (``binary``) or glTF JSON bytes into a rig; bugs surface as raw exceptions."""
    limits = limits or Limits()
    reader = (GltfReader.from_glb(data, base_dir, limits) if binary
              else GltfReader.from_gltf(data, base_dir, limits))
    return rig_from_reader(reader, file)


def _load(path: Path, limits: Limits, binary: bool) -> Rig:
    file = str(path)
    try:
        size = path.stat().st_size
        limits.check("file size (bytes)", size, limits.max_file_bytes, file=file)
        data = path.read_bytes()
    except OSError as err:
        raise CapfitError("IMPORT_FILE_NOT_FOUND", file=file, path=f"{file} ({err})") from None
    try:
        return read_rig_bytes(data, binary, path.parent, limits, file)
    except CapfitError as err:
        raise err.with_file(file) from None
    except MemoryError:
        raise CapfitError("IMPORT_LIMIT_EXCEEDED", file=file, what="memory", value="more",
                          limit=limits.load_memory_bytes) from None
    except Exception as err:  # a bug on an unforeseen input: still a coded error
        raise CapfitError("IMPORT_PARSE_FAILED", file=file,
                          detail=f"unexpected {type(err).__name__}: {err}") from None


def load_glb(path: Path, limits: Limits) -> Rig:
    """Read a binary glTF (``.glb``) file into a :class:`Rig` (see the module docstring)."""
    return _load(Path(path), limits, binary=True)


def load_gltf(path: Path, limits: Limits) -> Rig:
    """Read a JSON glTF (``.gltf``) file, buffers from data URIs or files beside it."""
    return _load(Path(path), limits, binary=False)


LOADERS = {"glb": load_glb, "gltf": load_gltf}
