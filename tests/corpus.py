"""A corpus of bad inputs, reproducible from a seed (used by ``tests/test_reliability.py`` and
``bench/reliability.py``).

Three families:

- **truncated**: every rig of ``../shared/rigs`` cut at fixed fractions of its length;
- **bitflip**: every rig with a few random bits flipped (positions and bits drawn from a
  :class:`random.Random` seeded with ``seed`` and the rig's name, so one case does not depend
  on which others were built);
- **crafted**: hand-made defects (glTF joint indices out of range, NaN/Inf, negative or
  all-zero weights, accessors outside the buffer, node cycles and dangling references, huge
  declared counts; USD joints not parents-first, ``elementSize`` mismatch, no skeleton
  relationship; FBX clusters bound to a missing bone; a usdz whose members escape; empty
  files; a PNG named ``.fbx``). These are built from a tiny synthetic glTF and the synthetic
  humanoid, so they exist even without ``../shared``.

Every case must end with a coded error or a valid asset: nothing here says which.
"""

from __future__ import annotations

import copy
import json
import random
import struct
import zipfile
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from worker.exchange.glb_export import pack_glb

TRUNCATE_AT = (0.0005, 0.01, 0.1, 0.33, 0.5, 0.75, 0.9, 0.999)
"""Fractions of the file kept by the truncation cases."""
RIG_SUFFIXES = (".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")


@dataclass(frozen=True)
class Case:
    name: str
    """Unique, also the file stem (so ``capfit fit`` writes ``OUT/<name>/``)."""
    path: Path
    family: str
    """``truncated``, ``bitflip`` or ``crafted``."""
    source: str
    """The rig it was made from (or ``synthetic``)."""
    detail: str = ""


def shared_rigs(rigs_dir: Path) -> list[Path]:
    if not rigs_dir.is_dir():
        return []
    return sorted(p for p in rigs_dir.iterdir() if p.suffix.lower() in RIG_SUFFIXES)


def _stem(path: Path) -> str:
    return path.name.replace(".", "_")


def truncations(rigs: Iterable[Path], folder: Path,
                fractions: Iterable[float] = TRUNCATE_AT) -> list[Case]:
    cases = []
    for rig in rigs:
        data = rig.read_bytes()
        for frac in fractions:
            keep = max(1, int(len(data) * frac))
            name = f"trunc_{_stem(rig)}_{keep}"
            path = folder / f"{name}{rig.suffix}"
            path.write_bytes(data[:keep])
            cases.append(Case(name, path, "truncated", rig.name, f"first {keep} of {len(data)} B"))
    return cases


def bitflips(rigs: Iterable[Path], folder: Path, seed: int, per_rig: int = 5,
             max_flips: int = 24) -> list[Case]:
    cases = []
    for rig in rigs:
        data = rig.read_bytes()
        rng = random.Random(f"{seed}:{rig.name}")
        for n in range(per_rig):
            buf = bytearray(data)
            flips = rng.randint(1, max_flips)
            # Half the cases flip bits in the first 4 KiB (headers, JSON, crate tables): that is
            # where parsers decide what to allocate and where to look.
            span = len(buf) if n % 2 else min(len(buf), 4096)
            for _ in range(flips):
                pos = rng.randrange(span)
                buf[pos] ^= 1 << rng.randrange(8)
            name = f"flip_{_stem(rig)}_{n}"
            path = folder / f"{name}{rig.suffix}"
            path.write_bytes(bytes(buf))
            cases.append(Case(name, path, "bitflip", rig.name, f"{flips} bits"))
    return cases


# --------------------------------------------------------------------------------------------
# A tiny skinned glTF: a quad on two joints, one clip
# --------------------------------------------------------------------------------------------




