"""The synthetic humanoid as the tests build it: with crafted clips, and written as a file.

:func:`worker.core.synthetic.make_humanoid` makes the rig (cylinders of known radius); these
give it the clips the default-clip, collider and USD-reuse tests need, and write it as a GLB
or a USD layer. The ``humanoid``/``humanoid_glb`` fixtures of ``tests/conftest.py`` build the
plain ones once per session.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from worker.core.rig import Animation, Rig
from worker.core.synthetic import make_humanoid

CLIP_FPS = 30.0


def still_clip(wave: Animation, name: str, frames: int, start: float = 0.0) -> Animation:
    """``frames`` identical samples of the wave's first pose (a Mixamo "Take 001")."""
    pick = [0] * frames
    return replace(wave, name=name, start_frame=start, translations=wave.translations[pick],
                   rotations=wave.rotations[pick], scales=wave.scales[pick])


def damped_clip(wave: Animation, name: str, amount: float, start: float = 0.0) -> Animation:
    """The wave with every joint's rotation pulled towards its first pose (less motion)."""
    first = wave.rotations[:1]
    mixed = first + amount * (wave.rotations - first)
    mixed /= np.linalg.norm(mixed, axis=-1, keepdims=True)
    return replace(wave, name=name, start_frame=start, rotations=mixed,
                   translations=np.repeat(wave.translations[:1], wave.frame_count, axis=0))


def humanoid_with_clips(clips: list[str], frames: int = 40) -> Rig:
    """The synthetic humanoid with clips named ``Take 001`` (static, 101 frames from 0),
    ``Wave`` (40 frames from 10) or ``Small`` (the wave damped to 30 %, 25 frames from 5)."""
    rig = make_humanoid(frames=frames, fps=CLIP_FPS).rig
    wave = replace(rig.animations[0], start_frame=10.0)
    made = {"Take 001": still_clip(wave, "Take 001", 101),
            "Wave": wave,
            "Small": replace(damped_clip(wave, "Small", 0.3), start_frame=5.0)}
    small = made["Small"]
    made["Small"] = replace(small, translations=small.translations[:25],
                            rotations=small.rotations[:25], scales=small.scales[:25])
    return replace(rig, animations=[made[name] for name in clips])


def write_humanoid_glb(path: Path, asset_name: str = "humanoid", **kwargs: Any) -> Path:
    """``make_humanoid(**kwargs)`` as a GLB at ``path`` (``build_glb``, no capsules)."""
    from worker.exchange.glb_export import build_glb  # the GLB writer: only for GLB inputs

    path.write_bytes(build_glb(make_humanoid(**kwargs).rig, asset_name=asset_name)[0])
    return path


def write_humanoid_usd(path: Path, **kwargs: Any) -> Path:
    """``make_humanoid(**kwargs)`` as a USD layer at ``path`` (``.usda``/``.usdc`` by suffix)."""
    from worker.usd.skel import write_rig  # pxr: only for USD inputs

    write_rig(make_humanoid(**kwargs).rig, path)
    return path
