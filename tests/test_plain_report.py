"""report.json is written from plain data conformed to the committed schema
(:mod:`worker.contracts.plain`): the same payload the pydantic model gives, and no pydantic in a
plain ``capfit fit`` process."""

from __future__ import annotations

import enum
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.support import shared_rig
from worker.contracts import plain
from worker.contracts.plain import conform, dumps, schema
from worker.contracts.report import FitReport
from worker.core.synthetic import make_humanoid
from worker.pipeline.fit import FitRequest, fit_asset
from worker.usd.skel import write_rig

REPORT = "fit_report.schema.json"


def _issue(**changes: Any) -> dict[str, Any]:
    return {"code": "FIT_X", "severity": "warning", "message": "m", **changes}


def _conform_node(value: Any, node: dict[str, Any], where: str) -> Any:
    """``value`` through one node of the report schema, refusals placed under ``where``."""
    convert = plain._Compiler(schema(REPORT)).compile(node)
    try:
        return convert(value)
    except plain._Refused as err:
        err.path.append(where)
        raise ValueError(err.text()) from None


def _conform_issue(value: Any) -> Any:
    """One ``IssueModel`` through the report schema (its ``$defs`` entry)."""
    return _conform_node(value, schema(REPORT)["$defs"]["IssueModel"], "issues/0")


def test_fields_come_in_the_models_order_with_literal_defaults_filled_in() -> None:
    out = _conform_issue({"file": "a.fbx", **_issue()})
    assert list(out) == ["code", "severity", "message", "pointer", "file"]
    assert out == {"code": "FIT_X", "severity": "warning", "message": "m", "pointer": "",
                   "file": "a.fbx"}


@pytest.mark.parametrize(("value", "message"), [
    (_issue(extra=1), "issues/0: unknown field(s) extra"),
    ({"code": "FIT_X", "message": "m"}, "issues/0/severity: missing"),
    (_issue(severity="fatal"), "issues/0/severity: 'fatal' is not one of"),
    (_issue(message=3), "issues/0/message: 3 is not a string"),
    ([], "issues/0: list is not an object"),
])
def test_a_payload_the_model_would_refuse_is_refused_with_its_place(value: Any,
                                                                    message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        _conform_issue(value)


def test_values_become_the_json_values_the_model_writes() -> None:
    class Colour(enum.Enum):
        RED = "warning"

    document = schema(REPORT)

    def one(value: Any, node: dict[str, Any]) -> Any:
        return _conform_node(value, node, "x")

    assert one(np.float32(0.5), {"type": "number"}) == 0.5
    assert type(one(np.float64(2.0), {"type": "number"})) is float
    assert type(one(3, {"type": "number"})) is float
    assert one(float("inf"), {"type": "number"}) is None  # pydantic writes null
    assert one(np.int64(7), {"type": "integer"}) == 7 and type(one(np.int64(7),
                                                                 {"type": "integer"})) is int
    assert one(4.0, {"type": "integer"}) == 4
    assert one(np.bool_(True), {"type": "boolean"}) is True
    assert one(Colour.RED, {"enum": ["warning"], "type": "string"}) == "warning"
    center = document["$defs"]["ColliderReport"]["properties"]["center"]
    assert one((1, 2.5, np.float64(3)), center) == [1.0, 2.5, 3.0]
    for bad, node in [(True, {"type": "number"}), ("1", {"type": "number"}),
                      (1.5, {"type": "integer"}), (True, {"type": "integer"}),
                      (1, {"type": "boolean"}), ((1.0, 2.0), center),
                      ("a", {"type": "string", "format": "email"}),
                      (1, {"oneOf": []})]:
        with pytest.raises(ValueError, match=r"^x: "):
            one(bad, node)


def test_a_refusal_names_the_place_in_the_payload(tmp_path: Path) -> None:
    data = {"code": "X", "severity": "info", "message": "m"}
    issues = schema(REPORT)["properties"]["issues"]
    with pytest.raises(ValueError, match=r"^issues/2/severity: 'bad' is not one of"):
        _conform_node([data, data, {**data, "severity": "bad"}], issues, "issues")
    with pytest.raises(ValueError, match=r"^capfit_version: missing"):
        conform({}, REPORT)


def test_dumps_writes_what_json_dumps_indent_2_writes() -> None:
    payload = {"a": [], "b": {}, "c": [{"d": None, "e": [1.5, -0.0, 1e-05, 10 ** 20, False]}],
               "t": (1, "x", (2.5,)), "n": 7,
               "é\u2603": "tab\there \"q\" \\ \x01 ☃", "f": True, "g": [[], [{}]]}
    assert dumps(payload) == json.dumps(payload, indent=2, ensure_ascii=False)
    with pytest.raises(ValueError):
        dumps({"x": float("nan")})


def _check_written_report(result: Any, folder: Path) -> None:
    data = result.report_data
    text = (folder / "report.json").read_text(encoding="utf-8")
    assert json.loads(text) == data
    model = FitReport.model_validate_json(text)
    # The model's own JSON payload: the same values, the same field order everywhere.
    assert json.dumps(model.model_dump(mode="json")) == json.dumps(data)
    assert result.report == model
    assert text == dumps(data) + "\n"
    assert dumps(data) == json.dumps(data, indent=2, ensure_ascii=False)
    assert conform(data, REPORT) == data  # already complete: conforming changes nothing


@pytest.mark.parametrize("physics", ["kinematic", "ragdoll"])
def test_the_written_report_is_the_models_payload(tmp_path: Path, physics: str) -> None:
    synthetic = make_humanoid(bind_differs_from_rest=True, frames=12)
    source = tmp_path / "synth.usda"
    write_rig(synthetic.rig, source)
    folder = tmp_path / "out" / "synth"
    result = fit_asset(FitRequest(input_path=source, output_dir=folder, bake=True,
                                  physics=physics))
    assert result.report_data["qa"] is not None and result.report_data["outputs"]["previews"]
    assert result.report_data["outputs"]["baked_layers"]
    _check_written_report(result, folder)


@pytest.mark.parametrize("name", ["mixamo_ybot.fbx", "quaternius_AnimatedHuman.fbx",
                                  "mixamo_Michelle.glb"])
def test_the_written_report_is_the_models_payload_on_shared_rigs(tmp_path: Path,
                                                                 name: str) -> None:
    source = shared_rig(name)
    folder = tmp_path / source.stem
    result = fit_asset(FitRequest(input_path=source, output_dir=folder))
    assert result.report_data["issues"]  # these rigs have warnings: issue blocks are checked
    _check_written_report(result, folder)


def test_a_plain_capfit_fit_imports_no_pydantic(tmp_path: Path) -> None:
    synthetic = make_humanoid(frames=6)
    source = tmp_path / "synth.usda"
    write_rig(synthetic.rig, source)
    env = {k: v for k, v in os.environ.items() if k != "CAPFIT_DEBUG"}
    run = subprocess.run([sys.executable, "-X", "importtime", "-m", "worker", "fit",
                          str(source), "-o", str(tmp_path / "out"), "-q"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    imported = [line.rsplit("|", 1)[-1].strip() for line in run.stderr.splitlines()
                if line.startswith("import time:")]
    assert "numpy" in imported and "pxr.Usd" in imported  # the listing is real
    assert not [m for m in imported if m.split(".")[0] == "pydantic"]
    assert json.loads((tmp_path / "out" / "synth" / "report.json").read_text())["ok"]
