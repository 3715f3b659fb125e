"""Payloads written without pydantic: plain data conformed to the committed JSON Schema of its
model.

The pydantic models are the contract (:mod:`worker.contracts.report`); ``schemas/`` holds the
JSON Schemas generated from them, and a test fails when those files drift from the models.
Building the models costs every process that writes a report: importing pydantic and building
the report's twenty models' validators is 0.15-0.35 s of CPU, more than the fit itself on a
small rig, for a ``capfit fit`` that only writes one ``report.json``. So a fit builds the report
as plain dicts and :func:`conform` checks it against the schema file and completes it as the
model would: keys in the model's field order, literal defaults filled in, unknown keys refused
(the models forbid extras), each value of the type the schema names (numpy scalars become
Python numbers, tuples lists, enums their values). Whoever wants the model validates the
result (``FitReport.model_validate``); the tests check that this gives the same payload.

Only the schema forms the models generate are read: ``$ref`` to ``$defs``, ``properties`` /
``required`` / ``additionalProperties``, ``items`` and ``prefixItems``, ``anyOf`` with ``null``,
``enum``, ``const`` and the JSON types. Anything else is refused, so a model change that needs
more fails the tests instead of writing a wrong report.

Each schema is read once per process into a tree of converters (one small function per schema
node), so conforming a report costs a call per value, not a walk of the schema.
"""

from __future__ import annotations

import copy
import enum
import functools
import json
import math
import operator
from collections.abc import Callable
from typing import Any

import numpy as np

from worker.resources import schema_dir

__all__ = ["conform", "dumps", "schema"]

Converter = Callable[[Any], Any]
"""One schema node read: the conformed value of a value, or :class:`_Refused`."""


@functools.cache
def schema(file_name: str) -> dict[str, Any]:
    """The committed JSON Schema ``schemas/<file_name>`` (read once per process)."""
    loaded: dict[str, Any] = json.loads((schema_dir() / file_name).read_text(encoding="utf-8"))
    return loaded


def conform(data: dict[str, Any], file_name: str) -> dict[str, Any]:
    """``data`` checked against and completed by the schema ``schemas/<file_name>``.

    Parameters
    ----------
    data : dict
        The payload's fields; a field that has a literal default in the schema may be left
        out (it is filled in), every other field must be given.
    file_name : str
        E.g. ``"fit_report.schema.json"``.

    Returns
    -------
    dict
        A new payload, fields in the schema's order, every value a JSON value (``float`` for
        numbers, non-finite numbers as ``None``: what pydantic writes to JSON).

    Raises
    ------
    ValueError
        A field is unknown or missing, or a value is not of the schema's type; the message
        names the place (``colliders/3/radius``).
    """
    try:
        result: dict[str, Any] = _root(file_name)(data)
    except _Refused as err:
        raise ValueError(err.text()) from None
    return result


def dumps(payload: dict[str, Any]) -> str:
    """``payload`` as JSON text, indented by 2 as pydantic's ``model_dump_json(indent=2)``
    (non-ASCII characters as they are; only the spelling of some floats differs:
    ``1e-05`` for pydantic's ``0.00001``, the same number): the text of
    ``json.dumps(payload, indent=2, ensure_ascii=False)``."""
    out: list[str] = []
    _write(payload, "", out)
    return "".join(out)


# --------------------------------------------------------------------------------------------
# conform: the schema read into converters
# --------------------------------------------------------------------------------------------


class _Refused(Exception):
    """A value the schema refuses; ``path`` is filled in on the way out (only on failure)."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message
        self.path: list[str] = []

    def text(self) -> str:
        return f"{'/'.join(reversed(self.path)) or '(payload)'}: {self.message}"


def _at(key: str, convert: Converter, value: Any) -> Any:
    """``convert(value)``, a refusal's place prefixed with ``key``."""
    try:
        return convert(value)
    except _Refused as err:
        err.path.append(key)
        raise


_READ = frozenset({"$ref", "anyOf", "const", "enum", "type", "properties", "required",
                   "additionalProperties", "items", "prefixItems", "minItems", "maxItems",
                   "title", "description", "default", "$schema", "$id", "$defs"})
"""The schema keywords :func:`conform` reads or that say nothing about a value's validity."""


