"""The queue form of learning jobs: a Redis-backed RQ queue, run by ``planshift worker`` processes.

With ``PLANSHIFT_QUEUE_URL=redis://...`` the API replicas enqueue learn jobs here instead of
spawning workers themselves.  What RQ does, and what is left to this module:

* **Distribution and concurrency.**  Any number of workers take jobs off one queue; RQ's
  ``RateLimit(concurrency=PLANSHIFT_MAX_CONCURRENT_JOBS)`` holds back the jobs beyond that many
  queued-or-running ones, across all workers.  The bound on waiting jobs (429) is counted in the
  database, where replicas agree (:meth:`service.store.Store.create_learning`).
* **Timeouts.**  RQ's ``job_timeout``: the work horse raises ``JobTimeoutException`` (or is killed
  by its worker 60 s later if it does not), and the job's failure callback records ``timeout``.
* **Cancel.**  A queued job is cancelled in RQ (``Job.cancel``); a running one gets RQ's
  ``stop-job`` command, which kills its work horse; ``DELETE /v1/jobs/{id}`` waits until it has.
* **Failure handling.**  RQ's callbacks report an exception (``on_failure``), a stop
  (``on_stopped``), a work horse killed under its worker (the worker's ``work_horse_killed_handler``)
  and a worker that died with its job (RQ's abandoned-job cleanup calls ``on_failure`` with
  ``AbandonedJobError``).  Each one writes the job's outcome to the database.
* **Progress.**  The work horse writes ``{"stage", "progress"}`` into the RQ job's ``meta``
  (``Job.save_meta``); the API reads it there while the job runs.

A worker killed mid-job leaves the job ``failed`` with error ``interrupted`` (not re-queued):
learning is deterministic, so a re-run gives the same model, and the client decides whether to
spend another run on it; a job that took its worker down (out of memory, say) would take the next
one down too.  The model is written in one database transaction with its row, after learning, so
a kill at any point leaves either nothing or the whole model.

Jobs carry only the job id (JSON serializer: nothing is pickled); the scene, seed and budget are
read from the database by the work horse.  The work horse dies with its worker (``PR_SET_PDEATHSIG``),
so that a killed worker does not leave an orphan learning on.
"""
from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time
from typing import Any

from service import db
from service import store as st
from service.settings import Settings

log = logging.getLogger("planshift.service.queue")

RATE_LIMIT_KEY = "planshift-learn"
_STOPPED_STATES = ("stopped", "canceled", "failed", "finished")


def connect(url: str) -> Any:
    from redis import Redis

    return Redis.from_url(url, health_check_interval=30, socket_connect_timeout=5)


def _serializer() -> Any:
    from rq.serializers import JSONSerializer

    return JSONSerializer


def make_queue(settings: Settings, connection: Any = None, *, in_threads: bool = False) -> Any:
    """The learn queue.  ``in_threads``: callbacks may run outside the main thread (the API's request
    threads run RQ's clean-up), so their time limit is a timer, not SIGALRM."""
    from rq import Queue
    from rq.timeouts import TimerDeathPenalty

    assert settings.queue_url
    return Queue(settings.queue_name, connection=connection or connect(settings.queue_url),
                 serializer=_serializer(), default_timeout=int(settings.job_timeout_s),
                 death_penalty_class=TimerDeathPenalty if in_threads else None)


