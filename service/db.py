"""The database: SQLAlchemy 2 Core tables, the engine for a URL, and the Alembic migrations.

``PLANSHIFT_DATABASE_URL`` picks the engine: ``sqlite:///PATH`` (the default, in the data directory)
or ``postgresql://...`` (driven by psycopg 3).  The schema is versioned by Alembic
(``service/migrations``); :func:`migrate` brings any database to the newest revision, under a lock
so that replicas starting together do not race.

SQLite is opened in WAL mode with ``synchronous=FULL`` (``NORMAL`` for the writes a client can
redo: plan rows) and every write transaction starts with ``BEGIN IMMEDIATE`` (the SQLAlchemy recipe for SQLite's transactions): a transaction that reads and
then writes cannot be overtaken by another writer.  A plan row is one statement, its own transaction
(:func:`sqlite_redoable`).  On PostgreSQL the same read-then-write steps
take a transaction-level advisory lock (:func:`serialize`).
"""
from __future__ import annotations

import errno
import os
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.engine import Connection, Engine

metadata = sa.MetaData()

models = sa.Table(
    "models", metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("state", sa.Text, nullable=False),
    sa.Column("scene", sa.Text, nullable=False),
    sa.Column("scene_name", sa.Text, nullable=False),
    sa.Column("seed", sa.BigInteger, nullable=False),
    sa.Column("budget", sa.Text),
    sa.Column("job_id", sa.Text, nullable=False),
    sa.Column("sha256", sa.Text),
    sa.Column("size", sa.BigInteger),
    sa.Column("summary", sa.Text),
    sa.Column("error", sa.Text),
    sa.Column("created_at", sa.Double, nullable=False),
    sa.Column("updated_at", sa.Double, nullable=False),
)

jobs = sa.Table(
    "jobs", metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("model_id", sa.Text, nullable=False),
    sa.Column("state", sa.Text, nullable=False),
    sa.Column("progress", sa.Double, nullable=False, server_default="0"),
    sa.Column("stage", sa.Text),
    sa.Column("error", sa.Text),
    sa.Column("worker_pid", sa.BigInteger),
    sa.Column("runner", sa.Text, nullable=False, server_default="local"),
    sa.Column("created_at", sa.Double, nullable=False),
    sa.Column("started_at", sa.Double),
    sa.Column("finished_at", sa.Double),
)

plans = sa.Table(
    "plans", metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("model_id", sa.Text, nullable=False),
    sa.Column("request", sa.Text, nullable=False),
    sa.Column("plan", sa.Text, nullable=False),
    sa.Column("created_at", sa.Double, nullable=False),
)

sa.Index("models_sha", models.c.sha256)
sa.Index("jobs_state", jobs.c.state)
sa.Index("plans_model", plans.c.model_id)

# The closed loop's state after each step (the library's Controller.to_state()), so that any replica
# can take the next step; ``version`` counts steps and makes two concurrent steps of one plan collide.
plan_states = sa.Table(
    "plan_states", metadata,
    sa.Column("plan_id", sa.Text, primary_key=True),
    sa.Column("version", sa.BigInteger, nullable=False),
    sa.Column("state", sa.Text, nullable=False),
    sa.Column("updated_at", sa.Double, nullable=False),
)

# Content-addressed model artifacts: one row per distinct SHA-256, verified on every read.
artifacts = sa.Table(
    "artifacts", metadata,
    sa.Column("sha256", sa.Text, primary_key=True),
    sa.Column("size", sa.BigInteger, nullable=False),
    sa.Column("data", sa.LargeBinary, nullable=False),
    sa.Column("created_at", sa.Double, nullable=False),
)

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
_PG_LOCK_MIGRATE = 0x706C_616E_7368_0001  # advisory lock keys ('plansh' + n), any fixed 63-bit numbers
PG_LOCK_WRITE = 0x706C_616E_7368_0002
PG_LOCK_LOCAL_RUNNER = 0x706C_616E_7368_0003


SQLITE_BUSY_TIMEOUT_MS = 30_000  # how long a SQLite write waits for another's lock (sqlite3's ``timeout``)
CHECKPOINT_TRIES = 20  # RESTART tries, a millisecond apart, of one WalCheckpointer checkpoint


