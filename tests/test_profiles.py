"""Bone profiles: CSV reading, name resolution, auto choice, lookup folders, real rigs."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_rig
from worker.core.rig import Skeleton, build_skeleton
from worker.core.synthetic import make_humanoid
from worker.issues import CapfitError, Severity
from worker.profiles.csv_io import parse_profile
from worker.profiles.library import (
    PROFILE_DIRS_ENV,
    SHIPPED_PROFILE_DIR,
    list_profiles,
    load_profile,
    load_types,
)
from worker.profiles.matching import check_profile, choose_profile, resolve, select_profile
from worker.profiles.model import Profile
from worker.profiles.names import BoneIndex, local_name

DATA = Path(__file__).parent / "data" / "profiles"
SEED = DATA / "seed_humanoid.csv"


def codes(issues) -> list[str]:
    return [i.code for i in issues]


def skeleton_of(names: list[str], parents: list[int]) -> Skeleton:
    rest = np.tile(np.eye(4), (len(names), 1, 1))
    skel, _, _ = build_skeleton(names, parents, rest)
    return skel


def humanoid(prefix: str = "mixamorig:") -> Skeleton:
    return make_humanoid(prefix=prefix, frames=0).rig.skeleton


def parse(text: str, name: str = "t") -> Profile:
    return parse_profile(text, name, f"{name}.csv", types=load_types())


# --------------------------------------------------------------------------------------------
# the namespace rule
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "local"), [
    ("mixamorig:Hips", "Hips"),
    ("mixamorig6:Neck", "Neck"),
    ("Model:Hips", "Hips"),
    ("mixamorig_Hips", "Hips"),
    ("mixamorig12_LeftArm", "LeftArm"),
    ("MIXAMORIG_Hips", "Hips"),
    ("a:b:Hips", "Hips"),
    ("Root/Hips/Spine", "Spine"),
    ("|grp|Hips", "Hips"),
    ("Hips", "Hips"),
    # "_" is a word separator, not a namespace: these must survive unchanged.
    ("thigh_l", "thigh_l"),
    ("spine_01", "spine_01"),
    ("b_Hip_01", "b_Hip_01"),
    ("HeadTop_End", "HeadTop_End"),
    ("_rootJoint", "_rootJoint"),
    ("mixamorig_", "mixamorig_"),
    ("thigh.l", "thigh.l"),
])
def test_local_name_rule(name: str, local: str) -> None:
    assert local_name(name) == local


def test_namespaced_spellings_match_each_other() -> None:
    spellings = ["mixamorig6:Neck", "Model:Neck", "mixamorig_Neck", "mixamorig:Neck", "Neck"]
    for joint in spellings:
        skel = skeleton_of(["Root", joint, "Other"], [-1, 0, 1])
        for bone in spellings:
            found = BoneIndex(skel.names).find(bone)
            assert found.joint == 1, (bone, joint)
            assert found.kind == ("exact" if bone == joint else "namespace")


# --------------------------------------------------------------------------------------------
# resolution against the synthetic humanoid
# --------------------------------------------------------------------------------------------


def test_mixamo_resolves_exactly_on_the_synthetic_rig() -> None:
    skel = humanoid()
    profile = load_profile("mixamo")
    parts, issues = resolve(profile, skel)
    assert issues == []
    assert [p.name for p in parts] == profile.part_names
    by_name = {p.name: p for p in parts}
    assert by_name["LeftArm"].head == skel.index("mixamorig:LeftArm")
    assert by_name["LeftArm"].tail == skel.index("mixamorig:LeftForeArm")
    # the seed's Head row (Neck -> Head); the skull is the extra HeadTop part
    assert (by_name["Head"].head, by_name["Head"].tail) == (skel.index("mixamorig:Neck"),
                                                          skel.index("mixamorig:Head"))
    assert by_name["HeadTop"].tail == skel.index("mixamorig:HeadTop_End")
    assert set(profile.required) <= set(by_name)


@pytest.mark.parametrize("prefix", ["", "Model:", "mixamorig_", "mixamorig6:"])
def test_mixamo_on_other_namespaces_warns_but_resolves(prefix: str) -> None:
    skel = humanoid(prefix)
    profile = load_profile("mixamo")
    parts, issues = resolve(profile, skel)
    assert len(parts) == len(profile.parts)
    assert set(codes(issues)) == {"PROFILE_BONE_NAMESPACE"}
    assert all(i.severity is Severity.WARNING for i in issues)
    # one warning per distinct bone, pointing at the first part that uses it
    bones = {i.args["bone"] for i in issues}
    assert len(bones) == len(issues)
    hips = next(i for i in issues if i.args["bone"] == "mixamorig:Hips")
    assert hips.pointer == "Hips (line 12)"
    assert hips.args["joint"] == prefix + "Hips"
    assert next(p for p in parts if p.name == "Hips").head == skel.index(prefix + "Hips")


def test_seed_sheet_as_shipped() -> None:
    """The seed's typos: mixamorig6:Neck (namespace warning), LeftUpLeg -> RightFoot (no chain)."""
    profile = load_profile(SEED)
    assert profile.type == "Humanoid"
    assert len(profile.parts) == 15
    assert profile.issues == ()
    skel = humanoid()
    parts, issues = resolve(profile, skel)
    assert codes(issues) == ["PROFILE_BONE_NAMESPACE", "PROFILE_NOT_A_CHAIN",
                             "PROFILE_MISSING_REQUIRED_PART"]
    ns, chain, missing = issues
    assert ns.pointer == "Neck (line 3)" and ns.args["joint"] == "mixamorig:Neck"
    assert ns.file == str(SEED)
    assert chain.pointer == "LeftHips (line 8)"
    assert "mixamorig:LeftUpLeg" in chain.message and "mixamorig:RightFoot" in chain.message
    assert missing.args["part"] == "LeftHips" and missing.args["why"] == "unresolvable"
    assert [p.name for p in parts] == [r.name for r in profile.parts if r.name != "LeftHips"]
    neck = next(p for p in parts if p.name == "Neck")
    assert neck.tail == skel.index("mixamorig:Neck")


