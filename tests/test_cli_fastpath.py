"""The direct argv route of ``capfit fit`` / ``convert``: the same call typer would make, or none."""

from __future__ import annotations

import functools
import inspect
from pathlib import Path
from typing import Annotated, Any

import pytest
import typer
from typer.testing import CliRunner

from worker.cli import direct_table
from worker.cli.direct import direct_call, params_of, parse
from worker.cli.fastpath import TABLE_PATH, read_params, render_table
from worker.cli.fit import convert, fit
from worker.cli.fit_run import convert_command, fit_command
from worker.cli.program import main

PLAIN_CALLS = [
    ["rig.fbx", "-o", "out"],
    ["rig.fbx", "-o", "out", "-q"],
    ["-o", "out", "rig.glb", "-q", "-v"],
    ["rig.fbx", "--output", "out", "--profile", "seed_humanoid", "--bake", "--clip", "Walk"],
    ["rig.fbx", "-o", "out", "--physics", "ragdoll", "-k", "8", "--membership", "seed"],
    ["rig.fbx", "-o", "out", "--overrides", "o.yaml", "--max-file-bytes", "1000",
     "--max-vertices", "0", "--max-joints", "64", "--max-animation-samples", "2000000"],
    ["rig.fbx", "-o", "out", "--load-seconds", "2.5", "--load-memory-bytes", "268435456"],
    ["rig.fbx", "-o", "out", "--load-seconds", "30", "--physics", "bogus"],
    ["a b/rig.fbx", "-o", "dir with spaces", "--profile", "auto-bones"],
]

# Calls typer must read itself: help, errors, spellings the direct route leaves alone.
TYPER_CALLS = [
    [], ["--help"], ["rig.fbx", "--help"], ["rig.fbx"], ["-o", "out"],
    ["rig.fbx", "-o", "out", "extra"], ["rig.fbx", "-o"], ["rig.fbx", "-o", "out", "-qv"],
    ["rig.fbx", "--output=out"], ["rig.fbx", "-o", "out", "-k", "x"],
    ["rig.fbx", "-o", "out", "-k", "4.0"], ["rig.fbx", "-o", "out", "-k", "-1"],
    ["rig.fbx", "-o", "out", "-k", "007"], ["rig.fbx", "-o", "out", "--load-seconds", "1e3"],
    ["rig.fbx", "-o", "out", "-q", "-q"], ["rig.fbx", "-o", "out", "--no-quiet"],
    ["rig.fbx", "-o", "out", "--unknown"], ["rig.fbx", "-o", "", "-q"], ["-", "-o", "out"],
    ["rig.fbx", "-o", "out", "--"], ["rig.fbx", "-o", "-q"],
]


def typer_kwargs(command: Any, args: list[str]) -> dict[str, Any] | None:
    """What typer calls ``command`` with for ``args`` (None: it does not call it)."""
    seen: list[dict[str, Any]] = []

    @functools.wraps(command)
    def capture(**kwargs: Any) -> None:
        seen.append(kwargs)

    app = typer.Typer()
    app.command()(capture)
    app.command("other")(lambda: None)  # a group, as capfit is: the command is named
    CliRunner().invoke(app, [command.__name__, *args])
    return seen[0] if seen else None


@pytest.mark.parametrize("args", PLAIN_CALLS, ids=" ".join)
def test_direct_route_calls_fit_as_typer_does(args: list[str]) -> None:
    direct = parse(args, params_of("fit"))
    assert direct is not None
    expected = typer_kwargs(fit, args)
    assert direct == expected
    assert {k: type(v) for k, v in direct.items()} == {k: type(v) for k, v in expected.items()}


@pytest.mark.parametrize("args", TYPER_CALLS, ids=" ".join)
def test_anything_else_is_left_to_typer(args: list[str]) -> None:
    assert parse(args, params_of("fit")) is None


def test_convert_reads_the_same(tmp_path: Path) -> None:
    args = ["rig.glb", "-o", "x.usda", "--clip", "Run", "-v"]
    assert parse(args, params_of("convert")) == typer_kwargs(convert, args)


def test_the_committed_table_is_the_annotations() -> None:
    """worker/cli/direct_table.py is what the typer annotations give (rewrite it with
    ``python -m worker.cli.fastpath``), and each body takes exactly its command's parameters."""
    assert TABLE_PATH.read_text(encoding="utf-8") == render_table(), \
        "worker/cli/direct_table.py is stale: run `python -m worker.cli.fastpath`"
    for command, body in (("fit", fit_command), ("convert", convert_command)):
        assert direct_table.COMMANDS[command][0] == f"worker.cli.fit_run:{body.__name__}"
        names = [p.name for p in params_of(command)]
        assert list(inspect.signature(body).parameters) == names


def test_the_table_refuses_what_the_route_cannot_read() -> None:
    def defaulted(out: Annotated[Path, typer.Option("-o")] = Path("x")) -> None: ...

    assert read_params(defaulted) is None  # only literal defaults go in the table


def test_debug_and_completion_go_through_typer(monkeypatch: pytest.MonkeyPatch) -> None:
    argv = ["fit", "rig.fbx", "-o", "out"]
    assert direct_call(argv) is not None
    assert direct_call(["profiles", "list"]) is None
    monkeypatch.setenv("CAPFIT_DEBUG", "1")
    assert direct_call(argv) is None
    monkeypatch.delenv("CAPFIT_DEBUG")
    monkeypatch.setenv("_CAPFIT_COMPLETE", "bash_complete")
    assert direct_call(argv) is None


def test_a_command_with_a_checked_option_is_not_read(tmp_path: Path) -> None:
    def checked(path: Annotated[Path, typer.Option("--path", exists=True)]) -> None: ...

    def ranged(n: Annotated[int, typer.Option("-n", min=1)] = 1) -> None: ...

    assert read_params(checked) is None
    assert read_params(ranged) is None


def test_main_exit_codes_are_the_commands(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["fit", str(tmp_path / "none.fbx"), "-o", str(tmp_path), "-q"])
    assert done.value.code == 1
    assert capsys.readouterr().err.startswith("IMPORT_FILE_NOT_FOUND")
    with pytest.raises(SystemExit) as done:
        main(["fit", str(tmp_path / "none.fbx"), "-o", str(tmp_path), "--physics", "x"])
    assert done.value.code == 2


def test_a_plain_fit_loads_no_console_queue_or_http_module(tmp_path: Path) -> None:
    """The direct route keeps ``capfit fit -q`` light: no rich (nothing to print), no click
    (typer's argument handling), no Celery, Redis, FastAPI or HTTP client (queue commands)."""
    import subprocess
    import sys

    from worker.core.synthetic import make_humanoid
    from worker.usd.skel import write_rig

    rig = tmp_path / "synth.usda"
    write_rig(make_humanoid(frames=3).rig, rig)
    code = ("import sys\nfrom worker.cli.program import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as done:\n    code = done.code\n"
            "print(code, *sorted(sys.modules))")
    done = subprocess.run([sys.executable, "-c", code, "fit", str(rig), "-o",
                           str(tmp_path / "out"), "-q"], capture_output=True, text=True,
                          timeout=120)
    status, *loaded = done.stdout.split()
    assert status == "0", done.stderr
    assert (tmp_path / "out" / "synth" / "report.json").is_file()
    packages = {name.split(".")[0] for name in loaded}
    assert not {"rich", "click", "celery", "kombu", "redis", "fastapi", "uvicorn"} & packages
    assert "http.client" not in loaded
