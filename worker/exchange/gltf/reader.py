"""Reading glTF files: the GLB container, the JSON text, and the importer entry points.

:data:`LOADERS` is what :mod:`worker.exchange` registers for ``.glb`` and ``.gltf``; the
loaders run in a forked child (:mod:`worker.exchange.sandbox`). :func:`read_rig_bytes` is the
same import without the file system or the safety net, for the robustness tests and the fuzzer.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

from worker.core.limits import Limits
from worker.core.rig import Rig
from worker.exchange.gltf.builder import rig_from_document
from worker.exchange.gltf.document import GltfDocument, parse_error
from worker.issues import CapfitError

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942


# --------------------------------------------------------------------------------------------
# The container
# --------------------------------------------------------------------------------------------


def read_glb(data: bytes, base_dir: Path | None = None,
             limits: Limits | None = None) -> GltfDocument:
    """Split a GLB container into its JSON and BIN chunks and parse the JSON."""
    limits = limits or Limits()
    if len(data) < 12:
        if GLB_MAGIC.startswith(bytes(data[:4])) and data:
            raise CapfitError("IMPORT_TRUNCATED", "GLB header",
                              detail=f"{len(data)} bytes, a GLB header needs 12")
        raise CapfitError("IMPORT_FORMAT_MISMATCH", "GLB header", expected="binary glTF (GLB)",
                          detail=sniff(data))
    if bytes(data[:4]) != GLB_MAGIC:
        raise CapfitError("IMPORT_FORMAT_MISMATCH", "GLB header", expected="binary glTF (GLB)",
                          detail=sniff(data))
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", "GLB header",
                          detail=f"GLB container version {version} (only glTF 2.0 is read)")
    if length > len(data):
        raise CapfitError("IMPORT_TRUNCATED", "GLB header",
                          detail=f"header says {length} bytes, the file has {len(data)}")
    if length < len(data):
        raise parse_error("GLB header", f"header says {length} bytes, "
                                        f"the file has {len(data)}")
    view = memoryview(data)
    offset, chunk_index = 12, 0
    json_chunk: memoryview | None = None
    bin_chunk: memoryview | None = None
    while offset < length:
        where = f"GLB chunk {chunk_index}"
        if offset + 8 > length:
            raise parse_error(where, f"chunk header at byte {offset} runs past the end")
        chunk_length, chunk_type = struct.unpack_from("<II", data, offset)
        start, end = offset + 8, offset + 8 + chunk_length
        if end > length:
            raise parse_error(where, f"chunk length {chunk_length} at byte {offset} runs "
                                     f"past the end of the {length}-byte file")
        if chunk_index == 0:
            if chunk_type != CHUNK_JSON:
                raise parse_error(where, f"first chunk must be JSON, got type "
                                         f"0x{chunk_type:08x}")
            json_chunk = view[start:end]
        elif chunk_type == CHUNK_JSON:
            raise parse_error(where, "a second JSON chunk")
        elif chunk_type == CHUNK_BIN:
            if bin_chunk is not None:
                raise parse_error(where, "a second BIN chunk")
            bin_chunk = view[start:end]
        # Other chunk types are extension data: skipped, as the spec asks. chunkLength
        # includes the padding to 4 bytes, so the next chunk starts right at ``end``.
        offset = end
        chunk_index += 1
    if json_chunk is None:
        raise CapfitError("IMPORT_TRUNCATED", "GLB chunk 0", detail="the GLB has no JSON chunk")
    document = parse_json(bytes(json_chunk), "GLB JSON chunk")
    return GltfDocument(document, bin_chunk, base_dir, limits, binary=True)

def read_gltf(data: bytes, base_dir: Path | None = None,
              limits: Limits | None = None) -> GltfDocument:
    """Parse a ``.gltf`` JSON document (buffers by URI)."""
    limits = limits or Limits()
    stripped = bytes(data[:64]).lstrip(b"\xef\xbb\xbf \t\r\n")
    if not stripped.startswith(b"{"):
        raise CapfitError("IMPORT_FORMAT_MISMATCH", "", expected="glTF JSON",
                          detail=sniff(data))
    return GltfDocument(parse_json(bytes(data), ""), None, base_dir, limits, binary=False)


def sniff(data: bytes) -> str:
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


def parse_json(data: bytes, where: str) -> dict[str, Any]:
    """The JSON root object of ``data`` (UTF-8, a BOM allowed); ``where`` names the chunk."""
    try:
        text = data.decode("utf-8-sig")
        document = json.loads(text)
    except UnicodeDecodeError as err:
        raise parse_error(where, f"JSON is not UTF-8: {err}") from None
    except RecursionError:
        raise parse_error(where, "JSON is nested too deeply") from None
    except ValueError as err:  # JSONDecodeError, and int-string-length limits
        raise parse_error(where, f"invalid JSON: {err}") from None
    if not isinstance(document, dict):
        raise parse_error(where, "the JSON root is not an object")
    return document


# --------------------------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------------------------


def read_rig_bytes(data: bytes, binary: bool, base_dir: Path | None = None,
                   limits: Limits | None = None, file: str = "") -> Rig:
    """Parse GLB (``binary``) or glTF JSON bytes into a rig; bugs surface as raw exceptions."""
    limits = limits or Limits()
    document = (read_glb(data, base_dir, limits) if binary
                else read_gltf(data, base_dir, limits))
    return rig_from_document(document, file)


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
    except Exception as err:  # noqa: BLE001 - a bug on an unforeseen input: still a coded error
        raise CapfitError("IMPORT_PARSE_FAILED", file=file,
                          detail=f"unexpected {type(err).__name__}: {err}") from None


def load_glb(path: Path, limits: Limits) -> Rig:
    """Read a binary glTF (``.glb``) file into a :class:`Rig` (see :mod:`worker.exchange.gltf`)."""
    return _load(Path(path), limits, binary=True)


def load_gltf(path: Path, limits: Limits) -> Rig:
    """Read a JSON glTF (``.gltf``) file, buffers from data URIs or files beside it."""
    return _load(Path(path), limits, binary=False)


LOADERS = {"glb": load_glb, "gltf": load_gltf}
