"""Persistent state of the service: SQLite metadata and content-addressed artifact files.

Knows nothing of HTTP.  Layout of the data directory::

    DATA_DIR/planshift.sqlite3          metadata (WAL journal, synchronous=FULL)
    DATA_DIR/artifacts/ab/abcdef....bin one file per distinct model, named by its SHA-256
    DATA_DIR/tmp/                       temp files of artifacts being written

Durability rules
----------------
* An artifact is written to ``tmp/``, fsynced, renamed to its content-addressed path and the
  directory fsynced **before** the row that names it is committed.  A crash in between leaves
  an unreferenced file (removed at the next start), never a row without its file.
* Reading an artifact recomputes its SHA-256 and refuses a file that does not match
  (:class:`ArtifactCorruptError`): a half-written or tampered artifact is never served.
* On open, jobs left ``queued``/``running`` by a process that died are marked ``failed``
  with error ``interrupted`` (and their models ``failed``); stray temp files are deleted.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
MODEL_STATES = ("learning", "ready", "failed", "cancelled")
ACTIVE_JOB_STATES = ("queued", "running")

INTERRUPTED = "interrupted"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS models (
    id          TEXT PRIMARY KEY,
    state       TEXT NOT NULL,
    scene       TEXT NOT NULL,
    scene_name  TEXT NOT NULL,
    seed        INTEGER NOT NULL,
    budget      TEXT,
    job_id      TEXT NOT NULL,
    sha256      TEXT,
    size        INTEGER,
    summary     TEXT,
    error       TEXT,
    created_at  REAL NOT NULL,
    updated_at  REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS jobs (
    id          TEXT PRIMARY KEY,
    model_id    TEXT NOT NULL,
    state       TEXT NOT NULL,
    progress    REAL NOT NULL DEFAULT 0,
    stage       TEXT,
    error       TEXT,
    worker_pid  INTEGER,
    created_at  REAL NOT NULL,
    started_at  REAL,
    finished_at REAL
);
CREATE TABLE IF NOT EXISTS plans (
    id          TEXT PRIMARY KEY,
    model_id    TEXT NOT NULL,
    request     TEXT NOT NULL,
    plan        TEXT NOT NULL,
    created_at  REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state);
CREATE INDEX IF NOT EXISTS plans_model ON plans(model_id);
CREATE INDEX IF NOT EXISTS models_sha ON models(sha256);
"""


class StoreError(Exception):
    """Base of the store's own errors."""


class NotFoundError(StoreError):
    """No row with that id."""


class ConflictError(StoreError):
    """The row is in a state that does not allow the operation."""


class ArtifactCorruptError(StoreError):
    """An artifact file is missing or its content does not match its SHA-256."""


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


