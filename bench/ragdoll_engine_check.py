"""Drop capfit ragdolls onto a ground plane in a physics engine that nobody here wrote (Newton).

Two halves, two environments:

1. **fit** (the project's venv): ``fit_asset(physics="ragdoll")`` of each rig into ``--out``
   (default ``bench/out/ragdoll``), with the shipped-profile choice (``auto``) and/or
   ``auto-bones``.
2. **simulate** (``.venv-physics``, its own venv: Newton's USD import pins ``usd-core<26.9``
   while capfit pins 26.11; ``--setup`` creates it with Newton *without* its 2 GB
   ``[importers]`` extra -- usd-core 26.8 and ``newton-usd-schemas`` are enough -- plus
   ``mujoco`` / ``mujoco-warp`` for the solver): this same file is run there with
   ``--simulate STAGE``. It reads the asset's ``<SkelRoot>/Ragdoll`` with usd-core and makes a
   copy in metres (Newton does not support ``metersPerUnit != 1``), scaled geometrically to
   1.8 m tall at the same density (:data:`TARGET_HEIGHT`; Fox is 77.6 m in its file, and at
   that size MuJoCo does not settle: ``--true-scale`` reports the unscaled run too), lifted so
   its lowest point is 10 % of its height above the ground. Bodies, shapes, masses, inertia
   and joint frames are converted; nothing else is touched. Newton imports it with
   ``ModelBuilder.add_usd`` (its UsdPhysics importer), a ground plane is added, and Newton's
   MuJoCo solver (CPU) steps it for ``max(16 s, 10 x the fall time)``. One JSON line out.

Checks (``passed``): the ragdoll does not explode (the largest body speed stays below twice
the free-fall speed from the top of the ragdoll's drop), comes to rest (every body slower than
2 % of ``sqrt(g * height)`` at the end, the lowest point within 2 % of the height of the
ground), and the joints stay connected (the largest gap between a joint's anchor in its two
bodies <= 1 % of the height, measured every frame). Then every revolute joint on its own
(``--hinges``, :func:`hinge_checks`; ``--no-hinges`` skips it): its parent pinned to the world,
its child hanging across gravity, once pulled toward the authored positive (flexion) side --
it must swing the full 90 deg -- and once toward the other -- it must stop at the authored
lower limit (5 deg of hyperextension for a straight limb), within 5 deg; and a knee must flex
toward the back, an elbow toward the front, of the ragdoll's ``capfit:forward``. The JSON
also carries the ragdoll's mass at its own size next to the mesh volume x density it was
shared from.

Engine notes: Newton's importer turns ``SphericalJoint`` into a ball joint *without* its cone
limits (revolute limits are imported), so the engine's ragdoll is floppier than the authored
one. Passive joint armature and damping (engine settings: UsdPhysics has none for spherical
joints) are set, scaled with the ragdoll's mass and size; without them thin capsules on free
ball joints spin up about their axes until MuJoCo reports an unstable QACC (Newton's XPBD
solver flails the same way).

Usage::

    python bench/ragdoll_engine_check.py --setup          # create .venv-physics
    python bench/ragdoll_engine_check.py [RIG ...] [--profile auto|auto-bones] [--json out.json]

With no RIG: the synthetic humanoid, the shared humanoids and Fox.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv-physics"
SHARED = Path(os.environ.get("CAPFIT_SHARED_RIGS", ROOT.parent / "shared" / "rigs"))
DEFAULT_RIGS = ["mixamo_ybot.fbx", "mixamo_Michelle.glb", "AnimLabSimpleMale.fbx",
                "AnimLabSimpleMale.usd", "mannequiny.glb", "quaternius_AnimatedHuman.fbx",
                "ufbx_maya_kenney_character_7700_binary.fbx", "CesiumMan.glb", "Fox.glb"]
REQUIREMENTS = ["newton==1.8.0", "newton-usd-schemas==0.6.0", "usd-core>=26.8,<26.9",
                "mujoco==4.0.0", "mujoco-warp==4.0.0"]
GRAVITY = 9.81


def venv_python(venv: Path = VENV) -> Path:
    return venv / "bin" / "python"


def setup(venv: Path = VENV) -> None:
    """Create the physics venv (Newton without its [importers] extra: usd-core is enough)."""
    if not venv_python(venv).exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(venv_python(venv)), "-m", "pip", "install", "-q", *REQUIREMENTS],
                   check=True)


# --------------------------------------------------------------------------------------------
# simulate (runs in the physics venv: usd-core + newton only, no capfit imports)
# --------------------------------------------------------------------------------------------


def metre_copy(stage_path: str, height: float | None = None):  # type: ignore[no-untyped-def]
    """The ragdoll of ``stage_path`` as a new in-memory stage in metres, lifted for the drop.

    ``height``: also scale it geometrically (lengths x k, masses x k^3 at the same density) to
    this height in metres. Returns (stage, height_m, up_index, drop_m, k).
    """
    import numpy as np
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics

    source = Usd.Stage.Open(stage_path)
    root = source.GetDefaultPrim()
    ragdoll = root.GetPath().AppendChild("Ragdoll")
    if not source.GetPrimAtPath(ragdoll):
        raise SystemExit(f"{stage_path}: no {ragdoll} (was it fitted with --physics ragdoll?)")
    mpu = UsdGeom.GetStageMetersPerUnit(source)
    k = 1.0
    if height is not None:
        bodies = [p for p in source.Traverse() if p.HasAPI(UsdPhysics.RigidBodyAPI)
                  and p.GetPath().HasPrefix(ragdoll)]
        bound = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render", "proxy", "guide"])
        box = Gf.Range3d()
        for prim in bodies:
            box.UnionWith(bound.ComputeWorldBound(prim).ComputeAlignedRange())
        k = height / (box.GetSize()[{"X": 0, "Y": 1, "Z": 2}[str(UsdGeom.GetStageUpAxis(source))]]
                      * mpu)
    mpu *= k
    up_token = UsdGeom.GetStageUpAxis(source)
    up = {"X": 0, "Y": 1, "Z": 2}[str(up_token)]
    flat = source.Flatten()
    layer = Sdf.Layer.CreateAnonymous("ragdoll_m.usda")
    Sdf.CreatePrimInLayer(layer, root.GetPath())
    layer.GetPrimAtPath(root.GetPath()).specifier = Sdf.SpecifierDef
    layer.GetPrimAtPath(root.GetPath()).typeName = "Xform"
    Sdf.CopySpec(flat, ragdoll, layer, ragdoll)
    groups = layer.GetPrimAtPath(ragdoll.AppendChild("CollisionGroups"))
    if groups:  # they name the hit boxes, which are not copied
        del layer.GetPrimAtPath(ragdoll).nameChildren["CollisionGroups"]
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, up_token)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    bodies = [p for p in stage.Traverse() if p.HasAPI(UsdPhysics.RigidBodyAPI)]
    low, high = math.inf, -math.inf
    for prim in bodies:
        capsule = UsdGeom.Capsule(prim)
        r = capsule.GetRadiusAttr().Get() * mpu
        h = capsule.GetHeightAttr().Get() * mpu
        capsule.GetRadiusAttr().Set(r)
        capsule.GetHeightAttr().Set(h)
        capsule.GetExtentAttr().Set([Gf.Vec3f(-r, -r, -h / 2 - r), Gf.Vec3f(r, r, h / 2 + r)])
        op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]
        m = np.array(op.Get(), dtype=np.float64)  # row-vector: translation in row 3
        m[3, :3] *= mpu
        op.Set(Gf.Matrix4d(m.tolist()))
        axis = m[2, :3] / np.linalg.norm(m[2, :3])
        reach = abs(axis[up]) * h / 2 + r
        low, high = min(low, m[3, up] - reach), max(high, m[3, up] + reach)
        mass = UsdPhysics.MassAPI(prim)
        mass.GetMassAttr().Set(mass.GetMassAttr().Get() * k ** 3)
        inertia = mass.GetDiagonalInertiaAttr().Get()
        mass.GetDiagonalInertiaAttr().Set(Gf.Vec3f(*(float(v) * mpu * mpu * k ** 3
                                                      for v in inertia)))
    for prim in stage.Traverse():
        if prim.IsA(UsdPhysics.Joint):
            joint = UsdPhysics.Joint(prim)
            for attr in (joint.GetLocalPos0Attr(), joint.GetLocalPos1Attr()):
                attr.Set(attr.Get() * mpu)
    height = high - low
    drop = 0.1 * height
    for prim in bodies:
        op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]
        m = np.array(op.Get(), dtype=np.float64)
        m[3, up] += drop - low
        op.Set(Gf.Matrix4d(m.tolist()))
    return stage, height, up, drop, k


REFERENCE_MASS, REFERENCE_HEIGHT = 79.1, 1.935
"""The synthetic humanoid's ragdoll (kg, m): joint armature and damping are set for it and
scaled to other ragdolls (armature ~ mass x length^2, damping ~ mass x length^1.5). Its mass
is its mesh's (137.8 kg while each body weighed its capsule's volume)."""
ARMATURE, DAMPING = 0.01, 1.0
SELF_COLLISIONS = True
SOLVER_OPTIONS: dict[str, object] = {}
TARGET_HEIGHT = 1.8
"""Ragdolls are simulated as a geometrically similar copy this tall (m), same density: Fox is
77.6 m tall in its file, and at that size MuJoCo (Newton keeps float32 states) never settles
(``--true-scale`` adds the unscaled run to the results)."""


def simulate(stage_path: str, seconds: float = 0.0, fps: int = 120, substeps: int = 4,
             height: float | None = None, dump: str | None = None) -> dict[str, object]:
    import newton
    import numpy as np
    import warp as wp

    wp.config.quiet = True
    stage, height, _up, drop, k = metre_copy(stage_path, height)
    fall = math.sqrt(2 * (drop + height) / GRAVITY)
    seconds = seconds or max(16.0, 10 * fall)
    builder = newton.ModelBuilder()  # Z up; add_usd rotates a Y-up stage onto it
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    builder.add_ground_plane()
    started = time.perf_counter()
    builder.add_usd(stage, load_visual_shapes=False, enable_self_collisions=SELF_COLLISIONS)
    # Engine settings, not asset data: UsdPhysics has no passive joint damping or armature
    # for spherical joints. Without them a ragdoll of thin capsules on free ball joints
    # (Newton imports SphericalJoint without its cone limits) spins up about the capsules'
    # axes until MuJoCo reports an unstable QACC (XPBD flails the same way).
    mass = float(sum(builder.body_mass))
    scale = mass / REFERENCE_MASS
    builder.joint_armature = [ARMATURE * scale * (height / REFERENCE_HEIGHT) ** 2
                              ] * len(builder.joint_armature)
    builder.joint_damping = [DAMPING * scale * (height / REFERENCE_HEIGHT) ** 1.5
                             ] * len(builder.joint_damping)
    model = builder.finalize()
    solver = newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=True, **SOLVER_OPTIONS)
    state_0, state_1 = model.state(), model.state()
    control = model.control()
    newton.eval_fk(model, model.joint_q, model.joint_qd, state_0)

    parents = model.joint_parent.numpy()
    children = model.joint_child.numpy()
    x_p = model.joint_X_p.numpy()
    x_c = model.joint_X_c.numpy()
    jointed = parents >= 0
    shape_body = model.shape_body.numpy()
    shape_scale = model.shape_scale.numpy()  # capsule: (radius, half height, -)
    shape_xform = model.shape_transform.numpy()
    body_shapes = [i for i in range(model.shape_count) if shape_body[i] >= 0]

    def lowest(body_q: np.ndarray) -> float:
        """Lowest point (z) of every body's capsules."""
        world = _compose(body_q[shape_body[body_shapes]], shape_xform[body_shapes])
        axis_z = _rotate(world[:, 3:], np.array([0.0, 0.0, 1.0]))[:, 2]
        radius, half = shape_scale[body_shapes, 0], shape_scale[body_shapes, 1]
        return float((world[:, 2] - np.abs(axis_z) * half - radius).min())

    start_q = state_0.body_q.numpy().copy()
    start_lowest = lowest(start_q)
    frames = int(seconds * fps)
    dt = 1.0 / fps / substeps
    max_speed, max_gap, final_speed, fastest = 0.0, 0.0, 0.0, 0
    for _frame in range(frames):
        for _ in range(substeps):
            state_0.clear_forces()
            solver.step(state_0, state_1, control, None, dt)  # MuJoCo does its own contacts
            state_0, state_1 = state_1, state_0
        body_q = state_0.body_q.numpy()
        body_qd = state_0.body_qd.numpy()
        if not np.isfinite(body_q).all():
            max_speed = math.inf
            break
        speeds = np.linalg.norm(body_qd[:, :3], axis=1)
        max_speed = max(max_speed, float(speeds.max()))
        final_speed = float(speeds.max())
        fastest = int(speeds.argmax())
        if jointed.any():
            gaps = np.linalg.norm(_compose(body_q[parents[jointed]], x_p[jointed])[:, :3]
                                  - _compose(body_q[children[jointed]], x_c[jointed])[:, :3],
                                  axis=1)
            max_gap = max(max_gap, float(gaps.max()))
    body_q = state_0.body_q.numpy()
    rest = lowest(body_q) if np.isfinite(body_q).all() else math.nan
    free_fall = math.sqrt(2 * GRAVITY * (drop + height))
    result = {
        **_masses(stage_path),
        "stage": stage_path, "engine": f"newton {newton.__version__} SolverMuJoCo (CPU)",
        "scaled_by": k, "bodies": int(model.body_count), "joints": int(jointed.sum()),
        "mass_kg": mass, "start_lowest_m": start_lowest, "height_m": height, "drop_m": drop,
        "seconds": seconds, "wall_s": time.perf_counter() - started,
        "max_speed": max_speed, "max_speed_bound": 2 * free_fall, "final_speed": final_speed,
        "final_fastest_body": str(model.body_label[fastest]),
        "rest_speed_bound": 0.02 * math.sqrt(GRAVITY * height),
        "rest_lowest_m": rest, "rest_lowest_rel": rest / height,
        "max_joint_gap_m": max_gap, "max_joint_gap_rel": max_gap / height,
    }
    if dump:  # body poses and capsule shapes for bench/ragdoll_picture.py (Z up, metres)
        Path(dump).write_text(json.dumps({
            "shapes": [{"body": int(shape_body[i]), "radius": float(shape_scale[i, 0]),
                        "half_height": float(shape_scale[i, 1]),
                        "xform": [float(v) for v in shape_xform[i]]} for i in body_shapes],
            "labels": [str(label) for label in model.body_label],
            "start": start_q.tolist(), "end": body_q.tolist()}))
    result["passed"] = bool(
        max_speed <= 2 * free_fall and final_speed <= 0.02 * math.sqrt(GRAVITY * height)
        and abs(rest) <= 0.02 * height and max_gap <= 0.01 * height)
    return result