def tiny_gltf() -> tuple[dict[str, Any], bytearray]:
    """A valid skinned quad: nodes 0 (root joint) -> 1 (child joint), node 2 the mesh."""
    blobs: list[bytes] = []
    views: list[dict[str, Any]] = []
    accessors: list[dict[str, Any]] = []

    def add(array: np.ndarray, component: int, kind: str, **extra: Any) -> int:
        raw = array.tobytes()
        offset = sum(len(b) for b in blobs)
        blobs.append(raw + b"\0" * (-len(raw) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw)})
        acc = {"bufferView": len(views) - 1, "componentType": component, "type": kind,
               "count": int(array.shape[0]), **extra}
        accessors.append(acc)
        return len(accessors) - 1

    pos = np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.5, 2, 0], [-0.5, 2, 0]], dtype="<f4")
    p = add(pos, 5126, "VEC3", min=[-0.5, 0, 0], max=[0.5, 2, 0])
    j = add(np.array([[0, 1, 0, 0]] * 4, dtype="<u1"), 5121, "VEC4")
    w = add(np.array([[1, 0, 0, 0], [1, 0, 0, 0], [0.2, 0.8, 0, 0], [0.2, 0.8, 0, 0]],
                     dtype="<f4"), 5126, "VEC4")
    idx = add(np.array([0, 1, 2, 0, 2, 3], dtype="<u2"), 5123, "SCALAR")
    ibm = np.array([np.eye(4), np.eye(4)], dtype="<f4")
    ibm[1][3, 1] = -1.0  # inverse of a translation by +1 in y (column-major storage)
    ibm_acc = add(ibm.reshape(2, 16), 5126, "MAT4")
    times = add(np.array([0.0, 1.0], dtype="<f4"), 5126, "SCALAR", min=[0.0], max=[1.0])
    rot = add(np.array([[0, 0, 0, 1], [0, 0, 0.3826834, 0.9238795]], dtype="<f4"), 5126, "VEC4")
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "capfit corpus"},
        "scene": 0,
        "scenes": [{"nodes": [0, 2]}],
        "nodes": [
            {"name": "root", "children": [1]},
            {"name": "child", "translation": [0, 1, 0]},
            {"name": "quad", "mesh": 0, "skin": 0},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": p, "JOINTS_0": j,
                                                   "WEIGHTS_0": w}, "indices": idx}]}],
        "skins": [{"joints": [0, 1], "inverseBindMatrices": ibm_acc}],
        "animations": [{"name": "bend", "samplers": [{"input": times, "output": rot}],
                        "channels": [{"sampler": 0, "target": {"node": 1,
                                                               "path": "rotation"}}]}],
        "accessors": accessors,
        "bufferViews": views,
    }
    binary = bytearray(b"".join(blobs))
    doc["buffers"] = [{"byteLength": len(binary)}]
    return doc, binary


def _put_f32(doc: dict[str, Any], binary: bytearray, accessor: int, values: np.ndarray) -> None:
    view = doc["bufferViews"][doc["accessors"][accessor]["bufferView"]]
    raw = np.asarray(values, dtype="<f4").tobytes()
    binary[view["byteOffset"]:view["byteOffset"] + len(raw)] = raw


