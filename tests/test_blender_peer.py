"""Blender (``bpy`` 5.0.1 in ``.venv-blender``) as an independent reader of every shared rig and
of capfit's output for it (issue 11): bind-pose bounds, skinned animation, and the round trip
of capfit's root layer with its colliders. ``bench/blender_peer.py`` does the work (one Blender
process per rig); ``python bench/blender_peer.py --report`` writes the same figures to
``docs/blender_peer_results.md``.

Without the Blender venv these tests skip locally (the reason says how to create it) and fail
in CI (``CI=true``: ``scripts/test.sh`` creates the venv first). A rig Blender's importer cannot
read is skipped for the checks that need Blender to read it, with Blender's message.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.support import ROOT, shared_rig, shared_rigs_with_suffix

_SPEC = importlib.util.spec_from_file_location("blender_peer", ROOT / "bench" / "blender_peer.py")
assert _SPEC is not None and _SPEC.loader is not None
peer = importlib.util.module_from_spec(_SPEC)
sys.modules["blender_peer"] = peer
_SPEC.loader.exec_module(peer)

RIGS = shared_rigs_with_suffix(*peer.SUFFIXES)
SYNTHETIC = "<synthetic humanoid>"
_RESULTS: dict[str, dict[str, Any]] = {}


def _need_blender() -> None:
    if peer.venv_python().exists():
        return
    message = ("no Blender venv at .venv-blender: run `python bench/blender_peer.py --setup` "
               "(bpy 5.0.1 from PyPI, about 375 MB, CPython 3.11)")
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message + " -- scripts/test.sh creates it in CI; these tests must not skip")
    pytest.skip(message)


def _rig_path(name: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    if name != SYNTHETIC:
        return shared_rig(name)
    from worker.core.synthetic import make_humanoid
    from worker.usd.skel import write_rig

    path = tmp_path_factory.mktemp("synthetic") / "synthetic_humanoid.usda"
    write_rig(make_humanoid(bind_differs_from_rest=True, frames=12).rig, path)
    return path


def measured(name: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The three checks' figures for one rig: one fit and one Blender process, shared by the
    rig's three tests."""
    _need_blender()
    if name not in _RESULTS:
        rig = _rig_path(name, tmp_path_factory)
        _RESULTS[name] = peer.check_rig(rig, tmp_path_factory.mktemp("blender_peer"))
        print(peer.summary_line(_RESULTS[name]))
    return _RESULTS[name]


def _readable(result: dict[str, Any]) -> None:
    if "blender_error" in result:
        pytest.skip(f"Blender {result['blender']} cannot read {result['rig']}: "
                    f"{result['blender_error']}")


ALL = [SYNTHETIC, *RIGS]


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.parametrize("name", ALL)
def test_bind_pose_bounds_match_blender(name: str, tmp_path_factory) -> None:
    """capfit's skinned meshes at bind (points x geomBindTransform x the skeleton's world, in
    metres, Z up) have Blender's bounding box: each extent within 1 %."""
    result = measured(name, tmp_path_factory)
    _readable(result)
    bind = result["bind"]
    assert "why" not in bind, bind["why"]
    assert bind["max_extent_error"] <= peer.TOLERANCE, (
        f"extents capfit {bind['capfit_extent_m']} m, Blender {bind['blender_extent_m']} m")
    assert bind["passed"]


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.parametrize("name", ALL)
def test_animation_matches_blender(name: str, tmp_path_factory) -> None:
    """At 5 samples of capfit's default clip, UsdSkel's skinned points and Blender's evaluated
    meshes (the same clip, the same second) are within 1 % of the height (Chamfer)."""
    result = measured(name, tmp_path_factory)
    _readable(result)
    animation = result["animation"]
    assert "why" not in animation, animation["why"]
    if result["clip"] is not None:
        assert len(result["sample_codes"]) >= min(peer.SAMPLES, result["clip_samples"])
        start = animation["clip_start_s"]
        assert abs(start["capfit"] - start["blender_first_key"]) <= 0.5 / result["tcps"], (
            f"the clip starts at {start['capfit']} s in capfit, {start['blender_first_key']} s "
            "in Blender")
    assert animation["max_chamfer_rel"] <= peer.TOLERANCE, (
        f"Chamfer / height per sample {animation['chamfer_rel']} (time codes "
        f"{result['sample_codes']} -> Blender frames {animation['frames']}, action "
        f"{animation['action']!r})")


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.parametrize("name", ALL)
def test_round_trip_colliders_follow_in_blender(name: str, tmp_path_factory) -> None:
    """Blender imports capfit's root layer: its frame range is the default clip's, and every
    collider is within 1 % of the height of capfit's baked transform at 5 samples."""
    result = measured(name, tmp_path_factory)
    trip = result["round_trip"]
    assert "why" not in trip, trip["why"]
    assert trip["frame_range_ok"], (
        f"Blender's range {trip['blender_frame_range']}, the clip's {result['clip_range']}")
    assert not trip["missing_in_blender"]
    assert trip["max_centre_error_rel"] <= peer.TOLERANCE, (
        f"{trip['worst_collider']}: {trip['max_centre_error_rel']:.3g} of the height")
    assert not trip["frozen_in_blender"], "these colliders move in capfit but not in Blender"
    if trip["mesh_chamfer_rel"] is not None:  # and the character moves with them
        assert trip["mesh_chamfer_rel"] <= peer.TOLERANCE, (
            f"Blender plays capfit's skinned meshes {trip['mesh_chamfer_rel']:.3g} of the "
            "height away from UsdSkel's skinning of them")


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.parametrize("name", ALL)
def test_checks_would_see_a_wrong_frame(name: str, tmp_path_factory) -> None:
    """The same comparisons against Blender's samples in reverse order fail: the figures above
    are small because the frames line up, not because the checks cannot see a difference."""
    result = measured(name, tmp_path_factory)
    if result["clip"] is None:
        pytest.skip(f"{result['rig']} has no animation")
    moves = result["round_trip"].get("moving_in_capfit", 0)
    if not moves:
        pytest.skip(f"{result['rig']}'s default clip {result['clip']!r} moves no collider "
                    "by more than 2 % of the height")
    assert result["round_trip"]["reversed_centre_error_rel"] > peer.TOLERANCE
    if "blender_error" not in result:
        assert result["animation"]["reversed_chamfer_rel"] > peer.TOLERANCE