def test_seed_monster_export_skips_zero_rows() -> None:
    profile = load_profile(DATA / "seed_monster.csv")
    assert profile.type == "Monster"
    assert profile.part_names == ["Head", "Body", "LeftLeg", "LeftArm", "RightLeg", "RightArm"]
    assert profile.required == ("Head", "Body", "LeftLeg", "LeftArm", "RightLeg", "RightArm")
    parts, issues = resolve(profile, humanoid())
    assert len(parts) == 6
    assert codes(issues) == ["PROFILE_BONE_NAMESPACE"]  # its Body row has mixamorig6:Neck too


def test_misspelt_bone_gets_suggestions_and_other_parts_still_resolve() -> None:
    profile = parse("Part Name,HeadBone,TailBone\n"
                    "LeftElbow,mixamorig:LeftForArm,mixamorig:LeftHand\n"
                    "Head,mixamorig:Head,mixamorig:HeadTop_End\n")
    parts, issues = resolve(profile, humanoid())
    assert [p.name for p in parts] == ["Head"]
    (bad,) = issues
    assert bad.code == "PROFILE_UNKNOWN_BONE" and bad.severity is Severity.ERROR
    assert bad.pointer == "LeftElbow (line 2)"
    assert bad.args["choices"][0] == "mixamorig:LeftForeArm"
    assert "mixamorig:LeftForeArm" in bad.message


def test_unknown_bone_without_close_names() -> None:
    profile = parse("Part Name,HeadBone,TailBone\nX,Zzzzqqq,mixamorig:Head\n")
    _, issues = resolve(profile, humanoid())
    assert codes(issues) == ["PROFILE_UNKNOWN_BONE"]
    assert issues[0].args["suggestions"] == "(none)"


def test_alternatives_use_the_first_bone_found() -> None:
    skel = humanoid("")
    profile = parse("Part Name,HeadBone,TailBone\n"
                    "Foot,LeftFoot,LeftToe|LeftToeBase\n"       # LeftToe is absent
                    "Head,Head,HeadTop_End|Head\n"              # both present: the first wins
                    "Nope,Nothing1|Nothing2,Head\n")
    parts, issues = resolve(profile, skel)
    assert [(p.name, p.tail) for p in parts] == [("Foot", skel.index("LeftToeBase")),
                                                  ("Head", skel.index("HeadTop_End"))]
    assert codes(issues) == ["PROFILE_UNKNOWN_BONE"]
    assert issues[0].args["bone"] == "Nothing1"


