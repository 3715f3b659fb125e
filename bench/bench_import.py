"""Import + convert time per shared rig, and the 20 s / 65-joint clip write target.

Run: ``.venv/bin/python bench/bench_import.py`` (writes the 'import' section of BENCHMARKS.md).
Targets: mixamo_ybot.fbx import <= 0.3 s; a 20 s, 65-joint clip written <= 0.5 s.
"""

from __future__ import annotations

import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import SHARED_RIGS, machine, table, timed, update_section

from worker.core.rig import Animation, build_skeleton
from worker.core.synthetic import make_humanoid
from worker.exchange import load_rig
from worker.issues import CapfitError
from worker.pipeline.load import load_normalized
from worker.usd.skel import write_rig


def sixty_five_joint_clip(seconds: float = 20.0, fps: float = 30.0, stretch: bool = False):
    """The synthetic humanoid grown to 65 joints (finger chains), with a random 20 s clip."""
    base = make_humanoid(frames=0).rig
    sk = base.skeleton
    names, parents = list(sk.names), list(sk.parents)
    rest = list(sk.rest_local)
    while len(names) < 65:
        parent = sk.names.index("mixamorig:LeftHand" if len(names) % 2 else "mixamorig:RightHand")
        chain_parent = parent
        for k in range(3):
            if len(names) >= 65:
                break
            local = np.eye(4)
            local[0, 3] = 0.02
            names.append(f"mixamorig:Finger{len(names)}_{k}")
            parents.append(chain_parent)
            rest.append(local)
            chain_parent = len(names) - 1
    skeleton, _, _ = build_skeleton(names, parents, np.array(rest))
    frames = int(seconds * fps)
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(frames, 65, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    # Every value changes every frame (no sample the crate format could share).
    translations = np.repeat(skeleton.rest_local[None, :, :3, 3], frames, 0)
    translations += rng.normal(scale=1e-3, size=translations.shape)
    scales = np.ones((frames, 65, 3))
    if stretch:  # squash and stretch: non-half-exact scales take the error-feedback path
        scales += rng.uniform(-0.03, 0.03, size=scales.shape)
    anim = Animation("Random", fps, 0.0, translations, quats, scales)
    return replace(base, skeleton=skeleton, animations=[anim])


def main() -> None:
    rows = []
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for path in sorted(SHARED_RIGS.glob("*")) if SHARED_RIGS.exists() else []:
            if path.suffix.lower() not in {".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz"}:
                continue
            try:
                t_import, rig = timed(lambda p=path: load_rig(p), repeat=3)
                rig = load_normalized(path)
                out = Path(tmp) / f"{path.stem}.usdc"
                t_write, _ = timed(lambda r=rig, o=out: write_rig(r, o), repeat=3)
            except CapfitError as err:
                rows.append([path.name, "—", "—", "—", "—", err.code])
                continue
            frames = sum(a.frame_count for a in rig.animations)
            results[path.name] = t_import
            rows.append([path.name, str(rig.skeleton.joint_count),
                         str(sum(m.vertex_count for m in rig.meshes)), str(frames),
                         f"{t_import * 1000:.0f}", f"{t_write * 1000:.0f}"])
        clip_rig = sixty_five_joint_clip()
        stretch_rig = sixty_five_joint_clip(stretch=True)
        out = Path(tmp) / "clip.usdc"
        t_clip, _ = timed(lambda: write_rig(clip_rig, out), repeat=5)
        t_stretch, _ = timed(lambda: write_rig(stretch_rig, out), repeat=5)
    headers = ["rig", "joints", "vertices", "frames (all clips)", "import ms", "convert (write) ms"]
    text = table(headers, rows)
    ybot = results.get("mixamo_ybot.fbx")
    summary = [
        f"- `mixamo_ybot.fbx` import: {ybot * 1000:.0f} ms (target <= 300 ms)" if ybot else
        "- `mixamo_ybot.fbx` not available",
        f"- 20 s, 65-joint clip (600 frames) written as .usdc: {t_clip * 1000:.0f} ms "
        "(target <= 500 ms)",
        f"- the same clip with squash-and-stretch scales (half-precision error feedback): "
        f"{t_stretch * 1000:.0f} ms",
    ]
    body = ("## Import and convert\n\n"
            f"`bench/bench_import.py` on {machine()}; medians of 3 runs (import includes the "
            "loader child process: a fork for FBX and glTF, a separate interpreter for USD, "
            "started for each load as in `capfit fit`; queue workers reuse it).\n\n"
            + text + "\n\n" + "\n".join(summary) + "\n")
    print(body)
    update_section("import", body)


if __name__ == "__main__":
    main()