def _gltf_variants() -> dict[str, tuple[str, Callable[[dict[str, Any], bytearray], None]]]:
    def joint_oob(d: dict[str, Any], b: bytearray) -> None:
        view = d["bufferViews"][d["accessors"][1]["bufferView"]]
        b[view["byteOffset"] + 9] = 200  # vertex 2, weight 0.8

    def nan_positions(d: dict[str, Any], b: bytearray) -> None:
        _put_f32(d, b, 0, np.array([[np.nan, 0, 0], [0.5, np.inf, 0]]))

    def inf_ibm(d: dict[str, Any], b: bytearray) -> None:
        m = np.eye(4).reshape(16)
        m[12] = np.inf
        _put_f32(d, b, 4, m)

    def nan_node_matrix(d: dict[str, Any], b: bytearray) -> None:
        d["nodes"][1].pop("translation")
        d["nodes"][1]["matrix"] = [1, 0, 0, 0, 0, "NaN", 0, 0, 0, 0, 1, 0, 0, 1, 0, 1]

    def nan_node_matrix_number(d: dict[str, Any], b: bytearray) -> None:
        d["nodes"][1].pop("translation")
        d["nodes"][1]["matrix"] = [1, 0, 0, 0, 0, 1e39, 0, 0, 0, 0, 1, 0, 0, 1, 0, 1]

    def negative_weights(d: dict[str, Any], b: bytearray) -> None:
        _put_f32(d, b, 2, np.array([[1.5, -0.5, 0, 0]]))

    def zero_weights(d: dict[str, Any], b: bytearray) -> None:
        _put_f32(d, b, 2, np.zeros((4, 4)))

    # The tolerant-weight rules (worker.core.rig.validate_rig): float noise down to -1e-3 is
    # clamped, a minority of unweighted vertices is bound rigidly; both are valid output.
    def tiny_negative_weight(d: dict[str, Any], b: bytearray) -> None:
        _put_f32(d, b, 2, np.array([[1.000056, -5.6e-5, 0, 0]]))

    def negative_beyond_tolerance(d: dict[str, Any], b: bytearray) -> None:
        _put_f32(d, b, 2, np.array([[1.002, -2e-3, 0, 0]]))

    def one_unweighted(d: dict[str, Any], b: bytearray) -> None:
        _put_f32(d, b, 2, np.zeros((1, 4)))  # vertex 0 of 4

    def mostly_unweighted(d: dict[str, Any], b: bytearray) -> None:
        _put_f32(d, b, 2, np.zeros((3, 4)))  # vertices 0..2 of 4

    def accessor_outside(d: dict[str, Any], b: bytearray) -> None:
        d["accessors"][0]["byteOffset"] = 1 << 20

    def view_outside(d: dict[str, Any], b: bytearray) -> None:
        d["bufferViews"][0]["byteLength"] = 1 << 30

    def node_cycle(d: dict[str, Any], b: bytearray) -> None:
        d["nodes"][1]["children"] = [0]

    def self_child(d: dict[str, Any], b: bytearray) -> None:
        d["nodes"][1]["children"] = [1]

    def missing_node(d: dict[str, Any], b: bytearray) -> None:
        d["skins"][0]["joints"] = [0, 99]

    def missing_child(d: dict[str, Any], b: bytearray) -> None:
        d["nodes"][0]["children"] = [1, 57]

    def millions_of_vertices(d: dict[str, Any], b: bytearray) -> None:
        for a in d["accessors"][:3]:
            a["count"] = 40_000_000

    def millions_without_view(d: dict[str, Any], b: bytearray) -> None:
        d["accessors"][0].pop("bufferView")
        d["accessors"][0]["count"] = 2_000_000_000

    def huge_animation(d: dict[str, Any], b: bytearray) -> None:
        d["accessors"][5]["count"] = 1 << 28
        d["accessors"][5]["max"] = [1e9]

    def negative_count(d: dict[str, Any], b: bytearray) -> None:
        d["accessors"][0]["count"] = -4

    return {
        "gltf_joint_index_out_of_range": ("JOINTS_0 refers to joint 200 of 2", joint_oob),
        "gltf_nan_positions": ("NaN and Inf in POSITION", nan_positions),
        "gltf_inf_inverse_bind": ("Inf in an inverse bind matrix", inf_ibm),
        "gltf_nan_node_matrix": ("a node matrix with a non-number", nan_node_matrix),
        "gltf_overflow_node_matrix": ("a node matrix entry 1e39 (Inf as float32)",
                                      nan_node_matrix_number),
        "gltf_negative_weights": ("a negative weight", negative_weights),
        "gltf_zero_weights": ("all weights zero", zero_weights),
        "gltf_tiny_negative_weight": ("a weight of -5.6e-5 (clamped: valid)",
                                      tiny_negative_weight),
        "gltf_negative_beyond_tolerance": ("a weight of -2e-3", negative_beyond_tolerance),
        "gltf_one_unweighted_vertex": ("1 of 4 vertices unweighted (bound rigidly: valid)",
                                       one_unweighted),
        "gltf_mostly_unweighted": ("3 of 4 vertices unweighted", mostly_unweighted),
        "gltf_accessor_outside_buffer": ("accessor byteOffset 1 MiB in a tiny buffer",
                                         accessor_outside),
        "gltf_view_outside_buffer": ("bufferView 1 GiB long", view_outside),
        "gltf_node_cycle": ("nodes 0 -> 1 -> 0", node_cycle),
        "gltf_node_own_child": ("node 1 is its own child", self_child),
        "gltf_missing_joint_node": ("skin joint node 99 does not exist", missing_node),
        "gltf_missing_child_node": ("child node 57 does not exist", missing_child),
        "gltf_millions_of_vertices": ("40 million vertices declared in 1 kB", millions_of_vertices),
        "gltf_billions_without_view": ("2e9 zero-filled vertices declared", millions_without_view),
        "gltf_huge_animation": ("268 million key times declared", huge_animation),
        "gltf_negative_count": ("accessor count -4", negative_count),
    }