def test_chain_direction_and_spheres() -> None:
    skel = humanoid()
    profile = parse("Part Name,HeadBone,TailBone\n"
                    "Reversed,mixamorig:LeftHand,mixamorig:LeftArm\n"
                    "Sphere,mixamorig:Head,mixamorig:Head\n"
                    "Across,mixamorig:LeftHand,mixamorig:RightHand\n")
    parts, issues = resolve(profile, skel)
    assert [p.name for p in parts] == ["Reversed", "Sphere"]
    assert parts[1].head == parts[1].tail
    assert codes(issues) == ["PROFILE_NOT_A_CHAIN"]
    assert issues[0].pointer == "Across (line 4)"


def test_ambiguous_namespace_match() -> None:
    skel = skeleton_of(["a:Hips", "a:Spine", "b:Hips", "b:Spine"], [-1, 0, -1, 2])
    profile = parse("Part Name,HeadBone,TailBone\nSpine,Hips,Spine\nExact,a:Hips,a:Spine\n")
    parts, issues = resolve(profile, skel)
    assert [p.name for p in parts] == ["Exact"]
    assert codes(issues) == ["PROFILE_AMBIGUOUS_BONE", "PROFILE_AMBIGUOUS_BONE"]
    assert "a:Hips, b:Hips" in issues[0].message


def test_usd_joint_paths_match_exactly() -> None:
    """UsdSkel joint paths (Root/Hips/Spine) match by their last element without warnings."""
    syn = humanoid("")
    paths = list(syn.paths)
    skel = skeleton_of(paths, syn.parents.tolist())
    parts, issues = resolve(load_profile("mixamo_noprefix"), skel)
    assert issues == []
    assert next(p for p in parts if p.name == "Hips").head == skel.names.index("Hips")


def test_required_part_missing_from_the_profile() -> None:
    profile = parse("# type: Monster\nPart Name,HeadBone,TailBone\n"
                    "Head,mixamorig:Head,mixamorig:HeadTop_End\n"
                    "Body,mixamorig:Hips,mixamorig:Nek\n")
    parts, issues = resolve(profile, humanoid())
    missing = [i for i in issues if i.code == "PROFILE_MISSING_REQUIRED_PART"]
    assert [(i.args["part"], i.args["why"]) for i in missing] == [
        ("Body", "unresolvable"), ("LeftLeg", "not in the profile"), ("LeftArm", "not in the profile"),
        ("RightLeg", "not in the profile"), ("RightArm", "not in the profile")]
    assert missing[0].pointer == "Body (line 4)"
    assert [p.name for p in parts] == ["Head"]


def test_unknown_type() -> None:
    profile = parse("# type: Robot\nPart Name,HeadBone,TailBone\nA,mixamorig:Head,mixamorig:Head\n")
    assert codes(profile.issues) == ["PROFILE_UNKNOWN_TYPE"]
    assert profile.issues[0].pointer == "line 1"
    assert profile.required == ()
    parts, issues = resolve(profile, humanoid())
    assert len(parts) == 1 and codes(issues) == ["PROFILE_UNKNOWN_TYPE"]


# --------------------------------------------------------------------------------------------
# CSV layouts and syntax
# --------------------------------------------------------------------------------------------


def test_clean_layout_with_option_columns() -> None:
    profile = parse(
        "# type: humanoid\n"
        "# description: tuned\n"
        "part_name,Head Bone,TAILBONE,Radius Scale,OffsetX,OffsetY,OffsetZ,FixedRadius,"
        "Membership,MinWeight,RadiusMode,Percentile,CoverFraction\n"
        "LeftArm,mixamorig:LeftArm,mixamorig:LeftForeArm,1.25,0.01,,-0.5,0.07,Dominant,0.2,"
        "Percentile,75,\n"
        "Head,mixamorig:Head,mixamorig:HeadTop_End,,,,,,,,cover,,0.9\n")
    assert profile.type == "Humanoid"  # matched case-insensitively, spelled as in types.csv
    assert profile.description == "tuned"
    assert codes(profile.issues) == []
    parts, _ = resolve(profile, humanoid())
    arm, head = parts
    assert arm.radius_scale == 1.25 and arm.offset == (0.01, 0.0, -0.5)
    assert arm.fixed_radius == 0.07 and arm.membership == "dominant" and arm.min_weight == 0.2
    assert arm.radius_mode == "percentile" and arm.percentile == 75.0
    assert arm.cover_fraction == 0.95  # default kept
    assert head.radius_mode == "cover" and head.cover_fraction == 0.9
    assert head.radius_scale == 1.0 and head.offset == (0.0, 0.0, 0.0) and head.fixed_radius is None


