"""Issue 12 item 5: FBX arrays that inflate to gigabytes are refused before anything inflates,
and each loader's memory limit follows the input limits.

The files are written here (``tests/fbx_craft.py``): a 2.3 MB binary FBX whose ``Vertices``
declares 300 M doubles (deflated zeros, ~1000:1), the same with a 500 M-int
``PolygonVertexIndex`` (4.3 MB), cluster weights, curve keys, normals, a stream that inflates
far beyond its header, and ASCII files declaring such counts. Before the pre-scan the loader
inflated them: 15-55 s and 2.5-6.1 GB per file (RELIABILITY.md, security section).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from tests.fbx_craft import Arr, bomb_ascii, bomb_binary, bomb_records, fbx_binary, zeros_deflate
from tests.support import shared_rig, shared_rigs_with_suffix
from worker.core.limits import Limits, derived_load_memory
from worker.issues import CapfitError

FBX_FILES = shared_rigs_with_suffix(".fbx")


def _status() -> dict[str, int]:
    with open("/proc/self/status") as fh:
        return {line.split(":")[0]: int(line.split()[1]) * 1024 for line in fh
                if line.startswith(("VmRSS", "VmHWM", "VmSize", "VmPeak"))}


def _load_measured(path: Path, limits: Limits) -> tuple[Any, float, int]:
    """Runs in the loader's forked child (as in production): the load's outcome (the issue
    or "loaded"), its seconds, and how far the child's peak RSS rose above its start."""
    from worker.exchange.fbx import load_fbx

    start = _status()
    began = time.perf_counter()
    try:
        load_fbx(path, limits)
        outcome: Any = "loaded"
    except CapfitError as err:
        outcome = err.issue
    return outcome, time.perf_counter() - began, _status()["VmHWM"] - start["VmRSS"]


def _refused(path: Path, limits: Limits | None = None) -> tuple[Any, float, int]:
    from worker.exchange.sandbox import run_isolated

    limits = limits or Limits()
    began = time.perf_counter()
    issue, _, grew = run_isolated(_load_measured, path, limits, timeout=120,
                                  memory_bytes=limits.load_memory_bytes, file=str(path))
    return issue, time.perf_counter() - began, grew


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("version", [7400, 7500])
def test_compressed_vertices_refused_before_inflating(tmp_path: Path, version: int) -> None:
    data = bomb_binary(version, vertices=100_000_000)  # 300 M doubles: 2.4 GB inflated
    assert len(data) < 4_000_000
    issue, seconds, grew = _refused(_write(tmp_path, "bomb.fbx", data))
    assert issue != "loaded" and issue.code == "IMPORT_LIMIT_EXCEEDED", issue
    assert issue.pointer == 'Objects/Geometry/Vertices ("Body")'
    assert "100000000" in issue.message and "vertex count" in issue.message
    # Before: 15 s and 2.5 GB (60 M vertices), 31 s and 4.6 GB (100 M: ufbx gave up).
    assert seconds < 2.0 and grew < 64 << 20, (seconds, grew)


def test_compressed_indices_refused(tmp_path: Path) -> None:
    """The 4.3 MB file of the issue: 300 M doubles and a 500 M-int PolygonVertexIndex."""
    both = bomb_binary(vertices=100_000_000, indices=500_000_000)
    assert len(both) < 5_000_000
    issue, seconds, grew = _refused(_write(tmp_path, "both.fbx", both))
    assert issue.code == "IMPORT_LIMIT_EXCEEDED" and "Vertices" in issue.pointer
    assert seconds < 2.0 and grew < 64 << 20, (seconds, grew)
    # Indices alone (a few vertices): over 16 indices per allowed vertex.
    limits = Limits(max_vertices=1_000_000)
    issue, seconds, grew = _refused(
        _write(tmp_path, "idx.fbx", bomb_binary(indices=500_000_000)), limits)
    assert issue.code == "IMPORT_LIMIT_EXCEEDED", issue
    assert issue.pointer == 'Objects/Geometry/PolygonVertexIndex ("Body")'
    assert "polygon-vertex indices" in issue.message and "16000000" in issue.message
    assert seconds < 2.0 and grew < 64 << 20, (seconds, grew)