HINGE_SECONDS = 4.0
HINGE_TOLERANCE = 5.0
"""Degrees: how close a hinge must come to where gravity and its limits put it."""


def _signed_angle(v0, v1, axis) -> float:  # type: ignore[no-untyped-def]
    """Degrees that turn v0 onto v1 about the unit axis (their parts across it)."""
    import numpy as np

    a = v0 - (v0 @ axis) * axis
    b = v1 - (v1 @ axis) * axis
    return math.degrees(math.atan2(float(np.cross(a, b) @ axis), float(a @ b)))


def hinge_checks(stage_path: str, height: float | None = None) -> list[dict[str, object]]:
    """Each revolute joint in the engine on its own, in two runs: its two bodies alone, the
    parent fixed to the world (the articulation root, ``floating=False``), the child hanging
    from the hinge with gravity across it, once toward the side the authored positive angle
    turns it to, once toward the other (the scene is turned so that gravity is -Z).

    The first run must turn the child by +90 deg (it hangs along gravity: the hinge lets it
    flex that far), the second must stop it at the authored lower limit (a few degrees past
    straight for a straight limb): the engine reads the axis, its sign and the one-sided
    limits as authored. Angles are measured from the bodies' poses, not the engine's joint
    coordinate. The side the child flexes to is reported against the ragdoll's
    ``capfit:forward`` (knees must flex toward the back, elbows toward the front).
    """
    import newton
    import numpy as np
    import warp as wp
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics

    wp.config.quiet = True
    stage, _height, _up, _drop, _k = metre_copy(stage_path, height)
    source = Usd.Stage.Open(stage_path)
    scope = source.GetPrimAtPath(source.GetDefaultPrim().GetPath().AppendChild("Ragdoll"))
    forward_attr = scope.GetAttribute("capfit:forward")
    forward = np.array(forward_attr.Get(), dtype=np.float64) if forward_attr.HasValue() else None

    def world(prim) -> np.ndarray:  # type: ignore[no-untyped-def]
        """Column-vector 4x4 of a body (its one transform op; no parents move it)."""
        return np.array(UsdGeom.Xformable(prim).GetOrderedXformOps()[0].Get(), dtype=np.float64).T

    def rotation(q) -> np.ndarray:  # type: ignore[no-untyped-def]
        quat = Gf.Quatd(float(q.GetReal()), Gf.Vec3d(*(float(v) for v in q.GetImaginary())))
        return np.array(Gf.Matrix3d(Gf.Rotation(quat)), dtype=np.float64).T

    results: list[dict[str, object]] = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdPhysics.RevoluteJoint):
            continue
        joint = UsdPhysics.RevoluteJoint(prim)
        parent = stage.GetPrimAtPath(joint.GetBody0Rel().GetTargets()[0])
        child = stage.GetPrimAtPath(joint.GetBody1Rel().GetTargets()[0])
        lower, upper = joint.GetLowerLimitAttr().Get(), joint.GetUpperLimitAttr().Get()
        w_parent, w_child = world(parent), world(child)
        frame = w_parent[:3, :3] @ rotation(joint.GetLocalRot0Attr().Get())
        anchor = (w_parent @ np.array([*joint.GetLocalPos0Attr().Get(), 1.0]))[:3]
        axis = frame[:, 0]
        # The lever is the anchor -> centre of mass (the capsule's axis need not pass through
        # the anchor): hanging at rest, it points along gravity.
        far_local = np.array(UsdPhysics.MassAPI(child).GetCenterOfMassAttr().Get(),
                             dtype=np.float64)
        lever = (w_child @ np.array([*far_local, 1.0]))[:3] - anchor
        lever -= float(lever @ axis) * axis
        flex_side = np.cross(axis, lever)
        flex_side /= np.linalg.norm(flex_side)
        row: dict[str, object] = {
            "joint": prim.GetName(), "lower": lower, "upper": upper,
            "limb": str(prim.GetAttribute("capfit:limb").Get() or ""),
            "rule": str(prim.GetAttribute("capfit:hingeRule").Get() or "")}
        if forward is not None:
            row["flexes_toward_forward"] = float(flex_side @ forward)
        mass_api = UsdPhysics.MassAPI(child)
        mass = float(mass_api.GetMassAttr().Get())
        length = 2 * float(np.linalg.norm(lever))  # about the child capsule's length
        for run, gravity_dir in (("flex", flex_side), ("extend", -flex_side)):
            # Rotate the scene so that this run's gravity is the engine's -Z.
            turn = _rotation_between(gravity_dir, np.array([0.0, 0.0, -1.0]))
            layer = Sdf.Layer.CreateAnonymous("hinge.usda")
            test = Usd.Stage.Open(layer)
            UsdGeom.SetStageUpAxis(test, UsdGeom.Tokens.z)
            UsdGeom.SetStageMetersPerUnit(test, 1.0)
            UsdPhysics.SetStageKilogramsPerUnit(test, 1.0)
            root = UsdGeom.Xform.Define(test, "/World")
            test.SetDefaultPrim(root.GetPrim())
            placed = np.eye(4)
            placed[:3, :3] = turn
            copies = {}
            for name, original in (("Parent", parent), ("Child", child)):
                body = UsdGeom.Capsule.Define(test, f"/World/{name}")
                for attr in ("radius", "height", "axis", "extent"):
                    body.GetPrim().CreateAttribute(
                        attr, original.GetAttribute(attr).GetTypeName()).Set(
                        original.GetAttribute(attr).Get())
                body.AddTransformOp().Set(Gf.Matrix4d((placed @ world(original)).T.tolist()))
                UsdPhysics.CollisionAPI.Apply(body.GetPrim())
                UsdPhysics.RigidBodyAPI.Apply(body.GetPrim())
                source_mass = UsdPhysics.MassAPI(original)
                copy = UsdPhysics.MassAPI.Apply(body.GetPrim())
                for attr in ("Mass", "DiagonalInertia", "PrincipalAxes", "CenterOfMass"):
                    getattr(copy, f"Create{attr}Attr")(getattr(source_mass, f"Get{attr}Attr")().Get())
                copies[name] = body.GetPath()
            # The parent is the articulation's root, fixed to the world (floating=False below).
            UsdPhysics.ArticulationRootAPI.Apply(test.GetPrimAtPath(copies["Parent"]))
            UsdPhysics.FilteredPairsAPI.Apply(test.GetPrimAtPath(copies["Parent"])) \
                .CreateFilteredPairsRel().SetTargets([copies["Child"]])
            hinge = UsdPhysics.RevoluteJoint.Define(test, "/World/Hinge")
            hinge.CreateAxisAttr(UsdPhysics.Tokens.x)
            hinge.CreateLowerLimitAttr(lower)
            hinge.CreateUpperLimitAttr(upper)
            hinge.CreateBody0Rel().SetTargets([copies["Parent"]])
            hinge.CreateBody1Rel().SetTargets([copies["Child"]])
            for attr in ("LocalPos0", "LocalRot0", "LocalPos1", "LocalRot1"):
                getattr(hinge, f"Create{attr}Attr")(getattr(joint, f"Get{attr}Attr")().Get())
            builder = newton.ModelBuilder()
            newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
            builder.add_usd(test, load_visual_shapes=False, floating=False)
            # Near-critical passive damping for a pendulum of this size, so it settles.
            inertia = mass * length * length / 3 + mass * length * length / 4
            omega = math.sqrt(GRAVITY / max(length, 1e-6))
            builder.joint_damping = [2 * inertia * omega] * len(builder.joint_damping)
            model = builder.finalize()
            solver = newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=True)
            state_0, state_1 = model.state(), model.state()
            control = model.control()
            newton.eval_fk(model, model.joint_q, model.joint_qd, state_0)
            fps, substeps = 120, 2
            for _ in range(int(HINGE_SECONDS * fps) * substeps):
                state_0.clear_forces()
                solver.step(state_0, state_1, control, None, 1.0 / fps / substeps)
                state_0, state_1 = state_1, state_0
            child_index = [str(label) for label in model.body_label].index(str(copies["Child"]))
            pose = state_0.body_q.numpy()[child_index]
            far = pose[:3] + _rotate(pose[3:], far_local)
            start = turn @ lever
            turned = _signed_angle(start, far - turn @ anchor, turn @ axis)
            row[f"{run}_deg"] = turned
            row[f"{run}_joint_q_deg"] = math.degrees(float(state_0.joint_q.numpy()[0]))
        expected_extend = max(lower, -90.0)
        row["passed"] = bool(
            abs(float(row["flex_deg"]) - min(90.0, upper)) <= HINGE_TOLERANCE  # type: ignore[arg-type]
            and abs(float(row["extend_deg"]) - expected_extend) <= HINGE_TOLERANCE  # type: ignore[arg-type]
            and (forward is None or row["limb"] not in ("leg", "arm")
                 or (float(row["flexes_toward_forward"]) < 0) == (row["limb"] == "leg")))  # type: ignore[arg-type]
        results.append(row)
    return results


