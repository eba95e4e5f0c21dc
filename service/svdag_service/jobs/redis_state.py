"""The shared job state in Redis: :class:`RedisJobState`, chosen by ``SVDAG_QUEUE_URL=redis://``.

The same protocol as :class:`~svdag_service.jobs.sqlite_state.SqliteJobState`, for API processes
and workers on many hosts. Every state change is one Lua script, so it is atomic
against every other client: the script checks the job's status (and the lease
token) and moves the job, as ``UPDATE ... WHERE`` does in SQLite.

Keys, all under ``prefix`` (``svdag``) in the URL's database (a standalone Redis,
not a Cluster: scripts touch keys they compute):

- ``{p}:job:{id}``: a hash per job, the fields of :class:`~svdag_service.jobs.models.Job`
  plus ``enqueued_at``, ``lease_token``, ``lease_expires`` and ``completions`` (how
  many times a worker finished it: 1 for a job built once).
- ``{p}:job:{id}:log``: the job's lease history, JSON events ``claim`` (token,
  worker) and ``done``/``failed``/``released``/``expired``/``cancelled`` (token), at
  most 100.
- ``{p}:job:{id}:owners``: a set per job, the names of the API keys that own it.
- ``{p}:owner:{owner}:jobs``: a set per owner, the ids of the jobs it owns (the
  reverse of the job's set, changed in the same scripts).
- ``{p}:status:{status}``: a sorted set per status, the index of the job hashes;
  scores are ``enqueued_at`` (queued), ``lease_expires`` (running) and
  ``finished_at`` (done, failed, cancelled).
- ``{p}:workers``: worker id to JSON :class:`~svdag_service.jobs.models.WorkerInfo`.
- ``{p}:builds``: the build-duration histogram, non-cumulative bucket counts and
  sums per outcome, written by the workers (:meth:`RedisJobState.observe_build`).

Times are the callers' ``time.time()``, as in SQLite; the hosts need synchronized
clocks. Floats are stored as ``repr`` strings, so they come back exactly.
"""

from __future__ import annotations

import json
import time
import uuid
from typing import Any

from svdag_service.jobs.models import (
    BUILD_BUCKETS,
    BuildDurations,
    Cancellation,
    Job,
    JobStatus,
    Lease,
    Reaped,
    WorkerInfo,
)
from svdag_service.jobs.state import (
    WORKER_FORGET_SECONDS,
    decode_cursor,
    encode_cursor,
    lost_worker_error,
)

STATUSES: tuple[JobStatus, ...] = tuple(JobStatus)

_LUA_HEAD = """
local P = ARGV[1]
local function jkey(id) return P .. ':job:' .. id end
local function skey(s) return P .. ':status:' .. s end
local function log(id, ev)
  local k = jkey(id) .. ':log'
  redis.call('RPUSH', k, cjson.encode(ev))
  redis.call('LTRIM', k, -100, -1)
end
local function move(id, from, to, score)
  redis.call('ZREM', skey(from), id)
  redis.call('ZADD', skey(to), score, id)
  redis.call('HSET', jkey(id), 'status', to)
end
local function okey(owner) return P .. ':owner:' .. owner .. ':jobs' end
local function owns(id, token)
  local s = redis.call('HMGET', jkey(id), 'status', 'lease_token')
  return s[1] == 'running' and s[2] == token
end
"""

# ARGV: prefix, id, created_at, field, value, ...
_CREATE = """
local id = ARGV[2]
local k = jkey(id)
if redis.call('EXISTS', k) == 1 then return {0, redis.call('HGETALL', k)} end
redis.call('HSET', k, unpack(ARGV, 4))
redis.call('ZADD', skey('queued'), ARGV[3], id)
return {1, redis.call('HGETALL', k)}
"""