def test_type_column_layout_and_conflicts() -> None:
    ok = parse("Part Name,HeadBone,TailBone,Type\nA,x,y,Monster\nB,x,y,\n")
    assert ok.type == "Monster" and codes(ok.issues) == []
    bad = parse("# type: Humanoid\nPart Name,HeadBone,TailBone,Type\nA,x,y,Monster\n")
    assert codes(bad.issues) == ["PROFILE_SYNTAX"]
    assert bad.issues[0].pointer == "line 3" and "contradicts" in bad.issues[0].message


def test_no_type_means_no_required_parts() -> None:
    profile = parse("Part Name,HeadBone,TailBone\nA,mixamorig:Head,mixamorig:Head\n")
    assert profile.type is None and profile.required == ()
    assert resolve(profile, humanoid())[1] == []


def test_semicolon_delimiter_bom_and_crlf(tmp_path: Path) -> None:
    path = tmp_path / "excel.csv"
    path.write_bytes("\ufeffPart Name;HeadBone;TailBone;;Type:;Humanoid\r\n"
                     "Head;mixamorig:Head;mixamorig:HeadTop_End;;;\r\n".encode())
    profile = load_profile(path)
    assert profile.type == "Humanoid" and profile.part_names == ["Head"]


def test_cp932_text(tmp_path: Path) -> None:
    path = tmp_path / "jp.csv"
    path.write_bytes("# description: 人型\nPart Name,HeadBone,TailBone\n頭,Head,Head\n"
                     .encode("cp932"))
    profile = load_profile(path)
    assert profile.description == "人型" and profile.part_names == ["頭"]


@pytest.mark.parametrize(("row", "needle"), [
    ("Bad,mixamorig:Head,mixamorig:Head,abc", "radius_scale"),
    ("Bad,mixamorig:Head,mixamorig:Head,-1", "radius_scale"),
    ("Bad,mixamorig:Head,mixamorig:Head,,sometimes", "membership"),
    ("Bad,mixamorig:Head,,", "needs both"),
    (",mixamorig:Head,mixamorig:Head", "no Part Name"),
])
def test_bad_rows_are_syntax_errors_with_line_numbers(row: str, needle: str) -> None:
    text = ("# a comment line counts as a line\n"
            "Part Name,HeadBone,TailBone,RadiusScale,Membership\n"
            "Head,mixamorig:Head,mixamorig:HeadTop_End\n"
            f"{row}\n"
            "Neck,mixamorig:Neck,mixamorig:Head\n")
    profile = parse(text)
    assert codes(profile.issues) == ["PROFILE_SYNTAX"]
    assert profile.issues[0].pointer == "line 4"
    assert needle in profile.issues[0].message
    assert profile.part_names == ["Head", "Neck"]  # the other rows still count


def test_unknown_column_is_reported_on_the_header_line() -> None:
    profile = parse("\n\nPart Name,HeadBone,TailBone,RadiusScal\nA,x,x,2\n")
    assert codes(profile.issues) == ["PROFILE_SYNTAX"]
    assert profile.issues[0].pointer == "line 3" and "RadiusScal" in profile.issues[0].message


def test_duplicate_part() -> None:
    profile = parse("Part Name,HeadBone,TailBone\nHead,a,b\nNeck,c,d\nHead,e,f\n")
    assert codes(profile.issues) == ["PROFILE_DUPLICATE_PART"]
    assert profile.issues[0].pointer == "Head (line 4)"
    assert profile.part("Head").head == "a"  # the first definition is kept


@pytest.mark.parametrize("text", ["", "\n\n", "# only: comments\n", "Name,Head,Tail\nA,b,c\n",
                                  'Part Name,HeadBone,TailBone\n"unterminated,a,b\n'])
