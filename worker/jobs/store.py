"""The job store: job records, their indices and leases in Redis (the result-backend URL).

This is the one place the store's Redis keys are built (:meth:`JobStore.redis_key`); everything
else asks the store. Updates are compare-and-set on a revision number (Lua scripts), so a
cancel and a worker start cannot both win; every state change is logged with the job's id.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from datetime import datetime

import redis

from worker.config import Settings
from worker.contracts.jobs import KEY_DIGITS, JobState, JobStatus, now_iso, read_status
from worker.issues import CapfitError
from worker.jobs.lease import Lease

log = logging.getLogger(__name__)

MAX_MESSAGE_CHARS = 1024 * 1024
"""Longest message body kept in a dead letter (the rest is cut)."""
MAX_DEAD_LETTERS = 10_000
"""Dead letters kept (the oldest go first)."""

_CREATE = """
-- KEYS[1] ref index, KEYS[2] job hash; ARGV id, doc, state, score, asset, prefix, force
local existing = redis.call('GET', KEYS[1])
if existing and ARGV[7] ~= '1' then
  local st = redis.call('HGET', ARGV[6] .. ':job:' .. existing, 'state')
  if st == 'queued' or st == 'running' or st == 'succeeded' then return existing end
end
if redis.call('EXISTS', KEYS[2]) == 1 then return ARGV[1] end
redis.call('HSET', KEYS[2], 'doc', ARGV[2], 'state', ARGV[3], 'rev', 1, 'asset', ARGV[5],
           'score', ARGV[4])
redis.call('SET', KEYS[1], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':state:' .. ARGV[3], ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':jobs', ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':asset:' .. ARGV[5], ARGV[4], ARGV[1])
return ARGV[1]
"""

_UPDATE = """
-- KEYS[1] job hash; ARGV expected rev, doc, state, prefix, id, ref key (or '')
local rev = redis.call('HGET', KEYS[1], 'rev')
if not rev then return -2 end
if rev ~= ARGV[1] then return -1 end
local old = redis.call('HGET', KEYS[1], 'state')
local score = redis.call('HGET', KEYS[1], 'score')
local newrev = tonumber(rev) + 1
redis.call('HSET', KEYS[1], 'doc', ARGV[2], 'state', ARGV[3], 'rev', newrev)
if old ~= ARGV[3] then
  redis.call('ZREM', ARGV[4] .. ':state:' .. old, ARGV[5])
  redis.call('ZADD', ARGV[4] .. ':state:' .. ARGV[3], score, ARGV[5])
end
if ARGV[6] ~= '' then redis.call('SET', ARGV[6], ARGV[5]) end
return newrev
"""

_PUT = """
-- KEYS[1] job hash, KEYS[2] ref index; ARGV id, doc, state, score, asset, prefix
local old = redis.call('HGET', KEYS[1], 'state')
local rev = tonumber(redis.call('HGET', KEYS[1], 'rev') or '0') + 1
if old then redis.call('ZREM', ARGV[6] .. ':state:' .. old, ARGV[1]) end
redis.call('HSET', KEYS[1], 'doc', ARGV[2], 'state', ARGV[3], 'rev', rev, 'asset', ARGV[5],
           'score', ARGV[4])
redis.call('SET', KEYS[2], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':state:' .. ARGV[3], ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':jobs', ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':asset:' .. ARGV[5], ARGV[4], ARGV[1])
return rev
"""

_RESCORE = """
-- KEYS[1] job hash; ARGV id, score, prefix: move the job in every index it is in
local state = redis.call('HGET', KEYS[1], 'state')
if not state then return 0 end
local asset = redis.call('HGET', KEYS[1], 'asset')
redis.call('HSET', KEYS[1], 'score', ARGV[2])
redis.call('ZADD', ARGV[3] .. ':jobs', ARGV[2], ARGV[1])
redis.call('ZADD', ARGV[3] .. ':state:' .. state, ARGV[2], ARGV[1])
if asset then redis.call('ZADD', ARGV[3] .. ':asset:' .. asset, ARGV[2], ARGV[1]) end
return 1
"""

_LEASE_TAKE = """
-- KEYS[1] lease key; ARGV value, ttl ms, value to replace ('' : only if free)
if ARGV[3] == '' then
  if redis.call('SET', KEYS[1], ARGV[1], 'NX', 'PX', ARGV[2]) then return '' end
  return redis.call('GET', KEYS[1]) or ''