# ARGV: prefix, id, from_status, now
_RESUBMIT = """
local id, from, now = ARGV[2], ARGV[3], ARGV[4]
local k = jkey(id)
if redis.call('HGET', k, 'status') ~= from then return 0 end
redis.call('HSET', k, 'stage', 'queued', 'progress', '0', 'attempts', '0',
  'created_at', now, 'enqueued_at', now)
redis.call('HDEL', k, 'error', 'started_at', 'finished_at', 'lease_token', 'lease_expires',
  'dag_bytes', 'etag')
move(id, from, 'queued', now)
return 1
"""

# ARGV: prefix, id, worker, token, now, expires
_CLAIM = """
local id, worker, token, now, expires = ARGV[2], ARGV[3], ARGV[4], ARGV[5], ARGV[6]
local k = jkey(id)
if redis.call('HGET', k, 'status') ~= 'queued' then return false end
local attempts = redis.call('HINCRBY', k, 'attempts', 1)
redis.call('HSET', k, 'stage', 'starting', 'progress', '0', 'worker', worker,
  'lease_token', token, 'lease_expires', expires, 'started_at', now)
move(id, 'queued', 'running', expires)
log(id, {ev = 'claim', token = token, worker = worker, at = now})
return attempts
"""

# ARGV: prefix, id, token, stage, progress, expires
_HEARTBEAT = """
local id, token = ARGV[2], ARGV[3]
if not owns(id, token) then return 0 end
redis.call('HSET', jkey(id), 'stage', ARGV[4], 'progress', ARGV[5], 'lease_expires', ARGV[6])
redis.call('ZADD', skey('running'), ARGV[6], id)
return 1
"""

# ARGV: prefix, id, token, now, dag_bytes, etag
_COMPLETE = """
local id, token, now = ARGV[2], ARGV[3], ARGV[4]
if not owns(id, token) then return 0 end
local k = jkey(id)
redis.call('HSET', k, 'stage', 'done', 'progress', '1', 'finished_at', now,
  'dag_bytes', ARGV[5], 'etag', ARGV[6])
redis.call('HDEL', k, 'lease_token', 'lease_expires')
redis.call('HINCRBY', k, 'completions', 1)
move(id, 'running', 'done', now)
log(id, {ev = 'done', token = token, at = now})
return 1
"""

# ARGV: prefix, id, error, now, token ('' for none: any queued or running job)
_FAIL = """
local id, err, now, token = ARGV[2], ARGV[3], ARGV[4], ARGV[5]
local k = jkey(id)
local s = redis.call('HMGET', k, 'status', 'lease_token')
if token ~= '' then
  if s[1] ~= 'running' or s[2] ~= token then return 0 end
elseif s[1] ~= 'queued' and s[1] ~= 'running' then
  return 0
end
redis.call('HSET', k, 'stage', 'failed', 'error', err, 'finished_at', now)
redis.call('HDEL', k, 'lease_token', 'lease_expires')
move(id, s[1], 'failed', now)
if s[1] == 'running' then log(id, {ev = 'failed', token = s[2] or '', at = now}) end
return 1
"""

# ARGV: prefix, id, now. Returns false (no such job) or {previous status, fields}.
_CANCEL = """
local id, now = ARGV[2], ARGV[3]
local k = jkey(id)
local s = redis.call('HMGET', k, 'status', 'lease_token')
if not s[1] then return false end
if s[1] == 'queued' or s[1] == 'running' then
  redis.call('HSET', k, 'stage', 'cancelled', 'finished_at', now)
  redis.call('HDEL', k, 'lease_token', 'lease_expires')
  move(id, s[1], 'cancelled', now)
  if s[1] == 'running' then log(id, {ev = 'cancelled', token = s[2] or '', at = now}) end
end
return {s[1], redis.call('HGETALL', k)}
"""

# ARGV: prefix, id, token, now
_RELEASE = """
local id, token, now = ARGV[2], ARGV[3], ARGV[4]
if not owns(id, token) then return 0 end
local k = jkey(id)
local attempts = tonumber(redis.call('HGET', k, 'attempts') or '0')
if attempts > 0 then attempts = attempts - 1 end
redis.call('HSET', k, 'stage', 'queued', 'progress', '0', 'attempts', attempts,
  'enqueued_at', now)
redis.call('HDEL', k, 'lease_token', 'lease_expires', 'started_at')
move(id, 'running', 'queued', now)
log(id, {ev = 'released', token = token, at = now})
return 1
"""