@pytest.mark.parametrize(("counts", "limits", "pointer", "what"), [
    # The arrays' own limits (low limits: with the defaults the inflated bytes come first).
    ({"weights": 100_000}, Limits(max_vertices=1000),
     'Objects/Deformer/Weights ("Cluster Hips")',
     "skin cluster weights (declared) is 100000, over the limit of 32000"),
    ({"keys": 100_000}, Limits(max_animation_samples=1000), "Objects/AnimationCurve/KeyTime",
     "animation curve keys (declared) is 100000, over the limit of 9000"),
    # With the defaults: the keys' own limit; for the others the inflated bytes (64 MiB + 64 x
    # the file's size) come first, whichever array takes the sum over, even one with no limit
    # of its own.
    ({"weights": 400_000_000}, None, 'Objects/Deformer/Indexes ("Cluster Hips")',
     "array data once inflated"),
    ({"keys": 300_000_000}, None, "Objects/AnimationCurve/KeyTime",
     "animation curve keys (declared) is 300000000, over the limit of 18000000"),
    ({"normals": 100_000_000}, None, "Objects/Geometry/LayerElementNormal/Normals",
     "array data once inflated"),
    # Under the vertex limit, but 96 MB of zeros in a 94 kB file.
    ({"vertices": 4_000_000}, None, "Objects/Geometry/Vertices", "array data once inflated"),
])
def test_other_compressed_arrays_refused(tmp_path: Path, counts: dict[str, int],
                                         limits: Limits | None, pointer: str, what: str
                                         ) -> None:
    path = _write(tmp_path, "bomb.fbx", bomb_binary(**counts))
    issue, seconds, grew = _refused(path, limits)
    assert issue != "loaded" and issue.code == "IMPORT_LIMIT_EXCEEDED", issue
    assert issue.pointer.startswith(pointer) and what in issue.message, issue.line()
    assert seconds < 2.0 and grew < 64 << 20, (seconds, grew)


def test_declared_counts_of_ascii_fbx(tmp_path: Path) -> None:
    path = _write(tmp_path, "bomb_ascii.fbx", bomb_ascii(vertices=100_000_000,
                                                         indices=500_000_000))
    issue, seconds, _ = _refused(path)
    assert issue.code == "IMPORT_LIMIT_EXCEEDED", issue
    assert issue.pointer == 'Vertices (line 8) ("Body")' and "100000000" in issue.message
    assert seconds < 2.0
    # FBX 6 ASCII declares no count: the values are counted.
    six = (b"; FBX 6.1.0 project file\nObjects:  {\n"
           b'\tModel: "Model::Body", "Mesh" {\n\t\tVertices: ' + b"0," * 3100 + b"0\n"
           b"\t}\n}\nConnections:  {\n}\n")
    issue, _, _ = _refused(_write(tmp_path, "six.fbx", six), Limits(max_vertices=1000))
    assert issue.code == "IMPORT_LIMIT_EXCEEDED" and "1033" in issue.message, issue
    assert issue.pointer == 'Vertices (line 4) ("Body")'


def test_record_declaring_more_values_than_bytes(tmp_path: Path) -> None:
    """A pre-7000 array record (a run of scalars) gets a buffer of its declared count: a
    header that declares 4 G values in a few bytes is refused before ufbx allocates."""
    import struct

    data = bytearray(fbx_binary(6100, bomb_records()))
    at = data.index(b"Vertices") - 13  # the record header: end, nprops, plen, name length
    end, _, plen, nlen = struct.unpack_from("<IIIB", data, at)
    struct.pack_into("<IIIB", data, at, end, 0xFFFFFFF0, plen, nlen)
    issue, seconds, _ = _refused(_write(tmp_path, "nprops.fbx", bytes(data)))
    assert issue.code == "IMPORT_PARSE_FAILED" and "Objects/Geometry/Vertices" in issue.pointer
    assert "4294967280 values" in issue.message and seconds < 2.0


