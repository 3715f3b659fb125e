"""USD importer: real UsdSkel files against usd-core's own skinning, and built stages for the
edge cases (wide influences, rigid meshes, mesh joint orders, clips, bad input)."""

from __future__ import annotations

import json
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_RIGS, shared_rig, shared_rigs_with_suffix
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, UsdUtils, Vt

from worker.core.limits import Limits
from worker.core.rig import Rig
from worker.core.skinning import skin_points
from worker.exchange import load_rig
from worker.issues import CapfitError

USD_RIGS = shared_rigs_with_suffix(".usd", ".usda", ".usdc", ".usdz")
# Time codes compared per file (the brief asks for 1/10/20/30 on OpenUSD_lbs).
TIMES = {"OpenUSD_lbs.usda": [1, 10, 20, 30], "CesiumMan.usdz": [1, 12, 30, 48]}


def _col(m: object) -> np.ndarray:
    """Gf (row-vector) matrices -> column-vector numpy (..., 4, 4)."""
    return np.swapaxes(np.array(m, dtype=np.float64).reshape(-1, 4, 4), -1, -2)


def _scale(rig: Rig) -> float:
    """Length scale for tolerances: height, or the bbox diagonal for a flat rig."""
    return max(rig.height(), float(np.linalg.norm(np.ptp(rig.bind_points(), axis=0))))


def _usd_reference(path: Path, times: list[float]) -> tuple[dict, dict, dict]:
    """UsdSkel's own results, in stage world space.

    Returns skinned points ``{(mesh name, t): (n, 3)}``, joint world transforms
    ``{t: {token: (4, 4)}}`` and bind transforms ``{token: (4, 4)}`` (bind x skeleton world).
    """
    stage = Usd.Stage.Open(str(path))
    cache = UsdSkel.Cache()
    points, joints, binds = {}, {}, {}
    pred = Usd.TraverseInstanceProxies()
    for prim in stage.Traverse():
        if not prim.IsA(UsdSkel.Root):
            continue
        root = UsdSkel.Root(prim)
        cache.Populate(root, pred)
        for binding in cache.ComputeSkelBindings(root, pred):
            query = cache.GetSkelQuery(binding.GetSkeleton())
            tokens = [str(t) for t in query.GetJointOrder()]
            skel_xf = UsdGeom.Xformable(query.GetPrim())
            world0 = _col(skel_xf.ComputeLocalToWorldTransform(Usd.TimeCode.EarliestTime()))[0]
            binds.update(zip(tokens, world0 @ _col(query.GetJointWorldBindTransforms()),
                             strict=True))
            for t in times:
                code = Usd.TimeCode(t)
                world = _col(query.ComputeJointWorldTransforms(UsdGeom.XformCache(code)))
                joints.setdefault(t, {}).update(zip(tokens, world, strict=True))
                skel_world = _col(skel_xf.ComputeLocalToWorldTransform(code))[0]
                xforms = query.ComputeSkinningTransforms(code)
                for target in binding.GetSkinningTargets():
                    if not target.GetPrim().IsA(UsdGeom.Mesh):
                        continue
                    rest = UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get(
                        Usd.TimeCode.EarliestTime())
                    pts = Vt.Vec3fArray(rest)
                    assert target.ComputeSkinnedPoints(xforms, pts, code)
                    arr = np.array(pts, dtype=np.float64)
                    points[(target.GetPrim().GetName(), t)] = (
                        arr @ skel_world[:3, :3].T + skel_world[:3, 3])
    return points, joints, binds


def _pose(rig: Rig, t: float) -> np.ndarray:
    """(j, 4, 4) joint world transforms of rig's first clip at time code t (rest if none)."""
    if not rig.animations:
        return rig.skeleton.rest_world()
    anim = rig.animations[0]
    frame = round(t - anim.start_frame)
    return anim.world_matrices(rig.skeleton.parents, [frame])[0]


# ---------------------------------------------------------------------------------------------
# Real files
# ---------------------------------------------------------------------------------------------


def _manifest(name: str) -> dict:
    entries = json.loads((SHARED_RIGS / "manifest.json").read_text())
    return next(e for e in entries if e["file"] == name)


