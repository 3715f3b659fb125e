"""The GLB exporter (worker/exchange/glb_export.py): read back with pygltflib and with our own
glTF importer, skinned and posed by hand from the file's own data, checked against capfit's
LBS and collider transforms; and the Khronos glTF-Validator (npm) when it is installed."""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import ROOT, shared_rig
from pygltflib import GLTF2

from worker.core import transforms as tf
from worker.core.rig import Animation, Rig
from worker.core.skinning import skin_points
from worker.core.synthetic import make_humanoid
from worker.exchange.glb_export import (
    CapsuleShape,
    build_glb,
    capsule_mesh,
    export_asset_folder,
    gltf_from_rig,
    top_influences,
)
from worker.pipeline.fit import FitRequest, FitResult, fit_asset
from worker.usd.colliders import collider_world_transforms
from worker.usd.skel import write_rig

VALIDATOR = ROOT / "worker" / "qa_web" / "node_modules" / "gltf-validator"
DTYPES = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def z_up(rig: Rig) -> Rig:
    """The same character in a Z-up rig space (+90 degrees about X: +Y becomes +Z)."""
    rot = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    skel = rig.skeleton
    roots = skel.parents < 0
    rest = skel.rest_local.copy()
    rest[roots] = rot @ rest[roots]
    anims = []
    for anim in rig.animations:
        t, r, s = anim.translations.copy(), anim.rotations.copy(), anim.scales.copy()
        local = tf.compose_trs(t[:, roots], r[:, roots], s[:, roots])
        t[:, roots], r[:, roots], s[:, roots] = tf.decompose_trs(rot @ local)
        anims.append(replace(anim, translations=t, rotations=r, scales=s))
    return replace(rig, skeleton=replace(skel, bind_world=rot @ skel.bind_world, rest_local=rest),
                   meshes=[replace(m, geom_bind=rot @ m.geom_bind) for m in rig.meshes],
                   animations=anims, up_axis="Z")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> tuple[FitResult, Path]:
    """A Z-up, centimetre humanoid with blended weights and bind != rest, fitted."""
    folder = tmp_path_factory.mktemp("glb")
    rig = z_up(make_humanoid(meters_per_unit=0.01, blend=0.25, frames=24,
                             bind_differs_from_rest=True).rig)
    source = folder / "zhero.usda"
    write_rig(rig, source)
    out = folder / "out" / "zhero"
    return fit_asset(FitRequest(input_path=source, output_dir=out, previews=False)), out


def accessor(doc: GLTF2, blob: bytes, index: int) -> np.ndarray:
    acc = doc.accessors[index]
    view = doc.bufferViews[acc.bufferView]
    width = WIDTH[acc.type]
    dtype = np.dtype(DTYPES[acc.componentType])
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    flat = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return flat.reshape(acc.count, width).astype(np.float64 if dtype.kind == "f" else np.int64)


def node_local(node: Any, overrides: dict[str, np.ndarray] | None = None) -> np.ndarray:
    o = overrides or {}
    t = o.get("translation", np.array(node.translation or [0.0, 0, 0]))
    r = o.get("rotation", np.array(node.rotation or [0.0, 0, 0, 1]))
    s = o.get("scale", np.array(node.scale or [1.0, 1, 1]))
    return tf.compose_trs(t, r, s)


def node_worlds(doc: GLTF2, posed: dict[int, dict[str, np.ndarray]]) -> dict[int, np.ndarray]:
    """World matrix of every node reachable from the scene, with ``posed`` TRS overrides."""
    out: dict[int, np.ndarray] = {}

    def visit(index: int, parent: np.ndarray) -> None:
        node = doc.nodes[index]
        assert node.matrix is None, "nodes carry TRS only"
        world = parent @ node_local(node, posed.get(index))
        out[index] = world
        for child in node.children or []:
            visit(child, world)

    for root in doc.scenes[doc.scene].nodes:
        visit(root, np.eye(4))
    return out


def pose_at(doc: GLTF2, blob: bytes, animation: int, key: int) -> dict[int, dict[str, np.ndarray]]:
    anim = doc.animations[animation]
    posed: dict[int, dict[str, np.ndarray]] = {}
    for channel in anim.channels:
        sampler = anim.samplers[channel.sampler]
        assert sampler.interpolation == "LINEAR"
        values = accessor(doc, blob, sampler.output)
        posed.setdefault(channel.target.node, {})[channel.target.path] = values[key]
    return posed


