"""Issue lines on stderr: written directly where rich would write them unchanged, by rich
everywhere else; either way the bytes are rich's."""

from __future__ import annotations

import io
import sys

import pytest
from rich.console import Console

from worker.cli import reporting
from worker.issues import Issue, issue

DETAILS = [
    "plain text, a 'mixamorig:Hips' bone and a path /a/b.fbx",
    "a\ttab",
    "emoji codes :smile: and :red_heart:",
    "a bone named Hips:Spine:Chest",
    "control \x07 bell, \r carriage return, \x0c form feed",
    "wide ☃ 漢字 characters and [bold]markup[/bold]",
]


def _rich_line(item: Issue, style: str) -> str:
    buffer = io.StringIO()
    Console(file=buffer, highlight=False, soft_wrap=True).print(item.line(), style=style,
                                                                 markup=False)
    return buffer.getvalue()


@pytest.mark.parametrize("detail", DETAILS)
def test_issue_lines_are_the_bytes_rich_writes(detail: str, capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("FORCE_COLOR", "TTY_COMPATIBLE"):
        monkeypatch.delenv(name, raising=False)
    items = [issue("JOB_INTERNAL", detail=detail),
             issue("QA_LOW_COVERAGE", "part X", part="X", inside="25%", minimum="40%")]
    reporting.print_issues(items)
    expected = _rich_line(items[0], "bold red") + _rich_line(items[1], "yellow")
    assert capsys.readouterr().err == expected


def test_a_line_rich_would_change_goes_through_rich(monkeypatch: pytest.MonkeyPatch) -> None:
    assert reporting._rich_writes_as_is("QA_LOW_COVERAGE: part 'LeftHand': only 25%")
    for line in ("a\tb", "x :smile: y", "a\rb", "Hips:Spine:Chest"):
        assert not reporting._rich_writes_as_is(line), line


def test_terminals_are_rich_s(monkeypatch: pytest.MonkeyPatch) -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    for name in ("FORCE_COLOR", "TTY_COMPATIBLE"):
        monkeypatch.delenv(name, raising=False)
    assert reporting._is_terminal(Tty()) and not reporting._is_terminal(io.StringIO())
    monkeypatch.setenv("FORCE_COLOR", "1")
    assert reporting._is_terminal(io.StringIO())
    monkeypatch.setenv("TTY_COMPATIBLE", "0")
    assert not reporting._is_terminal(Tty())
    for stream in (Tty(), io.StringIO()):  # the same answers as rich's own rule
        for env in ({}, {"FORCE_COLOR": ""}, {"FORCE_COLOR": "1"}, {"TTY_COMPATIBLE": "1"}):
            for name in ("FORCE_COLOR", "TTY_COMPATIBLE"):
                monkeypatch.delenv(name, raising=False)
            for key, value in env.items():
                monkeypatch.setenv(key, value)
            assert reporting._is_terminal(stream) == Console(file=stream).is_terminal, env
    assert sys.stderr is not None


def test_a_plain_line_to_a_file_does_not_need_rich(capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    class NoConsole:
        def print(self, *args: object, **kwargs: object) -> None:
            raise AssertionError("rich was asked to write a line it writes unchanged")

    for name in ("FORCE_COLOR", "TTY_COMPATIBLE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(reporting, "err_console", NoConsole())
    reporting.print_issues([issue("JOB_INTERNAL", detail=DETAILS[0])])
    assert capsys.readouterr().err.startswith("JOB_INTERNAL: ")