@pytest.mark.shared
@pytest.mark.parametrize("name", USD_RIGS)
def test_real_usd_imports_with_sane_counts(name: str) -> None:
    path = shared_rig(name)
    start = time.perf_counter()
    rig = load_rig(path)
    elapsed = time.perf_counter() - start
    facts = _manifest(name)
    assert rig.skeleton.joint_count == int(facts["joints"])
    assert len(rig.meshes) == facts["skinned_meshes"]
    assert sum(m.vertex_count for m in rig.meshes) == facts["skinned_vertices"]
    assert max(m.influences_per_vertex for m in rig.meshes) == facts["max_influences"]
    assert len(rig.animations) == facts["animations"]
    assert rig.up_axis == facts["up_axis"]
    assert rig.meters_per_unit == pytest.approx(facts["meters_per_unit"])
    assert rig.source_format == path.suffix.lstrip(".")
    for mesh in rig.meshes:
        assert np.allclose(mesh.joint_weights.sum(axis=1), 1.0)
        assert len(mesh.face_vertex_counts) > 0
    found = {n.code: n for n in rig.notes}
    assert found["IMPORT_USD_SKELETON"].message.startswith("skeleton /")
    assert found["IMPORT_USD_SKELETON"].args["path"] == found["IMPORT_USD_SKELETON"].pointer
    assert found["IMPORT_USD_SKEL_ROOT"].message.startswith("skel root /")
    assert elapsed < 5.0, f"{name} took {elapsed:.2f} s"


@pytest.mark.shared
@pytest.mark.parametrize("name", USD_RIGS)
def test_real_usd_skinning_matches_usdskel(name: str) -> None:
    path = shared_rig(name)
    rig = load_rig(path)
    times = TIMES.get(name, [0.0])
    ref_points, ref_joints, ref_binds = _usd_reference(path, times)
    scale = _scale(rig)
    tokens = rig.skeleton.paths
    bind_ref = np.stack([ref_binds[t] for t in tokens])
    assert np.abs(rig.skeleton.bind_world - bind_ref).max() <= 1e-6 * scale
    worst = 0.0
    for t in times:
        pose = _pose(rig, t)
        joint_ref = np.stack([ref_joints[t][tok] for tok in tokens])
        assert np.abs(pose - joint_ref).max() <= 1e-5 * scale, f"joints at t={t}"
        for mesh in rig.meshes:
            mine = skin_points(mesh, rig.skeleton, pose)
            err = float(np.abs(mine - ref_points[(mesh.name, t)]).max())
            worst = max(worst, err)
    assert worst <= 1e-4 * scale, f"max skinning error {worst:.3g} (scale {scale:.3g})"


@pytest.mark.shared
def test_real_usd_details() -> None:
    male = load_rig(shared_rig("AnimLabSimpleMale.usd"))
    assert male.skeleton.names[:3] == ["Root", "Hips", "Spine"]
    assert male.meshes[0].influences_per_vertex == 7
    # The mesh's own skel:joints order leaves "Root" out: no influence may land on it.
    assert not (male.meshes[0].joint_indices[male.meshes[0].joint_weights > 0] == 0).any()
    cesium = load_rig(shared_rig("CesiumMan.usdz"))
    assert cesium.source_app == "usdzconvert preview 0.67"
    anim = cesium.animations[0]
    assert (anim.start_frame, anim.frame_count, anim.fps) == (1.0, 48, 24.0)
    blender = load_rig(shared_rig("tinyusdz_skintest-blender-4.1.usda"))
    assert blender.source_app.startswith("Blender")
    lbs = load_rig(shared_rig("OpenUSD_lbs.usda"))
    left_out = {n.pointer for n in lbs.notes if "not a Mesh" in n.message}
    assert left_out == {"/Root/Curves", "/Root/Sphere", "/Root/Cube", "/Root/Cylinder"}


# ---------------------------------------------------------------------------------------------
# Built stages
# ---------------------------------------------------------------------------------------------

JOINTS = ["Hips", "Hips/Spine", "Hips/Spine/Chest", "Hips/LegL", "Hips/LegR"]
OFFSETS = [(0, 1, 0), (0, 0.3, 0), (0, 0.3, 0), (0.1, -0.1, 0), (-0.1, -0.1, 0)]


def _gf(m: np.ndarray) -> Gf.Matrix4d:
    """Column-vector numpy (4, 4) -> Gf (row-vector)."""
    return Gf.Matrix4d(np.asarray(m, dtype=np.float64).T.tolist())


