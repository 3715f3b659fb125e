"""``worker.cli.program.run``: the ``capfit`` program ends without the interpreter's teardown, and
nothing a normal exit gives the caller is lost (status, atexit handlers, buffered output)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from worker.cli import program

ROOT = Path(__file__).resolve().parents[1]


def _program(body: str) -> subprocess.CompletedProcess[str]:
    """Run ``body`` (which replaces ``program.main``) then ``program.run()`` in a fresh interpreter,
    its stdout and stderr pipes (so Python's stdout and C's are block-buffered)."""
    code = ("import atexit, ctypes, sys\nfrom worker.cli import program\n" + body
            + "\nprogram.run()\nprint('not reached')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=60)


def test_status_atexit_and_buffered_output_survive() -> None:
    done = _program(
        "atexit.register(lambda: print('atexit ran'))\n"
        "def main():\n"
        "    print('python out', end='')\n"
        "    sys.stderr.write('python err')\n"
        "    ctypes.CDLL(None).printf(b'c out ')\n"  # libc's stdout buffer, a pipe
        "    sys.exit(3)\n"
        "program.main = main")
    assert done.returncode == 3
    assert done.stdout.count("python out") == 1 and "atexit ran" in done.stdout
    assert "c out" in done.stdout and "not reached" not in done.stdout
    assert done.stderr == "python err"


@pytest.mark.parametrize(("exit_call", "status", "err"), [
    ("sys.exit()", 0, ""), ("sys.exit(None)", 0, ""), ("return None", 0, ""),
    ("sys.exit(True)", 1, ""), ("sys.exit(258)", 2, ""), ("sys.exit('bad input')", 1,
                                                         "bad input\n")])
def test_status_is_what_python_would_give(exit_call: str, status: int, err: str) -> None:
    done = _program(f"def main():\n    {exit_call}\nprogram.main = main")
    plain = subprocess.run([sys.executable, "-c", f"import sys\ndef main():\n    {exit_call}\n"
                            "main()"], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stderr) == (plain.returncode, plain.stderr) == (status, err)


def test_an_exception_leaves_as_usual() -> None:
    done = _program("def main():\n    raise RuntimeError('boom')\nprogram.main = main")
    assert done.returncode == 1
    assert "Traceback" in done.stderr and "RuntimeError: boom" in done.stderr


def test_a_running_thread_gets_the_usual_exit(monkeypatch: pytest.MonkeyPatch) -> None:
    """A non-daemon thread still running: SystemExit is raised (the interpreter joins the
    thread), no os._exit."""
    release = threading.Event()
    worker = threading.Thread(target=release.wait)
    worker.start()

    def main() -> None:
        sys.exit(4)

    monkeypatch.setattr(program, "main", main)
    try:
        with pytest.raises(SystemExit) as done:
            program.run()
    finally:
        release.set()
        worker.join()
    assert done.value.code == 4


def test_python_m_worker_runs_a_command() -> None:
    """``python -m worker`` is ``run``: a coded error's line and status reach the caller."""
    done = subprocess.run([sys.executable, "-m", "worker", "fit", "no/such/rig.fbx", "-o",
                           "out", "-q"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert done.returncode == 1
    assert done.stderr.startswith("IMPORT_FILE_NOT_FOUND")
    help_text = subprocess.run([sys.executable, "-m", "worker", "--help"], capture_output=True,
                               text=True, cwd=ROOT, timeout=60)
    assert help_text.returncode == 0 and "fit" in help_text.stdout


def test_a_fit_leaves_no_cyclic_garbage(tmp_path: Path, humanoid_glb: Path) -> None:
    """``capfit fit`` runs without the cyclic garbage collector (see ``worker.cli.program.run``): that
    costs no memory only while a fit's objects form no reference cycles. A second fit in this
    process (the first one did the imports) leaves nothing for the collector."""
    import gc

    from worker.pipeline.fit import FitRequest, fit_asset

    fit_asset(FitRequest(humanoid_glb, tmp_path / "first"))
    gc.collect()
    gc.disable()
    try:
        result = fit_asset(FitRequest(humanoid_glb, tmp_path / "second", bake=True))
        unreachable = gc.collect()
    finally:
        gc.enable()
    assert result.report.colliders and (tmp_path / "second" / "preview_frames.png").exists()
    assert unreachable == 0


@pytest.mark.parametrize(("command", "collecting"), [("fit", False), ("convert", False),
                                                      ("profiles", True), ("--help", True)])
def test_only_one_job_commands_run_without_the_collector(command: str, collecting: bool) -> None:
    """fit and convert are one job per process; every other command (queue workers, the API
    server) keeps the cyclic garbage collector."""
    done = _program(f"import gc\nsys.argv[1:] = [{command!r}]\n"
                    "program.main = lambda: print(gc.isenabled(), end='')")
    assert done.returncode == 0 and done.stdout == str(collecting)
