"""Picture of the synthetic humanoid's ragdoll: as authored, and at rest after an engine drop.

Headless (Pillow only, which capfit already depends on). Fits the built-in synthetic humanoid
with ``--physics ragdoll``, drops it with ``bench/ragdoll_engine_check.py`` in the physics venv
(Newton's UsdPhysics importer + MuJoCo), and draws both poses in an orthographic oblique view:
a capsule seen orthographically is exactly a "stadium" (its segment's projection widened by its
radius), so each body is two discs and a quad, painted far to near, with its shadow on the
ground. Only the synthetic rig is drawn (pictures of the shared rigs must not be committed).

Usage::

    python bench/ragdoll_picture.py [-o docs/images/ragdoll_at_rest.png]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    xyz, w = quat[..., :3], quat[..., 3:4]
    t = 2 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


def capsules(dump: dict, which: str) -> list[tuple[np.ndarray, np.ndarray, float, int]]:
    """(end A, end B, radius, body) of every capsule in pose ``which`` (Z up, metres)."""
    poses = np.array(dump[which])
    out = []
    for shape in dump["shapes"]:
        q = poses[shape["body"]]
        x = np.array(shape["xform"])
        centre = q[:3] + rotate(q[3:], x[:3])
        axis = rotate(q[3:], rotate(x[3:], np.array([0.0, 0.0, 1.0])))
        half = shape["half_height"]
        out.append((centre - axis * half, centre + axis * half, shape["radius"], shape["body"]))
    return out


def draw(dump: dict, path: Path, size: tuple[int, int] = (1200, 560)) -> None:
    from PIL import Image, ImageDraw, ImageFont

    width, height = size
    image = Image.new("RGB", size, (250, 250, 247))
    pen = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=20)
    # Oblique view: azimuth 35 deg, elevation 20 deg; screen x right, y up, depth towards eye.
    az, el = math.radians(35), math.radians(20)
    right = np.array([math.cos(az), -math.sin(az), 0.0])
    forward = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), -math.sin(el)])
    up = np.cross(right, forward)
    panels = [("start", "as authored (bind pose, 10 % above the ground)"),
              ("end", "at rest after the drop (Newton + MuJoCo)")]
    all_points = np.concatenate([np.stack([c[0], c[1]]) for w, _ in panels
                                 for c in capsules(dump, w)])
    span = max(float(np.ptp(all_points @ up)), float(np.ptp(all_points @ right)) / 2, 1e-6)
    scale = 0.74 * height / span
    colours = [(70, 110, 180), (200, 90, 60), (90, 150, 90), (170, 120, 190), (200, 160, 60)]
    for panel, (which, title) in enumerate(panels):
        caps = capsules(dump, which)
        pts = np.concatenate([np.stack([a, b]) for a, b, _, _ in caps])
        centre = pts.mean(axis=0)
        centre[2] = 0.0
        ox = width * (0.25 + 0.5 * panel)
        oy = height * 0.86

        def screen(p: np.ndarray, ox: float = ox, oy: float = oy,
                   centre: np.ndarray = centre) -> tuple[float, float]:
            d = p - centre
            return ox + scale * float(d @ right), oy - scale * float(d @ up)

        # Ground: a square of 1.4 x the ragdoll's extent, with a light grid.
        extent = min(max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1]))) * 0.75,
                     0.3 * width / scale)
        corners = [centre + np.array([sx * extent, sy * extent, 0.0])
                   for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        pen.polygon([screen(c) for c in corners], fill=(226, 228, 222), outline=(180, 182, 176))
        for k in np.linspace(-1, 1, 9):
            for a, b in ((np.array([k, -1, 0]), np.array([k, 1, 0])),
                         (np.array([-1, k, 0]), np.array([1, k, 0]))):
                pen.line([screen(centre + a * extent), screen(centre + b * extent)],
                         fill=(208, 210, 204), width=1)

        def stadium(a: np.ndarray, b: np.ndarray, r: float, fill: tuple[int, int, int],
                    outline: tuple[int, int, int] | None) -> None:
            (ax, ay), (bx, by) = screen(a), screen(b)
            rad = r * scale
            dx, dy = bx - ax, by - ay
            norm = math.hypot(dx, dy)
            if norm > 1e-9:
                nx, ny = -dy / norm * rad, dx / norm * rad
                pen.polygon([(ax + nx, ay + ny), (bx + nx, by + ny), (bx - nx, by - ny),
                             (ax - nx, ay - ny)], fill=fill)
            for x, y in ((ax, ay), (bx, by)):
                pen.ellipse([x - rad, y - rad, x + rad, y + rad], fill=fill)
            if outline is not None:
                if norm > 1e-9:
                    pen.line([(ax + nx, ay + ny), (bx + nx, by + ny)], fill=outline, width=2)
                    pen.line([(ax - nx, ay - ny), (bx - nx, by - ny)], fill=outline, width=2)
                ang = math.degrees(math.atan2(dy, dx))
                pen.arc([ax - rad, ay - rad, ax + rad, ay + rad], ang + 90, ang + 270,
                        fill=outline, width=2)
                pen.arc([bx - rad, by - rad, bx + rad, by + rad], ang - 90, ang + 90,
                        fill=outline, width=2)

        # Shadows straight down on the ground, then the bodies far to near.
        for a, b, r, _ in caps:
            flat = np.array([1.0, 1.0, 0.0])
            stadium(a * flat, b * flat, r, (196, 198, 192), None)
        order = sorted(caps, key=lambda c: -float(((c[0] + c[1]) / 2 - centre) @ forward))
        for a, b, r, body in order:
            depth = float(((a + b) / 2 - centre) @ forward) / max(span, 1e-9)
            base = np.array(colours[body % len(colours)], dtype=float)
            shade = np.clip(base * (1.05 - 0.5 * depth), 0, 255).astype(int)
            stadium(a, b, r, (int(shade[0]), int(shade[1]), int(shade[2])), (40, 40, 40))
        pen.text((ox - pen.textlength(title, font=font) / 2, 16), title, fill=(30, 30, 30),
                 font=font)
    image.save(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", type=Path,
                        default=ROOT / "docs" / "images" / "ragdoll_at_rest.png")
    args = parser.parse_args(argv)
    import ragdoll_engine_check as engine

    if not engine.venv_python().exists():
        print("no physics venv: run `python bench/ragdoll_engine_check.py --setup` first",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        stage = engine.fit(engine.synthetic(out), out, "auto")
        dump = out / "poses.json"
        result = engine.run_engine(stage, dump=dump)
        if not dump.exists():
            print(f"the engine run failed: {result}", file=sys.stderr)
            return 1
        args.output.parent.mkdir(parents=True, exist_ok=True)
        draw(json.loads(dump.read_text()), args.output)
    keys = ("bodies", "joints", "max_speed", "final_speed", "rest_lowest_rel", "max_joint_gap_rel")
    print(f"wrote {args.output}; drop: " + ", ".join(f"{k}={result.get(k)}" for k in keys))
    return 0 if result.get("passed") else 1


if __name__ == "__main__":
    sys.exit(main())