def crafted_gltf(folder: Path) -> list[Case]:
    cases = []
    doc, binary = tiny_gltf()
    good = folder / "gltf_valid_control.glb"
    good.write_bytes(pack_glb(doc, bytes(binary)))
    cases.append(Case("gltf_valid_control", good, "crafted", "synthetic", "the unmodified quad"))
    for name, (detail, edit) in _gltf_variants().items():
        d, b = copy.deepcopy(doc), bytearray(binary)
        edit(d, b)
        path = folder / f"{name}.glb"
        path.write_bytes(pack_glb(d, bytes(b)))
        cases.append(Case(name, path, "crafted", "synthetic", detail))
    # A .gltf whose buffer is a file outside its folder.
    d = copy.deepcopy(doc)
    d["buffers"][0]["uri"] = "../../../../etc/passwd"
    path = folder / "gltf_buffer_uri_escapes.gltf"
    path.write_text(json.dumps(d))
    cases.append(Case("gltf_buffer_uri_escapes", path, "crafted", "synthetic",
                      "buffer uri ../../../../etc/passwd"))
    return cases


# --------------------------------------------------------------------------------------------
# USD, FBX, archives, wrong content
# --------------------------------------------------------------------------------------------


def _synthetic_usda(path: Path) -> None:
    from tests.rigs import write_humanoid_usd  # pxr: only when the corpus is built

    write_humanoid_usd(path, frames=4, sides=6)


def _edit_usd(source: Path, target: Path, edit: Callable[[Any], None]) -> None:
    from pxr import Usd

    stage = Usd.Stage.Open(str(source))
    edit(stage)
    stage.GetRootLayer().Export(str(target))  # not stage.Export: that records the source path


def _prims(stage: Any, type_name: str) -> list[Any]:
    return [p for p in stage.Traverse() if p.GetTypeName() == type_name]


def crafted_usd(folder: Path) -> list[Case]:
    from pxr import Sdf, UsdSkel

    base = folder / "_synthetic_base.usda"
    _synthetic_usda(base)

    def not_parents_first(stage: Any) -> None:
        for prim in _prims(stage, "Skeleton"):
            skel = UsdSkel.Skeleton(prim)
            for attr in (skel.GetJointsAttr(), skel.GetBindTransformsAttr(),
                         skel.GetRestTransformsAttr()):
                value = attr.Get()
                if value is not None:
                    attr.Set(type(value)(list(reversed(list(value)))))

    def element_size_mismatch(stage: Any) -> None:
        for prim in stage.Traverse():
            api = UsdSkel.BindingAPI(prim)
            primvar = api.GetJointIndicesPrimvar()
            if primvar and primvar.IsDefined():
                primvar.SetElementSize(primvar.GetElementSize() + 1)

    def no_skeleton_rel(stage: Any) -> None:
        for prim in stage.Traverse():
            rel = prim.GetRelationship("skel:skeleton")
            if rel:
                prim.RemoveProperty("skel:skeleton")

    def skeleton_rel_dangling(stage: Any) -> None:
        for prim in stage.Traverse():
            rel = prim.GetRelationship("skel:skeleton")
            if rel:
                rel.SetTargets([Sdf.Path("/NoSuchSkeleton")])

    def joint_indices_out_of_range(stage: Any) -> None:
        for prim in stage.Traverse():
            primvar = UsdSkel.BindingAPI(prim).GetJointIndicesPrimvar()
            values = primvar.Get() if primvar and primvar.IsDefined() else None
            if values:
                values = list(values)
                values[0] = 10_000
                primvar.Set(values)

    edits = {
        "usd_joints_not_parents_first": ("Skeleton joints listed children first",
                                         not_parents_first),
        "usd_element_size_mismatch": ("jointIndices elementSize one more than the weights'",
                                      element_size_mismatch),
        "usd_missing_skeleton_rel": ("skel:skeleton relationship removed", no_skeleton_rel),
        "usd_dangling_skeleton_rel": ("skel:skeleton targets /NoSuchSkeleton",
                                      skeleton_rel_dangling),
        "usd_joint_index_out_of_range": ("jointIndices[0] = 10000", joint_indices_out_of_range),
    }
    cases = []
    for name, (detail, edit) in edits.items():
        path = folder / f"{name}.usda"
        _edit_usd(base, path, edit)
        cases.append(Case(name, path, "crafted", "synthetic", detail))
    cases += _usdz_cases(folder, base)
    return cases