def _rotation_between(a, b):  # type: ignore[no-untyped-def]
    """The rotation matrix turning unit vector a onto unit vector b."""
    import numpy as np

    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:  # opposite: a half turn about any axis across a
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        k = np.cross(a, helper)
        k /= np.linalg.norm(k)
        return 2 * np.outer(k, k) - np.eye(3)
    skew = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + skew + skew @ skew / (1 + c)


def _masses(stage_path: str) -> dict[str, object]:
    """The ragdoll's mass at the rig's own size (kg), the mesh volume x density it was shared
    from (``capfit:meshMass``) and the rule (``capfit:massRule``)."""
    from pxr import Usd, UsdPhysics

    stage = Usd.Stage.Open(stage_path)
    scope = stage.GetPrimAtPath(stage.GetDefaultPrim().GetPath().AppendChild("Ragdoll"))
    bodies = [p for p in Usd.PrimRange(scope) if p.HasAPI(UsdPhysics.MassAPI)]
    mesh = scope.GetAttribute("capfit:meshMass")
    rule = scope.GetAttribute("capfit:massRule")
    return {"own_mass_kg": float(sum(UsdPhysics.MassAPI(p).GetMassAttr().Get() for p in bodies)),
            "mesh_mass_kg": float(mesh.Get()) if mesh.HasValue() else None,
            "mass_rule": str(rule.Get()) if rule.HasValue() else None}


