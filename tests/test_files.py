"""worker.files: whole-or-nothing writes and signature caches."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from worker.files import SignatureCache, atomic_path, atomic_write, file_signature


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_new_file_gets_the_umask_mode_not_mkstemps_0600(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "sub" / "a.json", "{}")
    finally:
        os.umask(old)
    assert (tmp_path / "sub" / "a.json").read_text() == "{}"
    assert _mode(tmp_path / "sub" / "a.json") == 0o644


def test_replacing_keeps_the_old_mode_unless_told(tmp_path: Path) -> None:
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")
    target.chmod(0o640)
    atomic_write(target, b"new")
    assert target.read_bytes() == b"new" and _mode(target) == 0o640
    atomic_write(target, b"newer", mode=0o600)
    assert _mode(target) == 0o600


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "layer.usda"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("writer failed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["layer.usda"]


def test_signature_cache_rebuilds_only_when_the_file_changes(tmp_path: Path) -> None:
    source = tmp_path / "p.csv"
    source.write_text("a")
    builds: list[str] = []

    def build(path: Path) -> str:
        builds.append(path.read_text())
        return path.read_text().upper()

    cache = SignatureCache(build)
    assert cache.get(source) == "A" and cache.get(source) == "A"
    assert builds == ["a"]
    before = file_signature(source)
    atomic_write(source, "bb")  # a rename: new inode and size
    assert file_signature(source) != before
    assert cache.get(source) == "BB" and builds == ["a", "bb"]
    cache.discard(source)  # something else the value depends on changed
    assert cache.get(source) == "BB" and builds == ["a", "bb", "bb"]
    missing = tmp_path / "missing.csv"
    with pytest.raises(FileNotFoundError):
        cache.get(missing)