class RQRunner:
    """The service's view of the queue (same surface as :class:`service.jobs.LocalProcessRunner`)."""

    def __init__(self, settings: Settings, store: st.Store) -> None:
        self.settings = settings
        self.store = store
        self.redis = connect(settings.queue_url or "")
        self.queue = make_queue(settings, self.redis, in_threads=True)
        self._last_cleanup = 0.0
        self._cleanup_lock = threading.Lock()

    def ping(self) -> None:
        self.redis.ping()

    def submit(self, job_id: str) -> None:
        from rq import Callback, RateLimit

        s = self.settings
        self.queue.enqueue(
            "service.queue.run_learn_job", job_id,
            job_id=job_id,
            job_timeout=int(s.job_timeout_s),
            result_ttl=24 * 3600, failure_ttl=7 * 24 * 3600,
            rate_limit=RateLimit(RATE_LIMIT_KEY, concurrency=s.max_concurrent_jobs),
            on_failure=Callback(on_learn_failure), on_stopped=Callback(on_learn_stopped),
            meta={"stage": "queued", "progress": 0.0},
            description=f"learn {job_id}",
        )

    def _job(self, job_id: str) -> Any:
        from rq.exceptions import NoSuchJobError
        from rq.job import Job

        try:
            return Job.fetch(job_id, connection=self.redis, serializer=_serializer())
        except NoSuchJobError:
            return None

    def cancel(self, job_id: str) -> None:
        """Stop the job in RQ: cancel it when it waits, kill its work horse when it runs; then wait."""
        from rq.command import send_stop_job_command
        from rq.exceptions import InvalidJobOperation

        job = self._job(job_id)
        if job is None:
            return
        status = job.get_status(refresh=True)
        if status == "started":
            try:
                send_stop_job_command(self.redis, job_id, serializer=_serializer())
            except InvalidJobOperation:  # it finished meanwhile
                return
            deadline = time.monotonic() + self.settings.cancel_wait_s
            while time.monotonic() < deadline and job.get_status(refresh=True) not in _STOPPED_STATES:
                time.sleep(0.05)
        elif status not in _STOPPED_STATES:
            try:
                job.cancel()
            except InvalidJobOperation:
                pass

    def settle(self, job_id: str) -> None:
        """A job RQ has finished with but the database still calls active (its callback could not write,
        say): record RQ's verdict — failed as ``interrupted`` (or ``cancelled`` when it was stopped)."""
        job = self._job(job_id)
        status = "missing" if job is None else job.get_status(refresh=True)
        if status in ("failed", "missing"):
            self.store.job_finished_badly(job_id, state="failed", error=st.INTERRUPTED)
        elif status in ("stopped", "canceled"):
            self.store.job_finished_badly(job_id, state="cancelled", error=None)

    def progress(self, job_id: str) -> tuple[str | None, float | None]:
        """The running job's stage and progress from its RQ meta; also lets RQ fail abandoned jobs."""
        self.cleanup_abandoned()
        job = self._job(job_id)
        if job is None:
            return None, None
        meta = job.get_meta(refresh=False) or {}
        progress = meta.get("progress")
        return meta.get("stage"), float(progress) if isinstance(progress, (int, float)) else None

    def cleanup_abandoned(self, min_interval_s: float = 2.0) -> None:
        """RQ's own clean-up of jobs whose worker stopped sending heartbeats (their ``on_failure`` runs).

        Workers run it in their maintenance (every ten minutes); the API runs it when it is asked
        about a running job, so that a dead worker's job is reported soon after RQ can know it.
        """
        now = time.monotonic()
        with self._cleanup_lock:
            if now - self._last_cleanup < min_interval_s:
                return
            self._last_cleanup = now
        try:
            self.queue.started_job_registry.cleanup()
        except Exception:  # noqa: BLE001 - a clean-up that fails must not fail the request
            log.exception("RQ registry clean-up failed")

    def shutdown(self, timeout: float = 5.0) -> list[str]:
        self.redis.close()
        return []  # the jobs belong to the workers


# --------------------------------------------------------------------------- in the worker
_store: tuple[int, st.Store] | None = None


def worker_store() -> st.Store:
    """This process's store (a forked work horse opens its own connections, never its parent's)."""
    global _store
    from service.settings import get_settings

    if _store is None or _store[0] != os.getpid():
        if _store is not None:
            _store[1].forget_after_fork()
        s = get_settings()
        _store = (os.getpid(), st.Store(s.data_dir, s.database_url).open(recover=False))
    return _store[1]


def _die_with_parent() -> None:
    """The work horse is killed when its worker dies (Linux), so no orphan keeps learning."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - exotic libc
        return
    if os.getppid() != parent:  # the worker died before prctl took effect
        os._exit(3)


def run_learn_job(job_id: str) -> dict[str, Any]:
    """The RQ job: learn the model of ``job_id``'s row and store it, in the work horse."""
    from rq import get_current_job

    from service import metrics
    from service.worker import learn_job

    _die_with_parent()
    store = worker_store()
    if not store.job_started(job_id, os.getpid()):
        return {"skipped": "the job was no longer queued"}
    job = store.get_job(job_id)
    model = store.get_model(job.model_id)
    rq_job = get_current_job()
    last = [0.0, ""]

    def progress(stage: str, fraction: float) -> None:
        now = time.monotonic()
        stage = str(stage)[:200]
        if stage == last[1] and now - last[0] < 0.5:
            return
        last[0], last[1] = now, stage
        try:
            f = float(fraction)
        except (TypeError, ValueError):
            f = 0.0
        if rq_job is not None:
            rq_job.meta.update({"stage": stage, "progress": min(1.0, max(0.0, f)) if f == f else 0.0})
            rq_job.save_meta()

    t0 = time.monotonic()
    data, meta = learn_job({"scene": model.scene, "seed": model.seed, "budget": model.budget}, progress)
    sha = store.job_succeeded(job_id, data=data, summary=meta.get("summary") or {})
    metrics.learn_job_done("succeeded" if sha else "dropped", time.monotonic() - t0)
    log.info("job succeeded", extra={"job_id": job_id, "sha256": sha, "size": len(data)})
    return {"sha256": sha, "size": len(data)}


