"""Running learning jobs in the embedded form: the local process runner.

Without ``PLANSHIFT_QUEUE_URL`` the server runs learning jobs itself: :class:`LocalProcessRunner`
runs each job in its own worker process (``submit``, ``cancel``, ``stats``, ``shutdown``) and reports
through :class:`JobEvents`.  With a queue URL, RQ does all of this instead (:mod:`service.queue`):
its workers, timeouts, cancel and failure handling replace this module.

Why processes, and why ``spawn``
--------------------------------
Learning is CPU-bound Python + native solvers for 10+ seconds; it must not block the event loop or
hold the GIL of the process answering plans.  A *forked* worker would inherit uvicorn's listening
socket and keep the port bound after the server dies, so workers are started with the ``spawn``
method: a fresh interpreter that inherits no file descriptors.  On Linux a worker also asks the
kernel to kill it when its parent dies (``PR_SET_PDEATHSIG``) and watches its parent pid, so a
``kill -9`` of the server leaves no learning process behind.

The wire between worker and service carries only JSON and raw artifact bytes (``send_bytes``),
never a pickled object: the parent never unpickles anything a worker produced.

Frames (first byte = tag)::

    P {"stage": str, "fraction": float}        progress
    R <4-byte big-endian n> <n bytes JSON meta> <artifact bytes>   result
    E {"kind": str, "message": str}             failure (a sentence, no traceback)
"""
from __future__ import annotations

import ctypes
import importlib
import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import struct
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

log = logging.getLogger("planshift.service.jobs")

#: A job function: ``fn(params, progress) -> (artifact_bytes, meta_dict)``, importable as "module:name".
JobFunction = Callable[[dict[str, Any], Callable[[str, float], None]], tuple[bytes, dict[str, Any]]]


class QueueFullError(Exception):
    """The runner holds as many jobs as it may; try again later."""


@dataclass(frozen=True)
class JobSpec:
    """What to run: ``target`` is ``"package.module:function"``; ``params`` must be JSON-serialisable."""

    job_id: str
    target: str
    params: dict[str, Any]


@dataclass(frozen=True)
class RunnerStats:
    running: int
    queued: int
    max_running: int
    max_queued: int

    @property
    def full(self) -> bool:
        return self.queued >= self.max_queued and self.running >= self.max_running


class JobEvents(Protocol):
    """What a runner reports.  Called from the runner's own thread(s), never concurrently for one job."""

    def on_started(self, job_id: str, pid: int | None) -> None: ...
    def on_progress(self, job_id: str, stage: str, fraction: float) -> None: ...
    def on_succeeded(self, job_id: str, artifact: bytes, meta: dict[str, Any]) -> None: ...
    def on_failed(self, job_id: str, error: str) -> None: ...
    def on_cancelled(self, job_id: str) -> None: ...


class JobRunner(ABC):
    """The interface the service depends on."""

    @abstractmethod
    def submit(self, spec: JobSpec) -> None:
        """Queue a job; raise :class:`QueueFullError` when the bound is reached."""

    @abstractmethod
    def cancel(self, job_id: str) -> bool:
        """Stop a queued or running job; True if it was active.  Returns once the work has stopped."""

    @abstractmethod
    def stats(self) -> RunnerStats: ...

    @abstractmethod
    def shutdown(self, timeout: float = 5.0) -> list[str]:
        """Stop everything; return the ids of jobs that were still active."""


# --------------------------------------------------------------------------- worker side
def _set_parent_death_signal() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - exotic libc
        pass