@functools.cache
def _root(file_name: str) -> Converter:
    document = schema(file_name)
    return _Compiler(document).compile(document)


class _Compiler:
    """Reads one schema document's nodes into converters (``$defs`` entries once each)."""

    def __init__(self, document: dict[str, Any]) -> None:
        self.document = document
        self.defs: dict[str, Converter] = {}

    def compile(self, node: dict[str, Any]) -> Converter:
        unknown = set(node) - _READ
        if unknown:
            return _refusing(f"unsupported schema keyword(s) {sorted(unknown)}")
        if "$ref" in node:
            return self._ref(node["$ref"])
        if "anyOf" in node:
            return self._any_of(node["anyOf"])
        if "const" in node:
            return _const(node["const"])
        base = self._typed(node)
        if "enum" in node:
            return _enum(tuple(node["enum"]), base)
        return base

    def _ref(self, ref: str) -> Converter:
        if not ref.startswith("#/$defs/"):
            return _refusing(f"unsupported reference {ref}")
        name = ref[len("#/$defs/"):]
        if name not in self.defs:
            holder: list[Converter] = []
            self.defs[name] = lambda value: holder[0](value)  # a recursive reference
            holder.append(self.compile(self.document["$defs"][name]))
            self.defs[name] = holder[0]
        return self.defs[name]

    def _any_of(self, choices: list[dict[str, Any]]) -> Converter:
        others = [c for c in choices if c != {"type": "null"}]
        if len(others) != 1:
            return _refusing("a union of several types is not supported")
        inner, nullable = self.compile(others[0]), len(others) < len(choices)

        def convert(value: Any) -> Any:
            if value is None and nullable:
                return None
            return inner(value)
        return convert

    def _typed(self, node: dict[str, Any]) -> Converter:
        kind = node.get("type")
        if kind == "object":
            return self._object(node)
        if kind == "array":
            return self._array(node)
        simple = _SIMPLE.get(kind)  # type: ignore[arg-type]
        if simple is None:
            return _refusing(f"unsupported schema {sorted(node)}")
        return simple

    def _object(self, node: dict[str, Any]) -> Converter:
        properties: dict[str, Any] | None = node.get("properties")
        extra = node.get("additionalProperties", True)
        if properties is None:  # dict[str, X]
            if not isinstance(extra, dict):
                return _refusing("an object without properties or value schema")
            item = self.compile(extra)

            def mapping(value: Any) -> dict[str, Any]:
                if not isinstance(value, dict):
                    raise _Refused(f"{type(value).__name__} is not an object")
                for key in value:
                    if not isinstance(key, str):
                        raise _Refused(f"key {key!r} is not a string")
                return {key: _at(key, item, v) for key, v in value.items()}
            return mapping
        if extra is not False:
            return _refusing("a model that allows extra fields is not supported")
        fields = [(key, self.compile(field), "default" in field, field.get("default"))
                  for key, field in properties.items()]
        known = frozenset(properties)

        def model(value: Any) -> dict[str, Any]:
            if not isinstance(value, dict):
                raise _Refused(f"{type(value).__name__} is not an object")
            if not known.issuperset(value):
                raise _Refused("unknown field(s) "
                               f"{', '.join(str(k) for k in value if k not in known)}")
            out = {}
            for key, convert, has_default, default in fields:
                if key in value:
                    out[key] = _at(key, convert, value[key])
                elif has_default:
                    out[key] = copy.deepcopy(default)
                else:
                    missing = _Refused("missing (the schema gives no default)")
                    missing.path.append(key)
                    raise missing
            return out
        return model

    def _array(self, node: dict[str, Any]) -> Converter:
        if "prefixItems" in node:
            items = [self.compile(s) for s in node["prefixItems"]]

            def fixed(value: Any) -> list[Any]:
                if not isinstance(value, (list, tuple)):
                    raise _Refused(f"{type(value).__name__} is not an array")
                if len(value) != len(items):
                    raise _Refused(f"{len(value)} items, not {len(items)}")
                return [_at(str(n), convert, v) for n, (convert, v) in
                        enumerate(zip(items, value, strict=True))]
            return fixed
        if "items" not in node:
            return _refusing("an array without an item schema")
        item = self.compile(node["items"])

        def array(value: Any) -> list[Any]:
            if not isinstance(value, (list, tuple)):
                raise _Refused(f"{type(value).__name__} is not an array")
            return [_at(str(n), item, v) for n, v in enumerate(value)]
        return array