def failure_reason(exc_type: type | None, exc: BaseException | None, timeout_s: float | None) -> str:
    """One sentence for the client: what stopped the job."""
    from rq.exceptions import AbandonedJobError
    from rq.timeouts import JobTimeoutException

    from planshift import PlanshiftError

    if exc_type is not None and issubclass(exc_type, JobTimeoutException):
        return f"timeout: learning ran longer than {timeout_s:g} s" if timeout_s else "timeout"
    if exc_type is not None and issubclass(exc_type, AbandonedJobError):
        return st.INTERRUPTED
    if exc is not None and db.is_disk_full(exc):
        return STORAGE_FULL_JOB
    if isinstance(exc, PlanshiftError):
        return (str(exc) or type(exc).__name__)[:2000]
    kind = exc_type.__name__ if exc_type is not None else "error"
    return f"internal error in the learning worker ({kind}: {exc})"[:2000]


STORAGE_FULL_JOB = ("storage full: the learned model could not be stored because the database's disk is full;"
                    " free space and learn again")


def on_learn_failure(job: Any, connection: Any, exc_type: type, exc: BaseException, tb: Any) -> None:
    from service import metrics

    reason = failure_reason(exc_type, exc, job.timeout)
    if reason.startswith("internal error"):
        log.error("learning job failed", exc_info=(exc_type, exc, tb), extra={"job_id": job.id})
    if worker_store().job_finished_badly(job.id, state="failed", error=reason):
        metrics.learn_job_done("failed", None)
        log.warning("job failed", extra={"job_id": job.id, "error": reason})


def on_learn_stopped(job: Any, connection: Any) -> None:
    if worker_store().job_finished_badly(job.id, state="cancelled", error=None):
        log.info("job cancelled", extra={"job_id": job.id})


def on_horse_killed(job: Any, retpid: int, ret_val: int, rusage: Any) -> None:
    """The work horse died under a living worker (killed, out of memory, or past its timeout)."""
    from service import metrics

    ran = time.time() - job.started_at.timestamp() if job.started_at else 0.0
    timed_out = job.timeout not in (None, -1) and ran > job.timeout
    reason = f"timeout: learning ran longer than {job.timeout:g} s" if timed_out else st.INTERRUPTED
    if worker_store().job_finished_badly(job.id, state="failed", error=reason):
        metrics.learn_job_done("failed", None)
        log.warning("job failed: its work horse died", extra={"job_id": job.id, "error": reason,
                                                               "exit_status": ret_val})


def run_worker(settings: Settings, *, burst: bool = False) -> None:
    """``planshift worker``: one RQ worker on the learn queue (runs until SIGTERM/SIGINT)."""
    from rq import Worker

    from service import metrics

    if not settings.queue_url:
        raise ValueError("planshift worker needs PLANSHIFT_QUEUE_URL=redis://HOST:PORT/DB (the queue to work on)")
    if db.is_sqlite(db.normalise_url(settings.database_url or "sqlite:")):
        raise ValueError("planshift worker needs PLANSHIFT_DATABASE_URL=postgresql://... (a database that the API"
                         " replicas and every worker reach; SQLite serves one process)")
    metrics.serve_worker_metrics(settings.metrics_port)
    store = worker_store()  # fail here, at start, if the database cannot be reached or migrated
    log.info("worker started", extra={"queue": settings.queue_name, "schema": store.revision})
    connection = connect(settings.queue_url)
    worker = Worker([make_queue(settings, connection)], connection=connection, serializer=_serializer(),
                    job_monitoring_interval=settings.worker_heartbeat_s,
                    work_horse_killed_handler=on_horse_killed)
    worker.work(burst=burst, logging_level=settings.log_level, with_scheduler=False)
