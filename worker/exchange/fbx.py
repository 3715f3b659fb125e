"""FBX importer (binary and ASCII, FBX 6100-7700) built on ufbx.

Rig space is ufbx's world space after its unit/axis conversion (:data:`_ufbx_safe.LOAD_OPTIONS`:
metres, right-handed Y-up, applied to geometry and transforms), so every rig has
``meters_per_unit == 1`` and ``up_axis == "Y"``. Files that scale their armature object (Blender
exports with a 100x ``Armature``) keep that scale in the joints;
:func:`worker.core.rig.normalize_unit_scale` can move it into the stage units.

What is read, and from where:

- joints: every ``LimbNode`` plus every node a skin cluster uses as its bone (a ``Null``
  ``Root``...), named as in the file (``mixamorig:Hips``); the parent of a joint is its nearest
  joint ancestor. Non-joint nodes above or between joints (``Armature``, ``Root``) are folded
  into the joints' local transforms, rest pose and animation alike;
- bind transforms: skin cluster ``bind_to_world`` (FBX ``TransformLink``); joints without a
  cluster get binds derived from their parent (``build_skeleton(has_bind=...)``);
- meshes: control points in geometry space with ``geom_bind`` = the mesh's world transform at
  bind time (``bind_to_world @ geometry_to_bone`` of its clusters), every influence kept;
  an unskinned mesh under a joint is bound rigidly to it;
- animation: every animation stack, sampled at every frame of its time range with
  ``ufbx.evaluate_transform`` (only nodes the stack animates; the others hold their rest pose).

Corrupt input is diagnosed by a small structural scan of the file (record bounds and, on
failure, property arrays), because ufbx's own errors rarely say more than "Failed to load".
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import ufbx
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.limits import Limits
from worker.core.rig import Animation, Mesh, Rig, build_skeleton, parents_first_order
from worker.exchange import _ufbx_safe as us
from worker.exchange.context import ReaderContext
from worker.exchange.fbx_scan import check_declared_arrays
from worker.issues import CapfitError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# --------------------------------------------------------------------------------------------
# File sniffing and structural diagnosis
# --------------------------------------------------------------------------------------------

_BINARY_MAGIC = b"Kaydara FBX Binary  \x00"
_HEADER_BYTES = 27  # magic (21), 0x1A 0x00, uint32 version
_SIGNATURES = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"glTF", "a binary glTF (GLB) file"),
    (b"PK\x03\x04", "a ZIP archive (USDZ?)"),
    (b"PXR-USDC", "a USD crate file"),
    (b"#usda", "a USD text file"),
    (b"\x7fELF", "an ELF executable"),
    (b"%PDF", "a PDF document"),
)
# An ASCII FBX is a list of `Key: value` records, after optional `;` comment lines.
_ASCII_FIRST_KEY = re.compile(rb"\A(?:\xef\xbb\xbf)?(?:\s*;[^\n]*\n)*\s*[A-Za-z_][A-Za-z0-9_]*\s*:")
# Strings and comments may contain braces; remove them before counting blocks.
_ASCII_STRIP = re.compile(rb'"[^"\n]*"|;[^\n]*')
_ASCII_TOKENS = re.compile(rb'"[^"\n]*"|;[^\n]*|([A-Za-z_][A-Za-z0-9_]*)\s*:|(\{)|(\})|(\n)')
_ASCII_SECTION = re.compile(rb"^(Objects|Connections)\s*:", re.MULTILINE)
_REQUIRED_SECTIONS = ("Objects", "Connections")
_ARRAY_ITEM_BYTES = {ord("f"): 4, ord("d"): 8, ord("l"): 8, ord("i"): 4, ord("b"): 1}
_SCALAR_BYTES = {ord("Y"): 2, ord("C"): 1, ord("I"): 4, ord("F"): 4, ord("D"): 8, ord("L"): 8}


@dataclass(frozen=True)
class _Problem:
    """A structural fault found in the file: a catalogue code, where, and what."""

    code: str
    pointer: str
    detail: str

    def error(self, file: str) -> CapfitError:
        if self.code == "IMPORT_FORMAT_MISMATCH":
            return CapfitError(self.code, self.pointer, file, expected="FBX", detail=self.detail)
        return CapfitError(self.code, self.pointer, file, detail=self.detail)


def _read_head(path: Path, size: int = 4096) -> bytes:
    with path.open("rb") as fh:
        return fh.read(size)


def _sniff(head: bytes) -> str:
    """``"binary"`` or ``"ascii"``, or raise the problem that says it is not an FBX file."""
    if head.startswith(_BINARY_MAGIC[:18]) or (len(head) < 21 and _BINARY_MAGIC.startswith(head)):
        return "binary"
    near = sum(a != b for a, b in zip(head[:21], _BINARY_MAGIC, strict=False))
    if len(head) >= 21 and near <= 2:
        raise _ScanFault(_Problem("IMPORT_PARSE_FAILED", "header (byte 0)",
                                  "corrupt FBX binary header"))
    if b"\x00" not in head and _ASCII_FIRST_KEY.match(head):
        return "ascii"
    for signature, what in _SIGNATURES:
        if head.startswith(signature):
            raise _ScanFault(_Problem("IMPORT_FORMAT_MISMATCH", "header (byte 0)", what))
    shown = head[:8].hex(" ")
    raise _ScanFault(_Problem("IMPORT_FORMAT_MISMATCH", "header (byte 0)",
                              f"neither binary nor ASCII FBX (starts with {shown})"))


class _ScanFault(Exception):
    def __init__(self, problem: _Problem) -> None:
        super().__init__(problem.detail)
        self.problem = problem


def _scan_binary(data: bytes, deep: bool) -> _Problem | None:
    """Walk the record structure of a binary FBX; return the first fault found.

    ``deep=False`` checks only the top-level records and the end-of-records marker (a few
    microseconds; catches truncation at any point, even between records, where ufbx may
    silently load a partial scene). ``deep=True`` walks every nested record and property and
    inflates every compressed array: slower, only used to explain a failed load.
    """
    size = len(data)
    if size < _HEADER_BYTES:
        return _Problem("IMPORT_TRUNCATED", "header",
                        f"the file has {size} bytes, an FBX header needs {_HEADER_BYTES}")
    version = int.from_bytes(data[23:27], "little")
    head = struct.Struct("<QQQB" if version >= 7500 else "<IIIB")
    stack: list[tuple[int, int, str]] = [(_HEADER_BYTES, size, "")]  # (pos, end, path)
    top_closed = False
    sections: set[str] = set()
    while stack:
        pos, end, parent = stack.pop()
        while True:
            if pos + head.size > end:
                if not parent:
                    return _Problem("IMPORT_TRUNCATED", f"byte {pos}",
                                    f"the file ends at byte {size} before the end-of-records "
                                    "marker")
                break  # a child list without its null record: tolerated (some exporters)
            rec_end, nprops, plen, nlen = head.unpack_from(data, pos)
            if rec_end == 0 and nprops == 0 and plen == 0 and nlen == 0:
                if not parent:
                    top_closed = True
                break
            name_start = pos + head.size
            name = _printable(data[name_start:name_start + nlen])
            props_end = name_start + nlen + plen
            here = f"{parent}/{name}" if parent else name
            if not parent:
                sections.add(name)
            if rec_end > size:
                return _Problem("IMPORT_TRUNCATED", f"record {here} (byte {pos})",
                                f"record ends at byte {rec_end}, the file has {size} bytes")
            if rec_end > end or rec_end < props_end or rec_end <= pos:
                return _Problem("IMPORT_PARSE_FAILED", f"record {here} (byte {pos})",
                                f"inconsistent record length (ends at byte {rec_end})")
            if deep:
                label, fault = _scan_properties(data, name_start + nlen, props_end, nprops)
                if label:
                    here = f'{here} "{label}"'
                if fault:
                    return _Problem("IMPORT_PARSE_FAILED", f"record {here} (byte {pos})", fault)
                if props_end < rec_end:
                    stack.append((rec_end, end, parent))
                    pos, end, parent = props_end, rec_end, here
                    continue
            pos = rec_end
        if not deep and not parent:
            break
    if not top_closed:
        return _Problem("IMPORT_TRUNCATED", "end of file", "the end-of-records marker is missing")
    return _missing_section(sections)


def _missing_section(sections: set[str]) -> _Problem | None:
    """A scene without its Objects or Connections section cannot be a character."""
    for required in _REQUIRED_SECTIONS:
        if required not in sections:
            return _Problem("IMPORT_PARSE_FAILED", f"top-level section {required}",
                            f"the file has no {required} section (cut short or not a scene)")
    return None


def _scan_properties(data: bytes, pos: int, end: int, count: int) -> tuple[str, str]:
    """Check one record's property list; returns (object label, fault or "")."""
    label = ""
    for index in range(count):
        if pos >= end:
            return label, f"property {index} lies outside the record's property list"
        code = data[pos]
        pos += 1
        if code in _SCALAR_BYTES:
            pos += _SCALAR_BYTES[code]
        elif code in (ord("S"), ord("R")):
            if pos + 4 > end:
                return label, f"property {index}: string length outside the property list"
            length = int.from_bytes(data[pos:pos + 4], "little")
            if index <= 1 and code == ord("S") and not label:
                # Objects carry "name\x00\x01class" as their first string property.
                label = _printable(data[pos + 4:pos + 4 + min(length, 200)].split(b"\x00")[0])
            pos += 4 + length
        elif code in _ARRAY_ITEM_BYTES:
            if pos + 12 > end:
                return label, f"property {index}: array header outside the property list"
            items, encoding, stored = struct.unpack_from("<III", data, pos)
            pos += 12
            expected = items * _ARRAY_ITEM_BYTES[code]
            if pos + stored > end:
                return label, f"property {index}: array data outside the property list"
            if encoding == 0 and stored != expected:
                return label, f"property {index}: array of {items} items stored in {stored} bytes"
            if encoding == 1:
                try:
                    inflated = _inflated_size(data[pos:pos + stored], expected)
                except zlib.error as err:
                    return label, f"property {index}: compressed array is corrupt ({err})"
                if inflated != expected:
                    more = "more than " if inflated > expected else ""
                    return label, (f"property {index}: array inflates to {more}{inflated} "
                                   f"bytes, expected {expected}")
            elif encoding != 0:
                return label, f"property {index}: unknown array encoding {encoding}"
            pos += stored
        else:
            return label, f"property {index}: unknown type code 0x{code:02x}"
    if pos != end:
        return label, f"property list is {end - pos} bytes longer than its properties"
    return label, ""


