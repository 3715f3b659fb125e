"""Issue 12, item 1: a USD file composes only layers inside its own folder (or package).

Every layer, reference, payload and value clip a stage would read is confined *before* it is
opened (``worker.exchange.usd.open_confined``); anything else is the coded error
``IMPORT_REFERENCE_OUTSIDE_ROOTS``. Before the fix these files were fitted from a rig outside
every root with only a usd-core warning. Real usd-core files, the real loader child.
"""

from __future__ import annotations

import os
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from worker.core.limits import Limits
from worker.core.synthetic import make_humanoid
from worker.exchange import load_rig
from worker.issues import CapfitError
from worker.usd.skel import write_rig

LIMITS = Limits(load_seconds=60)


@pytest.fixture(scope="module")
def place(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``assets/`` (the file's folder) beside ``outside/private_rig.usda`` (a real rig)."""
    root = tmp_path_factory.mktemp("usdconfine")
    (root / "assets" / "parts").mkdir(parents=True)
    (root / "outside").mkdir()
    rig = make_humanoid(frames=3, sides=6).rig
    write_rig(rig, root / "outside" / "private_rig.usda")
    write_rig(rig, root / "assets" / "parts" / "own_rig.usda")
    return root


def _layer(folder: Path, name: str, body: str) -> Path:
    path = folder / name
    path.write_text("#usda 1.0\n" + body)
    return path


def _code(path: Path) -> tuple[str, str]:
    try:
        load_rig(path, LIMITS)
    except CapfitError as err:
        return err.code, err.issue.message
    return "imported", ""


PRIVATE_REL = "../outside/private_rig.usda"

CASES = {
    "sublayer_absolute": '(\n    subLayers = [@{abs}@]\n)\n',
    "sublayer_dotdot": f'(\n    subLayers = [@{PRIVATE_REL}@]\n)\n',
    "reference": f'(\n    defaultPrim = "Wrap"\n)\ndef SkelRoot "Wrap" (\n'
                 f'    references = @{PRIVATE_REL}@\n)\n{{\n}}\n',
    "payload_in_variant": '(\n    defaultPrim = "Wrap"\n)\ndef Xform "Wrap" (\n'
                          '    variants = {\n        string v = "a"\n    }\n'
                          '    prepend variantSets = "v"\n)\n{\n    variantSet "v" = {\n'
                          f'        "a" {{\n            def SkelRoot "In" (\n'
                          f'                payload = @{PRIVATE_REL}@\n            )\n'
                          '            {\n            }\n        }\n    }\n}\n',
    # The rig itself is inside; only a value clip names the private layer.
    "value_clip": '(\n    subLayers = [@./parts/own_rig.usda@]\n)\ndef Xform "C" (\n'
                  '    clips = {\n        dictionary default = {\n'
                  '            double2[] active = [(0, 0)]\n'
                  f'            asset[] assetPaths = [@{PRIVATE_REL}@]\n'
                  '            asset manifestAssetPath = @./parts/own_rig.usda@\n'
                  '            string primPath = "/private_rig"\n'
                  '            double2[] times = [(0, 0)]\n        }\n    }\n)\n{\n}\n',
    "clip_template": '(\n    subLayers = [@./parts/own_rig.usda@]\n)\ndef Xform "C" (\n'
                     '    clips = {\n        dictionary default = {\n'
                     '            string templateAssetPath = "../outside/clip.###.usda"\n'
                     '            double templateStartTime = 0\n'
                     '            double templateEndTime = 2\n'
                     '            double templateStride = 1\n'
                     '            string primPath = "/private_rig"\n        }\n    }\n)\n{\n}\n',
    # Refused by path: whether a file outside exists must not change the answer.
    "missing_outside": '(\n    subLayers = [@/nonexistent-capfit-dir/x.usda@]\n)\n',
    "expression": '(\n    subLayers = [@`"../outside/private_rig.usda"`@]\n)\n',
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_layer_outside_the_files_folder_is_refused(place: Path, case: str) -> None:
    body = CASES[case].replace("{abs}", str(place / "outside" / "private_rig.usda"))
    path = _layer(place / "assets", f"exfil_{case}.usda", body)
    code, message = _code(path)
    assert code == "IMPORT_REFERENCE_OUTSIDE_ROOTS", (code, message)
    assert str(place / "assets") in message


def test_a_symlink_inside_the_folder_that_points_out_is_refused(place: Path) -> None:
    link = place / "assets" / "innocent.usda"
    if not link.is_symlink():
        link.symlink_to(place / "outside" / "private_rig.usda")
    path = _layer(place / "assets", "exfil_link.usda", "(\n    subLayers = [@./innocent.usda@]\n)\n")
    assert _code(path)[0] == "IMPORT_REFERENCE_OUTSIDE_ROOTS"


def _usdz(path: Path, layer_text: str) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("root.usda", "#usda 1.0\n" + layer_text)
    return path


@pytest.mark.parametrize("target", ["absolute", "dotdot"])
def test_a_usdz_whose_layer_names_a_file_outside_is_refused(place: Path, target: str) -> None:
    asset = (str(place / "outside" / "private_rig.usda") if target == "absolute"
             else "../../outside/private_rig.usda")
    path = _usdz(place / "assets" / f"exfil_{target}.usdz",
                 f'(\n    subLayers = [@{asset}@]\n)\n')
    assert _code(path)[0] == "IMPORT_REFERENCE_OUTSIDE_ROOTS"


def test_layers_inside_the_folder_still_compose(place: Path) -> None:
    # With an internal reference and an inherit too (the same layer: no asset path).
    wrapper = _layer(place / "assets", "wrapper.usda",
                     '(\n    subLayers = [@./parts/own_rig.usda@]\n)\n'
                     'def Xform "A"\n{\n}\n'
                     'def Xform "C" (\n    references = </A>\n    inherits = </A>\n)\n{\n}\n')
    composed = load_rig(wrapper, LIMITS)
    direct = load_rig(place / "assets" / "parts" / "own_rig.usda", LIMITS)
    assert composed.skeleton.names == direct.skeleton.names
    assert [m.vertex_count for m in composed.meshes] == [m.vertex_count for m in direct.meshes]
    # No importer warning at all (each was IMPORT_WARNING before the codes were split).
    assert not [n for n in composed.notes if n.code.startswith("IMPORT_USD_") and n.severity == "warning"]


@pytest.mark.parametrize("case", ["sublayer_absolute", "sublayer_dotdot", "reference"])
def test_a_layer_in_an_asset_root_composes(place: Path, case: str, tmp_path: Path) -> None:
    """A studio's shared library beside the asset (``CAPFIT_ASSET_ROOTS``) may be composed;
    a folder that is neither the file's nor an asset root still may not."""
    body = CASES[case].replace("{abs}", str(place / "outside" / "private_rig.usda"))
    path = _layer(place / "assets", f"library_{case}.usda", body)
    library = Limits(load_seconds=60, layer_roots=(str(place / "outside"),))
    composed = load_rig(path, library)
    assert composed.skeleton.joint_count > 0 and composed.meshes
    elsewhere = Limits(load_seconds=60, layer_roots=(str(tmp_path),))
    with pytest.raises(CapfitError) as err:
        load_rig(path, elsewhere)
    assert err.value.code == "IMPORT_REFERENCE_OUTSIDE_ROOTS"
    assert str(tmp_path) in err.value.issue.message


def test_asset_roots_reach_the_loader_from_the_environment(place: Path) -> None:
    from worker.config import load_limits

    roots = f"{place / 'outside'}:{place / 'assets'}"
    limits = load_limits(env={"CAPFIT_ASSET_ROOTS": roots})
    assert limits.layer_roots == (str((place / "outside").resolve()),
                                  str((place / "assets").resolve()))
    assert load_limits(env={}).layer_roots == ()


@pytest.fixture
def fifo(place: Path) -> Iterator[tuple[Path, list[bool]]]:
    """A named pipe outside the folder and a thread that notices any process opening it for
    reading (a writer can open a FIFO without blocking only while a reader has it open)."""
    path = place / "outside" / f"pipe_{os.getpid()}_{time.monotonic_ns()}.usda"
    os.mkfifo(path)
    seen: list[bool] = []
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            try:
                fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:
                time.sleep(0.005)
                continue
            seen.append(True)
            os.close(fd)  # the reader sees the end of the file and goes on
    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        yield path, seen
    finally:
        stop.set()
        thread.join(5)
        path.unlink()


def test_the_outside_layer_is_never_opened(place: Path, fifo: tuple[Path, list[bool]]) -> None:
    pipe, seen = fifo
    path = _layer(place / "assets", "exfil_pipe.usda", f'(\n    subLayers = [@{pipe}@]\n)\n')
    code, message = _code(path)
    time.sleep(0.05)
    assert code == "IMPORT_REFERENCE_OUTSIDE_ROOTS", (code, message)
    assert not seen, "the loader opened the layer outside the folder before refusing it"


def test_a_search_path_that_resolves_outside_is_refused(place: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    # usd-core looks a bare "name.usda" up in PXR_AR_DEFAULT_SEARCH_PATH when it is not next
    # to the layer (the loader child inherits the variable).
    monkeypatch.setenv("PXR_AR_DEFAULT_SEARCH_PATH", str(place / "outside"))
    path = _layer(place / "assets", "exfil_search.usda",
                  "(\n    subLayers = [@private_rig.usda@]\n)\n")
    assert _code(path)[0] == "IMPORT_REFERENCE_OUTSIDE_ROOTS"
    # A bare name that resolves nowhere reads nothing: the stage's warning, as before.
    missing = _layer(place / "assets", "missing_sub.usda",
                     "(\n    subLayers = [@no_such_layer.usda@, @./parts/own_rig.usda@]\n)\n")
    rig = load_rig(missing, LIMITS)
    assert any("no_such_layer" in n.message for n in rig.notes if n.code == "IMPORT_USD_DIAGNOSTIC")
