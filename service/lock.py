"""One in-process job runner per database: a lock on the SQLite data directory, or a PostgreSQL advisory lock.

A server that runs learning jobs itself (no queue) marks, when it starts, the jobs a dead predecessor
left running as ``interrupted``.  A second such server on the same database would do that to the
first one's running jobs (and lose their models), so it is refused at start with the reason:

* SQLite: an exclusive ``flock`` on ``DATA_DIR/planshift.lock``, held for the process's life (the
  kernel releases it when the process dies, however it dies); the file names the holder's pid.
* PostgreSQL without a queue: a session-level advisory lock, held on a connection kept open.

Replicas are the queue form: with ``PLANSHIFT_QUEUE_URL`` no server runs jobs, and none takes a lock.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from service import db


class LockedError(Exception):
    """Another server holds the lock."""


class DataDirLock:
    def __init__(self, data_dir: Path) -> None:
        self.path = Path(data_dir) / "planshift.lock"
        self._fd: int | None = None

    def acquire(self) -> "DataDirLock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise LockedError(
                f"another planshift service (pid {holder}) is serving the data directory {self.path.parent};"
                " stop it first, or run several servers on PostgreSQL with a queue"
                " (PLANSHIFT_DATABASE_URL, PLANSHIFT_QUEUE_URL)") from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None


class PostgresRunnerLock:
    def __init__(self, engine: Any) -> None:
        self.engine = engine
        self._conn: Any = None

    def acquire(self) -> "PostgresRunnerLock":
        conn = self.engine.connect()
        got = conn.execute(sa.text("SELECT pg_try_advisory_lock(:k)"), {"k": db.PG_LOCK_LOCAL_RUNNER}).scalar_one()
        conn.commit()
        if not got:
            conn.close()
            raise LockedError(
                "another planshift service runs learning jobs in-process on this database; set PLANSHIFT_QUEUE_URL"
                " on every server (and run `planshift worker`) to serve it from several")
        self._conn = conn
        return self

    def release(self) -> None:
        if self._conn is not None:
            try:
                self._conn.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": db.PG_LOCK_LOCAL_RUNNER})
                self._conn.commit()
            except sa.exc.SQLAlchemyError:
                pass  # the connection is gone, and with it the session's lock
            self._conn.close()
            self._conn = None
