"""Left and right in part and joint names: ``LeftArm`` <-> ``RightArm``, ``thigh_l`` <->
``thigh_r``."""

from __future__ import annotations

import re

_SIDE_WORDS = (("Left", "Right"), ("left", "right"), ("LEFT", "RIGHT"))


_SIDE_TOKEN = re.compile(r"(?<![A-Za-z0-9])([LlRr])(?![A-Za-z0-9])")


def mirror_name(name: str) -> str | None:
    """The name of the mirrored part (``LeftArm`` -> ``RightArm``, ``thigh_l`` -> ``thigh_r``),
    or ``None`` for a name without a side."""
    for left, right in _SIDE_WORDS:
        if left in name or right in name:
            return _swap_words(name, left, right)
    if _SIDE_TOKEN.search(name):
        swap = {"L": "R", "R": "L", "l": "r", "r": "l"}
        return _SIDE_TOKEN.sub(lambda m: swap[m.group(1)], name)
    return None


def _swap_words(name: str, left: str, right: str) -> str:
    table = {left: right, right: left}
    return re.sub(f"{left}|{right}", lambda m: table[m.group(0)], name)


def is_left(name: str) -> bool:
    """Whether a sided name is the left one."""
    for left, right in _SIDE_WORDS:
        if left in name:
            return True
        if right in name:
            return False
    m = _SIDE_TOKEN.search(name)
    return bool(m and m.group(1) in "Ll")