def _rot(axis: int, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(4)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def _trans(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def build_stage(
    out: Path,
    joints: list[str] | None = None,
    k: int = 2,
    weights_element_size: int | None = None,
    interpolation: str = "vertex",
    skeleton_rel: bool = True,
    extra_indices: int = 0,
    mesh_joints: list[str] | None = None,
    animation: bool = True,
    skel_xform: bool = True,
    nan_point: bool = False,
    joint_names: list[str] | None = None,
    extra_clip: bool = False,
    variant_clip: bool = False,
    second_skeleton: bool = False,
    rest_transforms: bool = True,
) -> Path:
    """A small humanoid-ish UsdSkel stage built in memory, exported to ``out``."""
    joints = list(JOINTS if joints is None else joints)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetTimeCodesPerSecond(30)
    stage.GetRootLayer().customLayerData = {"creator": "capfit test builder"}
    UsdSkel.Root.Define(stage, "/Char")
    group = UsdGeom.Xform.Define(stage, "/Char/Rig")
    if skel_xform:  # a non-joint ancestor with rotation, translation and scale
        group.AddTransformOp().Set(_gf(_trans(0.5, 0, 0.2) @ _rot(0, 90) @ np.diag([2, 2, 2, 1])))
    skel = UsdSkel.Skeleton.Define(stage, "/Char/Rig/Skel")
    if skel_xform:  # animated skeleton prim transform, folded into the root joints
        op = skel.AddTranslateOp()
        for t in range(1, 11):
            op.Set(Gf.Vec3d(0.01 * t, 0, 0), t)
    skel.CreateJointsAttr(joints)
    if joint_names is not None:
        skel.CreateJointNamesAttr(joint_names)
    topo = UsdSkel.Topology(Vt.TokenArray(joints))
    parents = list(topo.GetParentIndices()) if topo.Validate()[0] else [-1] * len(joints)
    rest = np.stack([_trans(*OFFSETS[j % len(OFFSETS)]) @ _rot(1, 5 * j) for j in range(len(joints))])
    bind = rest.copy()
    for j, p in enumerate(parents):
        if 0 <= p < j:
            bind[j] = bind[p] @ rest[j]
    bind = bind @ _rot(2, 3)  # bind pose differs from the rest pose
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([_gf(m) for m in bind]))
    if rest_transforms:
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray([_gf(m) for m in rest]))
    binding = UsdSkel.BindingAPI.Apply(skel.GetPrim())

    rng = np.random.default_rng(7)
    mesh = UsdGeom.Mesh.Define(stage, "/Char/Body")
    n = 24
    pts = np.column_stack([rng.uniform(-0.2, 0.2, n), np.linspace(0, 1.8, n), rng.uniform(-0.1, 0.1, n)])
    if nan_point:
        pts[5, 1] = np.nan
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr([3] * (n - 2))
    mesh.CreateFaceVertexIndicesAttr([i for f in range(n - 2) for i in (f, f + 1, f + 2)])
    mesh.AddTranslateOp().Set(Gf.Vec3d(5, 5, 5))  # ignored by UsdSkel for skinned meshes
    mb = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    if skeleton_rel:
        mb.CreateSkeletonRel().SetTargets([skel.GetPath()])
    order = mesh_joints if mesh_joints is not None else joints
    if mesh_joints is not None:
        mb.CreateJointsAttr(mesh_joints)
    rows = 1 if interpolation == "constant" else n
    idx = rng.integers(0, len(order), size=(rows, k))
    wts = rng.uniform(0.1, 1.0, size=(rows, k))
    wts /= wts.sum(axis=1, keepdims=True)
    constant = interpolation == "constant"
    mb.CreateJointIndicesPrimvar(constant, k).Set(idx.ravel().tolist() + [0] * extra_indices)
    mb.CreateJointWeightsPrimvar(constant, weights_element_size or k).Set(wts.ravel().tolist())
    mb.CreateGeomBindTransformAttr(_gf(_trans(0, 0, 0.05) @ _rot(2, 10)))

    def add_anim(path: str, animated: list[str], speed: float) -> UsdSkel.Animation:
        anim = UsdSkel.Animation.Define(stage, path)
        anim.CreateJointsAttr(animated)
        ref = [joints.index(a) if a in joints else 0 for a in animated]
        for t in range(1, 11):
            locs = [rest[r] @ _rot(0, speed * t * (i + 1)) for i, r in enumerate(ref)]
            tr, rot, sc = UsdSkel.DecomposeTransforms(Vt.Matrix4dArray([_gf(m) for m in locs]))
            anim.CreateTranslationsAttr().Set(tr, t)
            anim.CreateRotationsAttr().Set(rot, t)
            anim.CreateScalesAttr().Set(sc, t)
        return anim

    if animation:
        # Only some joints are animated; the others hold their rest pose.
        anim = add_anim("/Char/Rig/Skel/Walk", [joints[0], joints[1], joints[-1]], 4.0)
        if not variant_clip:
            binding.CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    if extra_clip:
        add_anim("/Char/Clips/Wave", [joints[2]], -6.0)
        add_anim("/Char/Clips/Alien", ["Hips", "Tail"], 1.0)  # Tail is not a joint
    if variant_clip:
        # The animation source is chosen by a variant (local opinions would win over it).
        vset = skel.GetPrim().GetVariantSets().AddVariantSet("motion")
        for variant in ("walk", "jump"):
            vset.AddVariant(variant)
            vset.SetVariantSelection(variant)
            with vset.GetVariantEditContext():
                target = "/Char/Rig/Skel/Walk"
                if variant == "jump":
                    target = str(add_anim("/Char/Rig/Skel/Jump", [joints[1]], 9.0).GetPath())
                binding.CreateAnimationSourceRel().SetTargets([Sdf.Path(target)])
        vset.SetVariantSelection("walk")
    if second_skeleton:
        other = UsdSkel.Skeleton.Define(stage, "/Char/Prop")
        other.CreateJointsAttr(["Handle"])
        other.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1)]))
        other.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1)]))
        prop = UsdGeom.Mesh.Define(stage, "/Char/PropMesh")
        prop.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
        prop.CreateFaceVertexCountsAttr([3])
        prop.CreateFaceVertexIndicesAttr([0, 1, 2])
        pb = UsdSkel.BindingAPI.Apply(prop.GetPrim())
        pb.CreateSkeletonRel().SetTargets([other.GetPath()])
        pb.CreateJointIndicesPrimvar(True, 1).Set([0])
        pb.CreateJointWeightsPrimvar(True, 1).Set([1.0])
    out.parent.mkdir(parents=True, exist_ok=True)
    assert stage.GetRootLayer().Export(str(out))
    return out


