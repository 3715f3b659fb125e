"""The ``capfit`` command line.

Every command reports problems as one line per issue starting with its code
(``PROFILE_UNKNOWN_BONE: ...``) on stderr, and exits 0 only when no error occurred. No
traceback reaches the user (set ``CAPFIT_DEBUG=1`` to see one).
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
import time

# One OpenBLAS thread per capfit process (before numpy loads it; a caller's setting wins): the
# fit's matrix products are small, and idle BLAS threads spinning after each one cost more
# CPU than they save (`capfit fit -q`, medians of 3 alternating: Michelle 2.96 -> 2.60 s CPU,
# ybot 2.37 -> 2.12 s). Queue workers run one process per job slot, so they gain nothing
# from BLAS threads either.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, cast

import typer

from worker.issues import CapfitError, Issue, Severity, issue

if TYPE_CHECKING:
    from rich.console import Console


class _ConsoleOnFirstUse:
    """A ``rich.console.Console`` made when first used: importing rich costs about 0.06 s of
    CPU, and a quiet fit with nothing to report prints nothing. (Console looks ``sys.stdout``
    / ``sys.stderr`` up when it writes, so making it later changes nothing.)"""

    def __init__(self, **options: Any) -> None:
        self._options = options
        self._console: Console | None = None

    def _made(self) -> Console:
        if self._console is None:
            from rich.console import Console

            self._console = Console(**self._options)
        return self._console

    def __getattr__(self, name: str) -> Any:
        return getattr(self._made(), name)

    # Special methods are looked up on the type, not through __getattr__: rich's Progress and
    # Live enter the console they are given.
    def __enter__(self) -> Console:
        return self._made().__enter__()

    def __exit__(self, *exc: object) -> None:
        self._made().__exit__(*exc)


app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Fit capsule colliders to skinned characters and write them into USD.")
err_console = cast("Console", _ConsoleOnFirstUse(stderr=True, highlight=False, soft_wrap=True))
out_console = cast("Console", _ConsoleOnFirstUse(highlight=False, soft_wrap=True))

EXIT_ERROR = 1
EXIT_USAGE = 2
MEMBERSHIPS = ("segment", "seed", "any", "dominant")
WEIGHTINGS = ("area", "vertex")
CLIP_HELP = ("The default clip by name: the stage's time range, the selected animationClip "
             "variant, the colliders' time samples (default: the file's active clip, else the "
             "one with the most joint motion)")


@app.callback()
def _root() -> None:
    """capfit: capsule colliders for skinned characters, in USD."""


def print_issues(issues: Iterable[Issue], show_info: bool = False) -> None:
    styles = {Severity.ERROR: "bold red", Severity.WARNING: "yellow", Severity.INFO: "dim"}
    for item in issues:
        if item.severity is Severity.INFO and not show_info:
            continue
        err_console.print(item.line(), style=styles[item.severity], markup=False)


def run_guarded(action: Callable[[], int]) -> None:
    """Run a command body; coded errors and unexpected exceptions become one line + exit 1."""
    try:
        code = action()
    except CapfitError as err:
        print_issues([err.issue])
        raise typer.Exit(EXIT_ERROR) from None
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    except (typer.Exit, typer.Abort):
        raise
    except Exception as err:
        if os.environ.get("CAPFIT_DEBUG"):
            raise
        # Redis (or a broker) out of reach is an outage, not a bug of ours.
        unreachable = type(err).__module__.split(".")[0] in ("redis", "kombu", "amqp")
        print_issues([issue("JOB_UNAVAILABLE" if unreachable else "JOB_INTERNAL",
                            detail=f"{type(err).__name__}: {err}")])
        raise typer.Exit(EXIT_ERROR) from None
    raise typer.Exit(code)


@app.command()
def convert(
    input: Annotated[Path, typer.Argument(help="Rig file: .fbx .glb .gltf .usd .usda .usdc .usdz")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output stage (.usd/.usda/.usdc)")],
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Also print info notes")] = False,
    clip: Annotated[str | None, typer.Option("--clip", help=CLIP_HELP)] = None,
) -> None:
    """Convert a rig to a UsdSkel stage."""

    def body() -> int:
        from worker.pipeline.convert import convert_file

        started = time.perf_counter()
        result = convert_file(input, output, clip=clip)
        print_issues(result.issues, show_info=verbose)
        rig = result.rig
        out_console.print(
            f"wrote {output} ({rig.skeleton.joint_count} joints, {len(rig.meshes)} meshes, "
            f"{len(rig.animations)} clips) in {time.perf_counter() - started:.2f} s",
            markup=False)
        return 0

    run_guarded(body)


def _print_fit_summary(result: Any) -> None:
    from rich.table import Table

    report = result.report
    table = Table(title=f"{report.asset}: {len(report.colliders)} colliders "
                  f"(profile {report.profile.name})", show_lines=False)
    for column in ("part", "head -> tail", "radius m", "height m", "verts", "inside"):
        table.add_column(column, justify="right" if column not in ("part", "head -> tail")
                         else "left")
    for c in report.colliders:
        table.add_row(c.part, f"{c.head_joint} -> {c.tail_joint}", f"{c.radius_m:.4f}",
                      f"{c.height_m:.4f}", str(c.vertex_count), f"{c.inside_fraction:.0%}")
    out_console.print(table)
    if report.stage.default_clip is not None:
        out_console.print(f"clip:       {report.stage.default_clip} "
                          f"({report.stage.default_clip_reason})", markup=False)
    out_console.print(f"root layer: {report.outputs.root_layer}", markup=False)
    out_console.print(f"report:     {report.outputs.report}", markup=False)


def _fit(input: Path, output: Path, profile: str, overrides: Path | None, bake: bool,
         physics: str, max_influences: int, quiet: bool, verbose: bool,
         limits: dict[str, float | None] | None = None, clip: str | None = None,
         membership: str | None = None, weighting: str = "area") -> int:
    from worker.config import load_limits
    from worker.core.fitting import FitOptions
    from worker.pipeline.fit import FitRequest, fit_asset

    request = FitRequest(input_path=input, output_dir=output / input.stem, profile=profile,
                         overrides=overrides, bake=bake, physics=physics,
                         options=FitOptions(max_influences=max_influences,
                                            weighting=weighting),  # type: ignore[arg-type]
                         limits=load_limits(limits), clip=clip,
                         membership=membership)  # type: ignore[arg-type]  # checked in fit()
    result = fit_asset(request)
    print_issues(result.issues, show_info=verbose)
    if not quiet:
        _print_fit_summary(result)
    return 0 if result.ok else EXIT_ERROR


@app.command()
def fit(
    input: Annotated[Path, typer.Argument(help="Rig file: .fbx .glb .gltf .usd .usda .usdc .usdz")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder; the asset goes "
                                         "into OUTPUT/<asset>/")],
    profile: Annotated[str, typer.Option("--profile", help="auto, auto-bones (parts from the "
                                         "skeleton), a shipped profile name, or a path to a "
                                         "CSV / XLSX profile")] = "auto",
    overrides: Annotated[Path | None, typer.Option("--overrides", help="Per-asset overrides "
                         "(JSON/YAML); default: <input>.capfit.yaml|json if present")] = None,
    bake: Annotated[bool, typer.Option("--bake", help="Also write a layer of time-sampled "
                                       "collider transforms per clip (baked/<clip>.usda; the "
                                       "default clip's are in colliders.usda anyway)")] = False,
    clip: Annotated[str | None, typer.Option("--clip", help=CLIP_HELP)] = None,
    physics: Annotated[str, typer.Option("--physics", help="kinematic (animated kinematic "
                                         "bodies), none (colliders only) or ragdoll (kinematic "
                                         "hit boxes + a dynamic ragdoll layer)")] = "kinematic",
    max_influences: Annotated[int, typer.Option("-k", "--max-influences",
                                                help="Influences kept per vertex")] = 4,
    membership: Annotated[str | None, typer.Option(
        "--membership", help="Which vertices measure a part, for every part whose profile "
        "row does not set Membership: segment (the part's own segment; the default), seed "
        "(the seed tool's rule: any kept influence on the head or tail bone, counted as the "
        "seed counts), any (the seed's members, each vertex once), dominant (strongest "
        "influence only)")] = None,
    weighting: Annotated[str, typer.Option(
        "--weighting", help="How a part's members weigh in its radius median: area (each "
        "vertex by the surface around it, so dense joint loops do not pull the radius in; "
        "the default) or vertex (each vertex once, as the seed). Seed and any parts always "
        "count per vertex")] = "area",
    quiet: Annotated[bool, typer.Option("-q", "--quiet", help="No summary table")] = False,
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Also print info notes")] = False,
    max_file_bytes: Annotated[int | None, typer.Option(
        "--max-file-bytes", help="Largest input file (default $CAPFIT_MAX_FILE_BYTES or "
        "512 MiB)")] = None,
    max_vertices: Annotated[int | None, typer.Option(
        "--max-vertices", help="Most vertices (default $CAPFIT_MAX_VERTICES or 5000000)")] = None,
    max_joints: Annotated[int | None, typer.Option(
        "--max-joints", help="Most joints (default $CAPFIT_MAX_JOINTS or 4096)")] = None,
    max_animation_samples: Annotated[int | None, typer.Option(
        "--max-animation-samples", help="Most frames x joints over all clips (default "
        "$CAPFIT_MAX_ANIMATION_SAMPLES or 2000000)")] = None,
    load_seconds: Annotated[float | None, typer.Option(
        "--load-seconds", help="Wall time of the process reading the file (default "
        "$CAPFIT_LOAD_SECONDS or 300)")] = None,
    load_memory_bytes: Annotated[int | None, typer.Option(
        "--load-memory-bytes", help="Address space that process may add to "
        "its own start-up footprint (default $CAPFIT_LOAD_MEMORY_BYTES, else derived from the "
        "other limits: 256 MiB + file size + 1 KiB per vertex and per animation sample)")] = None,
) -> None:
    """Fit capsule colliders and write OUTPUT/<asset>/ (root layer, rig, colliders, report).

    Exceeding a limit is the coded error IMPORT_LIMIT_EXCEEDED (IMPORT_LOADER_TIMEOUT for time).
    """
    if physics not in ("kinematic", "none", "ragdoll"):
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--physics must be kinematic, none or "
                            f"ragdoll, not {physics!r}")])
        raise typer.Exit(EXIT_USAGE)
    if membership is not None and membership not in MEMBERSHIPS:
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--membership must be one of "
                            f"{', '.join(MEMBERSHIPS)}, not {membership!r}")])
        raise typer.Exit(EXIT_USAGE)
    if weighting not in WEIGHTINGS:
        print_issues([issue("JOB_BAD_REQUEST", detail=f"--weighting must be one of "
                            f"{', '.join(WEIGHTINGS)}, not {weighting!r}")])
        raise typer.Exit(EXIT_USAGE)
    limits: dict[str, float | None] = {
        "max_file_bytes": max_file_bytes, "max_vertices": max_vertices, "max_joints": max_joints,
        "max_animation_samples": max_animation_samples, "load_seconds": load_seconds,
        "load_memory_bytes": load_memory_bytes}
    run_guarded(lambda: _fit(input, output, profile, overrides, bake, physics, max_influences,
                             quiet, verbose, limits, clip, membership, weighting))


@app.command()
def demo(
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder")] = Path(
        "capfit-out"),
) -> None:
    """Fit the built-in synthetic humanoid (no input file, no Redis, no network)."""

    def body() -> int:
        from worker.core.synthetic import make_humanoid
        from worker.usd.skel import write_rig

        source = output / "synthetic_humanoid.usda"
        write_rig(make_humanoid(bind_differs_from_rest=True).rig, source)
        out_console.print(f"synthetic rig written to {source}", markup=False)
        return _fit(source, output, "auto", None, True, "kinematic", 4, False, False)

    run_guarded(body)


def _register_extensions() -> None:
    """Command groups that live in their own modules (queue, QA) add themselves here."""
    import importlib

    for name in ("worker.cli_profiles", "worker.cli_queue", "worker.cli_qa"):
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:
                continue
            raise
        module.register(app)


# Run as ``python -m worker.cli``, this file is ``__main__``, and the command groups import
# ``worker.cli`` again under its own name: that module registers them and runs the command.
if __name__ != "__main__":
    _register_extensions()


def main(argv: list[str] | None = None) -> Any:
    """Console-script entry point.

    A plain ``fit`` or ``convert`` call runs its command directly (see
    :mod:`worker.cli_fastpath`: typer's argument handling costs more CPU than a small fit);
    everything else, help and errors included, goes through typer.
    """
    args = list(argv if argv is not None else sys.argv[1:])
    from worker.cli_fastpath import direct_call

    call = direct_call(args, {"fit": fit, "convert": convert})
    if call is None:
        return app(args=args, prog_name="capfit")
    try:
        call()
    except typer.Exit as done:
        sys.exit(done.exit_code)
    except OSError as err:  # as click does: a closed pipe (capfit fit ... | head) is exit 1
        if err.errno != errno.EPIPE:
            raise
        sys.exit(1)
    sys.exit(0)


def run() -> NoReturn:
    """The ``capfit`` program (console script, ``python -m worker``): :func:`main`, then the
    process ends without the interpreter's teardown.

    Tearing down a process that has loaded numpy, pxr and pydantic (every module's objects
    freed one by one, then OpenUSD's static destructors) costs about 0.1 s of CPU, a tenth of
    a small ``capfit fit`` (mixamo_ybot, medians of 9 alternating: 1.19 -> 1.06 s), and
    leaves nothing behind that the caller sees: every file capfit writes is closed when its
    step ends. What an exit does that matters is done here, in the interpreter's order:
    the atexit handlers, then Python's and C's standard streams flushed; the status is the
    ``SystemExit``'s, as Python would give it. With a non-daemon thread still running, or a
    stream that cannot be flushed, the interpreter exits as usual (it joins the thread,
    reports the stream). An exception other than ``SystemExit`` leaves as usual too.
    """
    import atexit
    import ctypes
    import gc
    import threading

    if sys.argv[1:2] in (["fit"], ["convert"]):
        # One job, then the process ends: no cyclic garbage collection. A fit's own objects
        # form no reference cycles (tests/test_cli_exit.py checks it), so the collector's
        # passes only traverse, again and again, the objects the imports made: ~50 ms of CPU
        # per fit (mixamo_ybot, Michelle: 120 young, 11 middle and one full pass).
        gc.disable()
    code: str | int | None = None
    try:
        main()
    except SystemExit as done:
        code = done.code
    if any(t.is_alive() and not t.daemon for t in threading.enumerate()
           if t is not threading.main_thread()):
        sys.exit(code)
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # as Python does with sys.exit("message"), before its teardown
        with contextlib.suppress(Exception):
            print(code, file=sys.stderr)
        status = 1
    atexit._run_exitfuncs()  # runs and clears them: a fallback exit below does not rerun them
    try:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
    except (OSError, ValueError):
        sys.exit(status)
    ctypes.CDLL(None).fflush(None)  # C stdio of native libraries, as exit() would
    os._exit(status)


if __name__ == "__main__":
    from worker import cli as _cli

    _cli.run()
