"""The wheel, installed as a user installs it: built from a clean copy of the committed tree
(``git archive HEAD``: what a release would hold, not the work tree's leftovers), installed
into a fresh venv (no editable install, no access to this checkout), and it fits the
synthetic rig with the shipped profiles and writes a stage usd-core reads back.

The dependencies come from the package index through pip's cache, so a rerun downloads
nothing (measured on the 2-core machine: 86 s with a cold cache, 71 s warm, most of it pip
installing usd-core, numpy and the rest into the venv).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from tests.fit_checks import physics_capsules
from tests.support import ROOT

pytestmark = pytest.mark.slow

REPO = ROOT


def _run(cmd: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    # No PYTHONPATH: the test runs with this checkout on it, the installed wheel must not.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{' '.join(cmd)} exited {done.returncode}:\n{done.stdout[-3000:]}\n" \
                                 f"{done.stderr[-3000:]}"
    return done


def test_wheel_installs_and_fits(tmp_path: Path, humanoid_glb: Path) -> None:
    git = shutil.which("git")
    if git is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: no committed tree to build the wheel from")
    from worker import __version__

    start = time.monotonic()
    src = tmp_path / "src"
    src.mkdir()
    archive = subprocess.run([git, "-C", str(REPO), "archive", "HEAD"], capture_output=True,
                             check=True, timeout=60).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True, timeout=60)
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"),
          str(src)], tmp_path, 300)
    (wheel,) = (tmp_path / "dist").glob("capfit-*.whl")
    assert wheel.name.startswith(f"capfit-{__version__}-")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    # What the committed tree ships (the archive), not the work tree's uncommitted files.
    shipped = {f"worker/_data/profiles/{p.name}" for p in (src / "profiles").glob("*.csv")}
    schemas = {f"worker/_data/schemas/{p.name}" for p in (src / "schemas").iterdir()}
    assert shipped and schemas and (shipped | schemas) <= names, sorted((shipped | schemas) - names)
    built = time.monotonic()

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path, 120)
    python = venv / "bin" / "python"
    _run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", str(wheel)],
         tmp_path, 600)
    installed = time.monotonic()

    probe = _run([str(python), "-c",
                  "import importlib.metadata, json, worker\n"
                  "from worker.resources import schema_dir, shipped_profiles_dir\n"
                  "print(json.dumps({'file': worker.__file__, 'version': worker.__version__,\n"
                  "  'dist': importlib.metadata.version('capfit'),\n"
                  "  'profiles': str(shipped_profiles_dir()), 'schemas': str(schema_dir())}))"],
                 tmp_path, 60)
    found = json.loads(probe.stdout)
    assert found["version"] == found["dist"] == __version__
    for key in ("file", "profiles", "schemas"):
        assert Path(found[key]).is_relative_to(venv), (key, found[key])
    listed = _run([str(venv / "bin" / "capfit"), "profiles", "list"], tmp_path, 120).stdout
    assert "mixamo" in listed, listed

    rig = humanoid_glb
    _run([str(venv / "bin" / "capfit"), "fit", str(rig), "-o", str(tmp_path / "out")], tmp_path, 300)
    print(f"wheel: build {built - start:.1f} s, venv + install {installed - built:.1f} s, "
          f"fit {time.monotonic() - installed:.1f} s")

    from pxr import Usd

    (report_path,) = (tmp_path / "out").glob("*/report.json")
    report = json.loads(report_path.read_text())
    # The profile came from inside the installed package, not from this checkout.
    assert Path(report["profile"]["path"]).is_relative_to(venv), report["profile"]
    stage = Usd.Stage.Open(report["outputs"]["root_layer"])
    assert stage, "the output stage does not open"
    capsules = physics_capsules(stage)
    assert capsules and len(capsules) == len(report["colliders"]), sorted(capsules)
