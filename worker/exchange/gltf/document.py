"""The glTF JSON document: validated property access, buffers and numpy accessor decoding.

Every read from the file goes through here, so every problem becomes a :class:`CapfitError`
with an ``IMPORT_...`` code and a JSON pointer (RFC 6901) to the offending property. Pointers
are built only on failure: these helpers run for every property the importer reads.
:class:`NoteLog` collects the survivable findings, once each.
"""

from __future__ import annotations

import base64
import binascii
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
from numpy.typing import NDArray

from worker.core.limits import Limits
from worker.issues import CapfitError, Issue, issue

FloatArray = NDArray[np.float64]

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


# --------------------------------------------------------------------------------------------
# JSON access with validation
# --------------------------------------------------------------------------------------------


def pointer(*parts: object) -> str:
    """A JSON pointer (RFC 6901) from path parts: ``pointer("meshes", 0) == "/meshes/0"``."""
    text = "/" + "/".join(map(str, parts))
    if "~" not in text and text.count("/") == len(parts):
        return text
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in parts)


def parse_error(ptr: str, detail: str) -> CapfitError:
    return CapfitError("IMPORT_PARSE_FAILED", ptr, detail=detail)


def bad_reference(ptr: str, detail: str) -> CapfitError:
    return CapfitError("IMPORT_BAD_REFERENCE", ptr, detail=detail)


