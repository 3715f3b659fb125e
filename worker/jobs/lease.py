"""Who runs a job: a lease in the job store with a time to live, renewed by a heartbeat.

The store keeps the lease (:meth:`worker.jobs.store.JobStore.take_lease`); this module says
what a lease is, when its holder is known to be gone, and renews it while a job runs.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

log = logging.getLogger(__name__)


class LeaseKeeper(Protocol):
    """What a :class:`Heartbeat` needs of the job store."""

    def renew_lease(self, job_id: str, lease: Lease, seconds: float) -> bool:
        """Extend ``lease`` on ``job_id`` to ``seconds`` from now, if it is ours or free.

        Returns
        -------
        bool
            False when another delivery holds the lease: the heartbeat then stops and the
            job's next :meth:`Heartbeat.check` raises :class:`LeaseLost`.
        """
        ...

    def drop_lease(self, job_id: str, lease: Lease) -> None:
        """Release ``lease`` on ``job_id`` if it is still ours (someone else's is left alone)."""
        ...


def _process_start(pid: int) -> str:
    """The kernel's start time of ``pid`` (clock ticks since boot), '' if there is none: with
    the pid it tells a live process from a later one that reuses the number."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[-1].split()[19]


@dataclass(frozen=True)
class Lease:
    """Who runs a job: held in Redis with a time to live, renewed while the job runs.

    A delivery that finds the lease held stands down (the holder finishes the job) unless the
    holder is a process of this machine that is gone (a SIGKILLed pool process): then it takes
    over at once. A holder on another machine that stops renewing loses the lease after
    ``lease_seconds``; the sweeper then queues its ``running`` job again.
    """

    host: str
    pid: int
    started: str
    node: str = ""
    token: str = field(default_factory=lambda: uuid.uuid4().hex[:12])

    @classmethod
    def mine(cls, node: str = "") -> Lease:
        """A new lease for this process: its host, pid and kernel start time, a fresh token.

        Parameters
        ----------
        node
            The delivering worker's name (``RunContext.host``, Celery's worker hostname),
            for whoever reads the lease; :meth:`stale` goes by ``host`` and ``pid`` only.
        """
        pid = os.getpid()
        return cls(host=socket.gethostname(), pid=pid, started=_process_start(pid), node=node)

    def value(self) -> str:
        """The lease as stored in Redis: JSON with sorted keys.

        The store's Lua scripts compare this string byte for byte to tell our lease from
        another delivery's, so one lease must always serialise the same way (hence the sorted
        keys and the random ``token``, which keeps two leases of one process apart).
        """
        return json.dumps({"host": self.host, "pid": self.pid, "started": self.started,
                           "node": self.node, "token": self.token}, sort_keys=True)

    @classmethod
    def parse(cls, value: str) -> Lease | None:
        """The lease that :meth:`value` wrote, or None when ``value`` is not one.

        Parameters
        ----------
        value
            The lease key's content in Redis (JSON).

        Returns
        -------
        Lease or None
            None for anything that is not a lease's JSON (not JSON, a field missing or of
            the wrong type): the caller treats such a holder as unknown, never as stale.
        """
        try:
            doc = json.loads(value)
            return cls(host=str(doc["host"]), pid=int(doc["pid"]), started=str(doc["started"]),
                       node=str(doc.get("node", "")), token=str(doc["token"]))
        except (ValueError, KeyError, TypeError):
            return None

    def stale(self) -> bool:
        """True only when the holder is known to have ended: this very process (it runs one job
        at a time, so that delivery is over), or a process of this machine whose pid is free or
        now belongs to a later process. A holder on another machine is never stale here."""
        if self.host != socket.gethostname():
            return False
        if self.pid == os.getpid() and self.started == _process_start(self.pid):
            return True
        return not self.started or _process_start(self.pid) != self.started


class LeaseLost(Exception):
    """Another delivery took this job's lease: this one stops without recording an end."""


class Heartbeat:
    """Renews a job's lease from a daemon thread every quarter of ``seconds`` while the job
    runs; :meth:`check` (called at every progress step) raises :class:`LeaseLost` once another
    delivery holds the lease. Redis being away only skips renewals."""

    def __init__(self, store: LeaseKeeper, job_id: str, lease: Lease, seconds: float) -> None:
        self.store, self.job_id, self.lease, self.seconds = store, job_id, lease, seconds
        self._stop = threading.Event()
        self._lost = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job_id[:8]}",
                                        daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.seconds / 4):
            try:
                if not self.store.renew_lease(self.job_id, self.lease, self.seconds):
                    log.warning("job %s: another delivery took its lease", self.job_id)
                    self._lost.set()
                    return
            # Any failure (Redis away, mostly) only skips this beat: ending the thread would let
            # the lease lapse under a running job.
            except Exception as err:  # noqa: BLE001 - retried at the next beat
                log.warning("job %s: lease not renewed (%s: %s); next beat in %g s",
                            self.job_id, type(err).__name__, err, self.seconds / 4)

    def check(self) -> None:
        """Raise :class:`LeaseLost` if a renewal found another delivery holding the lease.

        Called at every progress step, so a delivery that lost its job stops before it
        writes more; it does not touch Redis (the daemon thread found out already).

        Raises
        ------
        LeaseLost
            Another delivery took the lease: this one must stop without recording an end.
        """
        if self._lost.is_set():
            raise LeaseLost(self.job_id)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        try:
            self.store.drop_lease(self.job_id, self.lease)
        except Exception as err:  # noqa: BLE001 - the lease lapses by itself; the job's end stands
            log.warning("job %s: lease not dropped (%s: %s); it lapses in %g s", self.job_id,
                        type(err).__name__, err, self.seconds)
