"""Sdf-level authoring: the specs the Usd schema API would author, written into a layer directly.

The text layers (colliders, baked clips, the root layer) are authored here rather than through
a ``Usd.Stage``: no stage is composed over them while they are written (the Usd API's
edit-target mapping, per-call change processing and the rig composed underneath were most of
the colliders' authoring time), and the exported text is the same byte for byte
(``tests/test_usd_write_reuse.py`` authors the same prims through the schema API and compares).
"""

from __future__ import annotations

from collections.abc import Sequence

from pxr import Sdf

VARYING = Sdf.VariabilityVarying
UNIFORM = Sdf.VariabilityUniform


def define(parent: Sdf.PrimSpec, name: str, type_name: str) -> Sdf.PrimSpec:
    """``def <type_name> "<name>"`` under ``parent`` (what ``<Schema>.Define`` authors when the
    parent is already defined in the composed stage)."""
    return Sdf.PrimSpec(parent, name, Sdf.SpecifierDef, type_name)


def over(layer: Sdf.Layer, path: Sdf.Path) -> Sdf.PrimSpec:
    """The prim spec at ``path``, made (with its missing ancestors) as ``over`` if absent
    (``Usd.Stage.OverridePrim``)."""
    spec = layer.GetPrimAtPath(path)
    return spec if spec else Sdf.CreatePrimInLayer(layer, path)


def attribute(owner: Sdf.PrimSpec, name: str, type_name: Sdf.ValueTypeName,
              value: object = None, variability: Sdf.Variability = VARYING,
              custom: bool = False) -> Sdf.AttributeSpec:
    """An attribute spec with its default ``value`` (none when ``None``): a schema attribute's
    ``Create<Name>Attr(value)`` is ``custom = False`` with the schema's variability."""
    spec = Sdf.AttributeSpec(owner, name, type_name, variability, custom)
    if value is not None:
        spec.default = value
    return spec


def relationship(owner: Sdf.PrimSpec, name: str, targets: Sequence[Sdf.Path]
                 ) -> Sdf.RelationshipSpec:
    """A schema relationship with explicit ``targets`` (``Create<Name>Rel().SetTargets``)."""
    spec = Sdf.RelationshipSpec(owner, name, False, UNIFORM)
    spec.targetPathList.explicitItems = list(targets)
    return spec


def apply_schemas(spec: Sdf.PrimSpec, *names: str) -> None:
    """Append ``names`` to the prim's prepended ``apiSchemas`` (``<API>.Apply``, in order)."""
    current = spec.GetInfo("apiSchemas") if spec.HasInfo("apiSchemas") else Sdf.TokenListOp()
    items = list(current.prependedItems)
    items += [name for name in names if name not in items]
    spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=items))
