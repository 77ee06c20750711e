"""Persistent state of the service: jobs, models, plans, the closed loop's state and the model artifacts,
all in one database (SQLite in the data directory, or PostgreSQL) that every process can reach.

Knows nothing of HTTP.  Tables in :mod:`service.db`; migrations in ``service/migrations``.

Why artifacts are rows, not files on a shared volume
----------------------------------------------------
API replicas and workers may run on different machines.  A model artifact (a few MB) stored as a
content-addressed row is reachable wherever the database is, with no second shared system to
deploy, back up and keep consistent; and it is written in the *same transaction* as the model row
that names it, so there is never a row without its artifact, nor an artifact left half-written: a
crash before the commit leaves nothing, after it leaves both.  The SHA-256 is recomputed on every
read; bytes that do not match are never served (:class:`ArtifactCorruptError`) and the model is
marked ``corrupt``.

Recovery
--------
A server with the in-process runner (no queue) owns the jobs it started (``runner = 'local'``); on
open it marks the ones a dead predecessor left ``queued``/``running`` as ``failed`` with error
``interrupted``.  Only one such server runs per database: SQLite's data directory is locked
(:mod:`service.lock`), on PostgreSQL a session advisory lock is held.  Jobs of the queue form
(``runner = 'rq'``) are RQ's to recover (:mod:`service.queue`).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from service import db
from service.walhold import WalHolder
from service.jsontext import dumps, fast_dumps, finite_json, loads  # noqa: F401 - st.dumps, st.finite_json

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
MODEL_STATES = ("learning", "ready", "failed", "cancelled", "corrupt")
ACTIVE_JOB_STATES = ("queued", "running")

INTERRUPTED = "interrupted"


class StoreError(Exception):
    """Base of the store's own errors."""


class NotFoundError(StoreError):
    """No row with that id."""


class ConflictError(StoreError):
    """The row is in a state that does not allow the operation."""


class QueueFullError(StoreError):
    """As many learning jobs are active as the service allows."""

    def __init__(self, running: int, queued: int) -> None:
        super().__init__(f"{running} jobs are running and {queued} are queued")
        self.running, self.queued = running, queued


class ArtifactCorruptError(StoreError):
    """An artifact is missing or its content does not match its SHA-256."""


@dataclass(frozen=True)
class ModelRow:
    id: str
    state: str
    scene: dict[str, Any]
    scene_name: str
    seed: int
    budget: dict[str, Any] | None
    job_id: str
    sha256: str | None
    size: int | None
    summary: dict[str, Any] | None
    error: str | None
    created_at: float
    updated_at: float


@dataclass(frozen=True)
class JobRow:
    id: str
    model_id: str
    state: str
    progress: float
    stage: str | None
    error: str | None
    worker_pid: int | None
    runner: str
    created_at: float
    started_at: float | None
    finished_at: float | None


@dataclass(frozen=True)
class PlanRow:
    id: str
    model_id: str
    request: dict[str, Any]
    plan: dict[str, Any]
    created_at: float


def new_id(prefix: str) -> str:
    """A random id like ``mdl_3f9a...`` (ids need not be deterministic; results are)."""
    return f"{prefix}_{secrets.token_hex(12)}"


M, J, P, S, A = db.models, db.jobs, db.plans, db.plan_states, db.artifacts
_INHERITED: list[Any] = []  # a forked child's copies of its parent's idle connections (Store.forget_after_fork)


def _model_row(r: sa.Row) -> ModelRow:
    d = dict(r._mapping)
    d["scene"] = json.loads(d["scene"])
    d["budget"] = None if d["budget"] is None else json.loads(d["budget"])
    d["summary"] = None if d["summary"] is None else json.loads(d["summary"])
    return ModelRow(**d)