def dumps(obj: Any) -> str:
    """Strict JSON: refuses NaN/inf rather than writing invalid JSON."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":"), sort_keys=True)


def finite_json(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` and tuples made lists.

    The library may report NaN (say, a statistic over an empty set); JSON has no NaN.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return finite_json(obj.tolist())
    return obj


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Store:
    """Thread-safe access to the metadata database and the artifact files."""

    def __init__(self, data_dir: str | os.PathLike[str]) -> None:
        self.data_dir = Path(data_dir)
        self.artifact_dir = self.data_dir / "artifacts"
        self.tmp_dir = self.data_dir / "tmp"
        self.db_path = self.data_dir / "planshift.sqlite3"
        self._lock = threading.RLock()
        self._conn: sqlite3.Connection | None = None
        self.recovered: dict[str, int] = {}

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "Store":
        """Create the layout if needed, recover from a previous crash, and connect."""
        for d in (self.data_dir, self.artifact_dir, self.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(self.db_path, isolation_level=None, check_same_thread=False, timeout=30)
        conn.row_factory = sqlite3.Row
        mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StoreError(f"SQLite refused WAL journal mode (got {mode!r}) on {self.db_path}")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version not in (0, SCHEMA_VERSION):
            conn.close()
            raise StoreError(f"{self.db_path} has schema version {version}; this service knows {SCHEMA_VERSION}")
        conn.executescript(_SCHEMA)
        conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        self._conn = conn
        self.recovered = self.recover()
        return self

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    @property
    def conn(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError("store is not open")
        return self._conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """One write transaction (BEGIN IMMEDIATE ... COMMIT), rolled back on any error."""
        with self._lock:
            conn = self.conn
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    def ping(self) -> None:
        """Raise if the database cannot be read or the data directory cannot be written."""
        with self._lock:
            self.conn.execute("SELECT count(*) FROM models").fetchone()
        probe = self.tmp_dir / f".ready-{os.getpid()}-{threading.get_ident()}"
        probe.write_bytes(b"")
        probe.unlink()

    def recover(self) -> dict[str, int]:
        """Fail jobs a dead process left active, delete temp files and unreferenced artifacts."""
        now = time.time()
        with self._tx() as c:
            rows = c.execute(
                "SELECT id, model_id FROM jobs WHERE state IN ('queued','running')"
            ).fetchall()
            for r in rows:
                c.execute(
                    "UPDATE jobs SET state='failed', error=?, finished_at=?, worker_pid=NULL WHERE id=?",
                    (INTERRUPTED, now, r["id"]),
                )
                c.execute(
                    "UPDATE models SET state='failed', error=?, updated_at=? WHERE id=? AND state='learning'",
                    (INTERRUPTED, now, r["model_id"]),
                )
        temps = 0
        for p in self.tmp_dir.iterdir():
            if p.is_file():
                p.unlink(missing_ok=True)
                temps += 1
        with self._lock:
            referenced = {r[0] for r in self.conn.execute("SELECT sha256 FROM models WHERE sha256 IS NOT NULL")}
        orphans = 0
        for p in self.artifact_dir.glob("*/*"):
            if p.is_file() and p.stem not in referenced:
                p.unlink(missing_ok=True)
                orphans += 1
        return {"interrupted_jobs": len(rows), "temp_files": temps, "orphan_artifacts": orphans}

    # ------------------------------------------------------------------ artifacts
    def artifact_path(self, sha256: str) -> Path:
        return self.artifact_dir / sha256[:2] / f"{sha256}.bin"

    def put_artifact(self, data: bytes) -> str:
        """Write ``data`` durably to its content-addressed path; return its SHA-256.

        temp file -> fsync -> rename -> fsync directory.  Writing the same bytes twice is a no-op
        the second time (same content, same name).
        """
        sha = hashlib.sha256(data).hexdigest()
        final = self.artifact_path(sha)
        if final.is_file() and self._file_sha(final) == sha:
            return sha
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.tmp_dir / f"{sha}.{secrets.token_hex(4)}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            tmp.unlink(missing_ok=True)
            raise
        os.close(fd)
        os.replace(tmp, final)
        _fsync_dir(final.parent)
        return sha

    @staticmethod
    def _file_sha(path: Path) -> str:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        return h.hexdigest()

    def read_artifact(self, sha256: str) -> bytes:
        """The artifact's bytes, after checking they hash to ``sha256``."""
        path = self.artifact_path(sha256)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise ArtifactCorruptError(f"artifact {sha256[:12]} is missing from the data directory") from None
        if hashlib.sha256(data).hexdigest() != sha256:
            raise ArtifactCorruptError(f"artifact {sha256[:12]} does not match its checksum (truncated or tampered)")
        return data

    # ------------------------------------------------------------------ models + jobs
    def create_learning(
        self, *, scene: dict[str, Any], scene_name: str, seed: int, budget: dict[str, Any] | None
    ) -> tuple[ModelRow, JobRow]:
        """A model in state ``learning`` and its ``queued`` job, in one transaction."""
        now = time.time()
        model_id, job_id = new_id("mdl"), new_id("job")
        with self._tx() as c:
            c.execute(
                "INSERT INTO models (id, state, scene, scene_name, seed, budget, job_id, created_at, updated_at)"
                " VALUES (?, 'learning', ?, ?, ?, ?, ?, ?, ?)",
                (model_id, dumps(scene), scene_name, seed, None if budget is None else dumps(budget), job_id, now, now),
            )
            c.execute(
                "INSERT INTO jobs (id, model_id, state, progress, stage, created_at) VALUES (?, ?, 'queued', 0, 'queued', ?)",
                (job_id, model_id, now),
            )
        return self.get_model(model_id), self.get_job(job_id)

    def discard_learning(self, model_id: str) -> None:
        """Undo :meth:`create_learning` (the job could not be queued after all)."""
        with self._tx() as c:
            c.execute("DELETE FROM jobs WHERE model_id=?", (model_id,))
            c.execute("DELETE FROM models WHERE id=?", (model_id,))

    def job_started(self, job_id: str, pid: int | None) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE jobs SET state='running', stage='starting', started_at=?, worker_pid=? WHERE id=? AND state='queued'",
                (time.time(), pid, job_id),
            )

    def job_progress(self, job_id: str, stage: str, fraction: float) -> None:
        fraction = min(1.0, max(0.0, fraction)) if math.isfinite(fraction) else 0.0
        with self._tx() as c:
            c.execute(
                "UPDATE jobs SET stage=?, progress=? WHERE id=? AND state='running'",
                (stage[:200], fraction, job_id),
            )

    def job_succeeded(self, job_id: str, *, sha256: str, size: int, summary: dict[str, Any]) -> None:
        """Commit a finished model.  The artifact must already be durable (:meth:`put_artifact`)."""
        if not self.artifact_path(sha256).is_file():
            raise ArtifactCorruptError(f"artifact {sha256[:12]} was not written before its row")
        now = time.time()
        with self._tx() as c:
            job = c.execute("SELECT model_id, state FROM jobs WHERE id=?", (job_id,)).fetchone()
            if job is None or job["state"] not in ACTIVE_JOB_STATES:
                return  # cancelled or failed in the meantime: the result is dropped
            c.execute(
                "UPDATE jobs SET state='succeeded', progress=1, stage='done', finished_at=?, worker_pid=NULL"
                " WHERE id=?",
                (now, job_id),
            )
            c.execute(
                "UPDATE models SET state='ready', sha256=?, size=?, summary=?, updated_at=? WHERE id=?",
                (sha256, size, dumps(finite_json(summary)), now, job["model_id"]),
            )

    def job_finished_badly(self, job_id: str, *, state: str, error: str | None) -> bool:
        """Mark an active job ``failed`` or ``cancelled`` (and its model alike); False if it was not active."""
        if state not in ("failed", "cancelled"):
            raise ValueError(state)
        now = time.time()
        with self._tx() as c:
            job = c.execute("SELECT model_id, state FROM jobs WHERE id=?", (job_id,)).fetchone()
            if job is None or job["state"] not in ACTIVE_JOB_STATES:
                return False
            c.execute(
                "UPDATE jobs SET state=?, error=?, finished_at=?, worker_pid=NULL WHERE id=?",
                (state, error, now, job_id),
            )
            c.execute(
                "UPDATE models SET state=?, error=?, updated_at=? WHERE id=? AND state='learning'",
                (state, error, now, job["model_id"]),
            )
        return True

    def get_job(self, job_id: str) -> JobRow:
        with self._lock:
            r = self.conn.execute("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone()
        if r is None:
            raise NotFoundError(f"no job with id {job_id!r}")
        return JobRow(**dict(r))

    def get_model(self, model_id: str) -> ModelRow:
        with self._lock:
            r = self.conn.execute("SELECT * FROM models WHERE id=?", (model_id,)).fetchone()
        if r is None:
            raise NotFoundError(f"no model with id {model_id!r}")
        return self._model_row(r)

    @staticmethod
    def _model_row(r: sqlite3.Row) -> ModelRow:
        d = dict(r)
        d["scene"] = json.loads(d["scene"])
        d["budget"] = None if d["budget"] is None else json.loads(d["budget"])
        d["summary"] = None if d["summary"] is None else json.loads(d["summary"])
        return ModelRow(**d)

    def list_models(self, *, limit: int = 50, offset: int = 0, state: str | None = None) -> tuple[list[ModelRow], int]:
        where, args = ("WHERE state=?", [state]) if state else ("", [])
        with self._lock:
            total = self.conn.execute(f"SELECT count(*) FROM models {where}", args).fetchone()[0]
            rows = self.conn.execute(
                f"SELECT * FROM models {where} ORDER BY created_at DESC, id LIMIT ? OFFSET ?", [*args, limit, offset]
            ).fetchall()
        return [self._model_row(r) for r in rows], total

    def delete_model(self, model_id: str) -> None:
        """Delete a model that is not learning, its plans, and its artifact if no other model shares it."""
        with self._tx() as c:
            r = c.execute("SELECT state, sha256 FROM models WHERE id=?", (model_id,)).fetchone()
            if r is None:
                raise NotFoundError(f"no model with id {model_id!r}")
            if r["state"] == "learning":
                raise ConflictError(f"model {model_id} is still learning; cancel its job first")
            c.execute("DELETE FROM plans WHERE model_id=?", (model_id,))
            c.execute("DELETE FROM models WHERE id=?", (model_id,))
            sha = r["sha256"]
            shared = sha is not None and c.execute(
                "SELECT 1 FROM models WHERE sha256=? LIMIT 1", (sha,)
            ).fetchone() is not None
        # after the commit: a crash here leaves an orphan file that the next start removes
        if sha is not None and not shared:
            self.artifact_path(sha).unlink(missing_ok=True)

    def job_counts(self) -> dict[str, int]:
        with self._lock:
            rows = self.conn.execute("SELECT state, count(*) FROM jobs GROUP BY state").fetchall()
        counts = dict.fromkeys(JOB_STATES, 0)
        counts.update({r[0]: r[1] for r in rows})
        return counts

    def model_counts(self) -> dict[str, int]:
        with self._lock:
            rows = self.conn.execute("SELECT state, count(*) FROM models GROUP BY state").fetchall()
        counts = dict.fromkeys(MODEL_STATES, 0)
        counts.update({r[0]: r[1] for r in rows})
        return counts

    # ------------------------------------------------------------------ plans
    def create_plan(self, *, model_id: str, request: dict[str, Any], plan: dict[str, Any]) -> PlanRow:
        plan_id = new_id("pln")
        with self._tx() as c:
            if c.execute("SELECT 1 FROM models WHERE id=? AND state='ready'", (model_id,)).fetchone() is None:
                raise ConflictError(f"model {model_id} is no longer ready")
            c.execute(
                "INSERT INTO plans (id, model_id, request, plan, created_at) VALUES (?, ?, ?, ?, ?)",
                (plan_id, model_id, dumps(request), dumps(finite_json(plan)), time.time()),
            )
        return self.get_plan(plan_id)

    def get_plan(self, plan_id: str) -> PlanRow:
        with self._lock:
            r = self.conn.execute("SELECT * FROM plans WHERE id=?", (plan_id,)).fetchone()
        if r is None:
            raise NotFoundError(f"no plan with id {plan_id!r}")
        d = dict(r)
        d["request"] = json.loads(d["request"])
        d["plan"] = json.loads(d["plan"])
        return PlanRow(**d)

    # ------------------------------------------------------------------ inspection (tests, operators)
    def snapshot(self) -> dict[str, Any]:
        """Every row and every artifact file name: to check that a bad request changed nothing."""
        with self._lock:
            tables = {
                t: [tuple(r) for r in self.conn.execute(f"SELECT * FROM {t} ORDER BY id")]
                for t in ("models", "jobs", "plans")
            }
        files = sorted(str(p.relative_to(self.data_dir)) for p in self.artifact_dir.glob("*/*"))
        return {"tables": tables, "artifacts": files}


def snapshot_of(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """:meth:`Store.snapshot` of a data directory another process is serving (read-only, no recovery)."""
    d = Path(data_dir)
    conn = sqlite3.connect(f"file:{d / 'planshift.sqlite3'}?mode=ro", uri=True, timeout=30)
    try:
        tables = {
            t: [tuple(r) for r in conn.execute(f"SELECT * FROM {t} ORDER BY id")] for t in ("models", "jobs", "plans")
        }
    finally:
        conn.close()
    files = sorted(str(p.relative_to(d)) for p in (d / "artifacts").glob("*/*"))
    return {"tables": tables, "artifacts": files}
