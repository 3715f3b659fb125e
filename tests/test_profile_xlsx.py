"""Excel profiles for planners: template, read as a profile, export to CSV, bad cells."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from openpyxl import Workbook, load_workbook

from worker.core.synthetic import make_humanoid
from worker.issues import CapfitError
from worker.pipeline.fit import FitRequest, fit_asset
from worker.profiles.csv_io import parse_profile, profile_to_csv
from worker.profiles.library import load_profile, load_types
from worker.profiles.matching import resolve
from worker.profiles.model import PartRow
from worker.profiles.xlsx import read_xlsx_profile, write_template
from worker.usd.skel import write_rig


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rig") / "synth.usda"
    write_rig(make_humanoid().rig, path)
    return path


def capfit(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "worker", *args], capture_output=True,
                          text=True, timeout=300)


def test_template_sheets_and_dropdowns(rig_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "profile.xlsx"
    done = capfit("profiles", "template", "--rig", str(rig_file), "--type", "Humanoid", "-o",
                  str(out))
    assert done.returncode == 0, done.stderr
    assert "pre-filled from 'mixamo'" in done.stdout
    book = load_workbook(out)
    assert book.sheetnames == ["Editor", "Bones", "Profile"]
    editor, bones, types = book["Editor"], book["Bones"], book["Profile"]
    assert [c.value for c in editor[1]][:6] == ["Part Name", "HeadBone", "TailBone", None,
                                               "Type:", "Humanoid"]
    rig = make_humanoid().rig
    assert [r[0] for r in bones.iter_rows(min_row=2, values_only=True)] == rig.skeleton.names
    validation = editor.data_validations.dataValidation[0]
    assert validation.type == "list"
    assert validation.formula1 == f"=Bones!$A$2:$A${rig.skeleton.joint_count + 1}"
    assert str(validation.sqref) == "B2:C200"
    required = load_types()
    assert [c.value for c in types[1]] == list(required)
    parts = [r[0] for r in editor.iter_rows(min_row=2, values_only=True) if r[0]]
    assert set(required["Humanoid"]) <= set(parts)
    heads = {r[0]: r[1] for r in editor.iter_rows(min_row=2, values_only=True) if r[0]}
    assert heads["LeftArm"] == "mixamorig:LeftArm"  # the rig's own joint name (drop-down value)


def test_round_trip_xlsx_csv_and_fit(rig_file: Path, tmp_path: Path) -> None:
    xlsx = tmp_path / "planner.xlsx"
    assert capfit("profiles", "template", "--rig", str(rig_file), "--type", "Humanoid",
                  "-o", str(xlsx)).returncode == 0
    # A planner edits it: a radius scale and a ragdoll joint limit on one part.
    book = load_workbook(xlsx)
    editor = book["Editor"]
    editor["G1"], editor["H1"], editor["I1"] = "RadiusScale", "Joint", "ConeLimit"
    row = next(r for r in range(2, editor.max_row + 1) if editor.cell(r, 1).value == "Neck")
    editor.cell(row, 7).value = 1.25
    editor.cell(row, 8).value = "Spherical"
    editor.cell(row, 9).value = 30
    book.save(xlsx)

    from_xlsx = load_profile(xlsx)
    assert from_xlsx.type == "Humanoid" and not from_xlsx.issues
    neck = from_xlsx.part("Neck")
    assert neck is not None
    assert neck.options == {"radius_scale": 1.25, "joint": "spherical", "cone_limit": 30.0}
    csv_path = tmp_path / "planner.csv"
    done = capfit("profiles", "export", str(xlsx), "-o", str(csv_path))
    assert done.returncode == 0, done.stderr
    from_csv = parse_profile(csv_path.read_text(), "planner", str(csv_path), types=load_types())
    strip = [(p.name, p.head, p.tail, p.options) for p in from_xlsx.parts]
    assert [(p.name, p.head, p.tail, p.options) for p in from_csv.parts] == strip
    assert from_csv.type == from_xlsx.type
    assert profile_to_csv(from_csv) == csv_path.read_text()
    # --profile planner.xlsx fits like the same rows from the CSV.
    a = fit_asset(FitRequest(input_path=rig_file, output_dir=tmp_path / "a", profile=str(xlsx),
                             previews=False, find_overrides=False))
    b = fit_asset(FitRequest(input_path=rig_file, output_dir=tmp_path / "b",
                             profile=str(csv_path), previews=False, find_overrides=False))
    assert a.ok and b.ok
    assert [(f.part, f.radius, f.spine_length) for f in a.fits] == \
        [(f.part, f.radius, f.spine_length) for f in b.fits]
    skel = make_humanoid().rig.skeleton
    specs = {s.name: s for s in resolve(from_xlsx, skel)[0]}
    assert specs["Neck"].radius_scale == 1.25 and specs["Neck"].cone_limit == 30.0


def _book(path: Path, rows: list[list[object]], sheet: str = "Editor") -> Path:
    book = Workbook()
    ws = book.active
    ws.title = sheet
    for row in rows:
        ws.append(row)
    book.save(path)
    return path


def test_bad_cells_are_reported_by_sheet_row_and_column(tmp_path: Path) -> None:
    path = _book(tmp_path / "bad.xlsx", [
        ["Part Name", "HeadBone", "TailBone", "RadiusScale", "Type:", "Humanoid"],
        ["Head", "Neck", "Head", 1.0],
        ["Spine", "Spine", None],           # no tail -> C3
        ["Hips", "Hips", "Spine", "big"],   # not a number -> D4
        [None, "Hips", "Spine"],            # bones without a part -> A5
    ])
    profile = read_xlsx_profile(path, load_types())
    pointers = {i.pointer for i in profile.issues if i.code == "PROFILE_SYNTAX"}
    assert {"Editor!C3", "Editor!D4", "Editor!A5"} <= pointers
    assert [p.name for p in profile.parts] == ["Head"]
    missing = [i for i in profile.issues if i.code == "PROFILE_MISSING_REQUIRED_PART"]
    assert not missing  # (reported at resolution, not while reading)


def test_unreadable_cells_and_files(tmp_path: Path) -> None:
    path = _book(tmp_path / "err.xlsx", [["Part Name", "HeadBone", "TailBone"],
                                         ["Head", "#REF!", "Head"]], sheet="Sheet1")
    with pytest.raises(CapfitError) as err:
        read_xlsx_profile(path, load_types())
    assert err.value.code == "PROFILE_SYNTAX" and err.value.issue.pointer == "Sheet1!B2"
    header = _book(tmp_path / "header.xlsx", [["Name", "Head", "Tail"], ["A", "B", "C"]])
    with pytest.raises(CapfitError) as err:
        read_xlsx_profile(header, load_types())
    assert err.value.code == "PROFILE_SYNTAX" and err.value.issue.pointer.startswith("Editor!")
    fake = tmp_path / "fake.xlsx"
    fake.write_text("Part Name,HeadBone,TailBone\n")
    with pytest.raises(CapfitError) as err:
        load_profile(fake)
    assert err.value.code == "PROFILE_SYNTAX" and "not a readable .xlsx" in str(err.value)


def test_template_without_a_matching_profile_has_empty_required_rows(tmp_path: Path) -> None:
    rig = make_humanoid().rig
    types = {"Robot": ("Torso", "Head")}
    out = write_template(tmp_path / "robot.xlsx", rig, "Robot", types,
                         [PartRow("Antenna", "mixamorig:Head", "mixamorig:HeadTop_End")])
    rows = list(load_workbook(out)["Editor"].iter_rows(min_row=2, values_only=True))
    assert [r[:3] for r in rows] == [("Antenna", "mixamorig:Head", "mixamorig:HeadTop_End"),
                                     ("Torso", None, None), ("Head", None, None)]
    profile = read_xlsx_profile(out, types)
    assert profile.type == "Robot" and profile.required == ("Torso", "Head")
    # The two rows without bones are PROFILE_SYNTAX at their (empty) HeadBone cells.
    assert sorted(i.pointer for i in profile.issues) == ["Editor!B3", "Editor!B4"]


def test_unknown_type_is_coded(rig_file: Path, tmp_path: Path) -> None:
    done = capfit("profiles", "template", "--rig", str(rig_file), "--type", "Dragon", "-o",
                  str(tmp_path / "x.xlsx"))
    assert done.returncode == 1 and done.stderr.startswith("PROFILE_UNKNOWN_TYPE")
    assert not (tmp_path / "x.xlsx").exists()