def test_stream_longer_than_its_header_is_diagnosed_without_inflating_it(tmp_path: Path
                                                                       ) -> None:
    """Vertices declares 9 doubles but its stream inflates to 2 GB: ufbx stops at the declared
    size and fails; the diagnosis of that failure reads no further than the header says."""
    data = bomb_binary(vertices_stream=zeros_deflate(2_000_000_000))
    issue, seconds, grew = _refused(_write(tmp_path, "liar.fbx", data))
    assert issue.code == "IMPORT_PARSE_FAILED", issue
    assert "Objects/Geometry" in issue.pointer and "inflates to more than" in issue.message
    # Before: the diagnosis inflated the whole stream (2 GB, several seconds).
    assert seconds < 2.0 and grew < 64 << 20, (seconds, grew)


def test_the_crafted_scene_itself_loads(tmp_path: Path) -> None:
    """The bombs are the same scene with big arrays: without them it is a valid rig (so the
    refusals above come from the sizes, not from a broken file)."""
    from worker.exchange import load_rig

    rig = load_rig(_write(tmp_path, "small.fbx", bomb_binary()))
    assert rig.skeleton.joint_count == 1 and rig.meshes[0].vertex_count == 3
    # Sizes within the limits are read: 1000 declared vertices of zeros (read, not validated:
    # their skin weights are zeros too).
    from worker.exchange.fbx import load_fbx

    rig = load_fbx(_write(tmp_path, "ok.fbx", bomb_binary(vertices=1000)), Limits())
    assert rig.meshes[0].vertex_count == 1000


@pytest.mark.parametrize("name", FBX_FILES)
def test_shared_rigs_pass_the_pre_scan(name: str) -> None:
    """Every shared FBX passes, and the declared control points are the file's vertices."""
    import json

    from tests.support import SHARED_RIGS
    from worker.exchange.fbx import _sniff
    from worker.exchange.fbx_scan import check_declared_arrays

    data = shared_rig(name).read_bytes()
    found = check_declared_arrays(data, _sniff(data[:4096]), Limits(), name)
    manifest = {e["file"]: e for e in json.loads((SHARED_RIGS / "manifest.json").read_text())}
    assert found.vertices == manifest[name]["vertices"]
    assert found.array_bytes < 4 * len(data)  # float arrays barely compress


def test_arrays_that_are_not_what_they_are_named_are_not_counted() -> None:
    """What the pre-scan's limits count: a blend shape's Vertices and the Weights of a
    deformer that is no cluster count towards the inflated bytes only; directly in Objects
    (no object owns them, though a cluster comes right before) Vertices count as control
    points and Weights do not."""
    from worker.exchange.fbx_scan import check_declared_arrays

    records = bomb_records()
    objects = records[1][2]
    objects += [("Geometry", [20, "Smile\x00\x01Geometry", "Shape"],
                 [("Vertices", [Arr.of("d", [0.0] * 3000)], [])]),
                ("Deformer", [21, "Blend\x00\x01Deformer", "BlendShape"],
                 [("Weights", [Arr.of("d", [0.0] * 40_000)], [])]),
                ("Vertices", [Arr.of("d", [0.0] * 3000)], []),
                ("Deformer", [22, "Spine\x00\x01SubDeformer", "Cluster"], [("Version", [100], [])]),
                ("Weights", [Arr.of("d", [0.0] * 40_000)], [])]
    for version in (7400, 7500):
        found = check_declared_arrays(fbx_binary(version, records), "binary", Limits())
        assert (found.vertices, found.weights) == (3 + 1000, 3)  # with the triangle's
        assert found.array_bytes > 8 * (2 * 3000 + 2 * 40_000)


