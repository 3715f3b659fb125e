"""The overrides file: an artist's fixes to a profile's parts that survive the next check-in.

An overrides file sits next to the asset (``hero.fbx.capfit.yaml``, see
:func:`worker.profiles.overrides.find_overrides`) and is applied to the profile's part list
*before* resolution (:func:`worker.profiles.overrides.apply_overrides`)::

    schema_version: 1
    parts:
      LeftArm:  {radius_scale: 1.1}
      Head:     {offset: [0, 0.04, 0], fixed_radius: 0.11}   # head-joint frame, rig units
      LeftHips: {head: LeftUpLeg, tail: LeftLeg}            # replace the bones
      Chest:    {delete: true}
    add:
      Tail: {head: b_Tail01_012, tail: b_Tail03_014, radius_mode: percentile, percentile: 75}

The profile is the request's (``capfit fit --profile``, the job's ``profile`` field), never the
file's: an overrides file holding a ``profile`` key is refused (``OVERRIDE_SYNTAX``), since the
key once in the schema never chose anything, and a profile named by a file beside the input
would be a second, unrecorded way to open profile files.

JSON with the same structure is accepted. The JSON Schema of the format is
``schemas/overrides.schema.json``, generated from :class:`Overrides` by :func:`write_schema`
(a test fails when it drifts).

This module holds the file's pydantic models and their reading. ``capfit fit`` imports it only
for an asset that has an overrides file, which keeps building the models out of every other
fit's start-up (the job service's request models include them, so it always does).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from worker.contracts.part_options import PartOptions
from worker.issues import CapfitError

if TYPE_CHECKING:
    import yaml

__all__ = [
    "SCHEMA_PATH",
    "SCHEMA_VERSION",
    "NewPart",
    "Overrides",
    "PartOverride",
    "load_overrides",
    "overrides_schema",
    "parse_overrides",
    "schema_text",
    "write_schema",
]

SCHEMA_VERSION = 1
SCHEMA_PATH = Path(__file__).resolve().parents[2] / "schemas" / "overrides.schema.json"


class PartOverride(PartOptions):
    """Changes to one part of the profile. Unset fields keep the profile's values."""

    model_config = ConfigDict(extra="forbid")

    delete: bool = Field(False, description="Remove the part (nothing else may be set).")
    head: str | None = Field(None, min_length=1, description="Replace the head bone.")
    tail: str | None = Field(None, min_length=1, description="Replace the tail bone.")

    @model_validator(mode="after")
    def _delete_alone(self) -> PartOverride:
        if self.delete and (self.spec_kwargs() or self.head or self.tail):
            raise ValueError("'delete: true' cannot be combined with other settings")
        return self


class NewPart(PartOptions):
    """A part the profile does not have, between two bones (``|`` alternatives allowed)."""

    model_config = ConfigDict(extra="forbid")

    head: str = Field(min_length=1, description="Head bone (segment start).")
    tail: str = Field(min_length=1, description="Tail bone (segment end); the head for a sphere.")


class Overrides(BaseModel):
    """The overrides of one asset."""

    model_config = ConfigDict(extra="forbid", title="capfit overrides")

    schema_version: Literal[1] = Field(description="Format version; 1.")
    parts: dict[str, PartOverride] = Field(
        default_factory=dict, description="Part name -> changes to that part of the profile.")
    add: dict[str, NewPart] = Field(
        default_factory=dict, description="Part name -> a new part.")

    _source: str = PrivateAttr("")

    @model_validator(mode="before")
    @classmethod
    def _no_profile_key(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and "profile" in data:
            raise ValueError("'profile' is not an overrides key: the profile is chosen by the "
                             "request (capfit fit --profile, the job's profile field), never "
                             "by the overrides file; remove the line")
        return data

    @property
    def source(self) -> str:
        """The file the overrides were read from (empty when built in memory)."""
        return self._source


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@functools.cache
def _unique_key_loader() -> type[yaml.SafeLoader]:
    """SafeLoader that rejects duplicate mapping keys (YAML would keep the last silently).

    Made on first use: most fits have no overrides file, and PyYAML is a noticeable part of
    a ``capfit fit`` process's start-up."""
    import yaml  # on first use, as said above

    class UniqueKeyLoader(yaml.SafeLoader):
        pass

    def construct_mapping(loader: UniqueKeyLoader, node: yaml.MappingNode) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return loader.construct_mapping(node)

    UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                    construct_mapping)
    return UniqueKeyLoader