def _inflated_size(stream: bytes, expected: int, chunk: int = 1 << 22) -> int:
    """Bytes ``stream`` inflates to, read in 4 MiB pieces and never more than ``expected``
    plus one piece: the array itself is never held, and a stream that inflates beyond what
    its header declares stops there (the diagnosis must not be a decompression bomb)."""
    inflater = zlib.decompressobj()
    total = len(inflater.decompress(stream, chunk))
    while inflater.unconsumed_tail and total <= expected:
        total += len(inflater.decompress(inflater.unconsumed_tail, chunk))
    if total <= expected:
        total += len(inflater.flush())
        if not inflater.eof:
            raise zlib.error("the stream ends before its end marker")
    return total


def _printable(raw: bytes, limit: int = 48) -> str:
    """A record or object name fit for an error pointer (corrupt names are binary noise)."""
    text = raw.decode("utf-8", "replace")
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text if len(text) <= limit else text[:limit] + "..."


def _scan_ascii(data: bytes, deep: bool) -> _Problem | None:
    """Check that an ASCII FBX's ``{ }`` blocks balance (a cut file ends inside a block)."""
    if not deep:
        cleaned = _ASCII_STRIP.sub(b"", data)
        if cleaned.count(b"{") == cleaned.count(b"}"):
            found = {m.group(1).decode() for m in _ASCII_SECTION.finditer(cleaned)}
            return _missing_section(found)
    line = 1
    key = ""
    blocks: list[tuple[str, int]] = []
    for match in _ASCII_TOKENS.finditer(data):
        name, opened, closed, newline = match.groups()
        if newline:
            line += 1
        elif name:
            key = name.decode("latin-1")
        elif opened:
            blocks.append((key, line))
        elif closed:
            if not blocks:
                return _Problem("IMPORT_PARSE_FAILED", f"line {line}", "unmatched '}'")
            blocks.pop()
    if blocks:
        where = " > ".join(f"{k or '?'} (line {n})" for k, n in blocks[:4])
        return _Problem("IMPORT_TRUNCATED", f"line {line}",
                        f"the file ends inside {len(blocks)} open block(s): {where}")
    return None