def skin_from_file(doc: GLTF2, blob: bytes, worlds: dict[int, np.ndarray], mesh_node: int
                   ) -> np.ndarray:
    """glTF 2.0 skinning (spec 3.7.3.3) computed from the file's accessors."""
    node = doc.nodes[mesh_node]
    skin = doc.skins[node.skin]
    ibm = accessor(doc, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    joint_matrices = np.stack([worlds[j] for j in skin.joints]) @ ibm
    attrs = doc.meshes[node.mesh].primitives[0].attributes
    pos = accessor(doc, blob, attrs.POSITION)
    joints = accessor(doc, blob, attrs.JOINTS_0).astype(np.int64)
    weights = accessor(doc, blob, attrs.WEIGHTS_0)
    blended = np.einsum("nk,nkij->nij", weights, joint_matrices[joints])
    return np.einsum("nij,nj->ni", blended[:, :3, :], np.concatenate([pos, np.ones((len(pos), 1))], 1))


# --------------------------------------------------------------------------------------------


def test_glb_poses_match_lbs_and_the_usd_colliders(fitted: tuple[FitResult, Path]) -> None:
    result, _ = fitted
    rig, fits = result.rig, result.fits
    shapes = [CapsuleShape.from_fit(f) for f in fits]
    glb, stats = build_glb(rig, shapes, "zhero")
    assert glb[:4] == b"glTF" and len(glb) % 4 == 0 and stats.byte_size == len(glb)
    doc = GLTF2.load_from_bytes(glb)
    blob = doc.binary_blob()
    assert doc.asset.version == "2.0"
    w = gltf_from_rig(rig.up_axis, rig.meters_per_unit)
    assert np.allclose(w[:3, :3] @ [0, 0, 1], [0, 0.01, 0])  # Z-up centimetres -> Y-up metres
    names = [n.name for n in doc.nodes]
    skin_nodes = doc.skins[0].joints
    assert [names[j] for j in skin_nodes] == rig.skeleton.names
    mesh_node = names.index(rig.meshes[0].name)
    capsule_nodes = {doc.nodes[i].extras["capfit"]["part"]: i for i in range(len(names))
                     if (doc.nodes[i].extras or {}).get("capfit")}
    assert set(capsule_nodes) == {f.part for f in fits}
    height = rig.height() * rig.meters_per_unit
    tol = 2e-6 * height + 1e-6  # float32 storage

    # Without a clip: the bind pose, exactly where the mesh was bound and the capsules fitted.
    worlds = node_worlds(doc, {})
    assert np.allclose(np.stack([worlds[j] for j in skin_nodes]), w @ rig.skeleton.bind_world,
                       atol=tol)
    bind_points = tf.transform_points(w, rig.meshes[0].bind_points())
    assert np.abs(skin_from_file(doc, blob, worlds, mesh_node) - bind_points).max() < tol
    for fit in fits:
        assert np.allclose(worlds[capsule_nodes[fit.part]], w @ fit.bind_transform, atol=tol)

    # Every key of the clip: the glTF skinning equals capfit's LBS, and each capsule node sits
    # where UsdSkel puts the collider (collider_world_transforms).
    from worker.core.precision import stored_animations

    anim: Animation = stored_animations(rig)[0]
    assert [a.name for a in doc.animations] == [anim.name]
    collider_world = collider_world_transforms(rig.skeleton, fits, anim)
    rig_world = anim.world_matrices(rig.skeleton.parents)
    moved = 0.0
    for key in (0, anim.frame_count // 2, anim.frame_count - 1):
        worlds = node_worlds(doc, pose_at(doc, blob, 0, key))
        expected = tf.transform_points(w, skin_points(rig.meshes[0], rig.skeleton, rig_world[key]))
        got = skin_from_file(doc, blob, worlds, mesh_node)
        assert np.abs(got - expected).max() < 5 * tol, key
        moved = max(moved, float(np.abs(expected - bind_points).max()))
        for part_index, fit in enumerate(fits):
            assert np.allclose(worlds[capsule_nodes[fit.part]], w @ collider_world[key, part_index],
                               atol=5 * tol), (fit.part, key)
    assert moved > 0.05 * height, "the clip should move the mesh"
    times = accessor(doc, blob, doc.animations[0].samplers[0].input)[:, 0]
    assert np.allclose(times, np.arange(anim.frame_count) / anim.fps, atol=1e-6)
    assert doc.animations[0].extras["capfit"]["start_frame"] == anim.start_frame


def test_capsule_vertices_lie_on_the_capsule(fitted: tuple[FitResult, Path]) -> None:
    result, _ = fitted
    fit = max(result.fits, key=lambda f: f.spine_length)
    glb, _ = build_glb(result.rig, [CapsuleShape.from_fit(fit, "error")], "one")
    doc = GLTF2.load_from_bytes(glb)
    blob = doc.binary_blob()
    node = next(i for i, n in enumerate(doc.nodes) if (n.extras or {}).get("capfit"))
    world = node_worlds(doc, {})[node]
    attrs = doc.meshes[doc.nodes[node].mesh].primitives[0].attributes
    pts = tf.transform_points(world, accessor(doc, blob, attrs.POSITION))
    w = gltf_from_rig(result.rig.up_axis, result.rig.meters_per_unit)
    centre = w @ fit.bind_transform
    axis = centre[:3, 2] / np.linalg.norm(centre[:3, 2])
    half = fit.spine_length * result.rig.meters_per_unit / 2
    a, b = centre[:3, 3] - axis * half, centre[:3, 3] + axis * half
    s = np.clip((pts - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-30), 0, 1)
    dist = np.linalg.norm(pts - (a + s[:, None] * (b - a)), axis=1)
    assert np.allclose(dist, fit.radius * result.rig.meters_per_unit, rtol=1e-5)
    material = doc.materials[doc.meshes[doc.nodes[node].mesh].primitives[0].material]
    assert material.alphaMode == "BLEND" and material.name == "capfit_capsule_error"


def test_capsule_mesh_is_closed_and_outward() -> None:
    for height in (0.0, 0.7):
        pts, normals, tris = capsule_mesh(0.2, height)
        edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 2).all(), "every edge shared by two triangles: closed"
        a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
        volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)
        exact = np.pi * 0.2 ** 2 * height + 4 / 3 * np.pi * 0.2 ** 3
        assert 0.95 * exact < volume < exact, "positive (outward) and close to the capsule"
        assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
        face = np.cross(b - a, c - a)
        assert (np.einsum("ij,ij->i", face, normals[tris].mean(axis=1)) > 0).all()