def _rotate(quat, v):  # type: ignore[no-untyped-def]
    """Rotate v (..., 3) by unit quaternions (..., 4: x, y, z, w)."""
    import numpy as np

    xyz, w = quat[..., :3], quat[..., 3:4]
    t = 2 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


def _compose(a, b):  # type: ignore[no-untyped-def]
    """Transforms a * b, both (..., 7: p, quat x y z w)."""
    import numpy as np

    pos = a[..., :3] + _rotate(a[..., 3:], b[..., :3])
    x1, y1, z1, w1 = (a[..., i] for i in (3, 4, 5, 6))
    x2, y2, z2, w2 = (b[..., i] for i in (3, 4, 5, 6))
    quat = np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2],
                    axis=-1)
    return np.concatenate([pos, quat], axis=-1)


# --------------------------------------------------------------------------------------------
# fit (runs in the project's venv)
# --------------------------------------------------------------------------------------------


def fit(rig: Path, out: Path, profile: str) -> Path:
    sys.path.insert(0, str(ROOT))
    from worker.pipeline.fit import FitRequest, fit_asset

    result = fit_asset(FitRequest(input_path=rig, output_dir=out / f"{rig.stem}-{profile}",
                                  profile=profile, physics="ragdoll", find_overrides=False))
    if not result.ok:
        raise SystemExit(f"{rig}: fit failed: " + "; ".join(i.line() for i in result.issues))
    return result.output_dir / Path(result.report.outputs.root_layer).name