def test_unreadable_profiles_raise(text: str) -> None:
    with pytest.raises(CapfitError) as err:
        parse(text)
    assert err.value.code == "PROFILE_SYNTAX"
    assert err.value.issue.pointer.startswith("line ")


def test_binary_file_raises_syntax(tmp_path: Path) -> None:
    path = tmp_path / "binary.csv"
    path.write_bytes(b"\xff\xfe\xfd\x00\x80" * 10)
    with pytest.raises(CapfitError) as err:
        load_profile(path)
    assert err.value.code == "PROFILE_SYNTAX" and err.value.issue.file == str(path)


# --------------------------------------------------------------------------------------------
# shipped profiles
# --------------------------------------------------------------------------------------------


def test_shipped_profiles_are_clean(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)
    infos = list_profiles()
    assert {i.name for i in infos} == {"mixamo", "mixamo_noprefix", "mixamo_monster",
                                       "ue_mannequin", "fox", "stegosaurus"}
    types = load_types()
    assert types["Humanoid"] == ("Head", "Neck", "Spine", "LeftShoulder", "LeftArm", "LeftElbow",
                                 "LeftHips", "LeftKnee", "LeftFoot", "RightShoulder", "RightArm",
                                 "RightElbow", "RightHips", "RightKnee", "RightFoot")
    assert types["Monster"] == ("Head", "Body", "LeftLeg", "LeftArm", "RightLeg", "RightArm")
    assert "Quadruped" in types
    for info in infos:
        assert info.shipped and not info.shadowed and not info.error
        profile = load_profile(info.name)
        assert profile.issues == (), info.name
        assert profile.type in types
        assert set(profile.required) <= set(profile.part_names), info.name


def test_mixamo_profiles_agree() -> None:
    """mixamo_noprefix is mixamo without the namespace, plus fallback alternatives."""
    with_ns, plain = load_profile("mixamo"), load_profile("mixamo_noprefix")
    assert with_ns.part_names == plain.part_names
    for a, b in zip(with_ns.parts, plain.parts, strict=True):
        assert a.head == "mixamorig:" + b.head.split("|")[0]
        assert a.tail == "mixamorig:" + b.tail.split("|")[0]


def test_ue_mannequin_covers_unreal_underscore_names() -> None:
    """UE4 names (thigh_l, spine_03) resolve exactly; "_l" is not mistaken for a namespace."""
    joints = [("pelvis", None), ("spine_01", "pelvis"), ("spine_02", "spine_01"),
              ("spine_03", "spine_02"), ("neck_01", "spine_03"), ("head", "neck_01")]
    for side in "lr":
        joints += [(f"clavicle_{side}", "spine_03"), (f"upperarm_{side}", f"clavicle_{side}"),
                   (f"lowerarm_{side}", f"upperarm_{side}"), (f"hand_{side}", f"lowerarm_{side}"),
                   (f"middle_01_{side}", f"hand_{side}"), (f"thigh_{side}", "pelvis"),
                   (f"calf_{side}", f"thigh_{side}"), (f"foot_{side}", f"calf_{side}"),
                   (f"ball_{side}", f"foot_{side}")]
    names = [n for n, _ in joints]
    skel = skeleton_of(names, [names.index(p) if p else -1 for _, p in joints])
    parts, issues = resolve(load_profile("ue_mannequin"), skel)
    assert issues == []
    spine = next(p for p in parts if p.name == "Spine")
    assert skel.names[spine.tail] == "spine_03"
    assert choose_profile(skel)[0].name == "ue_mannequin"


# --------------------------------------------------------------------------------------------
# auto choice
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("prefix", "expected"), [
    ("mixamorig:", "mixamo"), ("", "mixamo_noprefix"), ("Model:", "mixamo_noprefix")])
def test_auto_choice_on_the_synthetic_rig(prefix: str, expected: str,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)
    profile, choice = choose_profile(humanoid(prefix))
    assert profile.name == expected
    assert choice.code == "PROFILE_AUTO_CHOICE" and choice.severity is Severity.INFO
    assert choice.args["summary"].startswith("38/38 bones found")
    assert "15/15 required Humanoid parts" in choice.message
    if prefix == "Model:":
        assert "ignoring namespaces none -> 'Model:'" in choice.message