def test_top_influences_keep_the_four_largest_renormalized() -> None:
    from worker.core.rig import Mesh

    idx = np.array([[3, 1, 4, 1, 5, 9], [2, 0, 0, 0, 0, 0]], dtype=np.int32)
    wts = np.array([[0.05, 0.1, 0.4, 0.05, 0.3, 0.1], [1.0, 0, 0, 0, 0, 0]])
    mesh = Mesh("m", np.zeros((2, 3)), np.array([3], np.int32), np.array([0, 0, 1], np.int32),
                idx, wts)
    joints, weights = top_influences(mesh)
    assert joints.shape == (2, 4) and weights.dtype == np.float32
    assert joints[0, :2].tolist() == [4, 5] and set(joints[0, 2:].tolist()) == {1, 9}
    assert np.allclose(weights[0], np.array([0.4, 0.3, 0.1, 0.1]) / 0.9, atol=1e-6)
    assert weights.sum(axis=1, dtype=np.float32).tolist() == [1.0, 1.0]
    assert joints[1].tolist() == [2, 0, 0, 0] and weights[1].tolist() == [1.0, 0, 0, 0]


def test_our_gltf_importer_reads_the_export_back(fitted: tuple[FitResult, Path],
                                                  tmp_path: Path) -> None:
    from worker.exchange import load_rig

    result, folder = fitted
    rig = result.rig
    out = tmp_path / "zhero.glb"
    stats = export_asset_folder(folder, out)
    assert stats.capsules == len(result.fits) and stats.clips == 1
    back = load_rig(out)
    w = gltf_from_rig(rig.up_axis, rig.meters_per_unit)
    assert back.skeleton.names == rig.skeleton.names
    assert np.allclose(back.skeleton.bind_world, w @ rig.skeleton.bind_world, atol=1e-6)
    skinned = [m for m in back.meshes if m.rigid_joint is None]
    rigid = [m for m in back.meshes if m.rigid_joint is not None]
    assert len(skinned) == 1 and len(rigid) == len(result.fits)
    assert np.allclose(skinned[0].bind_points(),
                       tf.transform_points(w, rig.meshes[0].bind_points()), atol=1e-6)
    heads = sorted(rig.skeleton.names[f.head] for f in result.fits)
    assert sorted(back.skeleton.names[m.rigid_joint or 0] for m in rigid) == heads
    (anim,) = back.animations
    from worker.core.precision import stored_animations

    stored = stored_animations(rig)[0]
    assert anim.frame_count == stored.frame_count and anim.fps == stored.fps
    got = anim.world_matrices(back.skeleton.parents)
    want = w @ stored.world_matrices(rig.skeleton.parents)
    assert np.abs(got - want).max() < 1e-5