def _json_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def _parse_text(text: str, file: str, as_json: bool) -> Any:
    if as_json:
        try:
            return json.loads(text, object_pairs_hook=_json_pairs)
        except json.JSONDecodeError as err:
            raise CapfitError("OVERRIDE_SYNTAX", f"line {err.lineno}", file, detail=err.msg
                              ) from None
        except ValueError as err:
            raise CapfitError("OVERRIDE_SYNTAX", "", file, detail=str(err)) from None
    import yaml  # only YAML files need PyYAML (see _unique_key_loader)

    try:
        return yaml.load(text, Loader=_unique_key_loader())  # a SafeLoader subclass
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None) or getattr(err, "context_mark", None)
        pointer = f"line {mark.line + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        raise CapfitError("OVERRIDE_SYNTAX", pointer, file, detail=str(problem)) from None


def parse_overrides(data: Any, source: str = "") -> Overrides:
    """Validate already-parsed overrides (a mapping from JSON/YAML or an API request body).

    Raises
    ------
    CapfitError
        ``OVERRIDE_SYNTAX``; the pointer is the pydantic location of the first error
        (``parts.LeftArm.radius_scale``), the detail lists up to five errors.
    """
    if not isinstance(data, Mapping):
        raise CapfitError("OVERRIDE_SYNTAX", "", source,
                          detail=f"the top level must be a mapping, not {type(data).__name__}")
    try:
        model = Overrides.model_validate(dict(data))
    except ValidationError as err:
        errs = err.errors()
        where = [".".join(str(x) for x in e["loc"]) for e in errs]
        detail = "; ".join(f"{w or '(top)'}: {e['msg']}"
                           for w, e in list(zip(where, errs, strict=True))[:5])
        if len(errs) > 5:
            detail += f"; and {len(errs) - 5} more"
        raise CapfitError("OVERRIDE_SYNTAX", where[0], source, detail=detail,
                          locations=where) from None
    model._source = source
    return model


def load_overrides(path: str | os.PathLike[str]) -> Overrides:
    """Read an overrides file (``.json``; anything else is read as YAML).

    Raises
    ------
    CapfitError
        ``OVERRIDE_NOT_FOUND``, or ``OVERRIDE_SYNTAX`` (pointer ``line N`` for a parse error,
        the field location for a validation error).
    """
    p = Path(path)
    file = str(p)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise CapfitError("OVERRIDE_NOT_FOUND", file=file, path=file) from None
    except OSError as err:
        raise CapfitError("OVERRIDE_SYNTAX", file=file, detail=f"cannot read: {err}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise CapfitError("OVERRIDE_SYNTAX", file=file, detail="not UTF-8 text") from None
    parsed = _parse_text(text, file, as_json=p.suffix.lower() == ".json")
    if parsed is None:
        raise CapfitError("OVERRIDE_SYNTAX", "", file, detail="the file is empty")
    return parse_overrides(parsed, file)


# --------------------------------------------------------------------------------------------
# JSON Schema
# --------------------------------------------------------------------------------------------


def overrides_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of the overrides file, from :class:`Overrides`."""
    schema = Overrides.model_json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


def schema_text() -> str:
    """The exact text of ``schemas/overrides.schema.json``."""
    return json.dumps(overrides_schema(), indent=2, ensure_ascii=False) + "\n"


def write_schema(path: str | os.PathLike[str] = SCHEMA_PATH) -> Path:
    """Write the schema file (run ``python -m worker.contracts.overrides`` after changing the model)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(schema_text(), encoding="utf-8")
    return out


if __name__ == "__main__":
    write_schema()
