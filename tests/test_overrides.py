"""Per-asset overrides: each operation, unknown parts/bones, syntax, JSON and YAML, schema."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from worker.contracts.overrides import (
    SCHEMA_PATH,
    load_overrides,
    overrides_schema,
    parse_overrides,
    schema_text,
    write_schema,
)
from worker.core.synthetic import make_humanoid
from worker.issues import CapfitError, Severity
from worker.profiles.library import PROFILE_DIRS_ENV, load_profile
from worker.profiles.matching import resolve
from worker.profiles.overrides import apply_overrides, find_overrides


def codes(issues) -> list[str]:
    return [i.code for i in issues]


@pytest.fixture(autouse=True)
def _shipped_profiles_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PROFILE_DIRS_ENV, raising=False)


@pytest.fixture
def skel():
    return make_humanoid(frames=0).rig.skeleton


def resolved(skel, data: dict, profile: str = "mixamo"):
    ov = parse_overrides(data, "hero.capfit.yaml")
    prof, notes = apply_overrides(load_profile(profile), ov)
    parts, issues = resolve(prof, skel)
    return {p.name: p for p in parts}, notes, issues


def test_change_options_of_a_part(skel) -> None:
    parts, notes, issues = resolved(skel, {"schema_version": 1, "parts": {
        "Head": {"offset": [0, 0.04, -0.01], "fixed_radius": 0.11},
        "LeftArm": {"radius_scale": 1.1, "membership": "dominant", "min_weight": 0.3,
                    "radius_mode": "percentile", "percentile": 80, "cover_fraction": 0.9}}})
    assert issues == []
    assert parts["Head"].offset == (0.0, 0.04, -0.01) and parts["Head"].fixed_radius == 0.11
    assert parts["Head"].radius_scale == 1.0
    arm = parts["LeftArm"]
    assert (arm.radius_scale, arm.membership, arm.min_weight, arm.radius_mode, arm.percentile,
            arm.cover_fraction) == (1.1, "dominant", 0.3, "percentile", 80.0, 0.9)
    assert parts["RightArm"].radius_scale == 1.0  # untouched parts keep the defaults
    assert codes(notes) == ["OVERRIDE_APPLIED", "OVERRIDE_APPLIED"]
    assert notes[0].pointer == "parts.Head" and notes[0].severity is Severity.INFO
    assert "fixed_radius=0.11" in notes[0].message and notes[0].file == "hero.capfit.yaml"


def test_override_keeps_profile_options_it_does_not_set(tmp_path: Path, skel) -> None:
    path = tmp_path / "tuned.csv"
    path.write_text("Part Name,HeadBone,TailBone,RadiusScale,RadiusMode\n"
                    "Head,mixamorig:Head,mixamorig:HeadTop_End,1.5,max\n")
    ov = parse_overrides({"schema_version": 1, "parts": {"Head": {"radius_scale": 0.9}}})
    prof, _ = apply_overrides(load_profile(path), ov)
    (head,), _ = resolve(prof, skel)
    assert head.radius_scale == 0.9 and head.radius_mode == "max"


def test_delete_part(skel) -> None:
    parts, notes, issues = resolved(skel, {"schema_version": 1, "parts": {
        "Chest": {"delete": True}, "Neck": {"delete": True}}})
    assert "Chest" not in parts and "Neck" not in parts
    # Neck is required for a Humanoid: deleting it on purpose is not reported as missing
    assert issues == []
    assert "deleted part Neck (a required part)" in notes[1].message


def test_delete_and_add_again_under_the_same_name(skel) -> None:
    parts, _, issues = resolved(skel, {"schema_version": 1,
                                       "parts": {"Neck": {"delete": True}},
                                       "add": {"Neck": {"head": "mixamorig:Spine2",
                                                        "tail": "mixamorig:Head"}}})
    assert issues == []
    assert parts["Neck"].head == skel.index("mixamorig:Spine2")


def test_add_part_with_options(skel) -> None:
    parts, notes, issues = resolved(skel, {"schema_version": 1, "add": {
        "LeftToe": {"head": "mixamorig:LeftToeBase", "tail": "mixamorig:LeftToe_End",
                    "radius_scale": 0.8, "offset": [0, 0, 0.01]}}})
    assert issues == []
    toe = parts["LeftToe"]
    assert (toe.head, toe.tail) == (skel.index("mixamorig:LeftToeBase"),
                                    skel.index("mixamorig:LeftToe_End"))
    assert toe.radius_scale == 0.8 and toe.offset == (0.0, 0.0, 0.01)
    assert list(parts)[-1] == "LeftToe"  # added parts come after the profile's
    assert notes[0].pointer == "add.LeftToe" and "added part LeftToe" in notes[0].message


def test_replace_the_bones_of_a_part(skel) -> None:
    """The seed's LeftHips typo fixed per asset: LeftUpLeg -> RightFoot becomes -> LeftLeg."""
    seed = load_profile(Path(__file__).parent / "data" / "profiles" / "seed_humanoid.csv")
    ov = parse_overrides({"schema_version": 1,
                            "parts": {"LeftHips": {"tail": "mixamorig:LeftLeg"}}}, "o.yaml")
    fixed, _ = apply_overrides(seed, ov)
    parts, issues = resolve(fixed, skel)
    assert codes(issues) == ["PROFILE_BONE_NAMESPACE"]  # only the Neck typo is left
    hips = next(p for p in parts if p.name == "LeftHips")
    assert (hips.head, hips.tail) == (skel.index("mixamorig:LeftUpLeg"),
                                      skel.index("mixamorig:LeftLeg"))


