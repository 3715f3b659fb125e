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
"""

from __future__ import annotations

import copy
import enum
import functools
import json
import math
import operator
from typing import Any

import numpy as np

from worker.resources import schema_dir

__all__ = ["conform", "dumps", "schema"]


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
    document = schema(file_name)
    result: dict[str, Any] = _conform(data, document, document, "")
    return result


def dumps(payload: dict[str, Any]) -> str:
    """``payload`` as JSON text, indented by 2 as pydantic's ``model_dump_json(indent=2)``
    (non-ASCII characters as they are; only the spelling of some floats differs:
    ``1e-05`` for pydantic's ``0.00001``, the same number): the text of
    ``json.dumps(payload, indent=2, ensure_ascii=False)``."""
    out: list[str] = []
    _write(payload, "", out)
    return "".join(out)


_READ = frozenset({"$ref", "anyOf", "const", "enum", "type", "properties", "required",
                   "additionalProperties", "items", "prefixItems", "minItems", "maxItems",
                   "title", "description", "default", "$schema", "$id", "$defs"})
"""The schema keywords :func:`conform` reads or that say nothing about a value's validity."""


def _refuse(where: str, message: str) -> ValueError:
    return ValueError(f"{where or '(payload)'}: {message}")


def _conform(value: Any, node: dict[str, Any], document: dict[str, Any], where: str) -> Any:
    if not _READ.issuperset(node):
        raise _refuse(where, f"unsupported schema keyword(s) {sorted(set(node) - _READ)}")
    if "$ref" in node:
        ref = node["$ref"]
        if not ref.startswith("#/$defs/"):
            raise _refuse(where, f"unsupported reference {ref}")
        return _conform(value, document["$defs"][ref[len("#/$defs/"):]], document, where)
    if "anyOf" in node:
        choices = node["anyOf"]
        if value is None and {"type": "null"} in choices:
            return None
        others = [c for c in choices if c != {"type": "null"}]
        if len(others) != 1:
            raise _refuse(where, "a union of several types is not supported")
        return _conform(value, others[0], document, where)
    if isinstance(value, enum.Enum):
        value = value.value
    if "const" in node:
        if value != node["const"]:
            raise _refuse(where, f"{value!r} is not {node['const']!r}")
        return node["const"]
    if "enum" in node and value not in node["enum"]:
        raise _refuse(where, f"{value!r} is not one of {node['enum']}")
    kind = node.get("type")
    if kind == "object":
        return _object(value, node, document, where)
    if kind == "array":
        return _array(value, node, document, where)
    if kind == "number":
        if isinstance(value, bool) or (not isinstance(value, (int, float)) and \
                not hasattr(value, "__float__")):
            raise _refuse(where, f"{value!r} is not a number")
        number = float(value)
        return number if math.isfinite(number) else None
    if kind == "integer":
        if isinstance(value, (bool, np.bool_)):
            raise _refuse(where, f"{value!r} is not an integer")
        if isinstance(value, float):
            if not value.is_integer():
                raise _refuse(where, f"{value!r} is not an integer")
            return int(value)
        try:
            return operator.index(value)
        except TypeError:
            raise _refuse(where, f"{value!r} is not an integer") from None
    if kind == "string":
        if not isinstance(value, str):
            raise _refuse(where, f"{value!r} is not a string")
        return str(value)
    if kind == "boolean":
        if not isinstance(value, (bool, np.bool_)):
            raise _refuse(where, f"{value!r} is not a boolean")
        return bool(value)
    if kind == "null":
        if value is not None:
            raise _refuse(where, f"{value!r} is not null")
        return None
    raise _refuse(where, f"unsupported schema {sorted(node)}")


def _object(value: Any, node: dict[str, Any], document: dict[str, Any], where: str
            ) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _refuse(where, f"{type(value).__name__} is not an object")
    properties: dict[str, Any] | None = node.get("properties")
    extra = node.get("additionalProperties", True)
    if properties is None:  # dict[str, X]
        if not isinstance(extra, dict):
            raise _refuse(where, "an object without properties or value schema")
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise _refuse(where, f"key {key!r} is not a string")
            out[key] = _conform(item, extra, document, f"{where}/{key}")
        return out
    if extra is not False:
        raise _refuse(where, "a model that allows extra fields is not supported")
    unknown = [key for key in value if key not in properties]
    if unknown:
        raise _refuse(where, f"unknown field(s) {', '.join(map(str, unknown))}")
    out = {}
    for key, field in properties.items():
        here = f"{where}/{key}" if where else key
        if key in value:
            out[key] = _conform(value[key], field, document, here)
        elif "default" in field:
            out[key] = copy.deepcopy(field["default"])
        else:
            raise _refuse(here, "missing (the schema gives no default)")
    return out


def _array(value: Any, node: dict[str, Any], document: dict[str, Any], where: str
           ) -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise _refuse(where, f"{type(value).__name__} is not an array")
    if "prefixItems" in node:
        items = node["prefixItems"]
        if len(value) != len(items):
            raise _refuse(where, f"{len(value)} items, not {len(items)}")
        return [_conform(v, s, document, f"{where}/{n}") for n, (v, s) in
                enumerate(zip(value, items, strict=True))]
    item_schema = node.get("items")
    if item_schema is None:
        raise _refuse(where, "an array without an item schema")
    return [_conform(v, item_schema, document, f"{where}/{n}") for n, v in enumerate(value)]


_SCALAR = json.JSONEncoder(ensure_ascii=False, allow_nan=False).encode


def _write(value: Any, indent: str, out: list[str]) -> None:
    """``value`` as ``json.dumps(value, indent=2)`` writes it, into ``out``. The standard
    library's indenting encoder is pure Python built of closures that reference each other:
    each call leaves a reference cycle behind, which a ``capfit fit`` process (no cyclic
    collector, :func:`worker.cli.program.run`) would keep."""
    if isinstance(value, dict):
        if not value:
            out.append("{}")
            return
        inner = indent + "  "
        out.append("{")
        separator = "\n"
        for key, item in value.items():
            out.append(separator + inner + _SCALAR(key) + ": ")
            _write(item, inner, out)
            separator = ",\n"
        out.append("\n" + indent + "}")
    elif isinstance(value, list):
        if not value:
            out.append("[]")
            return
        inner = indent + "  "
        out.append("[")
        separator = "\n"
        for item in value:
            out.append(separator + inner)
            _write(item, inner, out)
            separator = ",\n"
        out.append("\n" + indent + "]")
    else:
        out.append(_SCALAR(value))
