"""The default clip (issue 11): the file's active clip, else the one with the most joint motion;
a static clip is never chosen by itself; ``--clip`` / the job option choose another; the stage's
time range, the selected variant, the report and the previews follow it.

Crafted files: a GLB whose first clip is a static "Take 001" (as in every Mixamo download) and
whose second clip moves; a USD stage bound to its second SkelAnimation; the shared Mixamo Y Bot
FBX (``ActiveAnimStackName`` = "mixamo.com"; both of its clips are static there, see the
MANIFEST: "mixamo.com" is a 2-key T-pose) and the ufbx sausage (``Takes: Current``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdSkel

from tests.fbx_craft import Record, fbx_binary
from tests.rigs import CLIP_FPS, humanoid_with_clips, still_clip
from tests.support import shared_rig
from worker.core import transforms as tf
from worker.core.clips import STATIC_TOLERANCE, choose_default_clip, clip_motion
from worker.core.synthetic import make_humanoid
from worker.exchange import load_rig
from worker.exchange.glb_export import build_glb
from worker.issues import CapfitError
from worker.pipeline.convert import convert_file
from worker.pipeline.fit import FitRequest, fit_asset
from worker.usd.skel import CLIP_VARIANT_SET, write_rig

# --------------------------------------------------------------------------------------------
# Crafted clips on the synthetic humanoid (tests/rigs.py)
# --------------------------------------------------------------------------------------------


def stage_range(path: Path) -> tuple[float, float]:
    stage = Usd.Stage.Open(str(path))
    return stage.GetStartTimeCode(), stage.GetEndTimeCode()


def selected_clip(path: Path) -> str:
    """The animationClip variant selected and the SkelAnimation the skeleton is bound to."""
    stage = Usd.Stage.Open(str(path))
    root = stage.GetDefaultPrim()
    variant = root.GetVariantSets().GetVariantSet(CLIP_VARIANT_SET).GetVariantSelection()
    skel = next(p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    bound = UsdSkel.BindingAPI(skel).GetAnimationSourceRel().GetTargets()
    assert [t.name for t in bound] == [variant]
    return variant


@pytest.fixture(scope="module")
def glb_static_first(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A GLB whose first clip is static ("Take 001", frames 0-100), the second moves."""
    glb, _ = build_glb(humanoid_with_clips(["Take 001", "Wave"]), asset_name="mixamo_like")
    path = tmp_path_factory.mktemp("glb") / "mixamo_like.glb"
    path.write_bytes(glb)
    return path


def fit(source: Path, out: Path, clip: str | None = None, bake: bool = False,
        previews: bool = False) -> Path:
    result = fit_asset(FitRequest(input_path=source, output_dir=out / source.stem, clip=clip,
                                  bake=bake, previews=previews))
    assert result.ok, [i.line() for i in result.issues if i.severity.value == "error"]
    return out / source.stem


# --------------------------------------------------------------------------------------------
# The choice itself (worker/core/clips.py)
# --------------------------------------------------------------------------------------------


def test_static_clip_is_never_the_default_and_most_motion_wins() -> None:
    rig = humanoid_with_clips(["Take 001", "Small", "Wave"])
    choice = choose_default_clip(rig)
    assert (choice.name, choice.rule) == ("Wave", "most_motion")
    assert "(next: 'Small'" in choice.reason
    motions = {c.name: c for c in choice.clips}
    assert motions["Take 001"].static and motions["Take 001"].motion == 0.0
    assert motions["Wave"].motion > motions["Small"].motion > 0
    codes = [(i.code, i.args["clip"]) for i in choice.issues()]
    assert codes == [("CLIP_STATIC", "Take 001"), ("CLIP_DEFAULT", "Wave")]


def test_declared_active_clip_wins_unless_it_is_static() -> None:
    rig = humanoid_with_clips(["Take 001", "Small", "Wave"])
    declared = choose_default_clip(replace(rig, active_clip="Small", source_format="fbx"))
    assert (declared.name, declared.rule) == ("Small", "declared")
    assert "FBX file's active animation stack" in declared.reason
    static = choose_default_clip(replace(rig, active_clip="Take 001", source_format="usda"))
    assert (static.name, static.rule) == ("Wave", "most_motion")
    assert "bound skel:animationSource 'Take 001' is static" in static.reason