def _validate(path: Path) -> dict[str, Any]:
    node = shutil.which("node")
    if node is None or not VALIDATOR.is_dir():
        pytest.skip("the Khronos glTF-Validator is not installed (npm ci in worker/qa_web)")
    script = ("const v=require(process.argv[1]);const fs=require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])),{maxIssues:100})"
              ".then(r=>console.log(JSON.stringify(r.issues)))"
              ".catch(e=>{console.error(String(e));process.exit(2)});")
    run = subprocess.run([node, "-e", script, str(VALIDATOR), str(path)], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    issues: dict[str, Any] = json.loads(run.stdout)
    return issues


def test_khronos_validator_finds_nothing(fitted: tuple[FitResult, Path], tmp_path: Path
                                         ) -> None:
    _, folder = fitted
    out = tmp_path / "zhero.glb"
    export_asset_folder(folder, out, max_frames_per_clip=10)
    issues = _validate(out)
    assert (issues["numErrors"], issues["numWarnings"], issues["numInfos"]) == (0, 0, 0), \
        issues["messages"][:10]
    doc = GLTF2.load_from_bytes(out.read_bytes())
    assert doc.animations[0].extras["capfit"]["keys"] == 10  # evenly spaced frames kept


def test_real_rig_exports_valid_glb(tmp_path: Path) -> None:
    fox = shared_rig("Fox.glb")
    out = tmp_path / "Fox"
    report = fit_asset(FitRequest(input_path=fox, output_dir=out, profile="fox",
                                  previews=False)).report
    glb = tmp_path / "Fox.glb"
    stats = export_asset_folder(out, glb)
    assert stats.clips == 3 and stats.capsules == len(report.colliders)
    doc = GLTF2.load_from_bytes(glb.read_bytes())
    severities = {n.extras["capfit"]["part"]: n.extras["capfit"]["severity"]
                  for n in doc.nodes if (n.extras or {}).get("capfit")}
    assert severities == {c.part: c.qa.severity for c in report.colliders if c.qa is not None}
    issues = _validate(glb)
    assert (issues["numErrors"], issues["numWarnings"]) == (0, 0), issues["messages"][:10]


def test_continuous_quaternions_matches_the_three_former_copies() -> None:
    """One sign-continuity rule for the glTF and FBX readers and the GLB writer, bit for bit
    the same as the copies each of them had (written out here as they were)."""
    rng = np.random.default_rng(7)
    quats = rng.normal(size=(50, 6, 4))
    quats[10:20] *= -1.0  # sign flips mid-clip
    quats[5, 2] = 0.0  # a zero dot product keeps the sign

    gltf_copy = quats.copy()  # worker/exchange/gltf.py: in place, cumprod of -1 / 1
    signs = np.ones(gltf_copy.shape[:2])
    signs[1:] = np.where(np.einsum("fjc,fjc->fj", gltf_copy[1:], gltf_copy[:-1]) < 0, -1.0, 1.0)
    np.cumprod(signs, axis=0, out=signs)
    gltf_copy *= signs[..., None]

    step = np.sign(np.einsum("fjk,fjk->fj", quats[1:], quats[:-1]))  # worker/exchange/fbx.py
    step[step == 0] = 1.0
    fbx_copy = quats * np.concatenate([np.ones((1, 6)), np.cumprod(step, axis=0)])[..., None]

    unit = quats / np.linalg.norm(quats, axis=-1, keepdims=True)  # glb_export.py: normalized
    export_copy = unit.copy()
    flips = np.cumsum(np.einsum("fjc,fjc->fj", unit[1:], unit[:-1]) < 0, axis=0) % 2 == 1
    export_copy[1:] = np.where(flips[..., None], -unit[1:], unit[1:])

    assert tf.continuous_quaternions(quats).tobytes() == gltf_copy.tobytes()
    assert tf.continuous_quaternions(quats).tobytes() == fbx_copy.tobytes()
    assert tf.continuous_quaternions(unit).tobytes() == export_copy.tobytes()
    assert tf.continuous_quaternions(quats[:1]).tobytes() == quats[:1].tobytes()
    assert not np.shares_memory(tf.continuous_quaternions(quats), quats)


def test_write_glb_gives_an_ordinary_file_mode(tmp_path: Path) -> None:
    import os

    from worker.exchange.glb_export import write_glb

    umask = os.umask(0o022)
    try:
        target = tmp_path / "out" / "asset.glb"
        write_glb(target, b"glTF-bytes")
    finally:
        os.umask(umask)
    assert target.read_bytes() == b"glTF-bytes"
    assert target.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600
    assert [p.name for p in target.parent.iterdir()] == ["asset.glb"]