# -- the declared active animation stack (ufbx 0.0.5 reads only the Document's RootNode) ------

_ASCII_ACTIVE_STACK = re.compile(
    rb'P:\s*"ActiveAnimStackName"\s*,\s*"KString"\s*,\s*"[^"\n]*"\s*,\s*"[^"\n]*"\s*,'
    rb'\s*"([^"\n]*)"')
# Comment lines end at their newline, so the pattern cannot backtrack through a run of ';'.
_ASCII_CURRENT_TAKE = re.compile(
    rb'^[ \t]*Takes\s*:\s*\{\s*(?:;[^\n]*\n\s*)*Current\s*:\s*"([^"\n]*)"', re.MULTILINE)


def _declared_stack(data: bytes, kind: str) -> str | None:
    """The animation stack the file declares active, or None.

    FBX 7 files name it in ``Documents > Document > Properties70 > P "ActiveAnimStackName"``
    (Mixamo writes ``mixamo.com`` beside a static ``Take 001``; Blender writes ""); FBX 6
    files in ``Takes > Current``. The first non-empty of the two wins. Read from the bytes
    because ufbx does not expose it; a malformed spot gives None (the scene already loaded).
    """
    try:
        if kind == "ascii":
            for pattern in (_ASCII_ACTIVE_STACK, _ASCII_CURRENT_TAKE):
                match = pattern.search(data)
                if match and match.group(1):
                    return match.group(1).decode("utf-8", "replace")
            return None
        return _binary_declared_stack(data)
    except (struct.error, IndexError, ValueError):
        return None