def _check_against_usdskel(path: Path, times: list[float]) -> Rig:
    rig = load_rig(path)
    ref_points, ref_joints, ref_binds = _usd_reference(path, times)
    scale = _scale(rig)
    tokens = rig.skeleton.paths
    assert np.abs(rig.skeleton.bind_world - np.stack([ref_binds[t] for t in tokens])).max() \
        <= 1e-6 * scale
    for t in times:
        pose = _pose(rig, t)
        assert np.abs(pose - np.stack([ref_joints[t][tok] for tok in tokens])).max() \
            <= 1e-5 * scale
        for mesh in rig.meshes:
            err = np.abs(skin_points(mesh, rig.skeleton, pose) - ref_points[(mesh.name, t)]).max()
            assert err <= 1e-4 * scale, (mesh.name, t, err)
    return rig


@pytest.mark.parametrize("suffix", ["usda", "usdc", "usd"])
def test_built_stage_five_influences(tmp_path: Path, suffix: str) -> None:
    path = build_stage(tmp_path / f"five.{suffix}", k=5)
    rig = _check_against_usdskel(path, [1, 4, 10])
    assert rig.meshes[0].influences_per_vertex == 5
    assert (rig.up_axis, rig.meters_per_unit) == ("Z", pytest.approx(0.01))
    assert rig.source_app == "capfit test builder"
    anim = rig.animations[0]
    assert (anim.name, anim.fps, anim.start_frame, anim.frame_count) == ("Walk", 30.0, 1.0, 10)
    # Joints the clip does not name hold their rest pose (root: rest of the rig's world).
    chest = rig.skeleton.index("Chest")
    assert np.allclose(anim.local_matrices()[:, chest], rig.skeleton.rest_local[chest])


def test_built_stage_breadth_first_joints(tmp_path: Path) -> None:
    # Parents-first but not depth-first: build_skeleton reorders, influences and clips follow.
    joints = ["Hips", "Hips/LegL", "Hips/Spine", "Hips/LegL/Knee", "Hips/Spine/Chest"]
    rig = _check_against_usdskel(build_stage(tmp_path / "bfs.usda", joints=joints, k=3),
                                 [1, 6, 10])
    assert rig.skeleton.names == ["Hips", "LegL", "Knee", "Spine", "Chest"]


