"""A direct route from argv to a command body for plain, well-formed calls, without typer.

``capfit fit RIG -o OUT -q`` runs once per asset in batch pipelines; importing typer and
letting it read the arguments (it builds a pydantic ``TypeAdapter`` per parameter) costs more
CPU than a small fit's own steps. :func:`direct_call` reads such a call against the commands'
argument table (:mod:`worker.cli.direct_table`, generated from their typer annotations by
:mod:`worker.cli.fastpath`; a test fails when it drifts from them) and returns the call of the
command's typer-free body, or None for anything it does not recognise exactly: help, an
unknown, repeated or grouped option, ``--name=value``, a value that is not a plain number
where a number is wanted, a missing required option, shell completion, ``CAPFIT_DEBUG``.
Those calls go through typer as before, so every message, default and exit code stays
typer's.
"""

from __future__ import annotations

import importlib
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from worker.cli.direct_table import COMMANDS
from worker.config import debug_enabled

KINDS: dict[str, type] = {"Path": Path, "str": str, "int": int, "float": float, "bool": bool}
"""The table's names of the value types the direct route reads."""
_INT = re.compile(r"0|[1-9][0-9]{0,17}")
_FLOAT = re.compile(r"(0|[1-9][0-9]{0,17})(\.[0-9]{1,17})?")
_UNSET = object()


@dataclass(frozen=True)
class Param:
    """One parameter of a command as argv names it."""

    name: str
    kind: type
    is_argument: bool
    decls: tuple[str, ...]
    required: bool
    default: Any = None


def params_of(command: str) -> list[Param]:
    """The parameters of ``command`` from the argument table."""
    _, rows = COMMANDS[command]
    return [Param(name, KINDS[kind], is_argument, tuple(decls), required, default)
            for name, kind, is_argument, decls, required, default in rows]


def _convert(kind: type, raw: str) -> Any:
    """``raw`` as typer would give it to the command, or _UNSET when typer should decide."""
    if raw == "" or raw.startswith("-"):
        return _UNSET
    if kind is Path:
        return Path(raw)
    if kind is str:
        return raw
    if kind is int:
        return int(raw) if _INT.fullmatch(raw) else _UNSET
    if kind is float:
        return float(raw) if _FLOAT.fullmatch(raw) else _UNSET
    return _UNSET


def parse(args: Sequence[str], params: Sequence[Param]) -> dict[str, Any] | None:
    """The keyword arguments typer would call the command with for ``args``, or None.

    Parameters
    ----------
    args : sequence of str
        The command's own arguments (after the command name).
    params : sequence of Param
        The command's parameters (:func:`params_of`).
    """
    positional = [p for p in params if p.is_argument]
    by_decl = {d: p for p in params if not p.is_argument for d in p.decls}
    values: dict[str, Any] = {}
    index = taken = 0
    while index < len(args):
        token = args[index]
        if token.startswith("-"):
            param = by_decl.get(token)
            if param is None or param.name in values:
                return None  # --help, --name=value, -qv, an unknown or repeated option
            if param.kind is bool:
                values[param.name] = True
                index += 1
                continue
            if index + 1 >= len(args):
                return None
            value = _convert(param.kind, args[index + 1])
            index += 2
        else:
            if taken >= len(positional):
                return None
            param = positional[taken]
            value = _convert(param.kind, token)
            index += 1
            taken += 1
        if value is _UNSET:
            return None
        values[param.name] = value
    for param in params:
        if param.name not in values:
            if param.required:
                return None  # typer names the missing parameter
            values[param.name] = param.default
    return values


def direct_call(argv: Sequence[str], prog_name: str = "capfit") -> Callable[[], int] | None:
    """The call ``argv`` asks for when it is a table command read plainly, else None.

    Parameters
    ----------
    argv : sequence of str
        The arguments after the program name: ``["fit", "rig.fbx", "-o", "out", "-q"]``.
    prog_name : str
        The program's name; shell completion (``_CAPFIT_COMPLETE``) is typer's.

    Returns
    -------
    callable or None
        Runs the command's body (:mod:`worker.cli.fit_run`) and returns its exit status.
    """
    if not argv or argv[0] not in COMMANDS or debug_enabled() \
            or f"_{prog_name.upper().replace('-', '_')}_COMPLETE" in os.environ:
        return None
    kwargs = parse(argv[1:], params_of(argv[0]))
    if kwargs is None:
        return None
    module, name = COMMANDS[argv[0]][0].split(":")
    body: Callable[..., int] = getattr(importlib.import_module(module), name)
    return lambda: body(**kwargs)