def test_when_no_clip_moves_the_declared_else_the_first_clip_stays() -> None:
    rig = humanoid_with_clips(["Take 001"])
    wave = make_humanoid(frames=40, fps=CLIP_FPS).rig.animations[0]
    rig = replace(rig, animations=[still_clip(wave, "Take 001", 101),
                                   still_clip(wave, "mixamo.com", 2)])
    first = choose_default_clip(rig)
    assert (first.name, first.rule) == ("Take 001", "all_static_first")
    declared = choose_default_clip(replace(rig, active_clip="mixamo.com"))
    assert (declared.name, declared.rule) == ("mixamo.com", "all_static_declared")
    assert [i.code for i in declared.issues()] == ["CLIP_STATIC", "CLIP_STATIC", "CLIP_DEFAULT"]


def test_requested_clip_wins_even_when_static_and_unknown_names_are_listed() -> None:
    rig = humanoid_with_clips(["Take 001", "Wave"])
    asked = choose_default_clip(rig, "Take 001")
    assert (asked.name, asked.index, asked.rule) == ("Take 001", 0, "requested")
    assert "no joint moves" in asked.reason
    with pytest.raises(CapfitError) as err:
        choose_default_clip(rig, "Samba")
    assert err.value.code == "CLIP_UNKNOWN"
    assert "'Take 001', 'Wave'" in str(err.value) and err.value.issue.pointer == "Samba"


def test_a_joint_turning_in_place_is_motion_a_control_bone_is_not() -> None:
    rig = humanoid_with_clips(["Take 001"])
    still = rig.animations[0]
    names = rig.skeleton.names
    # The head is the last deforming joint of its chain (its end joint carries no weight):
    # turning it about its own origin moves no deforming joint's position.
    head = names.index("mixamorig:Head")
    turn = still.rotations.copy()
    angles = np.linspace(0.0, 0.2, still.frame_count)
    turn[:, head] = tf.matrix3_to_quat(np.stack([
        [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]] for a in angles]))
    turning = replace(still, name="Turn", rotations=turn)
    world = turning.world_matrices(rig.skeleton.parents)[..., :3, 3]
    measured = clip_motion(rig, turning)
    assert not measured.static and measured.largest > 100 * STATIC_TOLERANCE
    # The same turn on a joint that deforms nothing (no skin weight) is no motion of the body.
    body = rig.meshes[0]
    assert head in body.joint_indices[body.joint_weights > 0]
    unweighted = replace(body, joint_weights=np.where(body.joint_indices == head, 0.0,
                                                      body.joint_weights))
    control = clip_motion(replace(rig, meshes=[unweighted]), turning)
    assert control.static, control
    assert np.ptp(world[:, head], axis=0).max() < 1e-9  # it really only turns in place


# --------------------------------------------------------------------------------------------
# Through the pipeline: GLB (no active clip in glTF), USD (bound animationSource), FBX
# --------------------------------------------------------------------------------------------


def test_glb_static_first_clip_default_is_the_moving_one(glb_static_first: Path,
                                                         tmp_path: Path) -> None:
    rig = load_rig(glb_static_first)
    assert [a.name for a in rig.animations] == ["Take 001", "Wave"] and rig.active_clip is None
    wave = rig.animations[1]
    folder = fit(glb_static_first, tmp_path, previews=True)
    root = folder / "mixamo_like.usda"
    first, last = wave.start_frame, wave.start_frame + wave.frame_count - 1
    assert stage_range(root) == (first, last) == (0.0, 39.0)  # GLB clips start at time 0
    assert stage_range(folder / "rig.usdc") == (first, last)
    assert selected_clip(root) == "Wave"
    report = json.loads((folder / "report.json").read_text())
    stage = report["stage"]
    assert stage["default_clip"] == "Wave"
    assert stage["default_clip_reason"].startswith("the most joint motion")
    assert [(c["name"], c["default"], c["static"]) for c in stage["clips"]] == [
        ("Wave", True, False), ("Take 001", False, True)]
    codes = {(i["code"], i["pointer"]) for i in report["issues"]}
    assert {("CLIP_STATIC", "Take 001"), ("CLIP_DEFAULT", "Wave")} <= codes
    assert report["options"]["clip"] is None
    assert (folder / "preview_frames.png").exists()


def test_contact_sheet_first_row_is_the_default_clip(glb_static_first: Path) -> None:
    from worker.pipeline.load import with_default_clip
    from worker.pipeline.preview import _sheet_clips

    rig, _ = with_default_clip(load_rig(glb_static_first))
    rows = _sheet_clips(rig, None)
    assert rig.animations[rows[0]].name == "Wave"


