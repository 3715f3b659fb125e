"""``capfit watch DIR``: a check-in drop folder, each new rig file submitted once.

Files are submitted through :mod:`worker.cli.client` (the API or the broker); what was
submitted is remembered in ``DIR/.capfit-watch.json`` (:data:`WATCH_STATE_FILE`).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from worker.cli.client import ApiError, make_submitter
from worker.cli.reporting import EXIT_USAGE, print_issues, run_guarded
from worker.files import atomic_write, sha256_of
from worker.issues import CapfitError, issue

WATCH_STATE_FILE = ".capfit-watch.json"
WATCH_SCHEMA = "WatchState.1"
_TEMP_SUFFIXES = (".part", ".tmp", ".crdownload", ".partial", ".download", "~")


def _open_for_writing(path: Path) -> bool:
    """True when a process (that we may inspect) holds ``path`` open for writing (Linux)."""
    proc = Path("/proc")
    if not proc.is_dir():
        return False
    target = str(path.resolve())
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        fd_dir = pid_dir / "fd"
        try:
            fds = list(fd_dir.iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(fd) != target:
                    continue
                flags = (pid_dir / "fdinfo" / fd.name).read_text().split("flags:")[1].split()[0]
            except (OSError, IndexError):
                continue
            if int(flags, 8) & (os.O_WRONLY | os.O_RDWR):
                return True
    return False


class DropFolder:
    """Submits each new file of a folder once it is completely written, never twice.

    A file is complete when its size and mtime have not changed for ``settle`` seconds and no
    process has it open for writing. What was submitted is persisted (``state_path``, written
    atomically) *before* the submission and again after it, keyed by the file's path and
    sha256: a restart resubmits nothing it already submitted (an interrupted submission is
    repeated, which the content-keyed deduplication turns into the same job), and a file
    rewritten with new content is a new check-in.
    """

    def __init__(self, folder: Path, submit: Callable[[Path], dict[str, Any]],
                 state_path: Path | None = None, settle: float = 2.0,
                 log: Callable[[str], None] = lambda _: None) -> None:
        from worker.exchange import supported_suffixes  # numpy: only when a folder is watched

        self.folder = folder.resolve()
        self.submit_fn = submit
        self.state_path = state_path or self.folder / WATCH_STATE_FILE
        self.settle = settle
        self.log = log
        self.suffixes = {"." + s for s in supported_suffixes()}
        self.seen: dict[str, tuple[tuple[int, int], float]] = {}
        self.state = self._load()

    def _load(self) -> dict[str, Any]:
        try:
            doc = json.loads(self.state_path.read_text(encoding="utf-8"))
            if doc.get("schema_version") == WATCH_SCHEMA:
                return dict(doc)
        except (OSError, ValueError):
            pass
        return {"schema_version": WATCH_SCHEMA, "folder": str(self.folder), "files": {}}

    def _save(self) -> None:
        atomic_write(self.state_path, json.dumps(self.state, indent=2, sort_keys=True) + "\n")

    def candidates(self) -> list[Path]:
        """Files in the folder that may be check-ins: supported suffixes, no hidden parts, no
        partial-download names."""
        found = []
        for path in sorted(self.folder.rglob("*")):
            rel = path.relative_to(self.folder)
            if any(part.startswith(".") for part in rel.parts):
                continue
            if path.name.endswith(_TEMP_SUFFIXES) or path.suffix.lower() not in self.suffixes:
                continue
            if path.is_file():
                found.append(path)
        return found

    def poll(self, now: float | None = None) -> list[tuple[Path, dict[str, Any]]]:
        """One scan; returns the (file, job record) pairs submitted by it."""
        now = time.monotonic() if now is None else now
        files: dict[str, Any] = self.state["files"]
        done = []
        for rel, entry in list(files.items()):  # interrupted before the job id was saved
            if entry.get("state") == "pending" and (self.folder / rel).is_file():
                done += self._submit(self.folder / rel, rel, entry)
        for path in self.candidates():
            rel = path.relative_to(self.folder).as_posix()
            try:
                st = path.stat()
            except OSError:
                continue
            signature = (st.st_size, st.st_mtime_ns)
            previous = self.seen.get(rel)
            if previous is None or previous[0] != signature:
                self.seen[rel] = (signature, now)
                continue
            entry = files.get(rel)
            if entry and (entry.get("size"), entry.get("mtime_ns")) == signature:
                continue  # already handled in this form
            if now - previous[1] < self.settle or st.st_size == 0 or _open_for_writing(path):
                continue
            sha = sha256_of(path)
            if entry and entry.get("sha256") == sha:
                entry.update(size=st.st_size, mtime_ns=st.st_mtime_ns)  # touched, same content
                self._save()
                continue
            entry = {"sha256": sha, "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                     "state": "pending", "job_id": None}
            files[rel] = entry
            self._save()
            done += self._submit(path, rel, entry)
        return done

    def _submit(self, path: Path, rel: str, entry: dict[str, Any]
                ) -> list[tuple[Path, dict[str, Any]]]:
        try:
            record = self.submit_fn(path)
        except (ApiError, CapfitError) as err:
            item = err.issue
            transient = item.code in ("JOB_UNAVAILABLE", "JOB_STORAGE")
            entry.update(state="pending" if transient else "refused", error=item.line())
            self._save()
            self.log(f"{rel}: {item.line()}")
            return []
        entry.update(state="submitted", job_id=record["id"], error=None,
                     submitted_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        self._save()
        self.log(f"{record['id']}\t{record['state']}\t{rel}")
        return [(path, record)]


def watch_command(
    folder: Annotated[Path, typer.Argument(help="The drop folder to watch")],
    api: Annotated[str | None, typer.Option("--api")] = None,
    token: Annotated[str | None, typer.Option("--token")] = None,
    broker: Annotated[bool, typer.Option("--broker")] = False,
    by_path: Annotated[bool, typer.Option("--by-path")] = False,
    profile: Annotated[str, typer.Option("--profile")] = "auto",
    settle: Annotated[float, typer.Option("--settle", help="Seconds a file must stay unchanged "
                                          "before it counts as completely written")] = 2.0,
    interval: Annotated[float, typer.Option("--interval", help="Seconds between scans")] = 1.0,
    state_file: Annotated[Path | None, typer.Option("--state", help="Where submitted files are "
                          f"remembered (default DIR/{WATCH_STATE_FILE})")] = None,
    once: Annotated[bool, typer.Option("--once", help="Scan until nothing is settling, then "
                                       "exit")] = False,
) -> None:
    """Watch a drop folder: check in each new rig file once it is completely written.

    Uploads (with an API) leave out overrides files beside the rigs; --by-path keeps them.
    """

    def body() -> int:
        if not folder.is_dir():
            print_issues([issue("JOB_BAD_REQUEST", detail=f"{folder} is not a folder")])
            return EXIT_USAGE
        submitter = make_submitter(api, token, broker, by_path, profile, None, False,
                                    "kinematic", 4, "watch")
        drop = DropFolder(folder, submitter.submit, state_file, settle,
                          log=lambda line: typer.echo(line))
        while True:
            drop.poll()
            if once and all(rel in drop.state["files"] for rel in drop.seen):
                return 0
            time.sleep(interval)

    run_guarded(body)