def _refusing(message: str) -> Converter:
    def refuse(value: Any) -> Any:
        raise _Refused(message)
    return refuse


def _const(expected: Any) -> Converter:
    def convert(value: Any) -> Any:
        if isinstance(value, enum.Enum):
            value = value.value
        if value != expected:
            raise _Refused(f"{value!r} is not {expected!r}")
        return expected
    return convert


def _enum(allowed: tuple[Any, ...], base: Converter) -> Converter:
    def convert(value: Any) -> Any:
        if isinstance(value, enum.Enum):
            value = value.value
        if value not in allowed:
            raise _Refused(f"{value!r} is not one of {list(allowed)}")
        return base(value)
    return convert


def _number(value: Any) -> float | None:
    if type(value) is float:  # the common case first
        return value if math.isfinite(value) else None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise _Refused(f"{value!r} is not a number")
    number = float(value)
    return number if math.isfinite(number) else None


def _integer(value: Any) -> int:
    if type(value) is int:
        return value
    if isinstance(value, (bool, np.bool_)):
        raise _Refused(f"{value!r} is not an integer")
    if isinstance(value, float):
        if not value.is_integer():
            raise _Refused(f"{value!r} is not an integer")
        return int(value)
    try:
        return operator.index(value)
    except TypeError:
        raise _Refused(f"{value!r} is not an integer") from None


def _string(value: Any) -> str:
    if isinstance(value, enum.Enum):
        value = value.value
    if not isinstance(value, str):
        raise _Refused(f"{value!r} is not a string")
    return str(value)


def _boolean(value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise _Refused(f"{value!r} is not a boolean")
    return bool(value)


def _null(value: Any) -> None:
    if value is not None:
        raise _Refused(f"{value!r} is not null")


_SIMPLE: dict[str, Converter] = {"number": _number, "integer": _integer, "string": _string,
                                 "boolean": _boolean, "null": _null}


# --------------------------------------------------------------------------------------------
# dumps
# --------------------------------------------------------------------------------------------

_SCALAR = json.JSONEncoder(ensure_ascii=False, allow_nan=False).encode
_STRING = json.encoder.encode_basestring  # the C function where there is one, as json uses


def _float(value: float) -> str:
    if not math.isfinite(value):
        return _SCALAR(value)  # refused, as json.dumps(allow_nan=False) refuses it
    return float.__repr__(value)


_LEAF: dict[type, Callable[[Any], str]] = {
    str: _STRING, float: _float, int: int.__repr__,
    bool: lambda value: "true" if value else "false", type(None): lambda value: "null"}
"""Writers of the scalar types, by exact type (json's own spellings)."""


def _write(value: Any, indent: str, out: list[str]) -> None:
    """``value`` as ``json.dumps(value, indent=2)`` writes it, into ``out``. The standard
    library's indenting encoder is pure Python built of closures that reference each other:
    each call leaves a reference cycle behind, which a ``capfit fit`` process (no cyclic
    collector, :func:`worker.cli.program.run`) would keep."""
    leaf = _LEAF.get(type(value))
    if leaf is not None:
        out.append(leaf(value))
        return
    inner = indent + "  "
    if isinstance(value, dict):
        if not value:
            out.append("{}")
            return
        separator = "{\n" + inner
        for key, item in value.items():
            leaf = _LEAF.get(type(item))
            if leaf is not None:
                out.append(f"{separator}{_STRING(key)}: {leaf(item)}")
            else:
                out.append(f"{separator}{_STRING(key)}: ")
                _write(item, inner, out)
            separator = ",\n" + inner
        out.append("\n" + indent + "}")
    elif isinstance(value, (list, tuple)):
        if not value:
            out.append("[]")
            return
        separator = "[\n" + inner
        for item in value:
            leaf = _LEAF.get(type(item))
            if leaf is not None:
                out.append(separator + leaf(item))
            else:
                out.append(separator)
                _write(item, inner, out)
            separator = ",\n" + inner
        out.append("\n" + indent + "]")
    else:  # subclasses of the scalar types: as json would
        out.append(_SCALAR(value))