def as_object(value: Any, ptr: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise parse_error(ptr, f"expected a JSON object at '{ptr or '/'}', "
                               f"got {type(value).__name__}")
    return value


def array_of(obj: dict[str, Any], key: str, ptr: str, required: bool = False) -> list[Any]:
    if key not in obj:
        if required:
            raise parse_error(pointer_join(ptr, key), f"required property '{key}' is missing")
        return []
    value = obj[key]
    if not isinstance(value, list):
        raise parse_error(pointer_join(ptr, key), f"'{key}' must be an array")
    return value


def pointer_join(ptr: str, *parts: object) -> str:
    return ptr + pointer(*parts)


def int_of(obj: dict[str, Any], key: str, ptr: str, default: int | None = None,
           minimum: int = 0, maximum: int | None = None) -> int:
    # Pointers are built only on failure: this runs for every property read.
    if key not in obj:
        if default is None:
            raise parse_error(pointer_join(ptr, key), f"required property '{key}' is missing")
        return default
    value = obj[key]
    # bool is an int subclass in Python; JSON true is not an integer.
    if type(value) is not int:
        raise parse_error(pointer_join(ptr, key), f"'{key}' must be an integer, "
                                                  f"got {value!r:.40}")
    if value < minimum or (maximum is not None and value > maximum):
        span = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
        raise parse_error(pointer_join(ptr, key), f"'{key}' is {value}, must be {span}")
    return value


def ref_of(obj: dict[str, Any], key: str, ptr: str, count: int, what: str,
           required: bool = True) -> int | None:
    """An index into a top-level array, or None when optional and absent."""
    if key not in obj and not required:
        return None
    index = int_of(obj, key, ptr)
    if index >= count:
        raise bad_reference(pointer_join(ptr, key), f"'{key}' refers to {what} {index}, "
                                                    f"but the file has {count}")
    return index


def str_of(obj: dict[str, Any], key: str) -> str:
    """A lenient string read (names, generator): non-strings count as absent."""
    value = obj.get(key)
    return value if isinstance(value, str) else ""


def numbers_of(obj: dict[str, Any], key: str, ptr: str, length: int) -> FloatArray | None:
    if key not in obj:
        return None
    where = pointer_join(ptr, key)
    value = obj[key]
    if (not isinstance(value, list) or len(value) != length
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise parse_error(where, f"'{key}' must be an array of {length} numbers")
    try:
        arr = np.array([float(v) for v in value], dtype=np.float64)
    except OverflowError:  # a JSON integer beyond float range
        raise CapfitError("IMPORT_NON_FINITE", where, what=f"'{key}'") from None
    if not np.isfinite(arr).all():
        raise CapfitError("IMPORT_NON_FINITE", where, what=f"'{key}'")
    return arr




class NoteLog:
    """The survivable findings of one import, each reported once.

    Parameters
    ----------
    file : str
        The file named in every issue.
    """

    def __init__(self, file: str) -> None:
        self.file = file
        self.issues: list[Issue] = []
        self._keys: set[str] = set()

    def note(self, code: str, ptr: str = "", key: str | None = None, **args: Any) -> None:
        """Add an issue once per ``key`` (default: code and pointer)."""
        key = key or f"{code}:{ptr}"
        if key not in self._keys:
            self._keys.add(key)
            self.issues.append(issue(code, ptr, self.file, **args))

    def extend(self, issues: list[Issue]) -> None:
        """Add issues made elsewhere as they are (no de-duplication)."""
        self.issues.extend(issues)


# --------------------------------------------------------------------------------------------
# The document: buffers and accessors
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


class GltfDocument:
    """A validated glTF document: the JSON, lazily loaded buffers and numpy accessor decoding.

    :func:`worker.exchange.gltf.reader.read_glb` and :func:`~worker.exchange.gltf.reader.read_gltf`
    build one from a file's bytes. Decoded accessors are cached, so samplers sharing one time
    accessor (common) decode it once.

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

    def _check_asset(self) -> None:
        asset = as_object(self.json.get("asset"), "/asset")
        version = asset.get("version")
        if not isinstance(version, str):
            raise parse_error("/asset/version", "asset.version is missing or not a string")
        if not re.fullmatch(r"2\.\d+", version):
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", "/asset/version",
                              detail=f"glTF version {version!r:.20} (only 2.x is read)")
        min_version = asset.get("minVersion")
        if isinstance(min_version, str) and min_version not in ("2.0",):
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", "/asset/minVersion",
                              detail=f"the file needs glTF {min_version!r:.20}")
        for i, name in enumerate(array_of(self.json, "extensionsRequired", "")):
            if name in UNSUPPORTED_REQUIRED:
                raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", pointer("extensionsRequired", i),
                                  detail=f"required extension {name} (compressed geometry); "
                                         "decompress the file first (gltf-transform)")

    # -- JSON helpers ---------------------------------------------------------------------

    def items(self, key: str) -> list[Any]:
        """A top-level array (``nodes``, ``meshes``...), ``[]`` when absent."""
        return array_of(self.json, key, "")

    def item(self, key: str, index: int) -> dict[str, Any]:
        return as_object(self.items(key)[index], pointer(key, index))

    @property
    def generator(self) -> str:
        return str_of(as_object(self.json.get("asset"), "/asset"), "generator")

    # -- buffers --------------------------------------------------------------------------

    def buffer(self, index: int) -> memoryview:
        """The bytes of buffer ``index``, exactly ``byteLength`` long."""
        if index in self._buffers:
            return self._buffers[index]
        ptr = pointer("buffers", index)
        buf = self.item("buffers", index)
        length = int_of(buf, "byteLength", ptr, minimum=1)
        uri = buf.get("uri")
        if uri is None:
            if not self.binary or index != 0:
                raise parse_error(ptr, "buffer has no uri (only buffer 0 of a GLB may omit it)")
            if self._bin is None:
                raise CapfitError("IMPORT_TRUNCATED", ptr,
                                  detail="buffer 0 refers to the GLB BIN chunk, which is missing")
            data = memoryview(self._bin)
            where = "the GLB BIN chunk"
        elif isinstance(uri, str):
            data = memoryview(self._read_uri(uri, length, pointer_join(ptr, "uri")))
            where = "its data"
        else:
            raise parse_error(pointer_join(ptr, "uri"), "uri must be a string")
        if len(data) < length:
            raise CapfitError("IMPORT_TRUNCATED", ptr,
                              detail=f"byteLength is {length} but {where} has {len(data)} bytes")
        self._buffers[index] = data[:length]
        return self._buffers[index]

    def _read_uri(self, uri: str, length: int, ptr: str) -> bytes:
        if uri.startswith("data:"):
            header, comma, payload = uri.partition(",")
            if not comma:
                raise parse_error(ptr, "data URI without ','")
            if not header.endswith(";base64"):
                raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", ptr,
                                  detail="data URI that is not base64")
            try:
                return base64.b64decode(payload, validate=True)
            except (binascii.Error, ValueError) as err:
                raise parse_error(ptr, f"bad base64 in data URI: {err}") from None
        return self._read_external(uri, length, ptr)

    def _read_external(self, uri: str, length: int, ptr: str) -> bytes:
        parts = urlsplit(uri)
        if parts.scheme or parts.netloc:
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", ptr,
                              detail=f"buffer URI {uri!r:.60} is not a relative file path")
        rel = unquote(parts.path)
        if not rel or "\x00" in rel or rel.startswith(("/", "\\")):
            raise bad_reference(ptr, f"buffer URI {uri!r:.60} is not a relative file path")
        if self.base_dir is None:
            raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", ptr,
                              detail="external buffer, but the document was read without a folder")
        try:
            base = self.base_dir.resolve()
            target = (base / rel).resolve()
            if not target.is_relative_to(base):
                raise bad_reference(ptr, f"buffer URI {uri!r:.60} points outside the file's folder")
            if not target.is_file():
                raise CapfitError("IMPORT_FILE_NOT_FOUND", ptr, path=rel)
            size = target.stat().st_size
            self.limits.check("external buffer size (bytes)", size, self.limits.max_file_bytes,
                              pointer=ptr)
            with target.open("rb") as fh:
                return fh.read(length)
        except (OSError, ValueError) as err:
            raise bad_reference(ptr, f"cannot read buffer {uri!r:.60}: {err}") from None

    def buffer_view(self, index: int) -> tuple[memoryview, int | None]:
        """The bytes of one bufferView and its ``byteStride`` (None when tightly packed)."""
        ptr = pointer("bufferViews", index)
        bv = self.item("bufferViews", index)
        buffer_index = ref_of(bv, "buffer", ptr, len(self.items("buffers")), "buffer")
        assert buffer_index is not None
        offset = int_of(bv, "byteOffset", ptr, default=0)
        length = int_of(bv, "byteLength", ptr, minimum=1)
        stride = int_of(bv, "byteStride", ptr, minimum=4, maximum=252) if "byteStride" in bv else None
        if stride is not None and stride % 4:
            raise parse_error(pointer_join(ptr, "byteStride"),
                              f"byteStride {stride} is not a multiple of 4")
        data = self.buffer(buffer_index)
        if offset + length > len(data):
            raise bad_reference(ptr, f"bytes {offset}..{offset + length} are outside buffer "
                                     f"{buffer_index} ({len(data)} bytes)")
        return data[offset:offset + length], stride

    # -- accessors ------------------------------------------------------------------------

    def accessor_info(self, index: int) -> AccessorInfo:
        """The validated header of accessor ``index`` (the caller checked the index)."""
        if index in self._info:
            return self._info[index]
        ptr = pointer("accessors", index)
        acc = self.item("accessors", index)
        count = int_of(acc, "count", ptr, minimum=1)
        ctype = int_of(acc, "componentType", ptr, minimum=0)
        if ctype not in COMPONENT_DTYPES:
            raise parse_error(pointer_join(ptr, "componentType"),
                              f"componentType {ctype} is not a glTF 2.0 component type")
        kind = acc.get("type")
        if not isinstance(kind, str) or kind not in TYPE_COMPONENTS:
            raise parse_error(pointer_join(ptr, "type"), f"accessor type {kind!r:.20} is unknown")
        normalized = acc.get("normalized", False)
        if not isinstance(normalized, bool):
            raise parse_error(pointer_join(ptr, "normalized"), "normalized must be a boolean")
        if normalized and ctype not in NORMALIZE_DIVISOR:
            raise parse_error(pointer_join(ptr, "normalized"),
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
            bv_index = ref_of(acc, "bufferView", ptr, len(self.items("bufferViews")), "bufferView")
            assert bv_index is not None
            data, stride = self.buffer_view(bv_index)
            stride = stride or element
            if stride < element:
                raise parse_error(pointer("bufferViews", bv_index, "byteStride"),
                                  f"byteStride {stride} is smaller than the {element}-byte "
                                  f"elements of accessor {index}")
            offset = int_of(acc, "byteOffset", ptr, default=0)
            end = offset + stride * (info.count - 1) + element
            if end > len(data):
                raise bad_reference(ptr, f"{info.count} elements of {element} bytes (stride {stride}) "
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
            self._apply_sparse(arr, as_object(acc["sparse"], pointer_join(ptr, "sparse")), info,
                               pointer_join(ptr, "sparse"))
        self._raw[index] = arr
        return arr

    def _apply_sparse(self, arr: NDArray[Any], sparse: dict[str, Any], info: AccessorInfo,
                      ptr: str) -> None:
        count = int_of(sparse, "count", ptr, minimum=1, maximum=info.count)
        ind = as_object(sparse.get("indices"), pointer_join(ptr, "indices"))
        val = as_object(sparse.get("values"), pointer_join(ptr, "values"))
        ind_type = int_of(ind, "componentType", pointer_join(ptr, "indices"))
        if ind_type not in UNSIGNED_INDEX_TYPES:
            raise parse_error(pointer_join(ptr, "indices", "componentType"),
                              f"sparse index componentType {ind_type} is not unsigned")
        idx = self._packed(ind, COMPONENT_DTYPES[ind_type], count, 1,
                           pointer_join(ptr, "indices"))[:, 0].astype(np.int64)
        if (idx >= info.count).any():
            raise bad_reference(pointer_join(ptr, "indices"),
                                f"sparse index {int(idx.max())} >= accessor count {info.count}")
        if count > 1 and (np.diff(idx) <= 0).any():
            raise parse_error(pointer_join(ptr, "indices"),
                              "sparse indices are not strictly increasing")
        values = self._packed(val, arr.dtype, count, info.components, pointer_join(ptr, "values"))
        arr[idx] = values

    def _packed(self, obj: dict[str, Any], dtype: np.dtype[Any], count: int, components: int,
                ptr: str) -> NDArray[Any]:
        """Tightly packed sparse indices or values."""
        bv_index = ref_of(obj, "bufferView", ptr, len(self.items("bufferViews")), "bufferView")
        assert bv_index is not None
        data, _stride = self.buffer_view(bv_index)
        offset = int_of(obj, "byteOffset", ptr, default=0)
        need = offset + count * components * dtype.itemsize
        if need > len(data):
            raise bad_reference(ptr, f"{count} sparse elements need {need} bytes, bufferView "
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
            raise parse_error(use, f"accessor {index} has integer components but is not "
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
            raise parse_error(use, f"accessor {index} must not be normalized")
        raw = self.raw(index)
        return raw if stored else raw.astype(np.int64)

    def check_use(self, index: int, use: str, types: tuple[str, ...],
                  component_types: tuple[int, ...] | None) -> AccessorInfo:
        """Validate that accessor ``index`` exists and has an allowed type for ``use``."""
        if isinstance(index, bool) or not isinstance(index, int):
            raise parse_error(use, f"accessor index must be an integer, got {index!r:.20}")
        if not 0 <= index < len(self.items("accessors")):
            raise bad_reference(use, f"refers to accessor {index}, but the file has "
                                     f"{len(self.items('accessors'))}")
        info = self.accessor_info(index)
        if info.type not in types:
            raise parse_error(use, f"accessor {index} has type {info.type}, expected "
                                    + " or ".join(types))
        if component_types is not None and info.component_type not in component_types:
            raise parse_error(use, f"accessor {index} has componentType {info.component_type}, "
                                   f"expected one of {list(component_types)}")
        return info