def _binary_declared_stack(data: bytes) -> str | None:
    version = int.from_bytes(data[23:27], "little")
    head = struct.Struct("<QQQB" if version >= 7500 else "<IIIB")

    def records(pos: int, end: int) -> list[tuple[str, int, int, int, int]]:
        """(name, properties start, property count, children start, record end) per record."""
        out = []
        while pos + head.size <= end:
            rec_end, nprops, plen, nlen = head.unpack_from(data, pos)
            if rec_end == 0 or rec_end <= pos or rec_end > end:
                break
            props = pos + head.size + nlen
            out.append((data[pos + head.size:props].decode("latin-1"), props, nprops,
                        props + plen, rec_end))
            pos = rec_end
        return out

    def strings(pos: int, count: int) -> list[str]:
        """The leading string properties of a record (stops at the first other type)."""
        out = []
        for _ in range(count):
            if data[pos] != ord("S"):
                break
            length = int.from_bytes(data[pos + 1:pos + 5], "little")
            out.append(data[pos + 5:pos + 5 + length].decode("utf-8", "replace"))
            pos += 5 + length
        return out

    top = records(_HEADER_BYTES, len(data))
    for name, _, _, children, end in top:
        if name != "Documents":
            continue
        for doc, _, _, doc_children, doc_end in records(children, end):
            if doc != "Document":
                continue
            for section, _, _, p_start, p_end in records(doc_children, doc_end):
                if section != "Properties70":
                    continue
                for prop, start, count, _, _ in records(p_start, p_end):
                    values = strings(start, count) if prop == "P" else []
                    if len(values) >= 5 and values[0] == "ActiveAnimStackName" and values[4]:
                        return values[4]
    for name, _, _, children, end in top:
        if name == "Takes":
            for child, start, count, _, _ in records(children, end):
                values = strings(start, count) if child == "Current" else []
                if values and values[0]:
                    return values[0]
    return None


def _diagnose(data: bytes, kind: str) -> _Problem | None:
    return _scan_binary(data, deep=True) if kind == "binary" else _scan_ascii(data, deep=True)


_UFBX_ERRORS: tuple[tuple[type[BaseException], str], ...] = (
    (ufbx.TruncatedFileError, "IMPORT_TRUNCATED"),
    (ufbx.UnrecognizedFileFormatError, "IMPORT_FORMAT_MISMATCH"),
    (ufbx.UnsupportedVersionError, "IMPORT_UNSUPPORTED_FEATURE"),
    (ufbx.FileNotFoundError, "IMPORT_FILE_NOT_FOUND"),
    (ufbx.EmptyFileError, "IMPORT_EMPTY_FILE"),
    (ufbx.OutOfMemoryError, "IMPORT_LIMIT_EXCEEDED"),
    (ufbx.MemoryLimitError, "IMPORT_LIMIT_EXCEEDED"),
    (ufbx.AllocationLimitError, "IMPORT_LIMIT_EXCEEDED"),
)


def _load_error(err: BaseException, path: Path, data: bytes, kind: str, limits: Limits
                ) -> CapfitError:
    """The coded error for a failed ``ufbx.load_file``: our diagnosis first, then ufbx's."""
    file = str(path)
    problem = _diagnose(data, kind)
    if problem is not None:
        return problem.error(file)
    message = str(err) or type(err).__name__
    detail = f"ufbx: {message}"
    code = next((c for t, c in _UFBX_ERRORS if isinstance(err, t)), "IMPORT_PARSE_FAILED")
    if code == "IMPORT_FORMAT_MISMATCH":
        return CapfitError(code, "header", file, expected="FBX", detail=detail)
    if code == "IMPORT_FILE_NOT_FOUND":
        return CapfitError(code, file=file, path=file)
    if code == "IMPORT_EMPTY_FILE":
        return CapfitError(code, file=file)
    if code == "IMPORT_LIMIT_EXCEEDED":
        return CapfitError(code, file=file, what="loader memory", value="more",
                           limit=limits.load_memory_bytes)
    return CapfitError(code, "", file, detail=detail)


# --------------------------------------------------------------------------------------------
# The loader
# --------------------------------------------------------------------------------------------


def load_fbx(path: Path, limits: Limits) -> Rig:
    """Read an FBX file into a :class:`Rig` (not yet validated; :func:`load_rig` does that).

    Raises
    ------
    CapfitError
        ``IMPORT_FORMAT_MISMATCH`` (not an FBX file), ``IMPORT_TRUNCATED``,
        ``IMPORT_PARSE_FAILED``, ``IMPORT_UNSUPPORTED_FEATURE``, ``IMPORT_BAD_REFERENCE``
        (a skin cluster without a bone, an influence on a missing vertex),
        ``IMPORT_LIMIT_EXCEEDED``, ``SKIN_NO_SKELETON``.
    """
    file = str(path)
    data = path.read_bytes()
    try:
        kind = _sniff(data[:4096])
        quick = _scan_binary(data, deep=False) if kind == "binary" else _scan_ascii(data, False)
    except _ScanFault as fault:
        raise fault.problem.error(file) from None
    if quick is not None:
        raise quick.error(file)
    # Before ufbx inflates a byte: what the arrays declare, against the limits (a few MB of
    # deflated zeros can declare gigabytes; see worker.exchange.fbx_scan).
    check_declared_arrays(data, kind, limits, file)
    try:
        scene = us.load_scene(path)
    except MemoryError:
        raise
    except Exception as err:  # noqa: BLE001 - ufbx.UfbxError and anything else the bindings raise
        raise _load_error(err, path, data, kind, limits) from None
    declared = _declared_stack(data, kind)
    del data
    rig = _SceneReader(scene, file, limits).read()
    if declared is not None and any(a.name == declared for a in rig.animations):
        rig.active_clip = declared
    return rig


