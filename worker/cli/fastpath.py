"""A direct route from argv to a command function for plain, well-formed calls.

``capfit fit RIG -o OUT -q`` runs once per asset in batch pipelines, and typer's argument
handling builds one pydantic ``TypeAdapter`` for every parameter of the command, given or not,
before the command runs: about 0.13 s of CPU per process for ``fit``'s 16 parameters, more
than the fit itself. :func:`direct_call` reads such a call from the command's own typer
annotations (the same names, defaults and types, so there is one definition of the
interface) and returns the call to make, or None for anything it does not recognise exactly:
help, an unknown, repeated or grouped option, ``--name=value``, a value that is not a plain
number where a number is wanted, a missing required option, shell completion,
``CAPFIT_DEBUG``. Those calls go through typer as before, so every message, default and exit
code stays typer's.
"""

from __future__ import annotations

import os
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from typer.models import ArgumentInfo, OptionInfo
from typer.utils import get_params_from_function

from worker.config import debug_enabled

# ParameterInfo attributes that change nothing about how a value is read from argv.
_PRESENTATION = {"param_decls", "help", "default", "rich_help_panel", "show_default", "metavar",
                 "show_choices", "show_envvar", "hidden"}
_KINDS = (Path, str, int, float, bool)
_INT = re.compile(r"0|[1-9][0-9]{0,17}")
_FLOAT = re.compile(r"(0|[1-9][0-9]{0,17})(\.[0-9]{1,17})?")
_UNSET = object()


@dataclass(frozen=True)
class _Param:
    """One parameter of a command as argv names it."""

    name: str
    kind: type
    is_argument: bool
    decls: tuple[str, ...]
    default: Any  # _UNSET when required


def _unoptional(hint: Any) -> Any:
    """``X | None`` -> ``X``; anything else unchanged."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return hint


def _read_params(function: Callable[..., Any]) -> list[_Param] | None:
    """The command's parameters as typer reads them (``typer.utils.get_params_from_function``),
    or None when one is of a kind this route does not read."""
    found: list[_Param] = []
    for name, meta in get_params_from_function(function).items():
        info = meta.default
        if not isinstance(info, (OptionInfo, ArgumentInfo)):
            return None
        plain = type(info)()
        if any(value != getattr(plain, key) for key, value in vars(info).items()
               if key not in _PRESENTATION):
            return None  # a callback, envvar, parser, range, prompt, path check...
        kind = _unoptional(meta.annotation)
        if kind not in _KINDS:
            return None
        default = _UNSET if info.default is ... else info.default
        is_argument = isinstance(info, ArgumentInfo)
        decls = tuple(info.param_decls or ())
        if not is_argument and (not decls or any("/" in d or not d.startswith("-")
                                                 for d in decls)):
            return None
        if kind is bool and (is_argument or default is not False):
            return None
        found.append(_Param(name, kind, is_argument, decls, default))
    return found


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


def parse(args: Sequence[str], function: Callable[..., Any]) -> dict[str, Any] | None:
    """The keyword arguments typer would call ``function`` with for ``args``, or None.

    Parameters
    ----------
    args : sequence of str
        The command's own arguments (after the command name).
    function : callable
        The typer command function (parameters annotated with ``typer.Option`` /
        ``typer.Argument``).
    """
    params = _read_params(function)
    if params is None:
        return None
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
            if param.default is _UNSET:
                return None  # typer names the missing parameter
            values[param.name] = param.default
    return values


def direct_call(argv: Sequence[str], commands: Mapping[str, Callable[..., Any]],
                prog_name: str = "capfit") -> Callable[[], Any] | None:
    """The call ``argv`` asks for when it is one of ``commands`` read plainly, else None.

    Parameters
    ----------
    argv : sequence of str
        The arguments after the program name: ``["fit", "rig.fbx", "-o", "out", "-q"]``.
    commands : mapping of str to callable
        Command name -> typer command function.
    prog_name : str
        The program's name; shell completion (``_CAPFIT_COMPLETE``) is typer's.
    """
    if not argv or argv[0] not in commands or debug_enabled() \
            or f"_{prog_name.upper().replace('-', '_')}_COMPLETE" in os.environ:
        return None
    function = commands[argv[0]]
    kwargs = parse(argv[1:], function)
    if kwargs is None:
        return None
    return lambda: function(**kwargs)