def test_built_stage_rigid_constant_mesh_with_own_joint_order(tmp_path: Path) -> None:
    path = build_stage(tmp_path / "rigid.usda", k=1, interpolation="constant",
                       mesh_joints=["Hips/Spine/Chest"])
    rig = _check_against_usdskel(path, [1, 5, 10])
    mesh = rig.meshes[0]
    chest = rig.skeleton.index("Chest")
    assert mesh.rigid_joint == chest
    assert mesh.influences_per_vertex == 1
    assert (mesh.joint_indices == chest).all()


def test_built_stage_mesh_joint_order_wide(tmp_path: Path) -> None:
    # skel:joints reorders and subsets the skeleton: indices address this list.
    order = ["Hips/LegR", "Hips/Spine/Chest", "Hips"]
    path = build_stage(tmp_path / "mapped.usda", k=3, mesh_joints=order)
    rig = _check_against_usdskel(path, [2, 7])
    used = {rig.skeleton.names[i] for i in np.unique(rig.meshes[0].joint_indices)}
    assert used <= {"LegR", "Chest", "Hips"}


def test_built_stage_joint_names_kept(tmp_path: Path) -> None:
    names = ["mixamorig:Hips", "mixamorig:Spine", "", "Left Leg", "RightLeg"]
    rig = load_rig(build_stage(tmp_path / "names.usda", joint_names=names))
    assert rig.skeleton.names == ["mixamorig:Hips", "mixamorig:Spine", "Chest", "Left Leg",
                                  "RightLeg"]


def test_built_stage_without_rest_transforms(tmp_path: Path) -> None:
    rig = load_rig(build_stage(tmp_path / "norest.usda", rest_transforms=False, animation=False))
    assert np.allclose(rig.skeleton.rest_world(), rig.skeleton.bind_world, atol=1e-9)
    assert any("no restTransforms" in n.message for n in rig.notes)


def test_built_stage_usdz_package(tmp_path: Path) -> None:
    layer = build_stage(tmp_path / "pkg" / "char.usdc")
    usdz = tmp_path / "char.usdz"
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(layer)), str(usdz))
    rig = _check_against_usdskel(usdz, [1, 10])
    assert rig.source_format == "usdz"
    assert not [n for n in rig.notes if n.code.startswith("IMPORT_USD_") and n.severity == "warning"]


def test_built_stage_extra_clips_and_variants(tmp_path: Path) -> None:
    path = build_stage(tmp_path / "clips.usda", extra_clip=True, variant_clip=True)
    rig = load_rig(path)
    names = [a.name for a in rig.animations]
    assert names == ["Walk", "Wave", "motion=jump"]
    left_out = [n for n in rig.notes if n.pointer == "/Char/Clips/Alien"]
    assert left_out and "left out" in left_out[0].message
    # The variant clip animates Spine; Hips holds its rest pose (with the skeleton's world).
    jump = rig.animations[2]
    spine, hips = rig.skeleton.index("Spine"), rig.skeleton.index("Hips")
    assert not np.allclose(jump.rotations[0, spine], jump.rotations[-1, spine])
    assert np.allclose(jump.rotations[:, hips], jump.rotations[0, hips])
    # The file's own variant selection is back in place afterwards.
    stage = Usd.Stage.Open(str(path))
    assert stage.GetPrimAtPath("/Char/Rig/Skel").GetVariantSet("motion").GetVariantSelection() \
        == "walk"


def test_built_stage_several_skeletons_picks_most_points(tmp_path: Path) -> None:
    rig = load_rig(build_stage(tmp_path / "two.usda", second_skeleton=True))
    assert rig.skeleton.names[0] == "Hips"
    assert [m.name for m in rig.meshes] == ["Body"]
    pointers = {n.pointer: n.code for n in rig.notes}
    assert pointers.get("/Char/Prop") == "IMPORT_USD_SKELETON_LEFT_OUT"
    assert pointers.get("/Char/PropMesh") == "SKIN_UNUSED_MESH"