@dataclass
class _Joints:
    """Source joints (before parents-first ordering) and the nodes needed to place them."""

    nodes: list[ufbx.Node]
    """Joint nodes, in ufbx node order."""
    closure: list[ufbx.Node]
    """Joints and all their ancestors, parents first."""
    closure_parents: NDArray[np.int32]
    joint_in_closure: IntArray
    """(j,) closure index of each joint."""
    parents: list[int]
    """Source parent joint per joint, -1 for roots."""
    parent_in_closure: IntArray
    """(j,) closure index of each joint's parent joint, -1 for roots."""
    direct: NDArray[np.bool_]
    """(j,) the joint's node parent is its parent joint (local = node local transform)."""


class _SceneReader(ReaderContext):
    """Turns one pinned ufbx scene into plain arrays."""

    def __init__(self, scene: ufbx.Scene, file: str, limits: Limits) -> None:
        super().__init__(file, limits)
        self.scene = scene

    # -- main -----------------------------------------------------------------------------------

    def read(self) -> Rig:
        scene = self.scene
        nodes = [scene.nodes[i] for i in range(len(scene.nodes))]
        skins = [scene.skin_deformers[i] for i in range(len(scene.skin_deformers))]
        joints = self._joints(nodes, skins)
        self.limits.check("joint count", len(joints.nodes), self.limits.max_joints,
                          file=self.file)
        rest_closure = self._rest_locals(joints)
        rest_world = tf.world_from_local(rest_closure, joints.closure_parents)
        self._check_rest(joints, rest_world)
        rest_local = self._joint_locals(joints, rest_closure[None], rest_world[None])[0]
        bind, has_bind = self._binds(joints, skins)
        names = [n.name for n in joints.nodes]
        skeleton, new_index, skel_notes = build_skeleton(names, joints.parents, rest_local,
                                                         bind, has_bind)
        self.notes.extend(skel_notes)
        meshes = self._meshes(joints, new_index, skeleton.bind_world)
        animations = self._animations(joints, rest_closure, new_index)
        settings, metadata = scene.settings, scene.metadata
        self.note("IMPORT_FBX_SCENE", version=metadata.version,
                  encoding="ASCII" if metadata.ascii else "binary",
                  unit=f"{settings.original_unit_meters:g}")
        return Rig(
            skeleton=skeleton,
            meshes=meshes,
            animations=animations,
            up_axis="Y",
            meters_per_unit=1.0,
            source_path=self.file,
            source_format="fbx",
            source_app=self._source_app(),
            notes=self.notes,
        )

    def _source_app(self) -> str:
        metadata = self.scene.metadata
        creator = metadata.creator.strip()
        original = metadata.original_application
        app = " ".join(p for p in (original.name.strip(), original.version.strip()) if p)
        if not app or creator.startswith(original.name.strip() or "\x00"):
            return creator or app
        return f"{app} ({creator})" if creator else app

    # -- joints ---------------------------------------------------------------------------------

    def _joints(self, nodes: list[ufbx.Node], skins: list[ufbx.SkinDeformer]) -> _Joints:
        is_joint = np.zeros(len(nodes), dtype=bool)
        for node in nodes:
            if node.attrib_type == ufbx.ElementType.BONE:
                is_joint[node.typed_id] = True
        for skin in skins:
            clusters = skin.clusters
            for i in range(len(clusters)):
                bone = clusters[i].bone_node
                if bone is not None:
                    is_joint[bone.typed_id] = True
        if not is_joint.any():
            raise self.fail("SKIN_NO_SKELETON")
        node_parent = [n.parent.typed_id if n.parent is not None else -1 for n in nodes]
        # The closure: joints and every ancestor, so that non-joint transforms can be folded in.
        in_closure = is_joint.copy()
        for j in np.nonzero(is_joint)[0]:
            p = node_parent[j]
            while p >= 0 and not in_closure[p]:
                in_closure[p] = True
                p = node_parent[p]
        closure_ids = np.nonzero(in_closure)[0]
        slot = -np.ones(len(nodes), dtype=np.int64)
        slot[closure_ids] = np.arange(len(closure_ids))
        local_parents = [int(slot[node_parent[i]]) if node_parent[i] >= 0 else -1
                         for i in closure_ids]
        order = parents_first_order(local_parents)
        closure_ids = closure_ids[order]
        slot[closure_ids] = np.arange(len(closure_ids))
        closure_parents = np.array(
            [slot[node_parent[i]] if node_parent[i] >= 0 else -1 for i in closure_ids],
            dtype=np.int32)
        joint_ids = np.nonzero(is_joint)[0]
        joint_slot = -np.ones(len(nodes), dtype=np.int64)
        joint_slot[joint_ids] = np.arange(len(joint_ids))
        parents, parent_closure, direct = [], [], []
        for j in joint_ids:
            p = node_parent[j]
            while p >= 0 and not is_joint[p]:
                p = node_parent[p]
            parents.append(int(joint_slot[p]) if p >= 0 else -1)
            parent_closure.append(int(slot[p]) if p >= 0 else -1)
            direct.append(p >= 0 and p == node_parent[j])
        return _Joints(
            nodes=[nodes[j] for j in joint_ids],
            closure=[nodes[i] for i in closure_ids],
            closure_parents=closure_parents,
            joint_in_closure=slot[joint_ids],
            parents=parents,
            parent_in_closure=np.array(parent_closure, dtype=np.int64),
            direct=np.array(direct, dtype=bool),
        )

    def _rest_locals(self, joints: _Joints) -> FloatArray:
        """(c, 4, 4) node-to-parent transforms of the closure's rest pose."""
        trs = us.transforms([n.local_transform for n in joints.closure])
        return tf.compose_trs(trs[:, :3], trs[:, 3:7], trs[:, 7:])

    def _check_rest(self, joints: _Joints, rest_world: FloatArray) -> None:
        """Plain matrix composition must reproduce ufbx's own node_to_world (inherit modes)."""
        ufbx_world = us.matrices([n.node_to_world for n in joints.closure])
        size = max(float(np.abs(ufbx_world[:, :3, 3]).max()), 1e-9)
        error = float(np.abs(rest_world - ufbx_world).max())
        if error > 1e-6 * max(size, 1.0):
            worst = int(np.abs(rest_world - ufbx_world).reshape(len(rest_world), -1)
                        .max(axis=1).argmax())
            self.note("IMPORT_FBX_INHERIT_MODE_APPROXIMATED", f"node {joints.closure[worst].name}",
                      error=f"{error:.3g}")

    @staticmethod
    def _joint_locals(joints: _Joints, local: FloatArray, world: FloatArray) -> FloatArray:
        """(frames, j, 4, 4) joint-to-parent-joint transforms from closure transforms.

        ``local`` and ``world`` are ``(frames, c, 4, 4)`` closure node transforms. A joint whose
        node parent is its parent joint takes its node local transform as is; the others
        (roots, joints below a non-joint node) get ``inverse(parent joint world) @ world``.
        """
        jc = joints.joint_in_closure
        out = world[:, jc].copy()
        direct = joints.direct
        out[:, direct] = local[:, jc[direct]]
        nested = (~direct) & (joints.parent_in_closure >= 0)
        if nested.any():
            parent_world = world[:, joints.parent_in_closure[nested]]
            out[:, nested] = tf.invert_affine(parent_world) @ world[:, jc[nested]]
        return out

    def _binds(self, joints: _Joints, skins: list[ufbx.SkinDeformer]
               ) -> tuple[FloatArray, NDArray[np.bool_]]:
        count = len(joints.nodes)
        slot = {n.typed_id: j for j, n in enumerate(joints.nodes)}
        bind = np.tile(np.eye(4), (count, 1, 1))
        has_bind = np.zeros(count, dtype=bool)
        worst, worst_joint = 0.0, -1
        for skin in skins:
            clusters = skin.clusters
            for i in range(len(clusters)):
                cluster = clusters[i]
                bone = cluster.bone_node
                if bone is None:
                    continue
                j = slot[bone.typed_id]
                matrix = us.matrix(cluster.bind_to_world)
                if has_bind[j]:
                    off = float(np.abs(matrix - bind[j]).max())
                    if off > worst:
                        worst, worst_joint = off, j
                    continue
                bind[j], has_bind[j] = matrix, True
        size = max(float(np.abs(bind[has_bind, :3, 3]).max(initial=0.0)), 1e-9)
        if worst > 1e-5 * size:
            self.note("IMPORT_FBX_SKIN_BIND_MISMATCH", f"joint {joints.nodes[worst_joint].name}",
                      mismatch=f"{worst:.3g}")
        return bind, has_bind

    # -- meshes -----------------------------------------------------------------------------------

    def _meshes(self, joints: _Joints, new_index: IntArray, bind_world: FloatArray
                ) -> list[Mesh]:
        scene = self.scene
        joint_of_node = {n.typed_id: j for j, n in enumerate(joints.nodes)}
        planned: list[tuple[ufbx.Mesh, ufbx.Node, str]] = []
        for i in range(len(scene.meshes)):
            mesh = scene.meshes[i]
            instances = mesh.instances
            for k in range(len(instances)):
                node = instances[k]
                name = node.name or mesh.name or f"mesh_{i}"
                if len(instances) > 1:
                    name = f"{name}_{k}" if not node.name else name
                planned.append((mesh, node, name))
        total = sum(m.num_vertices for m, _, _ in planned)
        self.limits.check("vertex count", total, self.limits.max_vertices, file=self.file)
        out: list[Mesh] = []
        for mesh, node, name in planned:
            if len(mesh.skin_deformers):
                skinned = self._skinned_mesh(mesh, name, joint_of_node, new_index)
                above = self._joint_above(node, joint_of_node)
                # Vertices the skin leaves without weight follow the bone the mesh is under.
                skinned.parent_joint = int(new_index[above]) if above >= 0 else None
                out.append(skinned)
                continue
            joint = self._joint_above(node, joint_of_node)
            if joint < 0:
                self.note("SKIN_UNUSED_MESH", f"mesh {name}")
                continue
            out.append(self._rigid_mesh(mesh, node, name, joints, joint, new_index, bind_world))
        return out

    @staticmethod
    def _joint_above(node: ufbx.Node, joint_of_node: dict[int, int]) -> int:
        current: ufbx.Node | None = node
        while current is not None:
            if current.typed_id in joint_of_node:
                return joint_of_node[current.typed_id]
            current = current.parent
        return -1

    def _topology(self, mesh: ufbx.Mesh, name: str
                  ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        faces = us.array(mesh.faces, np.int64, 2)
        indices = us.array(mesh.vertex_indices, np.int64)
        begin, counts = faces[:, 0], faces[:, 1]
        keep = counts >= 3
        if not keep.all():
            self.note("IMPORT_FBX_DEGENERATE_FACES", f"mesh {name}", count=int((~keep).sum()))
            begin, counts = begin[keep], counts[keep]
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else counts
        if np.array_equal(begin, offsets) and int(counts.sum()) == len(indices):
            face_indices = indices
        else:  # faces are not stored back to back: gather each face's index range
            starts = np.repeat(begin - offsets, counts)
            face_indices = indices[starts + np.arange(int(counts.sum()))]
        if len(face_indices) and (face_indices.min() < 0 or
                                  face_indices.max() >= mesh.num_vertices):
            bad = int(np.nonzero((face_indices < 0) | (face_indices >= mesh.num_vertices))[0][0])
            raise self.fail("IMPORT_BAD_REFERENCE", f"mesh {name} face index {bad}",
                            detail=f"vertex index {int(face_indices[bad])} is out of range "
                            f"({mesh.num_vertices} vertices)")
        return counts.astype(np.int32), face_indices.astype(np.int32)

    def _skinned_mesh(self, mesh: ufbx.Mesh, name: str, joint_of_node: dict[int, int],
                      new_index: IntArray) -> Mesh:
        deformers = mesh.skin_deformers
        skin = deformers[0]
        if len(deformers) > 1:
            self.note("IMPORT_FBX_EXTRA_SKIN_DEFORMERS", f"mesh {name}", count=len(deformers),
                      name=repr(skin.name))
        if skin.skinning_method not in (ufbx.SkinningMethod.LINEAR, ufbx.SkinningMethod.RIGID):
            self.note("IMPORT_FBX_SKINNING_METHOD", f"mesh {name}",
                      method=skin.skinning_method.name.lower())
        count = mesh.num_vertices
        points = us.array(mesh.vertices, np.float64, 3)
        counts, face_indices = self._topology(mesh, name)
        clusters = skin.clusters
        vertex_parts, joint_parts, weight_parts = [], [], []
        geom_bind: FloatArray | None = None
        for i in range(len(clusters)):
            cluster = clusters[i]
            bone = cluster.bone_node
            label = repr(cluster.name) if cluster.name else f"#{i}"
            where = f"mesh {name} skin cluster {label}"
            if bone is None:
                if cluster.num_weights:
                    raise self.fail("IMPORT_BAD_REFERENCE", where, detail=(
                        f"skin cluster {label} of mesh {name!r} has {cluster.num_weights} "
                        "weights but is not connected to a bone"))
                self.note("IMPORT_FBX_EMPTY_CLUSTER", where)
                continue
            if geom_bind is None:
                geom_bind = (us.matrix(cluster.bind_to_world)
                             @ us.matrix(cluster.geometry_to_bone))
            vertices = us.array(cluster.vertices, np.int64)
            if len(vertices) and (vertices.min() < 0 or vertices.max() >= count):
                raise self.fail("IMPORT_BAD_REFERENCE", where, detail=(
                    f"weights vertex {int(vertices.max())}, the mesh has {count} vertices"))
            vertex_parts.append(vertices)
            weight_parts.append(us.array(cluster.weights, np.float64))
            joint_parts.append(np.full(len(vertices), new_index[joint_of_node[bone.typed_id]]))
        if geom_bind is None:  # a skin without clusters: nothing binds this mesh
            geom_bind = us.matrix(mesh.instances[0].geometry_to_world)
        joint_indices, joint_weights = _influence_table(
            count, vertex_parts, joint_parts, weight_parts)
        return Mesh(name=name, points=points, face_vertex_counts=counts,
                    face_vertex_indices=face_indices, joint_indices=joint_indices,
                    joint_weights=joint_weights, geom_bind=geom_bind)

    def _rigid_mesh(self, mesh: ufbx.Mesh, node: ufbx.Node, name: str, joints: _Joints,
                    joint: int, new_index: IntArray, bind_world: FloatArray) -> Mesh:
        count = mesh.num_vertices
        points = us.array(mesh.vertices, np.float64, 3)
        counts, face_indices = self._topology(mesh, name)
        j = int(new_index[joint])
        # The mesh keeps its rest-pose offset from the joint, so at bind it sits where the
        # joint's bind transform puts it: bind @ inverse(joint world) @ geometry world.
        offset = (tf.invert_affine(us.matrix(joints.nodes[joint].node_to_world))
                  @ us.matrix(node.geometry_to_world))
        return Mesh(name=name, points=points, face_vertex_counts=counts,
                    face_vertex_indices=face_indices,
                    joint_indices=np.full((count, 1), j, dtype=np.int32),
                    joint_weights=np.ones((count, 1)), geom_bind=bind_world[j] @ offset,
                    rigid_joint=j)

    # -- animation ------------------------------------------------------------------------------

    def _animations(self, joints: _Joints, rest_closure: FloatArray, new_index: IntArray
                    ) -> list[Animation]:
        scene = self.scene
        fps = float(scene.settings.frames_per_second)
        if not np.isfinite(fps) or fps <= 0:
            self.note("IMPORT_FBX_BAD_FRAME_RATE", fps=fps)
            fps = 24.0
        stacks = [scene.anim_stacks[i] for i in range(len(scene.anim_stacks))]
        ranges = []
        for stack in stacks:
            begin, end = float(stack.time_begin), float(stack.time_end)
            if not (np.isfinite(begin) and np.isfinite(end)):
                raise self.fail("IMPORT_PARSE_FAILED", f"animation {stack.name}",
                                detail=f"time range {begin}..{end} is not finite")
            first = int(np.ceil(begin * fps - 1e-6))
            last = max(int(np.floor(end * fps + 1e-6)), first)
            ranges.append((first, last))
        total = sum((last - first + 1) * len(joints.nodes) for first, last in ranges)
        self.limits.check("animation samples (frames x joints)", total,
                          self.limits.max_animation_samples, file=self.file)
        slot = {n.element_id: c for c, n in enumerate(joints.closure)}
        order = np.argsort(new_index)  # skeleton index -> source joint index
        out = []
        for stack, (first, last) in zip(stacks, ranges, strict=True):
            animated = sorted({slot[e] for e in _animated_elements(stack) if e in slot})
            frames = np.arange(first, last + 1)
            local = np.broadcast_to(rest_closure, (len(frames), *rest_closure.shape)).copy()
            if animated:
                trs = us.sample_local_transforms(
                    stack.anim, [joints.closure[c] for c in animated], (frames / fps).tolist())
                local[:, animated] = tf.compose_trs(trs[..., :3], trs[..., 3:7], trs[..., 7:])
            world = tf.world_from_local(local, joints.closure_parents)
            joint_local = self._joint_locals(joints, local, world)[:, order]
            translations, rotations, scales = tf.decompose_trs(joint_local)
            out.append(Animation(name=stack.name, fps=fps, start_frame=float(first),
                                 translations=translations,
                                 rotations=tf.continuous_quaternions(rotations), scales=scales))
        return out


def _animated_elements(stack: ufbx.AnimStack) -> set[int]:
    """Element ids with at least one animated property in any layer of ``stack``."""
    ids: set[int] = set()
    layers = stack.layers
    for i in range(len(layers)):
        props = layers[i].anim_props
        for k in range(len(props)):
            ids.add(props[k].element.element_id)
    return ids


def _influence_table(count: int, vertex_parts: list[IntArray], joint_parts: list[IntArray],
                     weight_parts: list[FloatArray]
                     ) -> tuple[NDArray[np.int32], FloatArray]:
    """Per-vertex influence table from per-cluster (vertex, weight) lists, nothing dropped.

    Returns
    -------
    joint_indices : (count, k) int32, ``k`` = the most influences on one vertex
    joint_weights : (count, k) float64, each row sorted by decreasing weight, padded with 0
    """
    if not vertex_parts:
        return np.zeros((count, 1), dtype=np.int32), np.zeros((count, 1))
    vertices = np.concatenate(vertex_parts)
    # The order np.lexsort((-weights, vertices)) gave (by vertex, then decreasing weight, then
    # as listed), without its slow sort of the weights: a stable sort of the vertex indices,
    # then, for the vertices with k > 1 influences, one stable sort of each one's k weights
    # (all vertices with k at once). In a loader child, AnimLabSimpleMale's 41,000 influences:
    # 21 -> 15 ms; no table larger than the result is made (fresh pages cost there).
    by_vertex = np.argsort(vertices, kind="stable")
    vertices = vertices[by_vertex]
    weights = np.concatenate(weight_parts)[by_vertex]
    per_vertex = np.bincount(vertices, minlength=count)
    width = max(int(per_vertex.max(initial=0)), 1)
    place = np.arange(len(vertices)) - (np.cumsum(per_vertex) - per_vertex)[vertices]
    size = per_vertex[vertices]  # of each influence's vertex
    for k in (np.flatnonzero(np.bincount(per_vertex)[2:]) + 2).tolist():
        group = size == k  # whole vertices, each one's k influences in a row
        order = np.argsort(-weights[group].reshape(-1, k), axis=1, kind="stable")
        ranked = np.zeros_like(order)
        ranked[np.arange(len(order))[:, None], order] = np.arange(k)
        place[group] = ranked.reshape(-1)
    cell = vertices * width + place
    joint_indices = np.zeros(count * width, dtype=np.int32)
    joint_weights = np.zeros(count * width)
    joint_indices[cell] = np.concatenate(joint_parts)[by_vertex]
    joint_weights[cell] = weights
    return joint_indices.reshape(count, width), joint_weights.reshape(count, width)


LOADERS = {"fbx": load_fbx}