def test_clip_option_chooses_another_clip(glb_static_first: Path, tmp_path: Path) -> None:
    folder = fit(glb_static_first, tmp_path, clip="Take 001", bake=True)
    root = folder / "mixamo_like.usda"
    assert stage_range(root) == (0.0, 100.0)
    assert selected_clip(root) == "Take_001"  # the variant and prim name
    report = json.loads((folder / "report.json").read_text())
    assert report["options"]["clip"] == "Take 001"
    assert report["stage"]["default_clip_reason"] == "requested (no joint moves in it)"
    # --bake keeps its meaning: one layer per clip, the default clip's sublayered on top.
    assert sorted(report["outputs"]["baked_layers"]) == ["Take 001", "Wave"]
    layer = Sdf.Layer.FindOrOpen(str(root))
    assert layer.subLayerPaths[0] == "./baked/Take_001.usda"


def test_unknown_clip_is_coded_and_writes_nothing(glb_static_first: Path, tmp_path: Path
                                                  ) -> None:
    with pytest.raises(CapfitError) as err:
        fit_asset(FitRequest(input_path=glb_static_first, output_dir=tmp_path / "x",
                             clip="mixamo.com", previews=False))
    assert err.value.code == "CLIP_UNKNOWN" and err.value.issue.file == str(glb_static_first)
    assert "'Take 001', 'Wave'" in err.value.issue.message
    assert not (tmp_path / "x").exists() and list(tmp_path.iterdir()) == []


def test_cli_clip_flag(glb_static_first: Path, tmp_path: Path) -> None:
    def capfit(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "worker", *args], capture_output=True,
                              text=True, timeout=300)

    bad = capfit("fit", str(glb_static_first), "-o", str(tmp_path / "fit"), "--clip", "Samba")
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
    assert bad.stderr.startswith("CLIP_UNKNOWN: no clip named 'Samba'"), bad.stderr
    assert not (tmp_path / "fit").exists()
    out = tmp_path / "rig.usda"
    ok = capfit("convert", str(glb_static_first), "-o", str(out), "--clip", "Take 001", "-v")
    assert ok.returncode == 0, ok.stderr
    assert "CLIP_DEFAULT: default clip 'Take 001': requested" in ok.stderr
    assert stage_range(out) == (0.0, 100.0) and selected_clip(out) == "Take_001"


def usd_bound_to_second(tmp_path: Path) -> Path:
    """A UsdSkel stage with SkelAnimations Wave and Small whose skeleton is bound to Small
    (no variants: a plain ``skel:animationSource``), though Wave moves more."""
    path = tmp_path / "bound_second.usda"
    write_rig(humanoid_with_clips(["Wave", "Small"]), path)
    layer = Sdf.Layer.FindOrOpen(str(path))
    root = layer.GetPrimAtPath(layer.defaultPrim)
    root.variantSetNameList.ClearEdits()
    root.variantSelections.clear()
    del root.variantSets[CLIP_VARIANT_SET]
    layer.Save()
    stage = Usd.Stage.Open(str(path))
    skel = stage.GetPrimAtPath(root.path.AppendChild("Skeleton"))
    UsdSkel.BindingAPI(skel).CreateAnimationSourceRel().SetTargets(
        [root.path.AppendPath(Sdf.Path("Animations/Small"))])
    stage.Save()
    return path


def test_usd_bound_animation_source_is_the_default(tmp_path: Path) -> None:
    source = usd_bound_to_second(tmp_path)
    rig = load_rig(source)
    assert rig.active_clip == "Small"
    assert {a.name for a in rig.animations} == {"Wave", "Small"}
    assert choose_default_clip(replace(rig, active_clip=None)).name == "Wave"
    out = tmp_path / "converted.usda"
    result = convert_file(source, out)
    assert result.rig.animations[0].name == "Small"
    assert stage_range(out) == (5.0, 29.0) and selected_clip(out) == "Small"
    reason = next(i for i in result.issues if i.code == "CLIP_DEFAULT").args["reason"]
    assert reason == "declared active: the skeleton's bound skel:animationSource"


def test_mixamo_fbx_declares_its_active_stack(tmp_path: Path) -> None:
    source = shared_rig("mixamo_ybot.fbx")
    rig = load_rig(source)
    assert rig.active_clip == "mixamo.com"
    assert [a.name for a in rig.animations] == ["Take 001", "mixamo.com"]
    # In this download both clips hold still (MANIFEST: "mixamo.com" is a 2-key T-pose).
    out = tmp_path / "ybot.usda"
    result = convert_file(source, out)
    assert [(i.code, i.pointer) for i in result.issues if i.code.startswith("CLIP_")] == [
        ("CLIP_STATIC", "Take 001"), ("CLIP_STATIC", "mixamo.com"),
        ("CLIP_DEFAULT", "mixamo.com")]
    mixamo = rig.animations[1]
    assert stage_range(out) == (mixamo.start_frame, mixamo.start_frame + 1) == (0.0, 1.0)
    assert selected_clip(out) == "mixamo_com"


