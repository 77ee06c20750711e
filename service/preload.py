"""Loading models ahead of their first plan (a mixin of :class:`service.core.Core`).

A model's first load (~0.2-0.4 s: parsing its arrays, rebuilding its mappings, the planner's
per-model caches, :meth:`planshift.Model.prepare`) is paid before its first plan, not by it, and so
are the process's own first uses of the plan path (:meth:`Preloading.warm_up`):

* at start-up, for the most recent ready models (up to ``PLANSHIFT_MODEL_CACHE_SIZE``), in a thread:
  the server answers at once (importing the library and loading take seconds of CPU), ``/readyz``
  says ``preloading`` until it is done, and a plan for a model being loaded waits for that load
  instead of doing its own;
* embedded form: when a learn job's artifact arrives, from the bytes in hand, before the job is
  marked succeeded;
* queue form (a worker elsewhere stores the model): when a job poll on a replica first sees the job
  succeeded, and on every replica by a poller (``PLANSHIFT_PRELOAD_POLL_S``), for the replicas
  nobody polls.

Loading takes no library lock: it touches no CasADi solver or pyplot state, and the Model is
private until it is cached, so plans go on meanwhile.
"""
from __future__ import annotations

import hashlib
import logging
import threading
from typing import Any

from service import store as st

log = logging.getLogger("planshift.service")


class Preloading:
    """Needs ``self.store``, ``self.settings``, ``self._models`` (an LRU of id -> (sha256, Model)),
    ``self._ready`` (an LRU of id -> the ready row of that Model) and ``self._stop`` (a threading.Event
    set on close)."""

    store: Any
    settings: Any
    _models: Any
    _ready: Any
    _stop: Any

    def start_preloading(self) -> None:
        """Load the most recent ready models in a thread (:meth:`preload`); ``preloaded`` is set when done."""
        self._loading: dict[str, threading.Event] = {}
        self._loading_lock = threading.Lock()
        self.preloaded = threading.Event()

        def run() -> None:
            try:
                self.warm_up()
                self.preload()
            finally:
                self.preloaded.set()

        threading.Thread(target=run, name="planshift-preload-start", daemon=True).start()

    def warm_up(self) -> None:
        """What the first plan request would otherwise pay once per process, paid at start-up: importing
        the library's planning modules (~100 ms of CPU, most of a first plan's) and compiling the plan
        path's SQL statements (:meth:`service.store.Store.warm_up`)."""
        try:
            from planshift import Controller, Plan, plan  # noqa: F401 - imported for their modules

            self.store.warm_up()
        except Exception:  # noqa: BLE001 - only saves time; the first plan does it otherwise
            log.warning("plan path not warmed up", exc_info=True)

    def wait_loading(self, model_id: str, timeout: float = 120.0) -> None:
        """If ``model_id`` is being loaded ahead right now, wait for that load (then it is cached)."""
        with self._loading_lock:
            ev = self._loading.get(model_id)
        if ev is not None:
            ev.wait(timeout)

    def preload(self) -> int:
        """Load the most recent ready models (up to PLANSHIFT_MODEL_CACHE_SIZE) into the cache; how many."""
        try:
            rows, _ = self.store.list_models(limit=self.settings.model_cache_size, state="ready")
        except Exception:  # noqa: BLE001 - the first plan of each loads it; readiness reports the database
            log.warning("models not loaded ahead: the database could not be read", exc_info=True)
            return 0
        return sum(self.preload_row(r) for r in reversed(rows))  # the newest last: the LRU keeps it longest

    def preload_row(self, row: st.ModelRow) -> bool:
        """Load ``row``'s model into the cache unless it is there; True when it was loaded now."""
        cached = self._models.get(row.id)
        if row.state != "ready" or row.sha256 is None or (cached is not None and cached[0] == row.sha256):
            return False
        failed = self.__dict__.setdefault("_preload_failed", set())
        if (row.id, row.sha256) in failed:
            return False
        with self._loading_lock:
            if row.id in self._loading:
                return False  # another thread is loading it
            ev = self._loading[row.id] = threading.Event()
        try:
            from planshift import Model, ModelFormatError

            try:
                model = Model.from_bytes(self.store.read_artifact(row.sha256))
            except (st.ArtifactCorruptError, ModelFormatError):
                failed.add((row.id, row.sha256))  # not again (the poller): its first request marks it corrupt
                return False
            self._models.put(row.id, (row.sha256, model))
            self._ready.put(row.id, row)  # its first plan need not read the row again
        finally:
            with self._loading_lock:
                self._loading.pop(row.id, None)
            ev.set()
        log.info("model loaded ahead", extra={"model_id": row.id})
        return True

    def _preload_artifact(self, job_id: str, artifact: bytes) -> None:
        """Embedded form: the learned model, loaded from the bytes about to be stored, before its job succeeds."""
        from planshift import Model

        model_id = self.store.get_job(job_id).model_id
        model = Model.from_bytes(artifact)
        self._models.put(model_id, (hashlib.sha256(artifact).hexdigest(), model))

    def _poll_ready(self) -> None:
        while not self._stop.wait(self.settings.preload_poll_s):
            try:
                self.preload()
            except Exception:  # noqa: BLE001 - keep polling
                log.warning("loading models ahead failed", exc_info=True)