def test_no_match(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)
    skel = skeleton_of(["joint1", "joint2", "joint3"], [-1, 0, 1])
    with pytest.raises(CapfitError) as err:
        choose_profile(skel)
    assert err.value.code == "PROFILE_NO_MATCH" and "joint1" in str(err.value)
    # partly matching (only the spine of a humanoid): closest profile is named
    skel = skeleton_of(["Hips", "Spine", "Spine2", "Neck", "Head"], [-1, 0, 1, 2, 3])
    with pytest.raises(CapfitError) as err:
        choose_profile(skel)
    assert "closest is 'mixamo_noprefix'" in str(err.value)


def test_select_profile(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)
    skel = humanoid()
    profile, notes = select_profile("auto", skel)
    assert profile.name == "mixamo" and codes(notes) == ["PROFILE_AUTO_CHOICE"]
    profile, notes = select_profile("mixamo_monster", skel)
    assert profile.name == "mixamo_monster" and notes == []
    assert check_profile(profile, skel) == []


# --------------------------------------------------------------------------------------------
# lookup and reloading
# --------------------------------------------------------------------------------------------


def test_lookup_by_name_path_and_not_found(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)
    assert load_profile("mixamo").path == str(SHIPPED_PROFILE_DIR / "mixamo.csv")
    assert load_profile("MIXAMO").name == "mixamo"
    assert load_profile(str(SEED)).name == "seed_humanoid"
    with pytest.raises(CapfitError) as err:
        load_profile("mixamoo")
    assert err.value.code == "PROFILE_NOT_FOUND" and "mixamo_noprefix" in str(err.value)
    with pytest.raises(CapfitError) as err:
        load_profile("/nonexistent/profile.csv")
    assert err.value.code == "PROFILE_NOT_FOUND"


