"""Per-asset overrides: an artist's fixes to the profile's parts that survive the next check-in.

An overrides file sits next to the asset (``hero.fbx.capfit.yaml``, see :func:`find_overrides`)
and is applied to the profile's part list *before* resolution::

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

Order of application: ``parts`` (changes and deletions), then ``add`` -- so a part may be
deleted and added again under the same name. A deleted *required* part is not reported as
missing (the artist removed it on purpose; an ``OVERRIDE_APPLIED`` note says so).
"""

from __future__ import annotations

import difflib
import functools
import json
import os
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from worker.core.rig import Skeleton
from worker.issues import CapfitError, Issue, issue
from worker.override_files import OVERRIDE_SUFFIXES, find_overrides
from worker.profiles import (
    PartOptions,
    PartRow,
    Profile,
    with_parts,
)
from worker.resources import schema_dir

if TYPE_CHECKING:
    import yaml

__all__ = [
    "OVERRIDE_SUFFIXES",
    "SCHEMA_PATH",
    "SCHEMA_VERSION",
    "NewPart",
    "Overrides",
    "PartOverride",
    "apply_overrides",
    "find_overrides",
    "load_overrides",
    "overrides_schema",
    "parse_overrides",
    "schema_text",
    "write_schema",
]

SCHEMA_VERSION = 1
SCHEMA_PATH = schema_dir() / "overrides.schema.json"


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
    import yaml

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
    import yaml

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
# Applying
# --------------------------------------------------------------------------------------------


def _describe(options: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={list(v) if isinstance(v, tuple) else v}" for k, v in options.items())


def apply_overrides(profile: Profile, overrides: Overrides, skeleton: Skeleton | None = None
                    ) -> tuple[Profile, list[Issue]]:
    """The profile with the overrides applied to its part list (bones are not resolved here).

    ``skeleton`` is accepted for call-site symmetry and not used: bones named by overrides are
    checked when the result is resolved, so each problem is reported once.

    Returns
    -------
    profile : Profile
        A copy; changed parts keep their line unless their bones were replaced.
    issues : list of Issue
        ``OVERRIDE_APPLIED`` (info) per change, ``OVERRIDE_UNKNOWN_PART`` for a ``parts`` entry
        the profile lacks (with close part names in ``args["suggestions"]``),
        ``OVERRIDE_SYNTAX`` for an ``add`` entry whose name the profile already has.
        Unknown bones are found later by :func:`worker.profiles.resolve`
        (``OVERRIDE_UNKNOWN_BONE``).
    """
    file = overrides.source
    issues: list[Issue] = []
    rows = list(profile.parts)
    names = [r.name for r in rows]
    deleted: list[str] = []
    for name, change in overrides.parts.items():
        pointer = f"parts.{name}"
        if name not in names:
            close = difflib.get_close_matches(name, names, n=3, cutoff=0.6)
            issues.append(issue("OVERRIDE_UNKNOWN_PART", pointer, file, part=name,
                                suggestions=", ".join(close) or "(none)"))
            continue
        at = names.index(name)
        row = rows[at]
        if change.delete:
            deleted.append(name)
            note = " (a required part)" if name in profile.required else ""
            issues.append(issue("OVERRIDE_APPLIED", pointer, file,
                                detail=f"deleted part {name}{note}"))
            continue
        options = change.spec_kwargs()
        head = change.head or row.head
        tail = change.tail or row.tail
        bones_from = (("override" if change.head else row.bones_from[0]),
                      ("override" if change.tail else row.bones_from[1]))
        replaced = change.head is not None or change.tail is not None
        rows[at] = replace(row, head=head, tail=tail, options={**row.options, **options},
                           bones_from=bones_from, line=None if replaced else row.line,
                           file=file if replaced else row.file)
        what = [_describe(options)] if options else []
        if replaced:
            what.append(f"bones {head} -> {tail}")
        issues.append(issue("OVERRIDE_APPLIED", pointer, file,
                            detail=f"part {name}: " + ("; ".join(what) or "no change")))
    rows = [r for r in rows if r.name not in deleted]
    current = {r.name for r in rows}
    for name, new in overrides.add.items():
        pointer = f"add.{name}"
        if name in current:
            issues.append(issue("OVERRIDE_SYNTAX", pointer, file,
                                detail=f"part '{name}' is already in profile "
                                f"'{profile.name}'; change it under parts.{name}"))
            continue
        options = new.spec_kwargs()
        rows.append(PartRow(name, new.head, new.tail, options, None, "override", file,
                            ("override", "override")))
        current.add(name)
        extra = f" ({_describe(options)})" if options else ""
        issues.append(issue("OVERRIDE_APPLIED", pointer, file,
                            detail=f"added part {name}: {new.head} -> {new.tail}{extra}"))
    return with_parts(profile, rows, exempt=[d for d in deleted if d not in current]), issues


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
    """Write the schema file (run ``python -m worker.overrides`` after changing the model)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(schema_text(), encoding="utf-8")
    return out


if __name__ == "__main__":
    write_schema()
