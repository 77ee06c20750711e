"""The SQLite connection a store holds open: it keeps the WAL, and it writes the event loop's plan rows.

Closing the *last* connection to a WAL database checkpoints the WAL into the database, fsyncs it and
deletes it -- which the next write creates again: ~10 ms of a plan request (issue 13), whenever the
pool (:func:`service.db.make_engine`) held no idle connection.  With one held open, the WAL is
checkpointed as it fills, as SQLite intends.  A write refused for want of space lets go of it (and
the store disposes of the pool's), so that the space the failed write took in the WAL is given back.

The held connection also writes the plan rows the event loop stores (:meth:`WalHolder.write_now`):
it is set up once for that (``synchronous=NORMAL``, no busy wait: :func:`service.db.hold_for_writes_now`),
where a pooled one was checked out, set up and set back for every row (~0.12 of the ~0.28 ms a row
cost, issue 13).  The same statement, the same commit.
"""
from __future__ import annotations

import threading
from typing import Any

from sqlalchemy.engine import Engine

from service import db


class WalHolder:
    """One pooled connection taken out of the pool for as long as the store is open (SQLite only)."""

    def __init__(self) -> None:
        self.conn: Any = None  # the pool's connection record (a "fairy"), or None
        self._lock = threading.Lock()  # one thread at a time on it (write_now, hold, release)

    def hold(self, engine: Engine) -> None:
        with self._lock:
            if self.conn is not None:
                return
            conn = engine.raw_connection()  # the connect event's PRAGMAs; no transaction
            # what the WAL holds now goes into the database file while there is room for it: a
            # checkpoint can only give the WAL's space back if the file it copies into can grow
            try:
                conn.cursor().execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
            except Exception:  # noqa: BLE001 - busy or short of space: SQLite checkpoints later itself
                pass
            db.hold_for_writes_now(conn)
            self.conn = conn

    def release(self) -> None:
        """Give the connection back (set as the pool's others are), for the store to close the pool's."""
        with self._lock:
            conn, self.conn = self.conn, None
            if conn is None:
                return
            try:
                db.hold_for_writes_now(conn, hold=False)
            except Exception:  # noqa: BLE001 - a connection that cannot be set back is closed all the same
                pass
            try:
                conn.close()
            except Exception:  # noqa: BLE001 - closing frees what it can; nothing to report
                pass

    def forget(self) -> Any:
        """In a forked child: the parent's connection, no longer this holder's (never to be used or closed here)."""
        conn, self.conn = self.conn, None
        return conn

    def write_now(self, engine: Engine, statement: tuple[str, dict[str, Any]], values: dict[str, Any]) -> bool:
        """:func:`service.db.sqlite_redoable` with ``wait=False``, on the held connection when no other
        thread has it, else on a pooled one.

        Raises
        ------
        service.db.SQLiteBusy : another connection holds SQLite's write lock; nothing was written.
        sqlalchemy.exc.DBAPIError : the write failed (a full disk ...), as from the pool.
        """
        conn = self.conn
        if conn is None or not self._lock.acquire(blocking=False):
            return db.sqlite_redoable(engine, statement, values, wait=False)
        try:
            if self.conn is not conn:  # released meanwhile (a full disk)
                return db.sqlite_redoable(engine, statement, values, wait=False)
            try:
                return db.sqlite_redoable(engine, statement, values, held=conn)
            finally:
                if not conn.is_valid:  # a failed rollback invalidated it: the store holds another later
                    self.conn = None
        finally:
            self._lock.release()
