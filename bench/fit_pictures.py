"""Before/after pictures of capfit's fits: the previews of an earlier commit next to today's.

Run from the project root::

    python bench/fit_pictures.py                          # the README's three characters
    python bench/fit_pictures.py --before-commit 60f3799 --rigs Fox.glb --out /tmp/pictures

"Before" is ``capfit fit`` of ``--before-commit`` (default :data:`BEFORE_COMMIT`, the fits
as they were before the fit-quality work): a temporary ``git worktree`` of that commit, run
with this venv's Python and that checkout first on ``PYTHONPATH``. "After" is ``capfit fit``
of the work tree. Both use the default profile choice and options. Each picture
(``docs/images/fit_before_after_<rig>.png``) has the two fits' front and side previews
(``preview_front.png``, ``preview_side.png``: capsules coloured by their worst QA finding)
in two labelled rows, and a line of figures from each report (largest radius, capsules,
union / mesh volume).

Only rigs whose licence allows redistributing renders belong in the repository (see
``../shared/rigs/MANIFEST.md``: the ``mixamo_`` files do not); :data:`REDISTRIBUTABLE` lists
the ones this script accepts for ``docs/images``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SHARED_RIGS = ROOT.parent / "shared" / "rigs"
IMAGES = ROOT / "docs" / "images"
BEFORE_COMMIT = "60f3799"

RIGS = ["quaternius_AnimatedHuman.fbx", "quaternius_Stegosaurus.fbx",
        "ufbx_maya_kenney_character_7700_binary.fbx"]
"""The README's characters: ballooned thighs and shoulders (AnimatedHuman), a tail tip left
bare and flat back plates (Stegosaurus), a head capsule poking above the skull (Kenney)."""

REDISTRIBUTABLE = {
    "quaternius_AnimatedHuman.fbx": "CC0-1.0 (Quaternius)",
    "quaternius_Stegosaurus.fbx": "CC0-1.0 (Quaternius)",
    "Fox.glb": "CC0-1.0 mesh (PixelMannen), CC-BY-4.0 rig (@tomkranis)",
    "mannequiny.glb": "CC-BY-4.0 (GDQuest and contributors)",
    "CesiumMan.glb": "CC-BY-4.0 (Cesium)",
    "AnimLabSimpleMale.fbx": "BSD-3-Clause (Jerome Eippers)",
    "ufbx_maya_kenney_character_7700_binary.fbx": "CC0-1.0 (Kenney)",
}
"""Rig -> its licence, for the rigs whose renders may be committed (MANIFEST.md)."""


def fit(rig: Path, out: Path, pythonpath: Path) -> Path:
    """``capfit fit`` of the worker at ``pythonpath``; returns the asset folder."""
    env = dict(os.environ, PYTHONPATH=str(pythonpath))
    # worker.cli.program.main; in older trees worker.cli.main.main, and before worker/cli/ was
    # a package, worker.cli.main.
    code = ("import worker, sys\nsys.argv[0] = 'capfit'\ntry:\n"
            "    from worker.cli.program import main\nexcept ModuleNotFoundError:\n    try:\n"
            "        from worker.cli.main import main\n    except ImportError:\n"
            "        from worker.cli import main\nmain()")
    done = subprocess.run([sys.executable, "-c", code, "fit", str(rig), "-o", str(out), "-q"],
                          env=env, cwd=str(out.parent), capture_output=True, text=True)
    asset = out / rig.stem
    if not (asset / "report.json").exists():
        raise SystemExit(f"capfit fit {rig.name} ({pythonpath}) wrote no report "
                         f"(exit {done.returncode}):\n{done.stdout}\n{done.stderr}")
    return asset


def figures(asset: Path) -> str:
    """One line of a fit's figures from its report.json."""
    report: dict[str, Any] = json.loads((asset / "report.json").read_text())
    colliders = report.get("colliders", [])
    largest = max(colliders, key=lambda c: c.get("radius_m", 0.0), default=None)
    volume = (report.get("qa") or {}).get("volume") or {}
    parts = [f"{len(colliders)} capsules"]
    if largest is not None:
        parts.append(f"largest radius {largest['radius_m']:.3g} m ({largest.get('part')})")
    if isinstance(volume.get("ratio"), int | float):
        parts.append(f"capsule union / mesh volume {volume['ratio']:.2f}")
    return ", ".join(parts)


