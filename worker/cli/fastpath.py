"""The direct route's argument table (:mod:`worker.cli.direct_table`), read from the
commands' own typer annotations: the same names, defaults and types, so the interface has one
definition. ``python -m worker.cli.fastpath`` rewrites the table; a test fails when the
committed table differs from what this module reads.

Only parameters whose reading the direct route can reproduce exactly are accepted: a plain
option or argument of a path, text, integer, number or flag type, without callbacks,
environment variables, ranges or checks. A command with any other parameter is refused (it
would stay typer's alone).
"""

from __future__ import annotations

import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from typer.models import ArgumentInfo, OptionInfo
from typer.utils import get_params_from_function

from worker.cli.direct import KINDS

# ParameterInfo attributes that change nothing about how a value is read from argv.
_PRESENTATION = {"param_decls", "help", "default", "rich_help_panel", "show_default", "metavar",
                 "show_choices", "show_envvar", "hidden"}
_KIND_NAMES = {kind: name for name, kind in KINDS.items()}
_LITERALS = (type(None), str, int, float, bool)

Row = tuple[str, str, bool, tuple[str, ...], bool, Any]
"""(name, kind name, is an argument, option spellings, required, default): one table row."""


def _unoptional(hint: Any) -> Any:
    """``X | None`` -> ``X``; anything else unchanged."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return hint


def read_params(function: Callable[..., Any]) -> list[Row] | None:
    """The command's parameters as typer reads them (``typer.utils.get_params_from_function``),
    or None when one is of a kind the direct route does not read."""
    found: list[Row] = []
    for name, meta in get_params_from_function(function).items():
        info = meta.default
        if not isinstance(info, (OptionInfo, ArgumentInfo)):
            return None
        plain = type(info)()
        if any(value != getattr(plain, key) for key, value in vars(info).items()
               if key not in _PRESENTATION):
            return None  # a callback, envvar, parser, range, prompt, path check...
        kind = _unoptional(meta.annotation)
        if kind not in _KIND_NAMES:
            return None
        required = info.default is ...
        default = None if required else info.default
        if type(default) not in _LITERALS:
            return None  # the table holds literals only
        is_argument = isinstance(info, ArgumentInfo)
        decls = tuple(info.param_decls or ())
        if not is_argument and (not decls or any("/" in d or not d.startswith("-")
                                                 for d in decls)):
            return None
        if kind is bool and (is_argument or default is not False):
            return None
        found.append((name, _KIND_NAMES[kind], is_argument, decls, required, default))
    return found


def direct_commands() -> dict[str, tuple[Callable[..., Any], str]]:
    """Command name -> (its typer function, its typer-free body as ``module:function``)."""
    # typer commands: imported where they are read, as the table's users never import them
    from worker.cli.fit import convert, fit

    return {"fit": (fit, "worker.cli.fit_run:fit_command"),
            "convert": (convert, "worker.cli.fit_run:convert_command")}


TABLE_PATH = Path(__file__).with_name("direct_table.py")


def render_table() -> str:
    """The text of :mod:`worker.cli.direct_table` for the commands' current annotations."""
    lines = ['"""The direct route\'s argument table (:mod:`worker.cli.direct`): generated from the',
             "commands' typer annotations by ``python -m worker.cli.fastpath``; do not edit.",
             '"""', "", "from typing import Any", "",
             "COMMANDS: dict[str, tuple[str, tuple[tuple[Any, ...], ...]]] = {"]
    for command, (function, body) in direct_commands().items():
        rows = read_params(function)
        if rows is None:
            raise ValueError(f"capfit {command}: a parameter the direct route cannot read")
        lines.append(f"    {command!r}: ({body!r}, (")
        lines += [f"        {row!r}," for row in rows]
        lines.append("    )),")
    lines.append("}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    TABLE_PATH.write_text(render_table(), encoding="utf-8")
    print(f"wrote {TABLE_PATH}", file=sys.stderr)


