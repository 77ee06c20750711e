"""The work behind the model, plan, step, rollout and figure routes (a mixin of :class:`service.core.Core`).

Every call into the library holds ``self._library_lock`` (one library call at a time; why:
:class:`service.core.Core`).  A plan request for a model this process has loaded costs one database
transaction: the model's ready row and its loaded Model are cached together, the plan row's insert
checks in the same transaction that the model is still ready with that artifact (else the request
is answered as if nothing were cached: 404 for a deleted model, 409 for one marked corrupt), and the
stored row is returned as written rather than read back.
"""
from __future__ import annotations

import inspect
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from planshift import PlanshiftError
from service import db
from service import store as st
from service.problems import ServiceError

log = logging.getLogger("planshift.service")

#: a model whose recent plans took longer than this (wall seconds) is planned in the thread pool, not
#: on the event loop: the loop stays free for other requests while a slow plan runs (a 4-joint arm,
#: a long chain, much data). Paper plans take 2-8 ms; the first plan on a model is run in the pool.
INLINE_PLAN_MAX_S = 0.02


def n_observations(scene: dict[str, Any]) -> int:
    return 2 + len(scene.get("objects", []))


def n_joints(scene: dict[str, Any]) -> int:
    return len(scene["arm"]["links"])


class LibraryWork:
    """Needs ``self.store``, ``self.settings``, the LRUs ``self._models`` (id -> (sha256, Model)),
    ``self._ready`` (id -> the ready row of the cached Model), ``self._controllers`` and
    ``self._figures``, ``self._plan_seconds`` (id -> recent plan cost), ``self._library_lock``, ``self._rollouts`` and ``wait_loading``
    (:class:`service.preload.Preloading`)."""

    store: Any
    settings: Any
    _models: Any
    _ready: Any
    _plan_seconds: Any
    _controllers: Any
    _figures: Any
    _library_lock: Any
    _rollouts: Any
    wait_loading: Any

    # ------------------------------------------------------------------ models
    def get_model_row(self, model_id: str) -> st.ModelRow:
        try:
            return self.store.get_model(model_id)
        except st.NotFoundError as exc:
            raise ServiceError(404, str(exc), slug="not-found") from None

    @staticmethod
    def _corrupt(row: st.ModelRow, reason: str | None) -> ServiceError:
        return ServiceError(409, f"model {row.id} is corrupt: {reason or 'its stored artifact cannot be read'};"
                            " delete it and learn it again", slug="model-corrupt")

    def ready_model_row(self, model_id: str) -> st.ModelRow:
        row = self.get_model_row(model_id)
        if row.state == "learning":
            job = self.store.get_job(row.job_id)
            raise ServiceError(
                409,
                f"model {model_id} is still learning (job {job.id} is {job.state}, {job.progress:.0%} done); "
                "poll the job and retry when it has succeeded",
                slug="model-not-ready", job_id=job.id,
            )
        if row.state == "corrupt":
            raise self._corrupt(row, row.error)
        if row.state != "ready":
            why = f": {row.error}" if row.error else ""
            raise ServiceError(409, f"model {model_id} has no learned model (learning {row.state}{why})",
                               slug="model-not-ready")
        return row

    def delete_model(self, model_id: str) -> None:
        try:
            self.store.delete_model(model_id)
        except st.NotFoundError as exc:
            raise ServiceError(404, str(exc), slug="not-found") from None
        except st.ConflictError as exc:
            raise ServiceError(409, str(exc), slug="model-not-ready") from None
        self._models.pop(model_id)
        self._ready.pop(model_id)

    def load_model(self, row: st.ModelRow) -> Any:
        """The library's Model for a ready row, from the cache or from its verified artifact.

        An artifact that fails its checksum, or that the library refuses to read, marks the model
        ``corrupt`` (for every replica) and is refused with 409.
        """
        cached = self._models.get(row.id)
        if cached is None:
            self.wait_loading(row.id)  # being loaded ahead: that load, not a second one
            cached = self._models.get(row.id)
        if cached is not None and cached[0] == row.sha256:
            self._ready.put(row.id, row)
            return cached[1]
        from planshift import Model, ModelFormatError

        assert row.sha256 is not None
        try:
            data = self.store.read_artifact(row.sha256)
            with self._library_lock:
                model = Model.from_bytes(data)
        except (st.ArtifactCorruptError, ModelFormatError) as exc:
            reason = str(exc).rstrip(".")
            log.error("artifact unreadable: model marked corrupt", extra={"model_id": row.id, "error": reason})
            self.store.mark_corrupt(row.id, row.sha256, reason)
            raise self._corrupt(row, reason) from None
        self._models.put(row.id, (row.sha256, model))
        self._ready.put(row.id, row)
        return model

    def _cached_ready(self, model_id: str) -> tuple[st.ModelRow, Any] | None:
        """(ready row, Model) when this process has the model loaded, without reading the database:
        the plan's own transaction checks the row (:meth:`service.store.Store.create_plan`)."""
        row = self._ready.get(model_id)
        cached = self._models.get(model_id)
        if row is None or cached is None or cached[0] != row.sha256:
            return None
        return row, cached[1]

    # ------------------------------------------------------------------ plans
    def check_state(self, row: st.ModelRow, observation: list[float], joints: list[float],
                    target: dict[str, float] | None) -> None:
        n_obs, n_j = n_observations(row.scene), n_joints(row.scene)
        if len(observation) != n_obs:
            raise ServiceError(422, f"observation: has {len(observation)} values; model {row.id} observes {n_obs}",
                               slug="validation-error")
        if len(joints) != n_j:
            raise ServiceError(422, f"joints: has {len(joints)} values; the arm of model {row.id} has {n_j} joints",
                               slug="validation-error")
        for key in target or {}:
            if int(key) >= n_obs:
                raise ServiceError(422, f"target.{key}: index out of range; the observation has indices 0..{n_obs - 1}",
                                   slug="validation-error")

    def create_plan(self, model_id: str, observation: list[float], joints: list[float],
                    target: dict[str, float]) -> st.PlanRow:
        hit = self._cached_ready(model_id)
        if hit is not None:
            try:
                return self._plan_and_store(hit[0], hit[1], observation, joints, target)
            except st.ConflictError:  # deleted, marked corrupt or relearned since it was cached
                self._ready.pop(model_id)
            except (ServiceError, PlanshiftError):
                # a refusal (422) was decided without the database: a model deleted or marked
                # corrupt elsewhere meanwhile answers for what the database holds (404, 409) instead
                self.ready_model_row(model_id)
                raise
        row = self.ready_model_row(model_id)  # answers for what the database holds now (404, 409)
        try:
            return self._plan_and_store(row, self.load_model(row), observation, joints, target)
        except st.ConflictError as exc:  # deleted while we planned
            raise ServiceError(409, str(exc), slug="model-not-ready") from None

    def create_plan_now(self, model_id: str, observation: list[float], joints: list[float],
                        target: dict[str, float]) -> st.PlanRow | Callable[[], st.PlanRow]:
        """:meth:`create_plan` for the event loop's own thread: the stored row, or, where that would
        mean waiting, what is left to do, to be run in the thread pool.

        The thread-pool hop was ~7 % of a plan request's server time (py-spy, issue 13), and a plan
        on a loaded model is a few ms of CPU that the library lock serialises anyway.  But the loop
        must never block: so only on the embedded store (SQLite, a local file; a PostgreSQL round trip
        may hang on the network), only for a model this process has loaded (a load takes seconds) whose recent plans were
        quick (INLINE_PLAN_MAX_S; a model's first plan goes to the pool),
        only when the library lock is free (a rollout may hold it for seconds), and the plan row's
        write only when no other writer holds SQLite's lock (else the write goes to the pool).
        Everything else -- misses, conflicts, refusals -- is :meth:`create_plan` in the pool, as before.
        """
        hit = self._cached_ready(model_id) if self.store.sqlite else None
        if hit is None or (self._plan_seconds.get(model_id) or float("inf")) > INLINE_PLAN_MAX_S \
                or not self._library_lock.acquire_now():
            return lambda: self.create_plan(model_id, observation, joints, target)
        try:
            planned = self._plan(hit[0], hit[1], observation, joints, target)
        except (ServiceError, PlanshiftError) as exc:
            refusal = exc

            def answer() -> st.PlanRow:  # as create_plan answers a refusal on a cached model
                self.ready_model_row(model_id)
                raise refusal

            return answer
        finally:
            self._library_lock.__exit__(None, None, None)
        try:
            return self._store(hit[0], observation, joints, target, *planned, wait=False)
        except (db.SQLiteBusy, st.ConflictError):
            return lambda: self._stored_or_refused(hit[0], observation, joints, target, planned)

    def _stored_or_refused(self, row: st.ModelRow, observation: list[float], joints: list[float],
                           target: dict[str, float], planned: tuple[dict[str, Any], Any]) -> st.PlanRow:
        """The rest of :meth:`create_plan_now` in the pool: store what was planned, waiting for the lock."""
        try:
            return self._store(row, observation, joints, target, *planned)
        except st.ConflictError:  # deleted, marked corrupt or relearned since it was cached
            self._ready.pop(row.id)
        return self.create_plan(row.id, observation, joints, target)

    def _plan_and_store(self, row: st.ModelRow, model: Any, observation: list[float], joints: list[float],
                        target: dict[str, float]) -> st.PlanRow:
        """Plan with ``model`` and store the plan, if ``row`` is still ready with that artifact
        (:class:`service.store.ConflictError` otherwise)."""
        with self._library_lock:
            planned = self._plan(row, model, observation, joints, target)
        return self._store(row, observation, joints, target, *planned)

    def _plan(self, row: st.ModelRow, model: Any, observation: list[float], joints: list[float],
              target: dict[str, float]) -> tuple[dict[str, Any], Any]:
        """(the plan as a dict, its Controller); the caller holds the library lock.  An infeasible plan is a 422."""
        self.check_state(row, observation, joints, target)
        from planshift import Controller
        from planshift import plan as make_plan

        t0 = time.perf_counter()
        try:
            plan = make_plan(model, observation=observation, joints=joints, target={int(k): v for k, v in target.items()})
        finally:
            # a slow plan sends the model's next plans to the pool at once; the cost decays by half per
            # plan, so a model back to fast plans returns to the loop after a few (create_plan_now)
            took = time.perf_counter() - t0
            self._plan_seconds.put(row.id, max(took, 0.5 * (self._plan_seconds.get(row.id) or took)))
        plan_dict = plan.to_dict()  # made JSON-safe where it is stored (Store.create_plan)
        controller = Controller(model, plan)
        if not plan_dict.get("feasible", True):
            raise ServiceError(422, plan_dict.get("reason") or "the planner found no feasible plan",
                               slug="unreachable-target", reason=plan_dict.get("reason"))
        return plan_dict, controller

    def _store(self, row: st.ModelRow, observation: list[float], joints: list[float], target: dict[str, float],
               plan_dict: dict[str, Any], controller: Any, *, wait: bool = True) -> st.PlanRow:
        request = {"observation": observation, "joints": joints, "target": target}
        prow = self.store.create_plan(model_id=row.id, request=request, plan=plan_dict, sha256=row.sha256, wait=wait)
        self._controllers.put(prow.id, (0, threading.Lock(), controller))
        return prow

    def get_plan(self, plan_id: str) -> st.PlanRow:
        try:
            return self.store.get_plan(plan_id)
        except st.NotFoundError as exc:
            raise ServiceError(404, str(exc), slug="not-found") from None

    def _controller(self, row: st.ModelRow, prow: st.PlanRow, version: int, state: dict[str, Any] | None) -> Any:
        """The plan's controller after ``version`` steps: this process's own if it is that far, else rebuilt
        from the stored plan and the state the last step (on any replica) stored."""
        from planshift import Controller, Plan

        model = self.load_model(row)
        with self._library_lock:
            if state is None:
                return Controller(model, Plan.from_dict(prow.plan))
            return Controller.from_state(model, Plan.from_dict(prow.plan), state)

    def step(self, plan_id: str, observation: list[float], joints: list[float]) -> dict[str, Any]:
        """One closed-loop step; the controller's state after it is stored, so the next step may go to any replica.

        Two steps of one plan at the same time (from two clients, or retried on two replicas) are
        serialised by the state's version: the one that stores second is computed again from the
        state the first one stored.
        """
        prow = self.get_plan(plan_id)
        row = self.ready_model_row(prow.model_id)
        self.check_state(row, observation, joints, None)
        for _ in range(5):
            version, state = self.store.get_plan_state(plan_id)
            entry = self._controllers.get(plan_id)
            if entry is None or entry[0] != version:
                entry = (version, threading.Lock(), self._controller(row, prow, version, state))
            _, lock, controller = entry
            with lock, self._library_lock:
                out = controller.step(observation, joints)
                new_state = controller.to_state()
            if self.store.save_plan_state(plan_id, version, new_state):
                self._controllers.put(plan_id, (version + 1, lock, controller))
                return st.finite_json(dict(out))
            self._controllers.pop(plan_id)  # our copy took a step the database did not keep
        raise ServiceError(409, f"plan {plan_id} is being stepped by another request at the same time; send one step"
                           " at a time", slug="concurrent-step")

    # ------------------------------------------------------------------ rollouts + figures
    def rollout(self, model_id: str, target: dict[str, float], seed: int, max_steps: int | None) -> dict[str, Any]:
        s = self.settings
        if max_steps is not None and max_steps > s.max_rollout_steps:
            raise ServiceError(422, f"max_steps: {max_steps} is more than this service allows ({s.max_rollout_steps},"
                               " PLANSHIFT_MAX_ROLLOUT_STEPS)", slug="limit-exceeded")
        row = self.ready_model_row(model_id)
        self.check_state(row, [0.0] * n_observations(row.scene), [0.0] * n_joints(row.scene), target)
        if not self._rollouts.acquire(blocking=False):
            raise ServiceError(429, f"{s.max_concurrent_rollouts} rollouts are already running (the limit,"
                               " PLANSHIFT_MAX_CONCURRENT_ROLLOUTS); retry later", slug="too-many-rollouts",
                               headers={"Retry-After": "1"})
        try:
            from planshift import rollout

            model = self.load_model(row)
            default = inspect.signature(rollout).parameters["max_steps"].default  # `planshift run`'s
            steps = min(max_steps or default, s.max_rollout_steps)
            with self._library_lock:
                result = rollout(model, target={int(k): v for k, v in target.items()}, seed=seed, max_steps=steps)
        finally:
            self._rollouts.release()
        return st.finite_json(dict(result))

    def rollout_html(self, model_id: str, target: dict[str, float], seed: int, max_steps: int | None) -> str:
        """The rollout as its HTML replay page (planshift.replay_html)."""
        result = self.rollout(model_id, target, seed, max_steps)
        from planshift import replay_html

        model = self.load_model(self.ready_model_row(model_id))
        what = ", ".join(f"y[{k}] = {v:g}" for k, v in sorted(target.items(), key=lambda kv: int(kv[0])))
        with self._library_lock:
            return replay_html(model, result, title=f"model {model_id}: rollout to {what} (seed {seed})")

    def figure(self, model_id: str, name: str) -> bytes:
        row = self.ready_model_row(model_id)
        key = (row.sha256, name)
        png = self._figures.get(key)
        if png is None:
            from planshift import boundaries_png

            model = self.load_model(row)
            with self._library_lock:
                png = boundaries_png(model)
            self._figures.put(key, png)
        return png