def compose(rows: list[tuple[str, Path, str]], title: str) -> Any:
    """Rows of (label, asset folder, figures): front and side previews side by side."""
    from PIL import Image, ImageDraw, ImageFont

    def font(size: int) -> Any:
        try:
            return ImageFont.load_default(size=size)
        except TypeError:
            return ImageFont.load_default()

    pictures = [[Image.open(asset / name).convert("RGB")
                 for name in ("preview_front.png", "preview_side.png")] for _, asset, _ in rows]
    cell_h = max(im.height for row in pictures for im in row)
    width = max(sum(im.width for im in row) for row in pictures)
    label_h, title_h = 44, 40
    canvas = Image.new("RGB", (width, title_h + len(rows) * (label_h + cell_h)), "white")
    draw = ImageDraw.Draw(canvas)
    draw.text((10, 8), title, fill="black", font=font(22))
    y = title_h
    for (label, _, line), row in zip(rows, pictures, strict=True):
        draw.rectangle([0, y, width, y + label_h - 1], fill=(235, 235, 235))
        draw.text((10, y + 4), label, fill="black", font=font(20))
        draw.text((10, y + 26), line, fill=(60, 60, 60), font=font(14))
        x = 0
        for im in row:
            canvas.paste(im, (x, y + label_h))
            x += im.width
        y += label_h + cell_h
    return canvas


def _head() -> str:
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True, check=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "worker",
                            "profiles"], capture_output=True, text=True, check=True).stdout
    return rev + (" + uncommitted changes" if dirty.strip() else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--before-commit", default=BEFORE_COMMIT)
    parser.add_argument("--rigs", nargs="+", default=RIGS, help="rig file names in ../shared/rigs")
    parser.add_argument("--out", type=Path, default=IMAGES, help="folder of the pictures")
    parser.add_argument("--keep", type=Path, help="also keep both fits' asset folders here")
    args = parser.parse_args(argv)
    if args.out.resolve() == IMAGES.resolve():
        refused = [r for r in args.rigs if r not in REDISTRIBUTABLE]
        if refused:
            parser.error(f"renders of {', '.join(refused)} may not be committed (licence: "
                         "see ../shared/rigs/MANIFEST.md); use --out for a private folder")
    missing = [r for r in args.rigs if not (SHARED_RIGS / r).exists()]
    if missing:
        parser.error(f"not in ../shared/rigs: {', '.join(missing)}")
    args.out.mkdir(parents=True, exist_ok=True)
    after_label = _head()
    tmp = Path(tempfile.mkdtemp(prefix="capfit-pictures-"))
    tree = tmp / "before-tree"
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree),
                        args.before_commit], check=True)
        for name in args.rigs:
            rig = SHARED_RIGS / name
            before_dir, after_dir = tmp / "before", tmp / "after"
            before_dir.mkdir(exist_ok=True)
            after_dir.mkdir(exist_ok=True)
            print(f"  {name}: before ({args.before_commit}) ...", file=sys.stderr, flush=True)
            before = fit(rig, before_dir, tree)
            print(f"  {name}: after ({after_label}) ...", file=sys.stderr, flush=True)
            after = fit(rig, after_dir, ROOT)
            rows = [(f"before: {args.before_commit}", before, figures(before)),
                    (f"after: {after_label}", after, figures(after))]
            licence = REDISTRIBUTABLE.get(name, "not redistributable")
            image = compose(rows, f"{name} ({licence}): default profile and options")
            path = args.out / f"fit_before_after_{rig.stem}.png"
            image.save(path, format="PNG", optimize=True)
            print(path)
            if args.keep:
                for label, folder in (("before", before), ("after", after)):
                    dest = args.keep / label / rig.stem
                    shutil.rmtree(dest, ignore_errors=True)
                    shutil.copytree(folder, dest)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                       check=False, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