def test_loader_memory_follows_the_input_limits() -> None:
    from worker.config import load_limits

    default = Limits()
    assert default.load_memory_bytes == derived_load_memory(
        default.max_file_bytes, default.max_vertices, default.max_animation_samples)
    assert 7 << 30 < default.load_memory_bytes < 8 << 30
    small = Limits(max_file_bytes=64 << 20, max_vertices=200_000, max_animation_samples=500_000)
    assert small.load_memory_bytes == (256 << 20) + (64 << 20) + 1024 * 700_000
    assert Limits(load_memory_bytes=1 << 30).load_memory_bytes == 1 << 30
    # From the environment: the limits it sets, unless CAPFIT_LOAD_MEMORY_BYTES says otherwise.
    env = {"CAPFIT_MAX_VERTICES": "200000", "CAPFIT_MAX_ANIMATION_SAMPLES": "500000",
           "CAPFIT_MAX_FILE_BYTES": str(64 << 20)}
    assert load_limits(env=env).load_memory_bytes == small.load_memory_bytes
    assert load_limits(env={**env, "CAPFIT_LOAD_MEMORY_BYTES": str(3 << 30)}
                       ).load_memory_bytes == 3 << 30
    assert load_limits({"max_vertices": 200_000}, env=env).load_memory_bytes == \
        small.load_memory_bytes
    with pytest.raises(CapfitError, match="CAPFIT_LOAD_MEMORY_BYTES must be positive"):
        load_limits(env={"CAPFIT_LOAD_MEMORY_BYTES": "0"})


def test_unknown_ufbx_options_are_ignored_silently() -> None:
    """Why the memory limit is the loader child's and not ufbx's own: the binding (ufbx
    0.0.5) does not expose ``temp_allocator``/``result_allocator`` (``memory_limit``) and
    ignores keyword options it does not know, so they cannot be passed through. If a new
    binding starts refusing unknown options, this test says so."""
    import ufbx

    from worker.exchange import _ufbx_safe as us

    path = shared_rig("ufbx_maya_transformed_skin_6100_binary.fbx")
    scene = us.load_scene(path, temp_allocator={"memory_limit": 1000},
                          result_allocator={"memory_limit": 1000}, no_such_option=1)
    assert len(scene.nodes) > 0
    assert "memory_limit" not in ufbx.LoadOpts.__annotations__


def test_array_copy_helper_of_the_crafted_files() -> None:
    """zeros_deflate: the right length and checksum (zlib checks Adler-32) without
    compressing the whole length."""
    import zlib

    for size in (10, (1 << 24) * 3 + 12345):
        assert zlib.decompress(zeros_deflate(size)) == bytes(size)
    assert Arr.of("i", [1, 2]).count == 2


def test_a_loader_announcing_a_huge_answer_is_refused_before_allocating(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A child subverted by its file writes a frame header claiming 2**40 bytes: the parent
    # refuses it (coded, the child killed and reaped) instead of allocating a terabyte.
    import os
    import struct

    from worker.exchange import sandbox
    from worker.issues import CapfitError

    def subverted(func, args, memory_bytes):  # runs in the forked child
        return [struct.pack("!BQ", 0, 1 << 40)]

    monkeypatch.setattr(sandbox, "_answer", subverted)
    monkeypatch.setattr(sandbox, "_send_to_reserve", lambda *a: None)  # a direct fork
    before = set(os.listdir("/proc"))
    with pytest.raises(CapfitError) as raised:
        sandbox.run_isolated(len, "abc", timeout=30, memory_bytes=1 << 30, file="bad.fbx")
    assert raised.value.issue.code == "IMPORT_LOADER_CRASHED"
    assert "1099511627776 bytes" in raised.value.issue.message
    children = [p for p in set(os.listdir("/proc")) - before if p.isdigit()]
    for pid in children:  # no child of ours is left running or unreaped
        with open(f"/proc/{pid}/stat") as stat:
            assert int(stat.read().split(")")[1].split()[1]) != os.getpid()