# ARGV: prefix, now, max_attempts, error format (one %d: the attempts)
_REAP = """
local now, max_attempts, fmt = ARGV[2], tonumber(ARGV[3]), ARGV[4]
local ids = redis.call('ZRANGEBYSCORE', skey('running'), '-inf', '(' .. now)
local requeued, failed = {}, {}
for _, id in ipairs(ids) do
  local k = jkey(id)
  local s = redis.call('HMGET', k, 'status', 'attempts', 'lease_token')
  if s[1] ~= 'running' then
    redis.call('ZREM', skey('running'), id)
  else
    local attempts = tonumber(s[2] or '0')
    log(id, {ev = 'expired', token = s[3] or '', at = now})
    redis.call('HDEL', k, 'lease_token', 'lease_expires')
    if attempts >= max_attempts then
      redis.call('HSET', k, 'stage', 'failed', 'error', string.format(fmt, attempts),
        'finished_at', now)
      move(id, 'running', 'failed', now)
      table.insert(failed, id)
    else
      redis.call('HSET', k, 'stage', 'queued', 'progress', '0', 'enqueued_at', now)
      move(id, 'running', 'queued', now)
      table.insert(requeued, id)
    end
  end
end
return {requeued, failed}
"""

# ARGV: prefix, now, id, ...
_MARK_ENQUEUED = """
local now = ARGV[2]
for i = 3, #ARGV do
  local id = ARGV[i]
  if redis.call('ZSCORE', skey('queued'), id) then
    redis.call('ZADD', skey('queued'), now, id)
    redis.call('HSET', jkey(id), 'enqueued_at', now)
  end
end
return 0
"""

# ARGV: prefix, id
_DELETE = """
local id = ARGV[2]
local k = jkey(id)
local s = redis.call('HGET', k, 'status')
if s ~= 'done' and s ~= 'failed' and s ~= 'cancelled' then return 0 end
for _, owner in ipairs(redis.call('SMEMBERS', k .. ':owners')) do
  redis.call('SREM', okey(owner), id)
end
redis.call('DEL', k, k .. ':log', k .. ':owners')
redis.call('ZREM', skey(s), id)
return 1
"""

# ARGV: prefix, id, owner
_ADD_OWNER = """
local id, owner = ARGV[2], ARGV[3]
if redis.call('EXISTS', jkey(id)) == 0 then return 0 end
redis.call('SADD', jkey(id) .. ':owners', owner)
redis.call('SADD', okey(owner), id)
return 1
"""

# ARGV: prefix, id, owner. Returns the owners that remain.
_REMOVE_OWNER = """
local id, owner = ARGV[2], ARGV[3]
redis.call('SREM', jkey(id) .. ':owners', owner)
redis.call('SREM', okey(owner), id)
return redis.call('SMEMBERS', jkey(id) .. ':owners')
"""

# ARGV: prefix, owner. Returns {active jobs, bytes of done jobs}.
_USAGE = """
local active, bytes = 0, 0
for _, id in ipairs(redis.call('SMEMBERS', okey(ARGV[2]))) do
  local s = redis.call('HMGET', jkey(id), 'status', 'dag_bytes')
  if s[1] == 'queued' or s[1] == 'running' then
    active = active + 1
  elseif s[1] == 'done' then
    bytes = bytes + tonumber(s[2] or '0')
  end
end
return {active, bytes}
"""

# ARGV: prefix, owner. Returns {id, finished_at, ...} of the done jobs the owner owns.
_OWNED_DONE = """
local out = {}
for _, id in ipairs(redis.call('SMEMBERS', okey(ARGV[2]))) do
  local score = redis.call('ZSCORE', skey('done'), id)
  if score then
    table.insert(out, id)
    table.insert(out, score)
  end
end
return out
"""