def test_limits_checked(tmp_path: Path) -> None:
    path = build_stage(tmp_path / "limits.usda")
    with pytest.raises(CapfitError) as err:
        load_rig(path, Limits(max_vertices=10))
    assert err.value.code == "IMPORT_LIMIT_EXCEEDED"
    with pytest.raises(CapfitError) as err:
        load_rig(path, Limits(max_animation_samples=20))
    assert err.value.code == "IMPORT_LIMIT_EXCEEDED"
    assert err.value.issue.pointer == "/Char/Rig/Skel/Walk"


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def _code(path: Path) -> tuple[str, str]:
    with pytest.raises(CapfitError) as err:
        load_rig(path)
    return err.value.code, err.value.issue.pointer


@pytest.mark.parametrize(("joints", "detail"), [
    (["Hips/Spine", "Hips", "Hips/Spine/Chest", "Hips/LegL", "Hips/LegR"], "parents-first"),
    (["Hips", "Hips/Spine/Chest", "Hips/Spine/Chest/Neck", "Hips/LegL", "Hips/LegR"],
     "no parent joint 'Hips/Spine'"),
    (["Hips", "Hips/Spine", "Hips/Spine", "Hips/LegL", "Hips/LegR"], "repeats"),
    (["Hips", "Hips/Spine", "Hips/Sp ine", "Hips/LegL", "Hips/LegR"], "not a prim path"),
])
def test_bad_joint_topology(tmp_path: Path, joints: list[str], detail: str) -> None:
    path = build_stage(tmp_path / "topo.usda", joints=joints, animation=False)
    with pytest.raises(CapfitError) as err:
        load_rig(path)
    assert err.value.code == "SKIN_BAD_JOINT_TOPOLOGY"
    assert err.value.issue.pointer == "/Char/Rig/Skel"
    assert detail in err.value.issue.message


def test_missing_skeleton_relationship(tmp_path: Path) -> None:
    path = build_stage(tmp_path / "norel.usda", skeleton_rel=False)
    assert _code(path) == ("SKIN_NO_SKINNED_MESH", "/Char/Body")


@pytest.mark.parametrize("kwargs", [{"weights_element_size": 3}, {"extra_indices": 2}])
def test_influence_shape_mismatch(tmp_path: Path, kwargs: dict, capfd: pytest.CaptureFixture
                                  ) -> None:
    path = build_stage(tmp_path / "shape.usda", **kwargs)
    capfd.readouterr()
    assert _code(path) == ("SKIN_INFLUENCE_SHAPE", "/Char/Body")
    # usd-core's own warning about the mismatch is trapped, not printed.
    captured = capfd.readouterr()
    assert captured.err == "" and captured.out == ""


def test_nan_points(tmp_path: Path) -> None:
    assert _code(build_stage(tmp_path / "nan.usda", nan_point=True)) == (
        "IMPORT_NON_FINITE", "/Char/Body")


def test_no_skeleton(tmp_path: Path) -> None:
    stage = Usd.Stage.CreateInMemory()
    mesh = UsdGeom.Mesh.Define(stage, "/World/Box")
    mesh.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    path = tmp_path / "noskel.usda"
    stage.GetRootLayer().Export(str(path))
    assert _code(path)[0] == "SKIN_NO_SKELETON"


@pytest.mark.parametrize("member", ["../evil.usda", "/abs/evil.usda", "sub/../../evil.usda"])
def test_usdz_escaping_member(tmp_path: Path, member: str) -> None:
    inner = build_stage(tmp_path / "inner.usda")
    path = tmp_path / "evil.usdz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("char.usda", inner.read_text())
        archive.writestr(member, "#usda 1.0\n")
    with pytest.raises(CapfitError) as err:
        load_rig(path)
    assert err.value.code == "IMPORT_UNSAFE_ARCHIVE"
    assert err.value.issue.pointer == member


@pytest.mark.parametrize(("name", "content"), [
    ("text.usda", b"this is not a usd layer\n"),
    ("junk.usdc", b"\x00\x01\x02 definitely not a crate file" * 10),
    ("gltf.usd", b"glTF\x02\x00\x00\x00" + b"\x00" * 64),
    ("notzip.usdz", b"#usda 1.0\n"),
])
def test_not_a_usd_file(tmp_path: Path, name: str, content: bytes,
                        capfd: pytest.CaptureFixture) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    capfd.readouterr()
    assert _code(path)[0] == "IMPORT_PARSE_FAILED"
    captured = capfd.readouterr()
    assert captured.err == "" and captured.out == ""