def test_unknown_part(skel) -> None:
    _, notes, issues = resolved(skel, {"schema_version": 1, "parts": {"LeftArmm": {
        "radius_scale": 2}}})
    assert codes(notes) == ["OVERRIDE_UNKNOWN_PART"]
    assert notes[0].pointer == "parts.LeftArmm" and notes[0].severity is Severity.ERROR
    assert notes[0].args["suggestions"].startswith("LeftArm")
    assert issues == []  # the profile itself still resolves


def test_unknown_bones_from_overrides(skel) -> None:
    _, _, issues = resolved(skel, {"schema_version": 1,
                                   "add": {"Tail": {"head": "mixamorig:Hips",
                                                    "tail": "mixamorig:Tail1"}},
                                   "parts": {"LeftHand": {"tail": "mixamorig:LeftHandMidle1"}}})
    assert codes(issues) == ["OVERRIDE_UNKNOWN_BONE", "OVERRIDE_UNKNOWN_BONE"]
    hand, tail = issues[0], issues[1]
    assert hand.pointer == "LeftHand (overrides)" and hand.file == "hero.capfit.yaml"
    assert hand.args["choices"][0] == "mixamorig:LeftHandMiddle1"
    assert tail.pointer == "Tail (overrides)" and tail.args["bone"] == "mixamorig:Tail1"


def test_profile_bone_of_a_partly_overridden_part_stays_a_profile_issue(tmp_path: Path,
                                                                          skel) -> None:
    path = tmp_path / "typo.csv"
    path.write_text("Part Name,HeadBone,TailBone\nArm,mixamorig:LeftArmm,mixamorig:LeftHand\n")
    ov = parse_overrides({"schema_version": 1, "parts": {"Arm": {"tail": "mixamorig:Nope"}}})
    prof, _ = apply_overrides(load_profile(path), ov)
    _, issues = resolve(prof, skel)
    assert codes(issues) == ["PROFILE_UNKNOWN_BONE", "OVERRIDE_UNKNOWN_BONE"]


def test_add_a_part_the_profile_has(skel) -> None:
    _, notes, _ = resolved(skel, {"schema_version": 1,
                                  "add": {"Head": {"head": "mixamorig:Head",
                                                   "tail": "mixamorig:Head"}}})
    assert codes(notes) == ["OVERRIDE_SYNTAX"]
    assert notes[0].pointer == "add.Head" and "parts.Head" in notes[0].message


# --------------------------------------------------------------------------------------------
# files, syntax
# --------------------------------------------------------------------------------------------

YAML_TEXT = """\
schema_version: 1
parts:
  LeftArm: {radius_scale: 1.1}
  Head:
    offset: [0, 0.04, 0]
  Chest: {delete: true}
add:
  LeftToe: {head: "mixamorig:LeftToeBase", tail: "mixamorig:LeftToe_End"}
"""


def test_yaml_and_json_give_the_same_overrides(tmp_path: Path) -> None:
    y = tmp_path / "hero.fbx.capfit.yaml"
    y.write_text(YAML_TEXT)
    j = tmp_path / "hero.fbx.capfit.json"
    j.write_text(json.dumps({"schema_version": 1,
                             "parts": {"LeftArm": {"radius_scale": 1.1},
                                       "Head": {"offset": [0, 0.04, 0]},
                                       "Chest": {"delete": True}},
                             "add": {"LeftToe": {"head": "mixamorig:LeftToeBase",
                                                 "tail": "mixamorig:LeftToe_End"}}}))
    from_yaml, from_json = load_overrides(y), load_overrides(j)
    assert from_yaml.model_dump() == from_json.model_dump()  # (their sources differ)
    assert from_yaml.source == str(y) and from_json.source == str(j)
    assert from_yaml.parts["Head"].offset == (0.0, 0.04, 0.0)