def _usdz_cases(folder: Path, base: Path) -> list[Case]:
    cases = []
    for name, member in (("usdz_member_escapes", "../../escaped.usda"),
                         ("usdz_member_absolute", "/tmp/capfit-absolute.usda")):
        path = folder / f"{name}.usdz"
        with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
            for member_name in ("rig.usda", member):  # fixed dates: the same bytes every time
                archive.writestr(zipfile.ZipInfo(member_name, (2020, 1, 1, 0, 0, 0)),
                                 base.read_text())
        cases.append(Case(name, path, "crafted", "synthetic", f"member {member}"))
    path = folder / "usdz_not_a_zip.usdz"
    path.write_bytes(b"PK\x03\x04" + bytes(200))
    cases.append(Case("usdz_not_a_zip", path, "crafted", "synthetic", "zip magic, then zeros"))
    return cases


def crafted_fbx(folder: Path, rigs_dir: Path) -> list[Case]:
    sausage = rigs_dir / "ufbx_blender_279_sausage_6100_ascii.fbx"
    if not sausage.is_file():
        return []
    text = sausage.read_text(errors="replace")
    bone_link = 'Connect: "OO", "Model::Middle", "SubDeformer::Cluster Skin Middle"'
    cases = []
    if bone_link in text:
        path = folder / "fbx_cluster_missing_bone.fbx"
        path.write_text(text.replace(bone_link, bone_link.replace("Model::Middle",
                                                                  "Model::NoSuchBone")))
        cases.append(Case("fbx_cluster_missing_bone", path, "crafted", sausage.name,
                          "cluster 'Skin Middle' bound to a model that does not exist"))
        path = folder / "fbx_cluster_unbound.fbx"
        path.write_text(text.replace(bone_link, ""))
        cases.append(Case("fbx_cluster_unbound", path, "crafted", sausage.name,
                          "cluster 'Skin Middle' has no bone connection"))
    return cases


def _png_bytes() -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    raw = b"".join(b"\0" + bytes([255, 0, 0] * 4) for _ in range(4))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def crafted_misc(folder: Path, seed: int) -> list[Case]:
    rng = random.Random(f"{seed}:misc")
    items: list[tuple[str, str, bytes, str]] = [
        ("empty_glb", ".glb", b"", "0 bytes"),
        ("empty_fbx", ".fbx", b"", "0 bytes"),
        ("empty_usda", ".usda", b"", "0 bytes"),
        ("png_named_fbx", ".fbx", _png_bytes(), "a PNG image named .fbx"),
        ("png_named_glb", ".glb", _png_bytes(), "a PNG image named .glb"),
        ("json_named_glb", ".glb", b'{"asset": {"version": "2.0"}}', "glTF JSON named .glb"),
        ("garbage_usdc", ".usdc", b"PXR-USDC" + rng.randbytes(2000), "crate magic, then noise"),
        ("garbage_usda", ".usda", b"#usda 1.0\n" + rng.randbytes(500), "usda header, then noise"),
        ("garbage_fbx", ".fbx", b"Kaydara FBX Binary  \x00\x1a\x00" + rng.randbytes(3000),
         "FBX magic, then noise"),
        ("gltf_not_json", ".gltf", b"{" + rng.randbytes(300), "a brace, then noise"),
        ("gltf_deep_nesting", ".gltf", b'{"asset": {"version": "2.0"}, "x": ' + b"[" * 100_000
         + b"]" * 100_000 + b"}", "JSON nested 100000 deep"),
        ("unknown_suffix", ".obj", b"v 0 0 0\n", "a suffix no loader reads"),
    ]
    cases = []
    for name, suffix, data, detail in items:
        path = folder / f"{name}{suffix}"
        path.write_bytes(data)
        cases.append(Case(name, path, "crafted", "synthetic", detail))
    return cases


