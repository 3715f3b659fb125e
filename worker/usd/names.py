"""Valid, unique prim names: every prim name capfit authors goes through here."""

from __future__ import annotations

from pxr import Tf


def valid_prim_name(name: str, fallback: str = "prim") -> str:
    """``name`` made a valid USD identifier (``mixamorig:Hips`` -> ``mixamorig_Hips``)."""
    return Tf.MakeValidIdentifier(name) if name else fallback


class NameCache:
    """Hands out valid names unique within one parent: ``Body``, ``Body_1``, ..."""

    def __init__(self) -> None:
        self._taken: set[str] = set()

    def claim(self, name: str, fallback: str = "prim") -> str:
        """A valid name for ``name`` (``fallback`` when nothing of it is valid), suffixed
        ``_1``, ``_2``... when already handed out; it is taken from then on."""
        base = valid_prim_name(name, fallback)
        candidate, n = base, 1
        while candidate in self._taken:
            candidate = f"{base}_{n}"
            n += 1
        self._taken.add(candidate)
        return candidate
