"""Queue pieces that need no Redis: settings, the Celery configuration, path confinement,
file sniffing, the content key, retry backoff."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.queue_support import synthetic
from tests.support import SHARED_RIGS, shared_rig, shared_rig_names
from worker.config import ENV_VARS, load_settings
from worker.contracts.jobs import JobOptions, JobRequest
from worker.contracts.overrides import parse_overrides
from worker.files import sha256_of
from worker.issues import CapfitError
from worker.jobs.intake import confine_path, content_key, prepare, sniff_format
from worker.queue.app import celery_config


def test_settings_from_the_environment(tmp_path: Path) -> None:
    s = load_settings({})
    assert s.broker_url == "redis://127.0.0.1:6379/0" == s.result_backend
    assert s.api_token is None and s.asset_roots == ()
    assert s.upload_dir == s.output_root / ".uploads"
    env = {"CAPFIT_BROKER_URL": "redis://q:6380/2", "CAPFIT_ASSET_ROOTS": f"{tmp_path}/a:{tmp_path}/b",
           "CAPFIT_OUTPUT_ROOT": str(tmp_path / "out"), "CAPFIT_API_TOKEN": " t ",
           "CAPFIT_JOB_SOFT_LIMIT": "30", "CAPFIT_QUEUE": "rigs"}
    s = load_settings(env)
    assert s.result_backend == "redis://q:6380/2" and s.api_token == "t" and s.queue == "rigs"
    assert s.asset_roots == (tmp_path / "a", tmp_path / "b")
    assert (s.soft_time_limit, s.hard_time_limit) == (30, 90)
    assert s.visibility_timeout > s.hard_time_limit + 60
    assert s.load_seconds < s.soft_time_limit
    assert set(env) <= set(ENV_VARS)


@pytest.mark.parametrize("env", [
    {"CAPFIT_JOB_SOFT_LIMIT": "100", "CAPFIT_JOB_HARD_LIMIT": "50"},
    {"CAPFIT_JOB_HARD_LIMIT": "4000", "CAPFIT_VISIBILITY_TIMEOUT": "3600"},
    {"CAPFIT_JOB_SOFT_LIMIT": "ten"},
    {"CAPFIT_MAX_TASKS_PER_CHILD": "0"},
    {"CAPFIT_LEASE_SECONDS": "1"},
    {"CAPFIT_SWEEP_INTERVAL": "-1"},
])
def test_settings_that_would_lose_or_duplicate_jobs_are_refused(env: dict[str, str]) -> None:
    with pytest.raises(CapfitError) as err:
        load_settings(env)
    assert err.value.code == "JOB_CONFIG"


def test_celery_configuration() -> None:
    settings = load_settings({"CAPFIT_MAX_TASKS_PER_CHILD": "7"})
    conf = celery_config(settings)
    assert conf["accept_content"] == ["json"] == conf["result_accept_content"]
    assert conf["task_serializer"] == conf["result_serializer"] == "json"
    assert conf["task_acks_late"] and conf["task_reject_on_worker_lost"]
    assert conf["worker_prefetch_multiplier"] == 1
    assert conf["worker_max_tasks_per_child"] == 7
    assert conf["task_soft_time_limit"] < conf["task_time_limit"]
    assert conf["broker_transport_options"]["visibility_timeout"] > conf["task_time_limit"]
    assert conf["task_default_queue"] == "capfit"


def test_retry_backoff_grows_and_is_capped() -> None:
    from worker.queue.tasks import backoff

    for retries, (low, high) in enumerate([(1, 2), (2, 4), (4, 8), (8, 16)]):
        waits = [backoff(retries) for _ in range(50)]
        assert low <= min(waits) and max(waits) <= high
    assert max(backoff(20) for _ in range(50)) <= 60


def test_confine_path(tmp_path: Path) -> None:
    root, other = tmp_path / "root", tmp_path / "other"
    (root / "sub").mkdir(parents=True)
    other.mkdir()
    (root / "sub" / "a.fbx").write_text("x")
    (other / "b.fbx").write_text("x")
    (root / "link").symlink_to(other)
    (root / "inner").symlink_to(root / "sub")
    assert confine_path("sub/a.fbx", [root]) == root / "sub" / "a.fbx"
    assert confine_path(str(root / "sub" / "a.fbx"), [other, root]) == root / "sub" / "a.fbx"
    assert confine_path("inner/a.fbx", [root]) == root / "sub" / "a.fbx"  # a link inside
    assert confine_path("b.fbx", [root, other]) == other / "b.fbx"  # second root has it
    for raw in ["../other/b.fbx", "sub/../../other/b.fbx", "sub/../a.fbx", str(other / "b.fbx"),
                "link/b.fbx", "/etc/passwd"]:
        with pytest.raises(CapfitError) as err:
            confine_path(raw, [root])
        assert err.value.code == "JOB_PATH_OUTSIDE_ROOTS", raw
    with pytest.raises(CapfitError) as err:
        confine_path("sub/a.fbx", [])
    assert err.value.code == "JOB_PATH_OUTSIDE_ROOTS"
    with pytest.raises(CapfitError) as err:
        confine_path("a\x00.fbx", [root])
    assert err.value.code == "JOB_BAD_REQUEST"


@pytest.mark.parametrize("name", shared_rig_names() or ["<shared rigs absent>"])
def test_sniffing_accepts_every_real_rig_and_refuses_a_wrong_suffix(name: str,
                                                                    tmp_path: Path) -> None:
    path = shared_rig(name)
    if path.suffix.lower().lstrip(".") not in ("fbx", "glb", "gltf", "usd", "usda", "usdc",
                                               "usdz"):
        pytest.skip("not a rig file")
    sniff_format(path)
    wrong = {".fbx": ".glb", ".glb": ".fbx", ".usdz": ".usdc", ".usdc": ".usdz", ".usd": ".glb",
             ".usda": ".usdz"}[path.suffix.lower()]
    renamed = tmp_path / (path.stem + wrong)
    shutil.copyfile(path, renamed)
    with pytest.raises(CapfitError) as err:
        sniff_format(renamed)
    assert err.value.code == "IMPORT_FORMAT_MISMATCH"
    with pytest.raises(CapfitError) as err:
        sniff_format(path, ".obj")
    assert err.value.code == "IMPORT_UNSUPPORTED_FORMAT"


def test_content_key_covers_input_profiles_overrides_and_options(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch
                                                                 ) -> None:
    profiles = tmp_path / "profiles"
    profiles.mkdir()
    monkeypatch.setenv("CAPFIT_PROFILE_DIRS", str(profiles))
    base = content_key("ab" * 32, "auto", None, None, JobOptions(), None)
    assert base == content_key("ab" * 32, "auto", None, None, JobOptions(), None)
    overrides = parse_overrides({"schema_version": 1, "parts": {"Head": {"radius_scale": 1.1}}})
    file = tmp_path / "o.capfit.json"
    file.write_text('{"schema_version": 1}')
    variants = {
        "input": content_key("cd" * 32, "auto", None, None, JobOptions(), None),
        "profile": content_key("ab" * 32, "mixamo", None, None, JobOptions(), None),
        "options": content_key("ab" * 32, "auto", None, None, JobOptions(bake=True), None),
        "k": content_key("ab" * 32, "auto", None, None, JobOptions(max_influences=3), None),
        "inline": content_key("ab" * 32, "auto", None, overrides, JobOptions(), None),
        "file": content_key("ab" * 32, "auto", None, file, JobOptions(), None),
        "asset": content_key("ab" * 32, "auto", None, None, JobOptions(), "hero"),
    }
    (profiles / "extra.csv").write_text("Part Name,HeadBone,TailBone\nA,x,y\n")
    variants["new profile"] = content_key("ab" * 32, "auto", None, None, JobOptions(), None)
    (profiles / "extra.csv").write_text("Part Name,HeadBone,TailBone\nA,x,z\n")
    variants["edited profile"] = content_key("ab" * 32, "auto", None, None, JobOptions(), None)
    keys = [base, *variants.values()]
    assert len(set(keys)) == len(keys), "every change must change the key"


def test_prepare_resolves_and_checks_before_anything_is_queued(tmp_path: Path) -> None:
    assets = tmp_path / "assets"
    assets.mkdir()
    rig = synthetic(assets, "Hero Run!")
    settings = load_settings({"CAPFIT_ASSET_ROOTS": str(assets),
                              "CAPFIT_OUTPUT_ROOT": str(tmp_path / "out")})
    prepared = prepare(JobRequest(input="Hero Run!.usda"), settings)
    assert prepared.input == rig and prepared.asset == "Hero_Run"
    assert prepared.input_sha256 == sha256_of(rig) and len(prepared.key) == 64
    (assets / "Hero Run!.usda.capfit.yaml").write_text("schema_version: 1\n")
    with_sidecar = prepare(JobRequest(input=str(rig)), settings)
    assert with_sidecar.overrides == assets / "Hero Run!.usda.capfit.yaml"
    assert with_sidecar.key != prepared.key  # the overrides next to the asset count
    ignored = prepare(JobRequest(input=str(rig), find_overrides=False), settings)
    assert ignored.key == prepared.key
    (assets / "empty.fbx").write_bytes(b"")
    with pytest.raises(CapfitError) as err:
        prepare(JobRequest(input="empty.fbx"), settings)
    assert err.value.code == "IMPORT_EMPTY_FILE"
    with pytest.raises(CapfitError) as err:
        prepare(JobRequest(input=str(rig), profile="nope"), settings)
    assert err.value.code == "PROFILE_NOT_FOUND"
    if SHARED_RIGS.is_dir():
        outside = JobRequest(input=str(SHARED_RIGS / "Fox.glb"))
        with pytest.raises(CapfitError) as err:
            prepare(outside, settings)
        assert err.value.code == "JOB_PATH_OUTSIDE_ROOTS"
        assert prepare(outside, settings, confine=False).asset == "Fox"