def build_corpus(folder: Path, seed: int = 1, rigs_dir: Path | None = None,
                 families: Iterable[str] = ("crafted", "truncated", "bitflip"),
                 rigs: Iterable[str] | None = None, flips_per_rig: int = 5,
                 fractions: Iterable[float] = TRUNCATE_AT) -> list[Case]:
    """Write the corpus into ``folder`` and return its cases (same seed -> same bytes).

    Parameters
    ----------
    rigs : names of shared rigs to use (default: all of ``rigs_dir``).
    """
    folder.mkdir(parents=True, exist_ok=True)
    families = set(families)
    rigs_dir = rigs_dir or Path(__file__).resolve().parents[2] / "shared" / "rigs"
    sources = shared_rigs(rigs_dir)
    if rigs is not None:
        wanted = set(rigs)
        sources = [p for p in sources if p.name in wanted]
    cases: list[Case] = []
    if "crafted" in families:
        cases += crafted_gltf(folder) + crafted_usd(folder) + crafted_fbx(folder, rigs_dir)
        cases += crafted_misc(folder, seed)
    if "truncated" in families:
        cases += truncations(sources, folder, fractions)
    if "bitflip" in families:
        cases += bitflips(sources, folder, seed, flips_per_rig)
    names = [c.name for c in cases]
    assert len(names) == len(set(names)), "corpus case names must be unique"
    return cases


# --------------------------------------------------------------------------------------------
# Judging one run
# --------------------------------------------------------------------------------------------

OUTCOMES = ("valid", "coded", "traceback", "uncoded", "hang", "partial", "crash")
"""``valid``: exit 0 and a complete asset; ``coded``: exit 1, every error line a catalogue code
(an asset with per-part errors counts here when complete). The rest are failures."""


def leftovers(out: Path, cli_layout: bool = True) -> list[str]:
    """Temp or half-written folders anywhere under ``out`` (a partial output). With
    ``cli_layout`` (``capfit fit -o OUT``: ``OUT/<asset>/report.json``) a top-level folder
    without a report counts too; the queue's layout (``<asset>/<key>/``) is not checked so."""
    found = [str(p) for p in out.rglob(".*.tmp-*")] + [str(p) for p in out.rglob(".*.old-*")]
    for report_parent in out.iterdir() if out.is_dir() and cli_layout else []:
        if report_parent.is_dir() and not report_parent.name.startswith(".") and not (
                report_parent / "report.json").is_file():
            found.append(str(report_parent))
    return found


def judge(returncode: int | None, text: str, out: Path, asset: str) -> tuple[str, str]:
    """Classify one ``capfit fit`` run; returns (outcome, first error line or reason)."""
    import re

    from worker.issues import CATALOGUE

    if returncode is None:
        return "hang", "timed out"
    if "Traceback (most recent call last)" in text:
        return "traceback", text[text.index("Traceback"):][:300]
    if returncode < 0:
        return "crash", f"signal {-returncode}"
    partial = leftovers(out)
    if partial:
        return "partial", ", ".join(partial)[:300]
    folder = out / asset
    complete = (folder / "report.json").is_file()
    codes = re.findall(r"^([A-Z][A-Z0-9_]+):", text, re.M)
    if returncode == 0:
        return ("valid", "") if complete else ("partial", "exit 0 without a report")
    unknown = [c for c in codes if c not in CATALOGUE]
    if returncode == 1 and codes and not unknown:
        return "coded", next((ln for ln in text.splitlines() if ln.startswith(codes[0])), "")
    return "uncoded", f"exit {returncode}: {text.strip()[:300]}"
