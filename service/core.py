"""The service's state and the work behind the routes, independent of HTTP routing.

:class:`Core` owns the store, the job runner (the in-process pool, or the RQ queue) and the
in-memory caches (loaded models, controllers, rendered figures), and calls the library's public
API (the model, plan, rollout and figure work: :mod:`service.work`; loading ahead: :mod:`service.preload`).  Routers translate HTTP to these calls; errors come back as :class:`service.problems.ServiceError`
or the library's own :class:`planshift.errors.PlanshiftError`, which :mod:`service.problems` maps to
problem+json.

Everything a later request needs is in the database, so that any replica can serve it: the caches
only save work and are checked against the database (a model by its checksum, a controller by the
number of steps its plan has taken).
"""
from __future__ import annotations

import dataclasses
import errno
import logging
import os
import secrets
import shutil
import threading
import time
from collections import OrderedDict
from typing import Any

from service import db
from service import store as st
from service.jobs import JobSpec, LocalProcessRunner, QueueFullError
from service.lock import DataDirLock, LockedError, PostgresRunnerLock
from service.preload import Preloading
from service.problems import ServiceError
from service.settings import Settings
from service.work import LibraryWork, n_joints, n_observations  # noqa: F401 - re-exported

log = logging.getLogger("planshift.service")

LEARN_TARGET = "service.worker:learn_job"
STORAGE_FULL = ("The service's storage is full (no space left for the database); nothing was stored —"
                " free space and retry")


class StartupError(Exception):
    """The service cannot start with these settings; the message is one sentence for the operator."""


class _LRU:
    def __init__(self, size: int) -> None:
        self.size = size
        self._d: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any) -> Any:
        with self._lock:
            if key not in self._d:
                return None
            self._d.move_to_end(key)
            return self._d[key]

    def put(self, key: Any, value: Any) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)

    def pop(self, key: Any) -> None:
        with self._lock:
            self._d.pop(key, None)