def test_extra_folders_are_searched_at_every_call(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    first.mkdir()
    second.mkdir()
    monkeypatch.setenv(PROFILE_DIRS_ENV, f"{first}{os.pathsep}{second}")
    with pytest.raises(CapfitError):
        load_profile("studio")
    studio = second / "studio.csv"
    studio.write_text("# type: Monster\nPart Name,HeadBone,TailBone\nHead,a,b\n")
    assert load_profile("studio").part_names == ["Head"]  # picked up without a restart
    studio.write_text("# type: Monster\nPart Name,HeadBone,TailBone\nHead,a,b\nBody,c,d\n")
    os.utime(studio, ns=(1, 10**18))  # a different mtime even on coarse file systems
    assert load_profile("studio").part_names == ["Head", "Body"]  # changed file re-read
    # an earlier folder shadows the shipped profile of the same name
    (first / "mixamo.csv").write_text("Part Name,HeadBone,TailBone\nOnly,x,y\n")
    assert load_profile("mixamo").part_names == ["Only"]
    infos = [i for i in list_profiles() if i.name == "mixamo"]
    assert [(i.shipped, i.shadowed) for i in infos] == [(False, False), (True, True)]
    # a types file in an extra folder adds a type
    (second / "types.csv").write_text("Robot\nTorso\nHead\n")
    (first / "bot.csv").write_text("# type: Robot\nPart Name,HeadBone,TailBone\nHead,a,b\n")
    bot = load_profile("bot")
    assert bot.type == "Robot" and bot.required == ("Torso", "Head")
    assert load_types()["Humanoid"][0] == "Head"  # shipped types still there


def test_broken_user_profile_is_listed_and_skipped_by_auto(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "broken.csv").write_text("this is not a profile\n")
    monkeypatch.setenv(PROFILE_DIRS_ENV, str(tmp_path))
    info = next(i for i in list_profiles() if i.name == "broken")
    assert "PROFILE_SYNTAX" in info.error
    profile, _ = choose_profile(humanoid())
    assert profile.name == "mixamo"


def test_bad_types_file_raises(tmp_path: Path) -> None:
    (tmp_path / "types.csv").write_text("Humanoid,,Monster\nHead,,Head\n")
    with pytest.raises(CapfitError) as err:
        load_types([tmp_path])
    assert err.value.code == "PROFILE_SYNTAX" and err.value.issue.pointer == "line 1"


# --------------------------------------------------------------------------------------------
# real rigs
# --------------------------------------------------------------------------------------------

REAL = [
    ("mixamo_ybot.fbx", "mixamo"),
    ("mixamo_Michelle.glb", "mixamo"),
    ("quaternius_AnimatedHuman.fbx", "mixamo_noprefix"),
    ("AnimLabSimpleMale.usd", "mixamo_noprefix"),
    ("AnimLabSimpleMale.fbx", "mixamo_noprefix"),
    ("ufbx_maya_kenney_character_7700_binary.fbx", "mixamo_noprefix"),
    ("mannequiny.glb", "ue_mannequin"),
    ("Fox.glb", "fox"),
    ("quaternius_Stegosaurus.fbx", "stegosaurus"),
]
NO_PROFILE = ["CesiumMan.glb", "CesiumMan.usdz", "OpenUSD_lbs.usda", "quad_skin.glb",
              "assimp_animation_with_skeleton.fbx"]


def _glb_joints(path: Path) -> tuple[list[str], list[int]]:
    data = path.read_bytes()
    (length,) = struct.unpack_from("<I", data, 12)
    gltf = json.loads(data[20:20 + length])
    nodes = gltf["nodes"]
    joints = sorted({j for skin in gltf.get("skins", []) for j in skin["joints"]})
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    pos = {j: k for k, j in enumerate(joints)}
    return ([nodes[j].get("name", f"joint_{j}") for j in joints],
            [pos.get(parent.get(j, -1), -1) for j in joints])


def _usd_joints(path: Path) -> tuple[list[str], list[int]]:
    from pxr import Usd, UsdSkel

    stage = Usd.Stage.Open(str(path))
    skel = next(UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    paths = [str(t) for t in skel.GetJointsAttr().Get()]
    return ([p.rsplit("/", 1)[-1] for p in paths],
            [paths.index(p.rsplit("/", 1)[0]) if "/" in p else -1 for p in paths])


_FBX_SCRIPT = """
import ctypes, json, sys, ufbx
scene = ufbx.load_file(sys.argv[1])
elements = scene.elements
for i in range(len(elements)):  # pin the wrappers: ufbx 0.0.5 frees borrowed references
    e = elements[i]
    ctypes.c_ssize_t.from_address(id(e)).value += 1 << 30
nodes = scene.nodes
rows = []
for i in range(len(nodes)):
    n = nodes[i]
    if n.bone is not None:
        rows.append((n.name, n.parent.name if n.parent is not None and n.parent.bone is not None
                     else None))
print(json.dumps(rows))
"""


def _fbx_joints(path: Path) -> tuple[list[str], list[int]]:
    out = subprocess.run([sys.executable, "-c", _FBX_SCRIPT, str(path)], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    rows = json.loads(out)
    names = [n for n, _ in rows]
    return names, [names.index(p) if p else -1 for _, p in rows]


def real_skeleton(path: Path) -> Skeleton:
    """The skeleton via load_rig; read the names ourselves if its importer is not there yet."""
    from worker.exchange import load_rig

    try:
        return load_rig(path).skeleton
    except CapfitError as err:
        if err.code != "IMPORT_LOADER_UNAVAILABLE":
            raise
    reader = {".glb": _glb_joints, ".fbx": _fbx_joints}.get(path.suffix.lower(), _usd_joints)
    return skeleton_of(*reader(path))


@pytest.mark.shared
@pytest.mark.parametrize(("name", "expected"), REAL)
def test_real_rig_auto_choice(name: str, expected: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)
    skel = real_skeleton(shared_rig(name))
    profile, choice = choose_profile(skel)
    assert profile.name == expected, choice.message
    parts, issues = resolve(profile, skel)
    assert [i for i in issues if i.severity is Severity.ERROR] == []
    assert set(profile.required) <= {p.name for p in parts}
    assert len(parts) == len(profile.parts)
    assert choice.args["summary"].startswith(f"{2 * len(profile.parts)}/{2 * len(profile.parts)}")
    if name == "AnimLabSimpleMale.fbx":
        assert set(codes(issues)) == {"PROFILE_BONE_NAMESPACE"}
    else:
        assert issues == []


@pytest.mark.shared
@pytest.mark.parametrize("name", NO_PROFILE)
def test_real_rigs_without_a_profile(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)
    skel = real_skeleton(shared_rig(name))
    with pytest.raises(CapfitError) as err:
        choose_profile(skel)
    assert err.value.code == "PROFILE_NO_MATCH"