# -- the comparison's own pieces (no Blender, no shared rigs) --------------------------------


def test_chamfer_is_order_free_and_measures_offsets() -> None:
    rng = np.random.default_rng(3)
    points = rng.normal(size=(500, 3))
    assert peer.chamfer(points, points[rng.permutation(500)]) == pytest.approx(0, abs=1e-7)
    shifted = points + np.array([0.0, 0.0, 1e-3])  # far below the points' spacing: nearest = own copy
    assert peer.chamfer(points, shifted) == pytest.approx(1e-3, rel=1e-3)
    many = rng.normal(size=(9000, 3))  # queries strided down to MAX_QUERIES
    assert peer.chamfer(many, many + np.array([2e-3, 0, 0])) == pytest.approx(2e-3, rel=1e-2)


def test_samples_spread_over_the_clip() -> None:
    assert peer._spread([float(t) for t in range(10, 31)]) == [10.0, 15.0, 20.0, 25.0, 30.0]
    assert peer._spread([1.0, 2.0]) == [1.0, 2.0]


def test_flat_axis_measured_against_the_largest_extent() -> None:
    plane = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 1e-9]], dtype=float)
    _, _, errors = peer._extent_errors(plane, plane)
    assert errors.max() == 0
    _, _, errors = peer._extent_errors(plane * [1, 1, 0], plane)
    assert errors.max() <= 1e-6
    _, _, errors = peer._extent_errors(plane * [1.02, 1, 1], plane)
    assert errors.max() == pytest.approx(0.02)


def test_y_up_centimetres_become_z_up_metres(tmp_path: Path) -> None:
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    converted = peer._to_metres_z_up(np.array([[1.0, 180.0, 20.0]]), stage)
    # Blender's Y-up import: the character's height (Y) becomes Z, its front (+Z) becomes -Y.
    assert converted.tolist() == [[0.01, -0.2, 1.8]]


def test_missing_blender_venv_fails_in_ci_and_skips_elsewhere(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(peer, "VENV", tmp_path / "no-venv")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="must not skip"):
        _need_blender()
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception, match=r"blender_peer\.py --setup"):
        _need_blender()


def test_script_compiles() -> None:
    import py_compile

    py_compile.compile(str(ROOT / "bench" / "blender_peer.py"), doraise=True)


def test_results_page_keeps_its_hand_written_findings(tmp_path: Path) -> None:
    page = tmp_path / "results.md"
    peer.write_page("# old figures", page)
    page.write_text(page.read_text().replace("(Hand-written: what the figures mean.)",
                                             "quaternius: the root joint's scale"))
    peer.write_page("# new figures", page)
    text = page.read_text()
    assert "# new figures" in text and "# old figures" not in text
    assert "quaternius: the root joint's scale" in text