@pytest.mark.parametrize(("data", "pointer", "needle"), [
    ({"parts": {}}, "schema_version", "Field required"),
    ({"schema_version": 2}, "schema_version", "Input should be 1"),
    ({"schema_version": 1, "parts": {"LeftArm": {"radius_scale": -1}}},
     "parts.LeftArm.radius_scale", "greater than 0"),
    ({"schema_version": 1, "parts": {"LeftArm": {"radius": 0.1}}}, "parts.LeftArm.radius",
     "Extra inputs"),
    ({"schema_version": 1, "parts": {"LeftArm": {"offset": [0, 1]}}}, "parts.LeftArm.offset.2",
     "offset"),
    ({"schema_version": 1, "parts": {"LeftArm": {"delete": True, "radius_scale": 2}}},
     "parts.LeftArm", "cannot be combined"),
    ({"schema_version": 1, "add": {"Tail": {"head": "a"}}}, "add.Tail.tail", "Field required"),
    ({"schema_version": 1, "add": {"Tail": {"head": "a", "tail": "b",
                                            "membership": "most"}}},
     "add.Tail.membership", "membership"),
    ({"schema_version": 1, "colour": "red"}, "colour", "Extra inputs"),
])
def test_validation_errors_point_at_the_field(data: dict, pointer: str, needle: str) -> None:
    with pytest.raises(CapfitError) as err:
        parse_overrides(data, "x.yaml")
    assert err.value.code == "OVERRIDE_SYNTAX"
    assert err.value.issue.pointer == pointer
    assert err.value.issue.file == "x.yaml"
    assert needle in str(err.value)


@pytest.mark.parametrize(("name", "text", "pointer"), [
    ("a.capfit.yaml", "schema_version: 1\nparts:\n  Head: {offset: [0, 1\n", "line 4"),
    ("a.capfit.yaml", "schema_version: 1\nparts:\n  Head: {}\n  Head: {}\n", "line 4"),
    ("a.capfit.json", '{"schema_version": 1,\n "parts": {\n}\n', "line 4"),
    ("a.capfit.json", '{"schema_version": 1, "schema_version": 1}', ""),
    ("a.capfit.yaml", "- just\n- a list\n", ""),
    ("a.capfit.yaml", "", ""),
])
def test_parse_errors(tmp_path: Path, name: str, text: str, pointer: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CapfitError) as err:
        load_overrides(path)
    assert err.value.code == "OVERRIDE_SYNTAX"
    assert err.value.issue.pointer == pointer
    assert err.value.issue.file == str(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CapfitError) as err:
        load_overrides(tmp_path / "nope.capfit.yaml")
    assert err.value.code == "OVERRIDE_NOT_FOUND"


def test_find_overrides(tmp_path: Path) -> None:
    asset = tmp_path / "hero.fbx"
    asset.write_bytes(b"x")
    assert find_overrides(asset) is None
    by_stem = tmp_path / "hero.capfit.json"
    by_stem.write_text("{}")
    assert find_overrides(asset) == by_stem
    by_name = tmp_path / "hero.fbx.capfit.yml"
    by_name.write_text("{}")
    assert find_overrides(asset) == by_name  # the full file name is more specific
    (tmp_path / "hero.fbx.capfit.yaml").write_text("{}")
    assert find_overrides(asset) == tmp_path / "hero.fbx.capfit.yaml"
    assert find_overrides(tmp_path / "other.glb") is None


def test_a_profile_key_is_refused_with_the_reason(tmp_path: Path) -> None:
    """The overrides file never chooses the profile (issue 12, item 9): the key that once was
    in the schema, and chose nothing, is refused, saying where the profile is chosen."""
    path = tmp_path / "hero.fbx.capfit.yaml"
    path.write_text("schema_version: 1\nprofile: mixamo_monster\n")
    with pytest.raises(CapfitError) as err:
        load_overrides(path)
    assert err.value.code == "OVERRIDE_SYNTAX"
    assert "--profile" in err.value.issue.message
    assert "profile" not in overrides_schema()["properties"]


def test_schema_file_is_up_to_date() -> None:
    """schemas/overrides.schema.json is generated: run `python -m worker.contracts.overrides`."""
    assert SCHEMA_PATH.read_text(encoding="utf-8") == schema_text(), (
        "schemas/overrides.schema.json is stale: run `python -m worker.contracts.overrides`")


def test_schema_describes_the_model(tmp_path: Path) -> None:
    schema = json.loads(schema_text())
    assert schema["required"] == ["schema_version"]
    assert schema["properties"]["schema_version"]["const"] == 1
    assert schema["additionalProperties"] is False
    part = schema["$defs"]["PartOverride"]["properties"]
    assert {"offset", "fixed_radius", "radius_scale", "delete", "head", "tail"} <= set(part)
    written = write_schema(tmp_path / "s.json")
    assert written.read_text() == schema_text()


def test_a_fit_without_an_overrides_file_does_not_build_the_overrides_models(tmp_path: Path
                                                                               ) -> None:
    """The overrides' pydantic models are imported only for an asset that has overrides."""
    from worker.usd.skel import write_rig

    rig = tmp_path / "synth.usda"
    write_rig(make_humanoid().rig, rig)
    probe = ("import sys\nfrom worker.cli.program import main\ntry:\n    main(sys.argv[1:])\n"
             "except SystemExit as done:\n    assert done.code == 0, done.code\n"
             "print('worker.contracts.overrides' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", probe, "fit", str(rig), "-o",
                          str(tmp_path / "out"), "-q"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "False"
    (tmp_path / "synth.capfit.yaml").write_text("schema_version: 1\n")
    run = subprocess.run([sys.executable, "-c", probe, "fit", str(rig), "-o",
                          str(tmp_path / "out2"), "-q"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "True"