def _watch_parent(ppid: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != ppid:
            os._exit(3)


def _worker_logging(job_id: str) -> logging.Logger:
    """JSON lines on stderr like the service's own (the worker is a fresh interpreter: nothing is configured)."""
    from service.logs import JsonFormatter

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    wlog = logging.getLogger("planshift.service.worker")
    wlog.handlers[:] = [handler]
    wlog.propagate = False
    wlog.setLevel(logging.INFO)
    return logging.LoggerAdapter(wlog, {"job_id": job_id, "pid": os.getpid()})  # type: ignore[return-value]


def _worker_main(target: str, params_json: str, conn: multiprocessing.connection.Connection, ppid: int,
                 job_id: str = "") -> None:
    """Entry point of a spawned worker process."""
    _set_parent_death_signal()
    if os.getppid() != ppid:
        os._exit(3)
    threading.Thread(target=_watch_parent, args=(ppid,), daemon=True, name="parent-watch").start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C on the server's terminal: the server decides
    last = [0.0, ""]

    def progress(stage: str, fraction: float) -> None:
        now = time.monotonic()
        stage = str(stage)
        if stage == last[1] and now - last[0] < 0.1:
            return
        last[0], last[1] = now, stage
        try:
            f = float(fraction)
        except (TypeError, ValueError):
            f = 0.0
        conn.send_bytes(b"P" + json.dumps({"stage": stage, "fraction": f if f == f else 0.0}).encode())

    try:
        module_name, _, func_name = target.partition(":")
        fn: JobFunction = getattr(importlib.import_module(module_name), func_name)
        artifact, meta = fn(json.loads(params_json), progress)
        meta_b = json.dumps(meta, allow_nan=False).encode()
        conn.send_bytes(b"R" + struct.pack(">I", len(meta_b)) + meta_b + bytes(artifact))
    except BaseException as exc:  # noqa: BLE001 - everything becomes one sentence for the parent
        kind = type(exc).__name__
        message = str(exc) or kind
        if not _is_user_error(exc):
            # the traceback is for the operator's log, never for the client
            _worker_logging(job_id).error("learning worker failed", exc_info=True)
            message = f"internal error in the learning worker ({kind}: {message})"
        try:
            conn.send_bytes(b"E" + json.dumps({"kind": kind, "message": message[:2000]}).encode())
        except OSError:
            pass
    finally:
        conn.close()


def _is_user_error(exc: BaseException) -> bool:
    try:
        from planshift import PlanshiftError
    except ImportError:  # pragma: no cover
        return False
    return isinstance(exc, PlanshiftError)


# --------------------------------------------------------------------------- service side
@dataclass
class _Running:
    spec: JobSpec
    proc: Any  # multiprocessing.context.SpawnProcess
    conn: multiprocessing.connection.Connection
    started: float
    done: bool = False
    cancelled: bool = False
    parts: list[bytes] = field(default_factory=list)


class LocalProcessRunner(JobRunner):
    """Runs at most ``max_running`` jobs at once, each in a spawned process; queues ``max_queued`` more."""

    def __init__(
        self,
        events: JobEvents,
        *,
        max_running: int = 1,
        max_queued: int = 8,
        timeout_s: float = 1800.0,
        poll_s: float = 0.1,
    ) -> None:
        self.events = events
        self.max_running = max_running
        self.max_queued = max_queued
        self.timeout_s = timeout_s
        self.poll_s = poll_s
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.RLock()
        self._pending: deque[JobSpec] = deque()
        self._running: dict[str, _Running] = {}
        self._to_close: list[multiprocessing.connection.Connection] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="planshift-jobs", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- interface
    def submit(self, spec: JobSpec) -> None:
        json.dumps(spec.params, allow_nan=False)  # fail here, not in the worker
        with self._lock:
            if self._stop.is_set():
                raise QueueFullError("the runner is shutting down")
            if len(self._running) < self.max_running and not self._pending:
                self._start(spec)
            elif len(self._pending) < self.max_queued:
                self._pending.append(spec)
            else:
                raise QueueFullError(
                    f"{len(self._running)} jobs are running and {len(self._pending)} are queued (the limit)"
                )

    def cancel(self, job_id: str) -> bool:
        with self._lock:
            for spec in list(self._pending):
                if spec.job_id == job_id:
                    self._pending.remove(spec)
                    self.events.on_cancelled(job_id)
                    return True
            r = self._running.get(job_id)
            if r is None or r.done:
                return False
            r.cancelled = True
            self._stop_process(r)
            r.done = True
            self._running.pop(job_id, None)
            self._to_close.append(r.conn)  # the loop thread may be waiting on it right now
            self.events.on_cancelled(job_id)
            self._fill_slots()
            return True

    def stats(self) -> RunnerStats:
        with self._lock:
            return RunnerStats(len(self._running), len(self._pending), self.max_running, self.max_queued)

    def pids(self) -> dict[str, int | None]:
        """Worker pid of each running job (for operators and tests)."""
        with self._lock:
            return {jid: r.proc.pid for jid, r in self._running.items()}

    def shutdown(self, timeout: float = 5.0) -> list[str]:
        self._stop.set()
        with self._lock:
            active = [s.job_id for s in self._pending] + list(self._running)
            self._pending.clear()
            for r in list(self._running.values()):
                r.cancelled = True
                self._stop_process(r, grace=min(timeout, 2.0))
                self._to_close.append(r.conn)
            self._running.clear()
        self._thread.join(timeout)
        with self._lock:
            self._close_deferred()
        return active

    # ---------------------------------------------------------------- internals
    def _start(self, spec: JobSpec) -> None:
        parent, child = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(
            target=_worker_main,
            args=(spec.target, json.dumps(spec.params, allow_nan=False), child, os.getpid(), spec.job_id),
            name=f"planshift-job-{spec.job_id}",
            daemon=True,
        )
        proc.start()
        child.close()  # only the worker holds the writing end: EOF means it exited
        self._running[spec.job_id] = _Running(spec, proc, parent, time.monotonic())
        log.info("job started", extra={"job_id": spec.job_id, "pid": proc.pid})
        self.events.on_started(spec.job_id, proc.pid)

    def _fill_slots(self) -> None:
        while self._pending and len(self._running) < self.max_running and not self._stop.is_set():
            self._start(self._pending.popleft())

    @staticmethod
    def _stop_process(r: _Running, grace: float = 3.0) -> None:
        """SIGTERM, wait, SIGKILL, wait: when this returns the worker is gone (and reaped)."""
        if r.proc.is_alive():
            r.proc.terminate()
            r.proc.join(grace)
        if r.proc.is_alive():
            r.proc.kill()
            r.proc.join(grace)
        r.proc.join(0)

    def _loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                self._close_deferred()
                conns = {r.conn: r for r in self._running.values() if not r.done}
            if not conns:
                self._stop.wait(self.poll_s)
                self._check_timeouts()
                continue
            try:
                ready = multiprocessing.connection.wait(list(conns), timeout=self.poll_s)
            except (OSError, ValueError):  # a connection closed by cancel() under our feet
                ready = []
            for conn in ready:
                self._handle(conns[conn])
            self._check_timeouts()

    def _handle(self, r: _Running) -> None:
        with self._lock:
            if r.done or r.cancelled:
                return
            try:
                frame = r.conn.recv_bytes()
            except (EOFError, OSError):
                frame = None
            job_id = r.spec.job_id
            if frame is None:  # the worker exited without a result
                r.proc.join(5)
                code = r.proc.exitcode
                self._finish(r)
                self.events.on_failed(job_id, f"the learning worker exited unexpectedly (exit code {code})")
                return
            tag, body = frame[:1], frame[1:]
            try:
                if tag == b"P":
                    msg = json.loads(body)
                    self.events.on_progress(job_id, str(msg.get("stage", "")), float(msg.get("fraction", 0.0)))
                elif tag == b"R":
                    (n,) = struct.unpack(">I", body[:4])
                    meta = json.loads(body[4 : 4 + n])
                    artifact = body[4 + n :]
                    self._finish(r)
                    self.events.on_succeeded(job_id, artifact, meta)
                elif tag == b"E":
                    msg = json.loads(body)
                    self._finish(r)
                    self.events.on_failed(job_id, str(msg.get("message", "learning failed")))
                else:
                    raise ValueError(f"unknown frame tag {tag!r}")
            except Exception as exc:  # noqa: BLE001 - a bad frame or a failing event handler
                log.exception("job event failed", extra={"job_id": job_id})
                if not r.done:
                    self._stop_process(r)
                    self._finish(r)
                from service.db import is_disk_full
                from service.queue import STORAGE_FULL_JOB

                why = STORAGE_FULL_JOB if is_disk_full(exc) else \
                    f"internal error while finishing the job ({type(exc).__name__})"
                try:
                    self.events.on_failed(job_id, why)
                except Exception:  # noqa: BLE001
                    log.exception("could not record the failure", extra={"job_id": job_id})

    def _finish(self, r: _Running) -> None:
        r.done = True
        r.proc.join(10)
        if r.proc.is_alive():
            self._stop_process(r)
        r.conn.close()
        self._running.pop(r.spec.job_id, None)
        self._fill_slots()

    def _close_deferred(self) -> None:
        while self._to_close:
            self._to_close.pop().close()

    def _check_timeouts(self) -> None:
        now = time.monotonic()
        with self._lock:
            for r in list(self._running.values()):
                if not r.done and now - r.started > self.timeout_s:
                    r.cancelled = True
                    self._stop_process(r)
                    self._finish(r)
                    self.events.on_failed(r.spec.job_id, f"timeout: learning ran longer than {self.timeout_s:g} s")