class FairLock:
    """A re-entrant lock that serves waiters in arrival order.

    ``threading.Lock`` lets a thread that just released it take it straight back, so with many
    concurrent requests a few wait far longer than the rest (p99 of 1.7 s at 8 clients, p50 60 ms).
    A ticket queue keeps the waiting fair.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._next = 0
        self._serving = 0
        self._owner: int | None = None
        self._depth = 0

    def __enter__(self) -> "FairLock":
        me = threading.get_ident()
        with self._cond:
            if self._owner == me:
                self._depth += 1
                return self
            ticket = self._next
            self._next += 1
            while self._serving != ticket:
                self._cond.wait()
            self._owner, self._depth = me, 1
        return self

    def acquire_now(self) -> bool:
        """Take the lock only if that needs no wait (free, nobody queued, or already this thread's);
        release it with ``__exit__``.  For the event loop's own thread, which must never block on it."""
        me = threading.get_ident()
        with self._cond:
            if self._owner == me:
                self._depth += 1
                return True
            if self._owner is not None or self._serving != self._next:
                return False
            self._next += 1
            self._owner, self._depth = me, 1
            return True

    def __exit__(self, *exc: object) -> None:
        with self._cond:
            self._depth -= 1
            if self._depth == 0:
                self._owner = None
                self._serving += 1
                self._cond.notify_all()


class StoreJobEvents:
    """Events of the in-process runner written to the store (progress throttled: every write is a commit)."""

    def __init__(self, store: st.Store, on_artifact: Any = None) -> None:
        self.store = store
        self._last: dict[str, tuple[float, str, float]] = {}
        # called with (job_id, artifact) before the job is marked succeeded: the service loads the
        # model ahead, so that the first plan after "succeeded" does not pay for it
        self.on_artifact = on_artifact

    def on_started(self, job_id: str, pid: int | None) -> None:
        self.store.job_started(job_id, pid)

    def on_progress(self, job_id: str, stage: str, fraction: float) -> None:
        now = time.monotonic()
        last = self._last.get(job_id)
        if last and last[1] == stage and now - last[0] < 0.5 and abs(fraction - last[2]) < 0.05:
            return
        self._last[job_id] = (now, stage, fraction)
        try:
            self.store.job_progress(job_id, stage, fraction)
        except Exception as exc:
            if not db.is_disk_full(exc):
                raise
            log.warning("progress not stored: storage full", extra={"job_id": job_id})  # the job goes on

    def on_succeeded(self, job_id: str, artifact: bytes, meta: dict[str, Any]) -> None:
        from service import metrics
        from service.queue import STORAGE_FULL_JOB

        self._last.pop(job_id, None)
        if self.on_artifact is not None:
            try:
                self.on_artifact(job_id, artifact)
            except Exception:  # noqa: BLE001 - loading ahead only saves time; the first plan loads it otherwise
                log.warning("model not loaded ahead", exc_info=True, extra={"job_id": job_id})
        try:
            sha = self.store.job_succeeded(job_id, data=artifact, summary=meta.get("summary") or {})
        except Exception as exc:
            if not db.is_disk_full(exc):
                raise
            log.error("job failed: storage full", extra={"job_id": job_id})
            self.store.job_finished_badly(job_id, state="failed", error=STORAGE_FULL_JOB)
            metrics.learn_job_done("failed", None)
            return
        metrics.learn_job_done("succeeded" if sha else "dropped", None)
        log.info("job succeeded", extra={"job_id": job_id, "sha256": sha, "size": len(artifact)})

    def on_failed(self, job_id: str, error: str) -> None:
        from service import metrics

        self._last.pop(job_id, None)
        if self.store.job_finished_badly(job_id, state="failed", error=error):
            metrics.learn_job_done("failed", None)
        log.warning("job failed", extra={"job_id": job_id, "error": error})

    def on_cancelled(self, job_id: str) -> None:
        self._last.pop(job_id, None)
        self.store.job_finished_badly(job_id, state="cancelled", error=None)
        log.info("job cancelled", extra={"job_id": job_id})


def _os_reason(exc: OSError) -> str:
    return exc.strerror or errno.errorcode.get(exc.errno or 0, type(exc).__name__)


def check_data_dir(settings: Settings) -> None:
    """The SQLite data directory exists (or can be made), is a directory and is writable; else StartupError."""
    d = settings.data_dir
    if d.exists() and not d.is_dir():
        raise StartupError(f"the data directory {d} is not a directory (PLANSHIFT_DATA_DIR)")
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".planshift-probe-{secrets.token_hex(4)}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise StartupError(f"the data directory {d} is not usable: {_os_reason(exc)} (PLANSHIFT_DATA_DIR)") from None


class Core(LibraryWork, Preloading):
    def __init__(self, settings: Settings, runner: LocalProcessRunner | None = None) -> None:
        self.settings = settings
        self.queue: Any = None
        self.runner: LocalProcessRunner | None = None
        self._lock: DataDirLock | PostgresRunnerLock | None = None
        self.store = st.Store(settings.data_dir, settings.database_url)
        try:
            self._open(runner)
        except BaseException:
            self.close()
            raise
        self._submit_lock = threading.Lock()
        self._models = _LRU(settings.model_cache_size)
        self._ready = _LRU(settings.model_cache_size)  # id -> the ready row of the model in _models
        self._plan_seconds = _LRU(settings.model_cache_size)  # id -> its plans' recent cost (create_plan_now)
        self._controllers = _LRU(settings.plan_cache_size)
        self._figures = _LRU(8)
        self.last_disk_full = 0.0  # monotonic time of the last write refused for want of space
        # One library call at a time.  The planner used to keep CasADi/IPOPT solver objects in a
        # process-wide cache, and two threads inside one crashed the process (a segfault with four
        # threads planning at once); it no longer builds any (issue 13), but a rollout drives one DART
        # world, a model fills its caches on first use, and matplotlib's pyplot is not thread-safe
        # either, so the lock stays (loading a model ahead takes none: service/preload.py).  The GIL already
        # holds this process to about one core, so the lock costs little throughput; for more, run more
        # replicas (the queue form): every one serves every plan.
        self._library_lock = FairLock()
        self._rollouts = threading.BoundedSemaphore(settings.max_concurrent_rollouts)
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self.start_preloading()
        if self.queue is not None and settings.preload_poll_s > 0:
            # queue form: a worker elsewhere stores the model; every replica loads it ahead on its own
            self._poller = threading.Thread(target=self._poll_ready, name="planshift-preload", daemon=True)
            self._poller.start()

    def _open(self, runner: LocalProcessRunner | None) -> None:
        s = self.settings
        if s.queue_url and self.store.sqlite:
            raise StartupError("PLANSHIFT_QUEUE_URL needs a database that every server and worker reaches:"
                               " set PLANSHIFT_DATABASE_URL=postgresql://... (SQLite serves one process)")
        if self.store.sqlite:
            check_data_dir(s)
        try:
            if self.store.sqlite:
                self._lock = DataDirLock(s.data_dir).acquire()
            self.store.open(recover=False)
            if not self.store.sqlite and not s.queue_url:
                self._lock = PostgresRunnerLock(self.store.engine).acquire()
        except LockedError as exc:
            raise StartupError(str(exc)) from None
        except st.StoreError as exc:
            raise StartupError(f"the database cannot be used: {exc}") from None
        except OSError as exc:
            raise StartupError(f"the data directory {s.data_dir} is not usable: {_os_reason(exc)}") from None
        except Exception as exc:  # noqa: BLE001 - SQLAlchemy/driver errors: one sentence, no traceback
            if db.is_disk_full(exc):
                raise StartupError("the database's storage is full; free space and start again") from None
            orig = getattr(exc, "orig", None) or exc
            first = str(orig).strip().splitlines()[0] if str(orig).strip() else type(orig).__name__
            raise StartupError(f"the database cannot be used ({type(orig).__name__}: {first})") from None
        if s.queue_url:
            from service.queue import RQRunner

            self.queue = RQRunner(s, self.store)
            try:
                self.queue.ping()
            except Exception as exc:  # noqa: BLE001
                raise StartupError(f"the job queue PLANSHIFT_QUEUE_URL is not reachable ({type(exc).__name__})")
        else:
            self.store.recovered = self.store.recover()
            self.runner = runner or LocalProcessRunner(
                StoreJobEvents(self.store, on_artifact=self._preload_artifact), max_running=s.max_concurrent_jobs,
                max_queued=s.max_queued_jobs, timeout_s=s.job_timeout_s)

    def close(self) -> None:
        stop = getattr(self, "_stop", None)
        if stop is not None:
            stop.set()
            if self._poller is not None:
                self._poller.join(5)
            self.preloaded.wait(60)  # the start-up loads read the store: let them finish first
        if self.runner is not None:
            for job_id in self.runner.shutdown():
                try:
                    self.store.job_finished_badly(job_id, state="failed", error=st.INTERRUPTED)
                except Exception:  # noqa: BLE001 - the next start recovers it
                    log.exception("could not record an interrupted job", extra={"job_id": job_id})
            self.runner = None
        if self.queue is not None:
            self.queue.shutdown()
            self.queue = None
        if self._lock is not None and not isinstance(self._lock, DataDirLock):
            self._lock.release()
        self.store.close()
        if isinstance(self._lock, DataDirLock):
            self._lock.release()  # last: nobody may open the data directory before the store is closed
        self._lock = None

    @property
    def form(self) -> str:
        return "queue" if self.queue is not None else "embedded"

    # ------------------------------------------------------------------ health
    def readiness(self) -> dict[str, Any]:
        """Counts for /readyz; raises ServiceError(503) with the reason (never a path, pid or thread)."""
        def not_ready(reason: str) -> ServiceError:
            return ServiceError(503, f"not ready: {reason}", slug="not-ready", headers={"Retry-After": "5"})

        try:
            self.store.ping()
            models = self.store.model_counts()
            jobs = self.store.job_counts()
        except Exception as exc:  # noqa: BLE001 - any failure means not ready
            log.warning("readiness: database check failed", exc_info=True)
            raise not_ready("the storage is full" if db.is_disk_full(exc) else "the database is not reachable") from None
        if self.store.sqlite:
            d = self.settings.data_dir
            try:
                free = shutil.disk_usage(d).free
                probe = d / f".ready-{secrets.token_hex(6)}"
                with open(probe, "wb") as f:
                    f.write(b"\0" * 4096)
                    f.flush()
                    os.fsync(f.fileno())
                probe.unlink()
            except OSError as exc:
                log.warning("readiness: data directory check failed", exc_info=True)
                if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                    raise not_ready("the data directory's file system is full") from None
                if exc.errno == errno.EROFS:
                    raise not_ready("the data directory is on a read-only file system") from None
                raise not_ready(f"the data directory is not writable ({_os_reason(exc)})") from None
            if free < self.settings.min_free_bytes:
                raise not_ready(f"the data directory's file system is full ({free // 1_048_576} MiB free; at least"
                                f" {self.settings.min_free_bytes // 1_048_576} MiB are needed, PLANSHIFT_MIN_FREE_BYTES)")
        if time.monotonic() - self.last_disk_full < 30.0:
            raise not_ready("the storage is full (a write was refused for want of space in the last 30 s)")
        if self.queue is not None:
            try:
                self.queue.ping()
            except Exception:  # noqa: BLE001
                log.warning("readiness: queue check failed", exc_info=True)
                raise not_ready("the job queue is not reachable") from None
        return {"models": sum(models.values()), "models_corrupt": models.get("corrupt", 0),
                "jobs_running": jobs["running"], "jobs_queued": jobs["queued"],
                "preloading": not self.preloaded.is_set()}

    def check_free_space(self) -> None:
        """Embedded form: refuse work whose result could not be stored (507) when the data directory's
        file system has less than PLANSHIFT_MIN_FREE_BYTES free."""
        if not self.store.sqlite:
            return
        try:
            free = shutil.disk_usage(self.settings.data_dir).free
        except OSError:
            return  # the write itself will say what is wrong
        if free < self.settings.min_free_bytes:
            self.last_disk_full = time.monotonic()
            raise ServiceError(507, f"The service's storage is full ({free // 1_048_576} MiB free, less than"
                               " PLANSHIFT_MIN_FREE_BYTES): a learned model could not be stored; free space and retry",
                               slug="storage-full", headers={"Retry-After": "30"})

    def storage_full(self) -> ServiceError:
        self.last_disk_full = time.monotonic()
        return ServiceError(507, STORAGE_FULL, slug="storage-full", headers={"Retry-After": "30"})

    # ------------------------------------------------------------------ learning
    def check_scene_limits(self, scene: dict[str, Any]) -> None:
        s = self.settings
        if n_joints(scene) > s.max_joints:
            raise ServiceError(422, f"scene.arm.links: the arm has {n_joints(scene)} joints; this service allows at most"
                               f" {s.max_joints} (PLANSHIFT_MAX_JOINTS)", slug="limit-exceeded")
        if len(scene["objects"]) > s.max_objects:
            raise ServiceError(422, f"scene.objects: the scene has {len(scene['objects'])} objects; this service allows at"
                               f" most {s.max_objects} (PLANSHIFT_MAX_OBJECTS)", slug="limit-exceeded")

    def check_budget_limits(self, budget: dict[str, Any] | None) -> None:
        s = self.settings
        for key, value in (budget or {}).items():
            limit = s.max_babble_steps if key == "babble_steps" else s.max_explore_steps
            env = "PLANSHIFT_MAX_BABBLE_STEPS" if key == "babble_steps" else "PLANSHIFT_MAX_EXPLORE_STEPS"
            if value > limit:
                raise ServiceError(422, f"budget.{key}: {value} is more than this service allows ({limit}, {env})",
                                   slug="limit-exceeded")

    def start_learning(self, *, scene: dict[str, Any], scene_name: str, seed: int,
                       budget: dict[str, Any] | None) -> tuple[st.ModelRow, st.JobRow]:
        self.check_scene_limits(scene)
        self.check_budget_limits(budget)
        self.check_free_space()
        s = self.settings
        with self._submit_lock:  # check capacity, create rows and queue as one step (in this process)
            if self.runner is not None and self.runner.stats().full:
                st_ = self.runner.stats()
                raise self._busy(st_.running, st_.queued)
            try:
                model, job = self.store.create_learning(
                    scene=scene, scene_name=scene_name, seed=seed, budget=budget,
                    runner="rq" if self.queue is not None else "local",
                    max_running=s.max_concurrent_jobs, max_queued=s.max_queued_jobs)
            except st.QueueFullError as exc:  # counted in the database: across replicas
                raise self._busy(exc.running, exc.queued) from None
            try:
                if self.queue is not None:
                    self.queue.submit(job.id)
                else:
                    assert self.runner is not None
                    self.runner.submit(JobSpec(job.id, LEARN_TARGET, {"scene": scene, "seed": seed, "budget": budget}))
            except QueueFullError:
                self.store.discard_learning(model.id)
                st_ = self.runner.stats() if self.runner is not None else None
                raise self._busy(st_.running if st_ else 0, st_.queued if st_ else 0) from None
            except BaseException:
                self.store.discard_learning(model.id)
                raise
        return self.store.get_model(model.id), self.store.get_job(job.id)

    def _busy(self, running: int, queued: int) -> ServiceError:
        s = self.settings
        return ServiceError(
            429,
            f"too many learning jobs: {running} running and {queued} queued, the limit"
            f" (PLANSHIFT_MAX_CONCURRENT_JOBS={s.max_concurrent_jobs}, PLANSHIFT_MAX_QUEUED_JOBS={s.max_queued_jobs});"
            " retry later",
            slug="too-many-jobs",
            headers={"Retry-After": str(s.retry_after_s)},
        )

    def get_job(self, job_id: str) -> st.JobRow:
        try:
            row = self.store.get_job(job_id)
            if row.state in st.ACTIVE_JOB_STATES and row.runner == "rq" and self.queue is not None:
                self.queue.cleanup_abandoned()  # a dead worker's job becomes 'interrupted' here
                self.queue.settle(job_id)
                row = self.store.get_job(job_id)
                if row.state == "running":
                    stage, progress = self.queue.progress(job_id)
                    if stage is not None and progress is not None:
                        row = dataclasses.replace(row, stage=stage, progress=max(row.progress, progress))
            if row.state == "succeeded" and self.queue is not None:
                # queue form: a worker stored the model; the poll that sees the job done loads it, so
                # that the plan its client sends next does not (a no-op once it is cached)
                try:
                    self.preload_row(self.store.get_model(row.model_id))
                except st.NotFoundError:
                    pass
            return row
        except st.NotFoundError as exc:
            raise ServiceError(404, str(exc), slug="not-found") from None

    def cancel_job(self, job_id: str) -> st.JobRow:
        job = self.get_job(job_id)
        finished = ServiceError(409, f"job {job_id} has already {job.state}; there is nothing to cancel",
                                slug="job-finished")
        if job.state not in st.ACTIVE_JOB_STATES:
            raise finished
        if job.runner == "local" and self.runner is not None:
            if not self.runner.cancel(job_id):
                job = self.store.get_job(job_id)
                if job.state in st.ACTIVE_JOB_STATES:  # the runner lost it (should not happen): record it
                    self.store.job_finished_badly(job_id, state="cancelled", error=None)
                else:
                    raise ServiceError(409, f"job {job_id} has already {job.state}; there is nothing to cancel",
                                       slug="job-finished")
            return self.store.get_job(job_id)
        # queue form: the row first (a result that arrives later is dropped), then RQ stops the work
        if not self.store.job_finished_badly(job_id, state="cancelled", error=None):
            job = self.store.get_job(job_id)
            raise ServiceError(409, f"job {job_id} has already {job.state}; there is nothing to cancel",
                               slug="job-finished")
        if self.queue is not None:
            self.queue.cancel(job_id)
        return self.store.get_job(job_id)

    def runner_stats(self) -> dict[str, int]:
        if self.runner is not None:
            r = self.runner.stats()
            return {"running": r.running, "queued": r.queued, "max_running": r.max_running, "max_queued": r.max_queued}
        counts = self.store.job_counts()
        return {"running": counts["running"], "queued": counts["queued"],
                "max_running": self.settings.max_concurrent_jobs, "max_queued": self.settings.max_queued_jobs}