def test_legacy_fbx_current_take_is_the_active_clip() -> None:
    rig = load_rig(shared_rig("ufbx_blender_279_sausage_6100_ascii.fbx"))
    assert rig.active_clip == "Default Take"
    choice = choose_default_clip(rig)
    assert (choice.name, choice.rule) == ("Default Take", "declared")
    # Spin only turns the bones about their own axis: it still counts as motion.
    motions = {c.name: c for c in choice.clips}
    assert motions["Base"].static and not motions["Spin"].static


# --------------------------------------------------------------------------------------------
# The job option (same fit_asset, through a real Redis)
# --------------------------------------------------------------------------------------------


@pytest.fixture()
def job_store(tmp_path: Path, redis_base_url: str) -> Iterator[tuple[object, object]]:
    from tests.queue_support import flush_db
    from worker.config import load_settings
    from worker.jobs.store import JobStore

    url = f"{redis_base_url}/7"
    flush_db(url)
    settings = load_settings({"CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT":
                              str(tmp_path / "out"), "CAPFIT_QUEUE": "q-clip"})
    yield settings, JobStore.from_url(settings.store_url)
    flush_db(url)


def test_job_option_clip(job_store: tuple[object, object], glb_static_first: Path) -> None:
    from worker.contracts.jobs import JobRequest, JobState, JobStatus
    from worker.jobs.runner import RunContext, run_job
    from worker.jobs.submit import submit

    settings, store = job_store
    results = {}
    for clip in ("Take 001", "nope"):
        request = JobRequest.model_validate({"input": str(glb_static_first),
                                             "options": {"clip": clip}})
        queued: list[JobStatus] = []
        job = submit(request, settings, store, queued.append,  # type: ignore[arg-type]
                          confine=False).status
        results[clip] = run_job(job.id, queued[0].model_dump(mode="json"),
                                     RunContext(settings=settings,  # type: ignore[arg-type]
                                                     store=store))  # type: ignore[arg-type]
    done = results["Take 001"]
    assert done.state is JobState.SUCCEEDED, done.issues
    assert done.output is not None and stage_range(Path(done.output.root_layer)) == (0.0, 100.0)
    failed = results["nope"]
    assert failed.state is JobState.FAILED
    assert [i.code for i in failed.issues] == ["CLIP_UNKNOWN"]


# --------------------------------------------------------------------------------------------
# FBX: where the active stack is declared (read from the bytes: ufbx 0.0.5 does not expose it)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("version", [7400, 7500])
def test_fbx_binary_active_stack_and_current_take(version: int) -> None:
    from worker.exchange.fbx import _declared_stack

    def document(active: str) -> tuple[str, list[str], list]:
        prop: Record = ("P", ["ActiveAnimStackName", "KString", "", "", active], [])
        return ("Documents", [], [("Document", ["", "Scene"], [
            ("Properties70", [], [("P", ["SourceObject", "object", "", ""], []), prop])])])

    takes: Record = ("Takes", [], [("Current", ["Take 001"], [])])
    assert _declared_stack(fbx_binary(version, [document("mixamo.com"), takes]),
                           "binary") == "mixamo.com"
    # Blender writes an empty name: the legacy Takes section is next, else nothing.
    assert _declared_stack(fbx_binary(version, [document(""), takes]), "binary") == "Take 001"
    assert _declared_stack(fbx_binary(version, [document("")]), "binary") is None
    # A cut file (the scene loaded, the bytes are odd) gives no name rather than an error.
    assert _declared_stack(fbx_binary(version, [document("x")])[:60], "binary") is None


def test_fbx_ascii_active_stack_and_current_take() -> None:
    import time

    from worker.exchange.fbx import _declared_stack

    fbx7 = (b'; FBX 7.5.0 project file\nDocuments:  {\n\tDocument: 1, "Scene", "Scene" {\n'
            b'\t\tProperties70:  {\n\t\t\tP: "ActiveAnimStackName", "KString", "", "", "Walk"\n'
            b'\t\t}\n\t}\n}\nTakes:  {\n\tCurrent: "Take 001"\n}\n')
    assert _declared_stack(fbx7, "ascii") == "Walk"
    assert _declared_stack(fbx7.replace(b'"Walk"', b'""'), "ascii") == "Take 001"
    fbx6 = b'Takes:  {\n\t; the current take\n\tCurrent: "Default Take"\n\tTake: "Base" {\n\t}\n}\n'
    assert _declared_stack(fbx6, "ascii") == "Default Take"
    started = time.perf_counter()  # no catastrophic backtracking on a hostile file
    assert _declared_stack(b"Takes: {" + b";" * 200_000 + b"\n" * 200_000, "ascii") is None
    assert time.perf_counter() - started < 2.0