end
local held = redis.call('GET', KEYS[1])
if held == false or held == ARGV[3] then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return ''
end
return held
"""

_LEASE_RENEW = """
-- KEYS[1] lease key; ARGV value, ttl ms: renew our own lease, or take it back if it lapsed
-- (Redis was away longer than the lease) and nobody else took it
local held = redis.call('GET', KEYS[1])
if held == ARGV[1] or held == false then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return 1
end
return 0
"""

_LEASE_DROP = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""



FIT_SECONDS_BUCKETS = (0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)


def index_score(status: JobStatus) -> float:
    """Index order: the job's latest check-in (a re-check-in of identical content moves it)."""
    return datetime.fromisoformat(status.last_checkin_at or status.created_at).timestamp()


class JobStore:
    """Job records in Redis: one hash per job plus sorted-set indices.

    Keys (prefix ``capfit``): ``job:<id>`` (doc, state, rev), ``jobs`` (all, by check-in
    time), ``state:<state>``, ``asset:<asset>``, ``ref:<asset>/<key16>`` (the job that owns an
    output location; deduplicates check-ins), ``lease:<id>`` (who runs the job),
    ``metrics:fit_seconds``, ``dead`` (dead-lettered task messages, newest first),
    ``metrics:dead_letters`` and ``sweeper:<queue>`` (whose turn it is to sweep).
    """

    def __init__(self, client: redis.Redis, prefix: str = "capfit") -> None:
        self.client = client
        self.prefix = prefix
        self._create = client.register_script(_CREATE)
        self._update = client.register_script(_UPDATE)
        self._put = client.register_script(_PUT)
        self._rescore = client.register_script(_RESCORE)
        self._lease_take = client.register_script(_LEASE_TAKE)
        self._lease_renew = client.register_script(_LEASE_RENEW)
        self._lease_drop = client.register_script(_LEASE_DROP)

    @classmethod
    def from_url(cls, url: str, prefix: str = "capfit") -> JobStore:
        """A store on a new Redis client for ``url`` (the result-backend URL).

        The client decodes replies to ``str`` (the store's methods expect text) and has
        bounded socket timeouts, so an unreachable Redis raises :class:`redis.RedisError`
        instead of hanging a request or a job.

        Parameters
        ----------
        url
            A ``redis://``, ``rediss://`` or ``unix://`` URL.
        prefix
            The first part of every key (:meth:`redis_key`).
        """
        client = redis.Redis.from_url(url, decode_responses=True, socket_timeout=15,
                                      socket_connect_timeout=5, health_check_interval=30,
                                      retry_on_timeout=True)
        return cls(client, prefix)

    def redis_key(self, *parts: str) -> str:
        """The Redis key ``<prefix>:<part>:...``: every key of the store is made here."""
        return ":".join([self.prefix, *parts])

    @property
    def dead_key(self) -> str:
        """The list of dead-lettered task messages, newest first (:meth:`dead_letter`)."""
        return self.redis_key("dead")

    @property
    def dead_count_key(self) -> str:
        """The counter of dead-lettered task messages (:meth:`dead_letters`)."""
        return self.redis_key("metrics", "dead_letters")

    def dead_letter(self, body: str, reason: str) -> None:
        """Keep a refused message once: ``<prefix>:dead`` (newest first: the body, the reason
        and when), and count it (``capfit_dead_letters_total``).

        Raises
        ------
        redis.RedisError
            The store is unreachable (then the message is given back, as for any outage).
        """
        entry = json.dumps({"at": now_iso(), "reason": reason, "body": body[:MAX_MESSAGE_CHARS],
                            "truncated": len(body) > MAX_MESSAGE_CHARS})
        pipe = self.client.pipeline()
        pipe.lpush(self.dead_key, entry)
        pipe.ltrim(self.dead_key, 0, MAX_DEAD_LETTERS - 1)
        pipe.incr(self.dead_count_key)
        pipe.execute()

    def dead_letters(self) -> int:
        """Task messages dead-lettered since the store began (``capfit_dead_letters_total``)."""
        return int(self.client.get(self.dead_count_key) or 0)

    def ping(self) -> bool:
        """Whether Redis answers (the health check).

        Raises
        ------
        redis.RedisError
            Redis cannot be reached.
        """
        return bool(self.client.ping())

    # --- reading -------------------------------------------------------------------------

    def get(self, job_id: str) -> JobStatus | None:
        """The job's record, or None when there is no such job."""
        found = self._get(job_id)
        return found[0] if found else None

    def read(self, job_id: str) -> tuple[JobStatus, str] | None:
        """The record and its revision (for :meth:`update`'s ``known``)."""
        return self._get(job_id)

    def _get(self, job_id: str) -> tuple[JobStatus, str] | None:
        doc, rev = self.client.hmget(self.redis_key("job", job_id), ["doc", "rev"])
        if doc is None:
            return None
        return read_status(doc), str(rev)

    def find_ref(self, ref: str) -> str | None:
        """The id of the job that owns the output location ``ref`` (``<asset>/<key16>``).

        Returns
        -------
        str or None
            None when no job has claimed it. The index is not cleared when a job ends, so
            the job named may have failed or been cancelled: read its record.
        """
        value = self.client.get(self.redis_key("ref", ref))
        return str(value) if value is not None else None

    def list_jobs(self, state: JobState | None = None, asset: str | None = None, offset: int = 0,
             limit: int = 50) -> tuple[list[JobStatus], int]:
        """Jobs, newest first, filtered by state and/or asset; returns (page, total)."""
        c = self.client
        if asset is not None:
            ids = [str(i) for i in c.zrevrange(self.redis_key("asset", asset), 0, -1)]
            if state is not None:
                pipe = c.pipeline()
                for job_id in ids:
                    pipe.zscore(self.redis_key("state", state.value), job_id)
                ids = [i for i, s in zip(ids, pipe.execute(), strict=True) if s is not None]
            total, page = len(ids), ids[offset:offset + limit]
        else:
            index = self.redis_key("state", state.value) if state is not None else self.redis_key("jobs")
            total = int(c.zcard(index))
            page = ([str(i) for i in c.zrevrange(index, offset, offset + limit - 1)]
                    if limit > 0 else [])
        pipe = c.pipeline()
        for job_id in page:
            pipe.hget(self.redis_key("job", job_id), "doc")
        docs = pipe.execute() if page else []
        return [read_status(d) for d in docs if d is not None], total

    def get_many(self, job_ids: list[str]) -> list[JobStatus | None]:
        """The records of ``job_ids`` in one round trip (None: no such job)."""
        pipe = self.client.pipeline()
        for job_id in job_ids:
            pipe.hget(self.redis_key("job", job_id), "doc")
        docs = pipe.execute() if job_ids else []
        return [read_status(d) if d is not None else None for d in docs]

    def states(self, job_ids: list[str]) -> list[str | None]:
        """The state (its value) of each of ``job_ids`` in one round trip (None: no such job)."""
        pipe = self.client.pipeline()
        for job_id in job_ids:
            pipe.hget(self.redis_key("job", job_id), "state")
        return [str(s) if s is not None else None for s in pipe.execute()] if job_ids else []

    def recent_per_asset(self, limit: int) -> list[tuple[list[str], int]]:
        """Every asset's latest ``limit`` job ids (newest first) and its number of jobs, in
        the order of the assets' keys."""
        keys = sorted(str(k) for k in
                      self.client.scan_iter(match=self.redis_key("asset", "*"), count=1000))
        if not keys:
            return []
        pipe = self.client.pipeline()
        for key in keys:
            pipe.zrevrange(key, 0, limit - 1)
            pipe.zcard(key)
        answers = pipe.execute()
        return [([str(i) for i in answers[2 * n]], int(answers[2 * n + 1]))
                for n in range(len(keys))]

    def counts(self) -> dict[str, int]:
        """The number of jobs in each state, by the state's value, every state present (the
        ``capfit_jobs`` metric), from the state indices in one round trip."""
        pipe = self.client.pipeline()
        for state in JobState:
            pipe.zcard(self.redis_key("state", state.value))
        return {s.value: int(n) for s, n in zip(JobState, pipe.execute(), strict=True)}

    # --- writing -------------------------------------------------------------------------

    def create_or_get(self, status: JobStatus, force: bool = False) -> tuple[JobStatus, bool]:
        """Store a new job unless an identical one (same output location) is queued, running
        or succeeded; returns (the job that owns the check-in, created)."""
        got = self._create(keys=[self.redis_key("ref", status.ref), self.redis_key("job", status.id)],
                           args=[status.id, status.model_dump_json(), status.state.value,
                                 index_score(status), status.asset, self.prefix, "1" if force else "0"])
        if got == status.id:
            log.info("job %s %s (asset %s, key %s)", status.id, status.state.value,
                     status.asset, status.key[:KEY_DIGITS])
            return status, True
        existing = self.get(str(got))
        if existing is None:  # removed in between: try once more without dedup
            return self.create_or_get(status, force=True)
        return existing, False

    def update(self, job_id: str, change: Callable[[JobStatus], JobStatus | None],
               attempts: int = 100, known: tuple[JobStatus, str] | None = None
               ) -> JobStatus | None:
        """Compare-and-set ``change(current)``; ``change`` returns None to leave it alone.

        Returns the stored result (the unchanged record when ``change`` declined), or None when
        there is no such job. ``known``: the record and revision the caller has just read
        (:meth:`read`), tried first instead of reading again; a stale one only costs a retry.
        """
        for attempt in range(attempts):
            found = known if attempt == 0 and known is not None else self._get(job_id)
            if found is None:
                return None
            current, rev = found
            new = change(current.model_copy(deep=True))
            if new is None:
                return current
            new.updated_at = now_iso()
            ref_key = self.redis_key("ref", new.ref) if new.ref != current.ref else ""
            got = self._update(keys=[self.redis_key("job", job_id)],
                               args=[rev, new.model_dump_json(), new.state.value, self.prefix,
                                     job_id, ref_key])
            if int(got) > 0:
                if new.state is not current.state:
                    log.info("job %s %s -> %s (stage %s)", job_id, current.state.value,
                             new.state.value, new.progress.stage)
                return new
            if int(got) == -2:
                return None
        raise CapfitError("JOB_STORAGE", detail=f"job {job_id} kept changing under the update")

    def put(self, status: JobStatus) -> None:
        """Store ``status`` unconditionally (index rebuild, a record recreated by a worker)."""
        self._put(keys=[self.redis_key("job", status.id), self.redis_key("ref", status.ref)],
                  args=[status.id, status.model_dump_json(), status.state.value, index_score(status),
                        status.asset, self.prefix])
        log.info("job %s stored as %s (asset %s)", status.id, status.state.value, status.asset)

    def checked_in_again(self, job_id: str, stamp: str) -> JobStatus | None:
        """Note an identical check-in that ``job_id`` answers: ``last_checkin_at``,
        ``checkins``, and its place in the indices (so the asset's latest is this job
        again). Returns the updated record, or None when there is no such job."""

        def change(s: JobStatus) -> JobStatus:
            s.last_checkin_at = stamp
            s.checkins += 1
            return s

        updated = self.update(job_id, change)
        if updated is not None:
            self._rescore(keys=[self.redis_key("job", job_id)],
                          args=[job_id, index_score(updated), self.prefix])
        return updated

    # --- leases (who runs a job) ----------------------------------------------------------

    def lease_key(self, job_id: str) -> str:
        """The key of the job's lease: :meth:`worker.jobs.lease.Lease.value` with a time to
        live."""
        return self.redis_key("lease", job_id)

    def take_lease(self, job_id: str, lease: Lease, seconds: float,
                   replacing: Lease | None = None) -> Lease | None:
        """Take the job's lease; returns None when taken, else the current holder.

        ``replacing``: take it over from that (dead) holder, atomically, unless someone else
        took it in between.
        """
        held = self._lease_take(keys=[self.lease_key(job_id)],
                                args=[lease.value(), int(seconds * 1000),
                                      replacing.value() if replacing else ""])
        if not held:
            return None
        return Lease.parse(str(held)) or Lease(host="?", pid=0, started="", token=str(held))

    def renew_lease(self, job_id: str, lease: Lease, seconds: float) -> bool:
        """Extend our ``lease`` to ``seconds`` from now; called by the heartbeat.

        A Lua script, so the check and the write are one step: a lease that lapsed (Redis
        was away longer than ``seconds``) and that nobody else took is taken back, so an
        outage alone does not lose a running job its lease.

        Returns
        -------
        bool
            False when another delivery holds the lease (this one must stop).
        """
        return bool(self._lease_renew(keys=[self.lease_key(job_id)],
                                      args=[lease.value(), int(seconds * 1000)]))

    def drop_lease(self, job_id: str, lease: Lease) -> None:
        """Delete the job's lease if it is still ``lease`` (a Lua compare-and-delete, so a
        delivery that lost its lease cannot delete its successor's)."""
        self._lease_drop(keys=[self.lease_key(job_id)], args=[lease.value()])

    def leased(self, job_ids: list[str]) -> list[bool]:
        """Whether each of ``job_ids`` has a lease that has not lapsed, in one round trip
        (the sweeper: a ``running`` job without one has no live worker)."""
        pipe = self.client.pipeline()
        for job_id in job_ids:
            pipe.exists(self.lease_key(job_id))
        return [bool(n) for n in pipe.execute()] if job_ids else []

    def state_ids(self, state: JobState) -> list[str]:
        """The ids of every job in ``state``, oldest check-in first (the sweeper).

        A snapshot of the state index: a job may have moved on by the time its record is
        read, so callers read the record and change it by compare-and-set (:meth:`update`).
        """
        return [str(i) for i in self.client.zrange(self.redis_key("state", state.value), 0, -1)]

    def take_sweep_turn(self, queue: str, holder: str, seconds: float) -> bool:
        """Whether ``holder`` may sweep ``queue`` now: true for one caller per ``seconds``
        (the lock ``<prefix>:sweeper:<queue>`` expires by itself)."""
        return bool(self.client.set(self.redis_key("sweeper", queue), holder, nx=True,
                                    px=int(seconds * 1000)))

    # --- metrics -------------------------------------------------------------------------

    def record_fit_seconds(self, seconds: float) -> None:
        """Count one fit of ``seconds`` (the pipeline's wall time) in the histogram
        ``<prefix>:metrics:fit_seconds``.

        Only the smallest bucket that holds it is incremented (plus ``count`` and ``sum``);
        :meth:`fit_seconds` makes the buckets cumulative when it reads them. Buckets are
        :data:`FIT_SECONDS_BUCKETS` and ``+Inf``.
        """
        bucket = next((f"{b:g}" for b in FIT_SECONDS_BUCKETS if seconds <= b), "+Inf")
        pipe = self.client.pipeline()
        key = self.redis_key("metrics", "fit_seconds")
        pipe.hincrby(key, bucket, 1)
        pipe.hincrby(key, "count", 1)
        pipe.hincrbyfloat(key, "sum", seconds)
        pipe.execute()

    def fit_seconds(self) -> tuple[list[tuple[str, int]], float, int]:
        """(cumulative buckets ``[(le, count)]`` ending with ``+Inf``, sum, count)."""
        raw = self.client.hgetall(self.redis_key("metrics", "fit_seconds"))
        cumulative, running = [], 0
        for le in [*(f"{b:g}" for b in FIT_SECONDS_BUCKETS), "+Inf"]:
            running += int(raw.get(le, 0))
            cumulative.append((le, running))
        return cumulative, float(raw.get("sum", 0.0)), int(raw.get("count", 0))


def queue_lists(queue: str) -> list[str]:
    """The Redis lists a kombu Redis queue is made of: the queue and its priority sub-lists."""
    return [queue, *(f"{queue}\x06\x16{p}" for p in range(1, 10))]


def queue_depth(client: redis.Redis, queue: str) -> int:
    """Messages waiting in a kombu Redis queue (all priority sub-lists)."""
    pipe = client.pipeline()
    for name in queue_lists(queue):
        pipe.llen(name)
    return sum(int(n) for n in pipe.execute())


_stores: dict[tuple[str, str, int], JobStore] = {}


def store_for(settings: Settings) -> JobStore:
    """One store per process (and per fork: a pool child must not share its parent's socket)."""
    key = (settings.store_url, settings.key_prefix, os.getpid())
    if key not in _stores:
        _stores[key] = JobStore.from_url(settings.store_url, settings.key_prefix)
    return _stores[key]


def unavailable(err: Exception) -> CapfitError:
    """``JOB_UNAVAILABLE`` for a Redis error: the store (or the broker) cannot be reached."""
    return CapfitError("JOB_UNAVAILABLE", detail=f"{type(err).__name__}: {err}")
