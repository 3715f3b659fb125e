"""``capfit fit``, ``capfit convert`` and ``capfit demo``: one rig in, files out, no queue.

These are plain functions with typer annotations, registered by :mod:`worker.cli.main`: the
commands' interface. Their bodies are :mod:`worker.cli.fit_run` (without typer), which a plain
``fit`` / ``convert`` call reaches directly (:mod:`worker.cli.direct`, its argument table
generated from these annotations by :mod:`worker.cli.fastpath`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from worker.cli.fit_run import convert_command, fit_command, fit_rig
from worker.cli.reporting import out_console, run_guarded

CLIP_HELP = ("The default clip by name: the stage's time range, the selected animationClip "
             "variant, the colliders' time samples (default: the file's active clip, else the "
             "one with the most joint motion)")


def convert(
    input: Annotated[Path, typer.Argument(help="Rig file: .fbx .glb .gltf .usd .usda .usdc .usdz")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output stage (.usd/.usda/.usdc)")],
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Also print info notes")] = False,
    clip: Annotated[str | None, typer.Option("--clip", help=CLIP_HELP)] = None,
) -> None:
    """Convert a rig to a UsdSkel stage."""
    raise typer.Exit(convert_command(input, output, verbose=verbose, clip=clip))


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
    raise typer.Exit(fit_command(
        input, output, profile=profile, overrides=overrides, bake=bake, clip=clip,
        physics=physics, max_influences=max_influences, membership=membership,
        weighting=weighting, quiet=quiet, verbose=verbose, max_file_bytes=max_file_bytes,
        max_vertices=max_vertices, max_joints=max_joints,
        max_animation_samples=max_animation_samples, load_seconds=load_seconds,
        load_memory_bytes=load_memory_bytes))


def demo(
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder")] = Path(
        "capfit-out"),
) -> None:
    """Fit the built-in synthetic humanoid (no input file, no Redis, no network)."""

    def body() -> int:
        # numpy and pxr: only for the demo itself.
        from worker.core.synthetic import make_humanoid
        from worker.usd.skel import write_rig  # pxr: only for the demo itself

        source = output / "synthetic_humanoid.usda"
        write_rig(make_humanoid(bind_differs_from_rest=True).rig, source)
        out_console.print(f"synthetic rig written to {source}", markup=False)
        return fit_rig(source, output, "auto", None, True, "kinematic", 4, False, False)

    run_guarded(body)