def _num(value: float) -> str:
    return repr(float(value))


def _job_of(fields: dict[str, str]) -> Job:
    def opt_float(name: str) -> float | None:
        v = fields.get(name)
        return None if v is None else float(v)

    def opt_int(name: str) -> int | None:
        v = fields.get(name)
        return None if v is None else int(v)

    return Job(
        id=fields["id"],
        status=JobStatus(fields["status"]),
        options=json.loads(fields["options"]),
        filename=fields.get("filename"),
        mesh_bytes=int(fields.get("mesh_bytes", 0)),
        progress=float(fields.get("progress", 0.0)),
        stage=fields.get("stage", "queued"),
        error=fields.get("error"),
        created_at=float(fields["created_at"]),
        started_at=opt_float("started_at"),
        finished_at=opt_float("finished_at"),
        attempts=int(fields.get("attempts", 0)),
        worker=fields.get("worker"),
        dag_bytes=opt_int("dag_bytes"),
        etag=fields.get("etag"),
    )


def _pairs(flat: list[str]) -> dict[str, str]:
    return dict(zip(flat[0::2], flat[1::2], strict=True))


class RedisJobState:
    """:class:`~svdag_service.jobs.state.JobState` in Redis (see the module's key layout).

    Args:
        url: ``redis://[:password@]host:port/db`` (or ``rediss://``, ``unix://``).
        prefix: the key namespace.
        socket_timeout: seconds one command may take before it fails (and is retried
            by the client, then raised as ``redis.RedisError``).
    """

    def __init__(self, url: str, prefix: str = "svdag", socket_timeout: float = 10.0) -> None:
        import redis

        self.url = url
        self.prefix = prefix
        self.r: Any = redis.Redis.from_url(
            url,
            decode_responses=True,
            socket_timeout=socket_timeout,
            socket_connect_timeout=socket_timeout,
            health_check_interval=30,
        )
        self._scripts: dict[str, Any] = {
            name: self.r.register_script(_LUA_HEAD + body)
            for name, body in (
                ("create", _CREATE),
                ("resubmit", _RESUBMIT),
                ("claim", _CLAIM),
                ("heartbeat", _HEARTBEAT),
                ("complete", _COMPLETE),
                ("fail", _FAIL),
                ("cancel", _CANCEL),
                ("release", _RELEASE),
                ("reap", _REAP),
                ("mark_enqueued", _MARK_ENQUEUED),
                ("delete", _DELETE),
                ("add_owner", _ADD_OWNER),
                ("remove_owner", _REMOVE_OWNER),
                ("usage", _USAGE),
                ("owned_done", _OWNED_DONE),
            )
        }

    def _run(self, name: str, *args: str | int | float) -> Any:
        return self._scripts[name](keys=[], args=[self.prefix, *args])

    def _key(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}"

    def _status_key(self, status: str) -> str:
        return f"{self.prefix}:status:{status}"

    def create(self, job: Job) -> tuple[Job, bool]:
        fields: dict[str, str] = {
            "id": job.id,
            "status": str(JobStatus.QUEUED),
            "options": json.dumps(job.options, sort_keys=True),
            "mesh_bytes": str(job.mesh_bytes),
            "progress": "0",
            "stage": "queued",
            "created_at": _num(job.created_at),
            "enqueued_at": _num(job.created_at),
            "attempts": "0",
            "completions": "0",
        }
        if job.filename is not None:
            fields["filename"] = job.filename
        flat = [x for kv in fields.items() for x in kv]
        created, stored = self._run("create", job.id, fields["created_at"], *flat)
        return _job_of(_pairs(stored)), bool(created)

    def get(self, job_id: str) -> Job | None:
        fields: dict[str, str] = self.r.hgetall(self._key(job_id))
        return _job_of(fields) if fields else None

    def resubmit(self, job_id: str, from_status: JobStatus) -> bool:
        return bool(self._run("resubmit", job_id, from_status, _num(time.time())))

    def claim(self, job_id: str, worker: str, lease_seconds: float) -> Lease | None:
        now = time.time()
        token = uuid.uuid4().hex
        expires = now + lease_seconds
        attempt = self._run("claim", job_id, worker, token, _num(now), _num(expires))
        if attempt is None:
            return None
        return Lease(job_id, token, expires, int(attempt))

    def heartbeat(self, lease: Lease, stage: str, progress: float, lease_seconds: float) -> bool:
        expires = _num(time.time() + lease_seconds)
        return bool(
            self._run("heartbeat", lease.job_id, lease.token, stage, _num(progress), expires)
        )

    def complete(self, lease: Lease, dag_bytes: int, etag: str) -> bool:
        now = _num(time.time())
        return bool(self._run("complete", lease.job_id, lease.token, now, str(dag_bytes), etag))

    def fail(self, job_id: str, error: str, lease: Lease | None = None) -> bool:
        token = "" if lease is None else lease.token
        return bool(self._run("fail", job_id, error, _num(time.time()), token))

    def cancel(self, job_id: str) -> Cancellation | None:
        found = self._run("cancel", job_id, _num(time.time()))
        if found is None:
            return None
        previous, fields = found
        return Cancellation(_job_of(_pairs(fields)), JobStatus(previous))

    def release(self, lease: Lease) -> bool:
        return bool(self._run("release", lease.job_id, lease.token, _num(time.time())))

    def reap(self, now: float, max_attempts: int) -> Reaped:
        requeued, failed = self._run("reap", _num(now), max_attempts, lost_worker_error("%d"))
        return Reaped([str(i) for i in requeued], [str(i) for i in failed])

    def stale_queued(self, older_than: float) -> list[str]:
        ids: list[str] = self.r.zrangebyscore(
            self._status_key("queued"), "-inf", f"({_num(older_than)}"
        )
        return ids

    def mark_enqueued(self, job_ids: list[str], now: float) -> None:
        if job_ids:
            self._run("mark_enqueued", _num(now), *job_ids)

    def running_ids(self) -> set[str]:
        return set(self.r.zrange(self._status_key("running"), 0, -1))

    def delete(self, job_id: str) -> None:
        self._run("delete", job_id)

    def list_done(
        self, limit: int, cursor: str | None, owner: str | None = None
    ) -> tuple[list[Job], str | None]:
        after = None if cursor is None else decode_cursor(cursor)
        if owner is None:
            page = self._done_page(limit + 1, after)
        else:
            page = self._owned_done_page(owner, limit + 1, after)
        pipe = self.r.pipeline(transaction=False)
        for job_id in page:
            pipe.hgetall(self._key(job_id))
        jobs = [_job_of(f) for f in pipe.execute() if f and f.get("status") == "done"]
        more = len(page) > limit
        jobs = jobs[:limit]
        next_cursor = (
            encode_cursor(jobs[-1].finished_at or 0.0, jobs[-1].id) if more and jobs else None
        )
        return jobs, next_cursor

    def _done_page(self, count: int, after: tuple[float, str] | None) -> list[str]:
        """Ids of up to ``count`` done jobs, newest first, after the cursor ``after``
        (``finished_at``, id)."""
        key = self._status_key("done")
        if after is None:
            page: list[str] = self.r.zrevrangebyscore(key, "+inf", "-inf", start=0, num=count)
            return page
        at, last = after
        # Members with the cursor's own score come first (ties sort by id, descending):
        # fetch enough to skip those at or above the cursor's id.
        ties = int(self.r.zcount(key, _num(at), _num(at)))
        scored = self.r.zrevrangebyscore(
            key, _num(at), "-inf", start=0, num=count + ties, withscores=True
        )
        return [i for i, s in scored if s < at or (s == at and i < last)][:count]

    def _owned_done_page(
        self, owner: str, count: int, after: tuple[float, str] | None
    ) -> list[str]:
        """:meth:`_done_page` of the done jobs ``owner`` owns, in the same order."""
        flat = self._run("owned_done", owner)
        scored = sorted(
            ((float(score), str(i)) for i, score in zip(flat[0::2], flat[1::2], strict=True)),
            reverse=True,
        )
        if after is not None:
            scored = [(s, i) for s, i in scored if (s, i) < after]
        return [i for _, i in scored[:count]]

    def add_owner(self, job_id: str, owner: str) -> None:
        self._run("add_owner", job_id, owner)

    def remove_owner(self, job_id: str, owner: str) -> set[str]:
        return set(self._run("remove_owner", job_id, owner))

    def owners(self, job_id: str) -> set[str]:
        return set(self.r.smembers(f"{self._key(job_id)}:owners"))

    def active_jobs(self, owner: str) -> int:
        active, _ = self._run("usage", owner)
        return int(active)

    def stored_bytes(self, owner: str) -> int:
        _, total = self._run("usage", owner)
        return int(total)

    def worker_seen(self, info: WorkerInfo) -> None:
        body = {
            "id": info.id,
            "host": info.host,
            "pid": info.pid,
            "device": info.device,
            "job": info.job,
            "seen_at": info.seen_at,
        }
        self.r.hset(f"{self.prefix}:workers", info.id, json.dumps(body))

    def worker_gone(self, worker_id: str) -> None:
        self.r.hdel(f"{self.prefix}:workers", worker_id)

    def live_workers(self, since: float) -> list[WorkerInfo]:
        key = f"{self.prefix}:workers"
        out: list[WorkerInfo] = []
        gone: list[str] = []
        for worker_id, text in self.r.hgetall(key).items():
            info = WorkerInfo(**json.loads(text))
            if info.seen_at >= since:
                out.append(info)
            elif info.seen_at < since - WORKER_FORGET_SECONDS:
                gone.append(worker_id)
        if gone:  # workers killed without saying goodbye
            self.r.hdel(key, *gone)
        return out

    def ping(self) -> None:
        self.r.ping()

    def status_counts(self) -> dict[JobStatus, int]:
        pipe = self.r.pipeline(transaction=False)
        for status in STATUSES:
            pipe.zcard(self._status_key(status))
        return dict(zip(STATUSES, (int(n) for n in pipe.execute()), strict=True))

    def observe_build(self, seconds: float, outcome: str) -> None:
        bucket = next(i for i, b in enumerate(BUILD_BUCKETS) if seconds <= b)
        key = f"{self.prefix}:builds"
        pipe = self.r.pipeline(transaction=True)
        pipe.hincrby(key, f"{outcome}:count", 1)
        pipe.hincrbyfloat(key, f"{outcome}:sum", seconds)
        pipe.hincrby(key, f"{outcome}:bucket:{bucket}", 1)
        pipe.execute()

    def build_durations(self) -> dict[str, BuildDurations]:
        out: dict[str, BuildDurations] = {}
        for name, value in self.r.hgetall(f"{self.prefix}:builds").items():
            outcome, kind, *rest = name.split(":")
            d = out.setdefault(outcome, BuildDurations([0] * len(BUILD_BUCKETS), 0.0))
            if kind == "sum":
                d.sum = float(value)
            elif kind == "bucket":
                d.counts[int(rest[0])] = int(value)
        return out

    # Not in the protocol: the audit of a job's builds (the scale tests read it).

    def completions(self, job_id: str) -> int:
        """How many times a worker completed ``job_id`` (under a valid lease)."""
        return int(self.r.hget(self._key(job_id), "completions") or 0)

    def history(self, job_id: str) -> list[dict[str, Any]]:
        """The job's lease events, oldest first: ``ev``, ``token``, ``at`` (and ``worker``)."""
        events = [json.loads(e) for e in self.r.lrange(f"{self._key(job_id)}:log", 0, -1)]
        for e in events:
            e["at"] = float(e["at"])
        return events