class Store:
    """Access to the database; thread-safe (one SQLAlchemy engine, a pooled connection per operation)."""

    def __init__(self, data_dir: str | os.PathLike[str], url: str | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.url = db.normalise_url(url) if url else db.default_url(self.data_dir)
        self.sqlite = db.is_sqlite(self.url)
        self._engine: Engine | None = None
        self._wal = WalHolder()  # SQLite: the idle connection that keeps the WAL and writes the loop's plan rows
        self.recovered: dict[str, int] = {}
        self.revision = ""

    # ------------------------------------------------------------------ lifecycle
    def open(self, *, recover: bool = True) -> "Store":
        """Connect, migrate to the newest schema and (``recover``) fail jobs a dead local runner left."""
        if self.sqlite:
            self.data_dir.mkdir(parents=True, exist_ok=True)
        self._engine = db.make_engine(self.url)
        self.checkpointer = db.WalCheckpointer(lambda: self._engine)
        try:
            self.revision = db.migrate(self._engine, self.data_dir if self.sqlite else None)
        except db.SchemaError as exc:
            self.close()
            raise StoreError(str(exc)) from None
        except BaseException:
            self.close()
            raise
        self._hold_wal()
        if recover:
            self.recovered = self.recover()
        return self

    def close(self) -> None:
        self._release_wal()
        if self._engine is not None:
            self._engine.dispose()
            self._engine = None

    def _hold_wal(self) -> None:
        """SQLite: keep one idle connection open for as long as the store is open (:class:`service.walhold.WalHolder`)."""
        if self.sqlite and self._engine is not None:
            self._wal.hold(self._engine)

    def _release_wal(self) -> None:
        """Close the idle connection: the last connection's close then checkpoints and deletes the WAL."""
        self._wal.release()

    @property
    def engine(self) -> Engine:
        if self._engine is None:
            raise StoreError("store is not open")
        return self._engine

    @contextmanager
    def _tx(self, *, redoable: bool = False) -> Iterator[Connection]:
        """One write transaction, committed at the end, rolled back on any error.

        ``redoable``: a write the client can redo (SQLite commits it without waiting for the disk,
        see :func:`service.db.make_engine`; PostgreSQL ignores it).
        """
        try:
            if not redoable:
                with self.engine.begin() as conn:
                    yield conn
            else:
                with self.engine.connect() as raw:
                    conn = raw.execution_options(planshift_redoable=True)
                    with conn.begin():
                        yield conn
        except Exception as exc:
            self._write_failed(exc)
            raise
        self._write_went_through()

    def _write_failed(self, exc: BaseException) -> None:
        if self.sqlite and db.is_disk_full(exc):
            # every idle connection closed (the failed one is back in the pool): the last close
            # checkpoints and deletes the WAL, so the space the failed write took in it is free again
            self._release_wal()
            if self._engine is not None:
                self._engine.dispose()

    def _write_went_through(self) -> None:
        if self._wal.conn is None:
            self._hold_wal()  # a write went through again (after a full disk)

    @contextmanager
    def _read(self) -> Iterator[Connection]:
        with self.engine.connect() as conn:
            yield conn.execution_options(planshift_read=True)

    def forget_after_fork(self) -> None:
        """In a forked child: drop the parent's pooled connections without closing them (they are the parent's)."""
        inherited = self._wal.forget()
        if inherited is not None:
            _INHERITED.append(inherited)  # the parent's: never closed (nor checkpointed) from here
        if self._engine is not None:
            self._engine.dispose(close=False)
            self._engine = None

    def ping(self) -> None:
        """Raise if the database cannot be read."""
        with self._read() as c:
            c.execute(sa.select(sa.func.count()).select_from(M)).scalar_one()

    def recover(self) -> dict[str, int]:
        """Fail the local jobs a dead process left active (the caller holds the local-runner lock)."""
        now = time.time()
        with self._tx() as c:
            rows = c.execute(sa.select(J.c.id, J.c.model_id).where(
                J.c.state.in_(ACTIVE_JOB_STATES), J.c.runner == "local")).all()
            for r in rows:
                c.execute(J.update().where(J.c.id == r.id).values(
                    state="failed", error=INTERRUPTED, finished_at=now, worker_pid=None))
                c.execute(M.update().where(M.c.id == r.model_id, M.c.state == "learning").values(
                    state="failed", error=INTERRUPTED, updated_at=now))
        return {"interrupted_jobs": len(rows)}

    # ------------------------------------------------------------------ artifacts
    def read_artifact(self, sha256: str) -> bytes:
        """The artifact's bytes, after checking they hash to ``sha256``."""
        with self._read() as c:
            data = c.execute(sa.select(A.c.data).where(A.c.sha256 == sha256)).scalar_one_or_none()
        if data is None:
            raise ArtifactCorruptError(f"artifact {sha256[:12]} is missing from the store")
        data = bytes(data)
        if hashlib.sha256(data).hexdigest() != sha256:
            raise ArtifactCorruptError(f"artifact {sha256[:12]} does not match its checksum (truncated or altered)")
        return data

    # ------------------------------------------------------------------ models + jobs
    def create_learning(
        self, *, scene: dict[str, Any], scene_name: str, seed: int, budget: dict[str, Any] | None,
        runner: str = "local", max_running: int | None = None, max_queued: int | None = None,
    ) -> tuple[ModelRow, JobRow]:
        """A model in state ``learning`` and its ``queued`` job, in one transaction.

        With ``max_running``/``max_queued``, refuses (:class:`QueueFullError`) when the database already
        holds that many active jobs: counted and inserted under one lock, so that replicas together
        keep the bound.
        """
        now = time.time()
        model_id, job_id = new_id("mdl"), new_id("job")
        with self._tx() as c:
            if max_running is not None and max_queued is not None:
                db.serialize(c)
                counts = dict(c.execute(sa.select(J.c.state, sa.func.count()).where(
                    J.c.state.in_(ACTIVE_JOB_STATES)).group_by(J.c.state)).all())
                running, queued = counts.get("running", 0), counts.get("queued", 0)
                if running + queued >= max_running + max_queued:
                    raise QueueFullError(running, queued)
            c.execute(M.insert().values(
                id=model_id, state="learning", scene=dumps(scene), scene_name=scene_name, seed=seed,
                budget=None if budget is None else dumps(budget), job_id=job_id, created_at=now, updated_at=now))
            c.execute(J.insert().values(id=job_id, model_id=model_id, state="queued", progress=0.0, stage="queued",
                                        runner=runner, created_at=now))
        return self.get_model(model_id), self.get_job(job_id)

    def discard_learning(self, model_id: str) -> None:
        """Undo :meth:`create_learning` (the job could not be queued after all)."""
        with self._tx() as c:
            c.execute(J.delete().where(J.c.model_id == model_id))
            c.execute(M.delete().where(M.c.id == model_id))

    def job_started(self, job_id: str, pid: int | None) -> bool:
        """Mark a queued job running; False if it is no longer queued (cancelled meanwhile)."""
        with self._tx() as c:
            n = c.execute(J.update().where(J.c.id == job_id, J.c.state == "queued").values(
                state="running", stage="starting", started_at=time.time(), worker_pid=pid)).rowcount
        return n == 1

    def job_progress(self, job_id: str, stage: str, fraction: float) -> None:
        fraction = min(1.0, max(0.0, fraction)) if math.isfinite(fraction) else 0.0
        with self._tx() as c:
            c.execute(J.update().where(J.c.id == job_id, J.c.state == "running").values(
                stage=stage[:200], progress=fraction))

    def job_succeeded(self, job_id: str, *, data: bytes, summary: dict[str, Any]) -> str | None:
        """Store the learned model's bytes and mark its job and model done, in one transaction.

        Returns the artifact's SHA-256, or None when the job was no longer active (cancelled or failed
        meanwhile: the result is dropped and nothing is written).
        """
        sha = hashlib.sha256(data).hexdigest()
        now = time.time()
        with self._tx() as c:
            job = c.execute(sa.select(J.c.model_id, J.c.state).where(J.c.id == job_id)).one_or_none()
            if job is None or job.state not in ACTIVE_JOB_STATES:
                return None
            if c.execute(sa.select(A.c.sha256).where(A.c.sha256 == sha)).scalar_one_or_none() is None:
                c.execute(A.insert().values(sha256=sha, size=len(data), data=data, created_at=now))
            c.execute(J.update().where(J.c.id == job_id).values(
                state="succeeded", progress=1.0, stage="done", finished_at=now, worker_pid=None))
            c.execute(M.update().where(M.c.id == job.model_id).values(
                state="ready", sha256=sha, size=len(data), summary=dumps(finite_json(summary)), updated_at=now))
        return sha

    def job_finished_badly(self, job_id: str, *, state: str, error: str | None) -> bool:
        """Mark an active job ``failed`` or ``cancelled`` (and its model alike); False if it was not active."""
        if state not in ("failed", "cancelled"):
            raise ValueError(state)
        now = time.time()
        with self._tx() as c:
            job = c.execute(sa.select(J.c.model_id).where(
                J.c.id == job_id, J.c.state.in_(ACTIVE_JOB_STATES))).one_or_none()
            if job is None:
                return False
            c.execute(J.update().where(J.c.id == job_id).values(
                state=state, error=error, finished_at=now, worker_pid=None))
            c.execute(M.update().where(M.c.id == job.model_id, M.c.state == "learning").values(
                state=state, error=error, updated_at=now))
        return True

    def mark_corrupt(self, model_id: str, sha256: str, reason: str) -> None:
        """A ready model whose artifact failed its checksum: state ``corrupt`` with the reason."""
        with self._tx() as c:
            c.execute(M.update().where(M.c.id == model_id, M.c.sha256 == sha256, M.c.state == "ready").values(
                state="corrupt", error=reason[:2000], updated_at=time.time()))

    def get_job(self, job_id: str) -> JobRow:
        with self._read() as c:
            r = c.execute(sa.select(J).where(J.c.id == job_id)).one_or_none()
        if r is None:
            raise NotFoundError(f"no job with id {job_id!r}")
        return JobRow(**r._mapping)

    def get_model(self, model_id: str) -> ModelRow:
        with self._read() as c:
            r = c.execute(sa.select(M).where(M.c.id == model_id)).one_or_none()
        if r is None:
            raise NotFoundError(f"no model with id {model_id!r}")
        return _model_row(r)

    def list_models(self, *, limit: int = 50, offset: int = 0, state: str | None = None) -> tuple[list[ModelRow], int]:
        where = [M.c.state == state] if state else []
        with self._read() as c:
            total = c.execute(sa.select(sa.func.count()).select_from(M).where(*where)).scalar_one()
            rows = c.execute(sa.select(M).where(*where).order_by(M.c.created_at.desc(), M.c.id)
                             .limit(limit).offset(offset)).all()
        return [_model_row(r) for r in rows], total

    def delete_model(self, model_id: str) -> None:
        """Delete a model that is not learning, its plans, and its artifact if no other model shares it."""
        with self._tx() as c:
            r = c.execute(sa.select(M.c.state, M.c.sha256).where(M.c.id == model_id)).one_or_none()
            if r is None:
                raise NotFoundError(f"no model with id {model_id!r}")
            if r.state == "learning":
                raise ConflictError(f"model {model_id} is still learning; cancel its job first")
            plan_ids = sa.select(P.c.id).where(P.c.model_id == model_id)
            c.execute(S.delete().where(S.c.plan_id.in_(plan_ids)))
            c.execute(P.delete().where(P.c.model_id == model_id))
            c.execute(M.delete().where(M.c.id == model_id))
            if r.sha256 is not None and c.execute(
                    sa.select(M.c.id).where(M.c.sha256 == r.sha256).limit(1)).first() is None:
                c.execute(A.delete().where(A.c.sha256 == r.sha256))

    def job_counts(self) -> dict[str, int]:
        with self._read() as c:
            rows = c.execute(sa.select(J.c.state, sa.func.count()).group_by(J.c.state)).all()
        counts = dict.fromkeys(JOB_STATES, 0)
        counts.update({r[0]: r[1] for r in rows})
        return counts

    def model_counts(self) -> dict[str, int]:
        with self._read() as c:
            rows = c.execute(sa.select(M.c.state, sa.func.count()).group_by(M.c.state)).all()
        counts = dict.fromkeys(MODEL_STATES, 0)
        counts.update({r[0]: r[1] for r in rows})
        return counts

    def active_jobs(self, runner: str) -> list[JobRow]:
        with self._read() as c:
            rows = c.execute(sa.select(J).where(J.c.state.in_(ACTIVE_JOB_STATES), J.c.runner == runner)).all()
        return [JobRow(**r._mapping) for r in rows]

    # ------------------------------------------------------------------ plans
    def create_plan(self, *, model_id: str, request: dict[str, Any], plan: dict[str, Any],
                    sha256: str | None = None, wait: bool = True) -> PlanRow:
        """Store a plan of a ready model (with ``sha256``: of that artifact); :class:`ConflictError` if it
        is not.  Returns the row as :meth:`get_plan` would read it back, without reading it back.

        One statement, built once (:data:`_PLAN_INSERT`): the row is inserted only if the model is
        ready, and the id it returns (SQLite: its row count) says that it was.
        ``wait=False`` (SQLite): :class:`service.db.SQLiteBusy` instead of waiting for another writer.
        """
        plan_id = new_id("pln")
        # orjson: what dumps(finite_json(...)) wrote, ~10x faster, and read back the same (service.jsontext)
        plan_text, request_text, now = fast_dumps(plan).decode(), fast_dumps(request).decode(), time.time()
        values = {"id": plan_id, "model_id": model_id, "request": request_text, "plan": plan_text,
                  "created_at": now, "ready_id": model_id, "ready_sha": sha256}
        if self.sqlite:
            # the same statement, straight on a pooled connection's sqlite3 handle (service.db.sqlite_redoable)
            try:
                statement = _PLAN_INSERT_SQLITE[sha256 is not None]
                inserted = db.sqlite_redoable(self.engine, statement, values) if wait else \
                    self._wal.write_now(self.engine, statement, values)
            except db.SQLiteBusy:
                raise
            except Exception as exc:
                self._write_failed(exc)
                raise
            self._write_went_through()
            # a thread checkpoints ahead of the loop's commits; the pool's count too, as their frames
            # are in the WAL it measures frames per commit by
            self.checkpointer.committed()
        else:
            with self._tx(redoable=True) as c:
                inserted = c.execute(_PLAN_INSERT[sha256 is not None], values).first() is not None
        if not inserted:
            raise ConflictError(f"model {model_id} is no longer ready")
        return PlanRow(id=plan_id, model_id=model_id, request=loads(request_text), plan=loads(plan_text),
                       created_at=now)

    def warm_up(self) -> None:
        """Run the plan path's statements once, writing nothing, so that SQLAlchemy has compiled them
        before the first request: the plan insert for a model that does not exist inserts no row."""
        missing = new_id("warm")
        values = {"id": missing, "model_id": missing, "request": "{}", "plan": "{}", "created_at": 0.0,
                  "ready_id": missing, "ready_sha": missing}
        if self.sqlite:
            for compiled in _PLAN_INSERT_SQLITE:
                db.sqlite_redoable(self.engine, compiled, values)
        else:
            with self._tx(redoable=True) as c:
                for stmt in _PLAN_INSERT:
                    c.execute(stmt, values).all()
        for read in (self.get_model, self.get_plan):
            try:
                read(missing)
            except NotFoundError:
                pass

    def get_plan(self, plan_id: str) -> PlanRow:
        with self._read() as c:
            r = c.execute(sa.select(P).where(P.c.id == plan_id)).one_or_none()
        if r is None:
            raise NotFoundError(f"no plan with id {plan_id!r}")
        d = dict(r._mapping)
        d["request"] = loads(d["request"])
        d["plan"] = loads(d["plan"])
        return PlanRow(**d)

    def get_plan_state(self, plan_id: str) -> tuple[int, dict[str, Any] | None]:
        """(number of steps taken, the controller's state after the last one); (0, None) before the first."""
        with self._read() as c:
            r = c.execute(sa.select(S.c.version, S.c.state).where(S.c.plan_id == plan_id)).one_or_none()
        return (0, None) if r is None else (int(r.version), json.loads(r.state))

    def save_plan_state(self, plan_id: str, version: int, state: dict[str, Any]) -> bool:
        """Store the state after step ``version + 1``; False when another step got there first."""
        text, now = dumps(state), time.time()
        with self._tx() as c:
            if version == 0:
                if c.execute(sa.select(S.c.plan_id).where(S.c.plan_id == plan_id)).first() is not None:
                    return False
                try:
                    with c.begin_nested():
                        c.execute(S.insert().values(plan_id=plan_id, version=1, state=text, updated_at=now))
                except sa.exc.IntegrityError:
                    return False
                return True
            n = c.execute(S.update().where(S.c.plan_id == plan_id, S.c.version == version).values(
                version=version + 1, state=text, updated_at=now)).rowcount
        return n == 1

    # ------------------------------------------------------------------ inspection (tests, operators)
    def snapshot(self) -> dict[str, Any]:
        """Every row (artifacts by checksum and size): to check that a bad request changed nothing."""
        return _snapshot(self.engine)


def _plan_insert(with_sha: bool, returning: bool = True) -> sa.Insert:
    """INSERT INTO plans ... SELECT the values WHERE the model is ready (and has that artifact); with
    ``returning``, RETURNING the id (PostgreSQL's driver reports no row count for it; SQLite's
    statement goes without, :func:`service.db.sqlite_redoable`)."""
    cols = ("id", "model_id", "request", "plan", "created_at")
    ready = [M.c.id == sa.bindparam("ready_id"), M.c.state == "ready"]
    if with_sha:
        ready.append(M.c.sha256 == sa.bindparam("ready_sha"))
    values = sa.select(*(sa.bindparam(c, type_=P.c[c].type) for c in cols)).where(sa.exists().where(*ready))
    insert = P.insert().from_select(list(cols), values)
    return insert.returning(P.c.id) if returning else insert  # a row back (or a row count): it was ready


#: the plan insert without and with the artifact check; built once, so a request does not build it again
_PLAN_INSERT = (_plan_insert(False), _plan_insert(True))
#: the same two without RETURNING, compiled once for SQLite (named parameters; the constants they bind: 'ready')
_PLAN_INSERT_SQLITE = tuple(db.sqlite_statement(_plan_insert(with_sha, returning=False)) for with_sha in (False, True))


def _snapshot(engine: Engine) -> dict[str, Any]:
    with engine.connect() as c:
        tables = {t.name: [tuple(r) for r in c.execute(sa.select(t).order_by(t.c.id))] for t in (M, J, P)}
        tables["plan_states"] = [tuple(r) for r in c.execute(sa.select(S).order_by(S.c.plan_id))]
        arts = [tuple(r) for r in c.execute(sa.select(A.c.sha256, A.c.size).order_by(A.c.sha256))]
    return {"tables": tables, "artifacts": arts}


def snapshot_of(target: str | os.PathLike[str]) -> dict[str, Any]:
    """:meth:`Store.snapshot` of a database another process is serving: a data directory (its SQLite
    file, opened read-only) or a database URL."""
    text = str(target)
    if "://" in text:
        engine = db.make_engine(text)
    else:
        engine = db.make_engine(db.default_url(Path(text)), read_only=True)
    try:
        return _snapshot(engine)
    finally:
        engine.dispose()