def normalise_url(url: str) -> str:
    """``postgresql://`` and ``postgres://`` mean psycopg 3 (SQLAlchemy's default would be psycopg2)."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix):]
    return url


def default_url(data_dir: Path) -> str:
    return f"sqlite:///{Path(data_dir).resolve() / 'planshift.sqlite3'}"


def is_sqlite(engine_or_url: Engine | str) -> bool:
    url = engine_or_url if isinstance(engine_or_url, str) else str(engine_or_url.url)
    return url.startswith("sqlite")


def make_engine(url: str, *, read_only: bool = False) -> Engine:
    """An engine for ``url``; SQLite gets WAL, FULL sync, a busy timeout and BEGIN IMMEDIATE."""
    url = normalise_url(url)
    if not is_sqlite(url):
        return sa.create_engine(url, pool_pre_ping=True, pool_size=5, max_overflow=10)
    if read_only:
        path = sa.make_url(url).database
        engine = sa.create_engine(f"sqlite:///file:{path}?mode=ro&uri=true", poolclass=sa.pool.NullPool)
    else:
        # A pool of open connections: opening one per transaction (NullPool) cost ~3 ms of a plan
        # request (the file, the PRAGMAs, SQLite parsing the schema again) -- issue 13.  With 13b's pool a
        # full disk stayed full (the WAL held the failed write's space) and a learn job could not be
        # marked failed (tests/test_service_defects.py, full disk): so a write refused for want of space
        # now closes every idle connection, the pool's and the one that keeps the WAL
        # (service.store.Store._tx), and the last close checkpoints and deletes the WAL, which gives the
        # space back -- what closing a NullPool connection did.
        engine = sa.create_engine(url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000, "check_same_thread": False},
                                  poolclass=sa.pool.QueuePool, pool_size=4, max_overflow=12)

    wal = [read_only]  # WAL mode is a property of the database file: set (and checked) once

    @event.listens_for(engine, "connect")
    def _connect(dbapi_conn: sqlite3.Connection, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # SQLAlchemy emits BEGIN itself (below)
        if not wal[0]:
            mode = dbapi_conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise sqlite3.OperationalError(f"SQLite refused WAL journal mode (got {mode!r})")
            wal[0] = True
        dbapi_conn.execute("PRAGMA synchronous=FULL")
        _record.info["planshift_sync"] = "FULL"
        dbapi_conn.execute("PRAGMA foreign_keys=ON")
        # A burst can take the WAL past its auto-checkpoint size (a checkpoint that cannot get the
        # lock in time); SQLite never shrinks the file by itself.  With this limit the WAL is cut back
        # to twice the auto-checkpoint size whenever it is reset, so the disk it holds stays bounded.
        pages = dbapi_conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0]
        page = dbapi_conn.execute("PRAGMA page_size").fetchone()[0]
        dbapi_conn.execute(f"PRAGMA journal_size_limit={2 * max(int(pages), 1) * (int(page) + 24)}")

    @event.listens_for(engine, "begin")
    def _begin(conn: Connection) -> None:
        # reads take no write lock (WAL readers never wait); a write transaction takes it at BEGIN
        opts = conn.get_execution_options()
        reading = read_only or opts.get("planshift_read", False)
        if not reading:
            # FULL: the commit is on disk when it returns (an fsync of the WAL per commit).  A write
            # that can be redone (a plan row: the client asks again) may be NORMAL instead: in WAL
            # mode that is still atomic and survives a crash of the process, and only a power loss
            # can take back the last such commits — without the fsync that was most of a plan
            # request's time.  Set per transaction, so every other write stays FULL — and only when
            # it changes (the setting is the connection's; remembered on its pool record): the
            # PRAGMA through SQLAlchemy was ~0.2 ms of every plan request (issue 13)
            want = "NORMAL" if opts.get("planshift_redoable") else "FULL"
            info = conn.connection.info
            if info.get("planshift_sync") != want:
                conn.exec_driver_sql(f"PRAGMA synchronous={want}")
                info["planshift_sync"] = want
        conn.exec_driver_sql("BEGIN" if reading else "BEGIN IMMEDIATE")

    return engine


def sqlite_statement(stmt: Any) -> tuple[str, dict[str, Any]]:
    """``stmt`` compiled once for SQLite with named parameters: (SQL, the values it binds itself)."""
    from sqlalchemy.dialects import sqlite as sqlite_dialect

    compiled = stmt.compile(dialect=sqlite_dialect.dialect(paramstyle="named"))
    return str(compiled), dict(compiled.params)


class SQLiteBusy(Exception):
    """:func:`sqlite_redoable` with ``wait=False``: another connection holds the write lock; nothing was done."""


def sqlite_redoable(engine: Engine, statement: tuple[str, dict[str, Any]], values: dict[str, Any],
                    *, wait: bool = True, held: Any = None) -> bool:
    """Run one compiled write (:func:`sqlite_statement`), a single statement, as its own transaction;
    True if it changed a row.

    What ``Store._tx(redoable=True)`` does -- ``synchronous=NORMAL`` (set only when the pooled
    connection has the other one, as :func:`make_engine`'s begin event does), the statement, its
    commit -- but on the pooled connection's own ``sqlite3`` handle, without SQLAlchemy's Connection,
    Transaction, event and result layers: those were ~0.5 ms of the ~0.9 ms a plan row cost (issue 13).
    sqlite3 keeps the statement prepared (its per-connection statement cache).  A driver error is
    raised as SQLAlchemy would raise it (``sqlalchemy.exc.OperationalError`` ...), which the problem
    handlers and the full-disk handling know.

    One statement in autocommit mode (the driver connection's ``isolation_level`` is None): SQLite
    takes the write lock, writes, commits and lets go inside the one ``sqlite3_step``, during which
    the driver has released the GIL.  It was BEGIN IMMEDIATE, the statement and COMMIT, three calls:
    a thread-pool thread holding the write lock between them waited for the GIL while the event
    loop planned, up to the interpreter's 5 ms switch interval each time, and every plan row the
    loop wrote meanwhile found the lock taken and went to the pool as well.  Under 8 clients 38 % of
    the rows went that way and the p99 was 66-109 ms (issue 13).  A failed statement writes
    nothing, so the write stays redoable; the commit is the same commit, so a 201 means what it
    meant.  The statement must not have a RETURNING clause: its rows would keep the statement, and
    the lock, open past the call.

    ``wait=False``: :class:`SQLiteBusy` at once, instead of the busy timeout's wait, when another
    connection holds the write lock (for the event loop's thread: ``service.work``).  The commit keeps
    SQLite's auto-checkpoint either way; :class:`WalCheckpointer` runs ahead of it in a thread.

    ``held``: a connection taken from the pool for the caller alone, already set up for ``wait=False``
    by :func:`hold_for_writes_now` (:class:`service.walhold.WalHolder`'s), used instead of one from the pool: the
    checkout and return, and setting ``busy_timeout`` to 0 and back, were ~0.12 of this call's ~0.28 ms.
    """
    sql, constants = statement
    params = {**constants, **values}
    fairy = held if held is not None else engine.raw_connection()  # a pooled one: the connect event's PRAGMAs ran
    try:
        conn = fairy.driver_connection
        try:
            if held is not None:
                return _write_now(conn, sql, params)  # NORMAL and no busy wait already (hold_for_writes_now)
            if fairy.info.get("planshift_sync") != "NORMAL":
                conn.execute("PRAGMA synchronous=NORMAL")
                fairy.info["planshift_sync"] = "NORMAL"
            if wait:
                return conn.execute(sql, params).rowcount > 0
            conn.execute("PRAGMA busy_timeout=0")
            try:
                return _write_now(conn, sql, params)
            finally:
                conn.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        except sqlite3.Error as exc:
            if conn.in_transaction:  # not after a failed autocommit statement; a connection left so is not reused
                try:
                    conn.execute("ROLLBACK")
                except sqlite3.Error:
                    fairy.invalidate()  # not usable for the next transaction: the pool opens another
            raise sa.exc.DBAPIError.instance(sql, params, exc, sqlite3.Error, dialect=engine.dialect) from exc
    finally:
        if held is None:
            fairy.close()  # back to the pool (its reset-on-return rollback is a no-op outside a transaction)


def _write_now(conn: sqlite3.Connection, sql: str, params: dict[str, Any]) -> bool:
    """The statement on a connection whose busy timeout is 0: :class:`SQLiteBusy` if another has the lock."""
    try:
        return conn.execute(sql, params).rowcount > 0
    except sqlite3.OperationalError as exc:
        if exc.sqlite_errorcode & 0xFF == sqlite3.SQLITE_BUSY:
            raise SQLiteBusy() from None
        raise


def hold_for_writes_now(fairy: Any, hold: bool = True) -> None:
    """Set up a pooled connection taken out for :func:`sqlite_redoable`'s ``held`` (``synchronous=NORMAL``,
    no busy wait), or (``hold=False``) set it back as the pool's other connections are, before it goes
    back to the pool."""
    conn = fairy.driver_connection
    conn.execute(f"PRAGMA busy_timeout={0 if hold else SQLITE_BUSY_TIMEOUT_MS}")
    conn.execute(f"PRAGMA synchronous={'NORMAL' if hold else 'FULL'}")
    fairy.info["planshift_sync"] = "NORMAL" if hold else "FULL"


class WalCheckpointer:
    """Checkpoints a SQLite WAL in a thread, ahead of the auto-checkpoint of the event loop's commits.

    SQLite checkpoints inside the commit that takes the WAL past ``wal_autocheckpoint`` pages: the
    copy into the database file and its fsyncs stalled 8 of ~1,500 plan commits by 11-115 ms under
    8 clients (issue 13) -- on the event loop, every request waits.  Here half that threshold is
    kept by counting commits: every ``wal_autocheckpoint / frames per commit / 2`` of them, one
    RESTART checkpoint runs on a pooled connection in a daemon thread (never two at a time).  RESTART,
    not PASSIVE: it holds off writers while it copies, so the next writer starts the WAL from its
    beginning (a PASSIVE one overlapping a commit leaves the WAL to grow on); an inline write meanwhile
    finds the lock taken and goes to the thread pool (:class:`SQLiteBusy`), so the loop still never
    waits.  A checkpoint that fails (busy, short of space) is left to the next one and to SQLite's own
    auto-checkpoint, which every commit keeps: running ahead of it, this thread leaves the commits
    seldom a WAL to copy.  Skipping the commits' auto-checkpoint altogether let the WAL grow
    without bound on a busy machine (15-20 MB after 1,500 commits in ``test_service_plan_inline``
    under CPU contention, 8 MB being the bound).

    The frames per commit are measured by a checkpoint's first try after one that reset the WAL:
    the WAL's frames it reports are those of the commits counted since that reset.  Measured by its
    last try, which can follow a reset by an earlier try (one that copied the whole WAL as a PASSIVE
    one lets the next writer restart it), or counting the commits from when the thread was asked
    for, ~20 commits "wrote" 6 frames and the next checkpoint came 1,800 commits later: the WAL was
    left to the commits' auto-checkpoint, on the loop.
    """

    def __init__(self, engine: Callable[[], Engine | None]) -> None:
        self.engine = engine  # the store's engine while it is open, else None
        self.commits = 0  # since the last checkpoint ended: it asks for the next one
        self.total = 0  # every commit counted: the frames per commit are measured on it
        self.every = 1  # until a checkpoint has measured the frames a commit writes
        self.running = False
        self.done = 0  # checkpoints finished (tests)
        self._reset_at: int | None = None  # ``total`` when a checkpoint last reset the WAL
        self._lock = threading.Lock()

    def committed(self) -> None:
        with self._lock:
            self.commits += 1
            self.total += 1
            if self.running or self.commits < self.every:
                return
            self.running = True
        threading.Thread(target=self._run, name="planshift-wal-checkpoint", daemon=True).start()

    def _run(self) -> None:
        pages, first, reset_at = 0, None, None
        try:
            engine = self.engine()
            if engine is not None:  # else the store was closed meanwhile
                fairy = engine.raw_connection()
                try:
                    conn = fairy.driver_connection
                    pages = conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0]
                    first, reset_at = self._checkpoint(conn)
                finally:
                    fairy.close()
        except Exception:  # noqa: BLE001 - best effort: the next commits try again
            pass
        with self._lock:
            if first is not None and self._reset_at is not None and pages > 0:
                total, frames = first
                if total > self._reset_at and frames > 0:
                    # at most half the auto-checkpoint's pages: a commit writes at least one frame
                    every = int(pages * (total - self._reset_at) / frames) // 2
                    self.every = min(max(1, every), max(1, pages // 2))
            self._reset_at = reset_at
            self.commits = 0
            self.running = False
            self.done += 1

    def _checkpoint(self, conn: sqlite3.Connection) -> tuple[tuple[int, int], int | None]:
        """RESTART checkpoints that never wait on a lock, until one resets the WAL.

        Returns the commits counted and the WAL's frames at the first try, and the commits counted
        when one reset the WAL (None if none did).

        Left to SQLite's busy handler, the RESTART waited for the write lock while the loop's commits
        kept taking it (its probes back off to 100 ms apart), for up to 200 ms and 1,200 commits,
        holding the checkpoint lock all the while: the commits' own auto-checkpoint could not run, and
        the WAL grew to 4,700 frames here and 3,200 (13 MB) in CI, the bound being 2,000.  Here each
        try gives up at once (running as a PASSIVE one: it copies what it can) and the next comes a
        millisecond later, between two commits; after the last try the commits' auto-checkpoint is
        left to run.
        """
        first, reset_at = None, None
        conn.execute("PRAGMA busy_timeout=0")
        try:
            for _ in range(CHECKPOINT_TRIES):
                total = self.total  # before the RESTART reads the WAL's frames: never fewer commits
                busy, frames, _ = conn.execute("PRAGMA wal_checkpoint(RESTART)").fetchone()
                first = first or (total, int(frames))
                if not busy:
                    reset_at = self.total  # after: the commits since are in the new WAL
                    break
                time.sleep(0.001)
            if _wal_size(conn) > _wal_size_limit(conn):
                # a burst the checkpoints fell behind grew the file; SQLite would cut it back only at
                # the next write after a reset, which an idle service may never make
                conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        finally:
            conn.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        return first, reset_at


def _wal_size(conn: sqlite3.Connection) -> int:
    """The bytes of the main database's WAL file (0 if there is none)."""
    path = conn.execute("PRAGMA database_list").fetchone()[2]
    try:
        return os.path.getsize(f"{path}-wal")
    except OSError:
        return 0


def _wal_size_limit(conn: sqlite3.Connection) -> int:
    limit = conn.execute("PRAGMA journal_size_limit").fetchone()[0]
    return limit if limit >= 0 else 1 << 62


def serialize(conn: Connection) -> None:
    """Inside a transaction: wait for every other writer doing the same (SQLite: BEGIN IMMEDIATE did)."""
    if conn.dialect.name == "postgresql":
        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": PG_LOCK_WRITE})


def alembic_config(connection: Connection, data_dir: Path | None) -> Any:
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["connection"] = connection
    cfg.attributes["data_dir"] = data_dir
    return cfg


def head_revision() -> str:
    from alembic.script import ScriptDirectory

    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    head = ScriptDirectory.from_config(cfg).get_current_head()
    assert head is not None
    return head


class SchemaError(Exception):
    """The database holds a schema this service does not know."""


def migrate(engine: Engine, data_dir: Path | None = None) -> str:
    """Upgrade the database to the newest revision; return it.

    A SQLite database written before the migrations existed (``PRAGMA user_version = 1``, no
    ``alembic_version`` table) is stamped as revision 0001, the schema it has, and upgraded from there.
    """
    from alembic import command
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_MIGRATE})
        cfg = alembic_config(conn, data_dir)
        current = MigrationContext.configure(conn).get_current_revision()
        known = {s.revision for s in ScriptDirectory.from_config(cfg).walk_revisions()}
        if current is not None and current not in known:
            raise SchemaError(f"the database has schema revision {current!r}; this service knows up to"
                              f" {head_revision()!r} (is a newer planshift using it?)")
        if current is None and conn.dialect.name == "sqlite" and sa.inspect(conn).has_table("models"):
            version = conn.exec_driver_sql("PRAGMA user_version").fetchone()[0]
            if version != 1:
                raise SchemaError(f"the database has schema version {version}; this service knows 1 and the"
                                  " Alembic revisions after it")
            command.stamp(cfg, "0001")
        command.upgrade(cfg, "head")
        return MigrationContext.configure(conn).get_current_revision() or ""


# --------------------------------------------------------------------------- errors the operator must see
def _errno_of(exc: BaseException) -> int | None:
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno is not None:
            return exc.errno
        exc = exc.__cause__ or exc.__context__  # type: ignore[assignment]
    return None


def is_disk_full(exc: BaseException) -> bool:
    """True for 'no space left' from the OS, SQLite (SQLITE_FULL) or PostgreSQL (SQLSTATE 53100)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if isinstance(e, sqlite3.Error) and (getattr(e, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
                                             or "database or disk is full" in str(e)):
            return True
        if getattr(e, "sqlstate", None) in ("53100", "53000"):  # disk_full, insufficient_resources
            return True
        orig = getattr(e, "orig", None)
        e = orig if isinstance(orig, BaseException) else (e.__cause__ or e.__context__)
    return False


def is_read_only(exc: BaseException) -> bool:
    e: BaseException | None = exc
    seen: set[int] = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            return True
        if isinstance(e, sqlite3.Error) and ("readonly" in str(e) or "read-only" in str(e)):
            return True
        orig = getattr(e, "orig", None)
        e = orig if isinstance(orig, BaseException) else (e.__cause__ or e.__context__)
    return False


def is_unreachable(exc: BaseException) -> bool:
    return isinstance(exc, (sa.exc.OperationalError, sa.exc.InterfaceError)) and not is_disk_full(exc)