def synthetic(out: Path) -> Path:
    sys.path.insert(0, str(ROOT))
    from worker.core.synthetic import make_humanoid
    from worker.usd.skel import write_rig

    path = out / "synthetic_humanoid.usda"
    out.mkdir(parents=True, exist_ok=True)
    write_rig(make_humanoid().rig, path)
    return path


def run_engine(stage: Path, venv: Path = VENV, height: float | None = TARGET_HEIGHT,
               timeout: float = 1200, dump: Path | None = None, hinges: bool = False
               ) -> dict[str, object]:
    """The drop (:func:`simulate`) in the physics venv; with ``hinges``, the revolute joints'
    check (:func:`hinge_checks`) instead, as ``{"hinges": [...], "passed": ...}``."""
    command = [str(venv_python(venv)), str(Path(__file__).resolve()), "--simulate", str(stage)]
    if height is not None:
        command += ["--height", str(height)]
    if dump is not None:
        command += ["--dump", str(dump)]
    if hinges:
        command += ["--hinges"]
    # cwd: MuJoCo writes MUJOCO_LOG.TXT into the working directory when it complains.
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout,
                          cwd=stage.parent)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        return {"stage": str(stage), "passed": False,
                "error": (done.stderr or done.stdout).strip().splitlines()[-5:]}
    return dict(json.loads(lines[-1]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rigs", nargs="*", help="rig files or names in ../shared/rigs")
    parser.add_argument("--profile", action="append", help="auto (default) and/or auto-bones")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "ragdoll")
    parser.add_argument("--json", type=Path, help="write all results here")
    parser.add_argument("--venv", type=Path, default=VENV)
    parser.add_argument("--setup", action="store_true", help="create the physics venv first")
    parser.add_argument("--no-synthetic", action="store_true")
    parser.add_argument("--true-scale", action="store_true",
                        help="also simulate each ragdoll at its own size (reported, not checked)")
    parser.add_argument("--simulate", help=argparse.SUPPRESS)
    parser.add_argument("--height", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--dump", help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--hinges", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-hinges", action="store_true",
                        help="skip the per-hinge gravity check (the drop only)")
    args = parser.parse_args(argv)
    if args.simulate and args.hinges:
        rows = hinge_checks(args.simulate, height=args.height)
        print(json.dumps({"hinges": rows, "passed": all(r["passed"] for r in rows)}))
        return 0
    if args.simulate:
        print(json.dumps(simulate(args.simulate, seconds=args.seconds, height=args.height,
                                  dump=args.dump)))
        return 0
    if args.setup:
        setup(args.venv)
    if not venv_python(args.venv).exists():
        print(f"no physics venv at {args.venv}: run with --setup", file=sys.stderr)
        return 2
    rigs = [Path(r) if Path(r).exists() else SHARED / r for r in (args.rigs or DEFAULT_RIGS)]
    rigs = [r for r in rigs if r.exists()]
    profiles = args.profile or ["auto"]
    jobs = [] if args.no_synthetic or args.rigs else [synthetic(args.out)]
    jobs += rigs
    results = []
    for rig in jobs:
        for profile in profiles:
            stage = fit(rig, args.out, profile)
            result = run_engine(stage, args.venv)
            result.update(rig=rig.name, profile=profile)
            if not args.no_hinges:
                hinge = run_engine(stage, args.venv, hinges=True)
                result["hinges"] = hinge.get("hinges", hinge.get("error"))
                result["hinges_passed"] = bool(hinge["passed"])
                result["passed"] = bool(result["passed"]) and bool(hinge["passed"])
            if args.true_scale:
                true = run_engine(stage, args.venv, height=None)
                result["true_scale"] = {k: true.get(k) for k in (
                    "height_m", "max_speed", "final_speed", "rest_speed_bound",
                    "rest_lowest_rel", "max_joint_gap_rel", "passed")}
            results.append(result)
            keys = ("bodies", "joints", "own_mass_kg", "mesh_mass_kg", "mass_rule", "scaled_by",
                    "max_speed", "final_speed", "rest_lowest_rel", "max_joint_gap_rel",
                    "hinges_passed", "wall_s")
            shown = " ".join(f"{k}={result[k]:.4g}" if isinstance(result.get(k), float)
                             else f"{k}={result.get(k)}" for k in keys)
            print(f"{'PASS' if result['passed'] else 'FAIL'} {rig.name} [{profile}] {shown}"
                  + (f" error={result['error']}" if "error" in result else ""), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0 if all(r["passed"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
