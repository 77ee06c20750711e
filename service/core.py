"""The service's state and the work behind the routes, independent of HTTP routing.

:class:`Core` owns the store, the job runner and the in-memory caches (loaded models, live
controllers, rendered figures), and calls the library's public API.  Routers translate HTTP to
these calls; errors come back as :class:`service.problems.ServiceError` or the library's own
:class:`planshift.errors.PlanshiftError`, which :mod:`service.routers` maps to problem+json.
"""
from __future__ import annotations

import inspect
import logging
import threading
import time
from collections import OrderedDict
from typing import Any

from service import store as st
from service.jobs import JobRunner, JobSpec, LocalProcessRunner, QueueFullError
from service.problems import ServiceError
from service.settings import Settings

log = logging.getLogger("planshift.service")

LEARN_TARGET = "service.worker:learn_job"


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

    def __exit__(self, *exc: object) -> None:
        with self._cond:
            self._depth -= 1
            if self._depth == 0:
                self._owner = None
                self._serving += 1
                self._cond.notify_all()


class StoreJobEvents:
    """Runner events written to the store (progress throttled: every write is an fsync)."""

    def __init__(self, store: st.Store) -> None:
        self.store = store
        self._last: dict[str, tuple[float, str, float]] = {}

    def on_started(self, job_id: str, pid: int | None) -> None:
        self.store.job_started(job_id, pid)

    def on_progress(self, job_id: str, stage: str, fraction: float) -> None:
        now = time.monotonic()
        last = self._last.get(job_id)
        if last and last[1] == stage and now - last[0] < 0.5 and abs(fraction - last[2]) < 0.05:
            return
        self._last[job_id] = (now, stage, fraction)
        self.store.job_progress(job_id, stage, fraction)

    def on_succeeded(self, job_id: str, artifact: bytes, meta: dict[str, Any]) -> None:
        self._last.pop(job_id, None)
        sha = self.store.put_artifact(artifact)  # durable before the row commits
        self.store.job_succeeded(job_id, sha256=sha, size=len(artifact), summary=meta.get("summary") or {})
        log.info("job succeeded", extra={"job_id": job_id, "sha256": sha, "size": len(artifact)})

    def on_failed(self, job_id: str, error: str) -> None:
        self._last.pop(job_id, None)
        self.store.job_finished_badly(job_id, state="failed", error=error)
        log.warning("job failed", extra={"job_id": job_id, "error": error})

    def on_cancelled(self, job_id: str) -> None:
        self._last.pop(job_id, None)
        self.store.job_finished_badly(job_id, state="cancelled", error=None)
        log.info("job cancelled", extra={"job_id": job_id})


def n_observations(scene: dict[str, Any]) -> int:
    return 2 + len(scene.get("objects", []))


def n_joints(scene: dict[str, Any]) -> int:
    return len(scene["arm"]["links"])


class Core:
    def __init__(self, settings: Settings, runner: JobRunner | None = None) -> None:
        self.settings = settings
        self.store = st.Store(settings.data_dir).open()
        self.events = StoreJobEvents(self.store)
        self.runner: JobRunner = runner or LocalProcessRunner(
            self.events,
            max_running=settings.max_concurrent_jobs,
            max_queued=settings.max_queued_jobs,
            timeout_s=settings.job_timeout_s,
        )
        self._submit_lock = threading.Lock()
        self._models = _LRU(settings.model_cache_size)
        self._controllers = _LRU(settings.plan_cache_size)
        self._figures = _LRU(8)
        # One library call at a time.  The planner keeps CasADi/IPOPT solver objects in a process-wide
        # cache, and two threads inside one of them crash the whole process (a segfault, reproduced with
        # four threads planning at once); matplotlib's pyplot is not thread-safe either.  The GIL already
        # holds this process to about one core, so the lock costs little throughput; for more, run more
        # replicas behind a balancer, each with its own data directory.
        self._library_lock = FairLock()
        self._rollouts = threading.BoundedSemaphore(settings.max_concurrent_rollouts)

    def close(self) -> None:
        active = self.runner.shutdown()
        for job_id in active:
            self.store.job_finished_badly(job_id, state="failed", error=st.INTERRUPTED)
        self.store.close()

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
        with self._submit_lock:  # check capacity, create rows and queue as one step
            if self.runner.stats().full:
                raise self._busy("learning jobs")
            model, job = self.store.create_learning(scene=scene, scene_name=scene_name, seed=seed, budget=budget)
            try:
                self.runner.submit(JobSpec(job.id, LEARN_TARGET, {"scene": scene, "seed": seed, "budget": budget}))
            except QueueFullError:
                self.store.discard_learning(model.id)
                raise self._busy("learning jobs") from None
            except BaseException:
                self.store.discard_learning(model.id)
                raise
        return self.store.get_model(model.id), self.store.get_job(job.id)

    def _busy(self, what: str) -> ServiceError:
        s = self.runner.stats()
        return ServiceError(
            429,
            f"too many {what}: {s.running} running and {s.queued} queued, the limit"
            f" (PLANSHIFT_MAX_CONCURRENT_JOBS={s.max_running}, PLANSHIFT_MAX_QUEUED_JOBS={s.max_queued}); retry later",
            slug="too-many-jobs",
            headers={"Retry-After": str(self.settings.retry_after_s)},
        )

    def get_job(self, job_id: str) -> st.JobRow:
        try:
            return self.store.get_job(job_id)
        except st.NotFoundError as exc:
            raise ServiceError(404, str(exc), slug="not-found") from None

    def cancel_job(self, job_id: str) -> st.JobRow:
        job = self.get_job(job_id)
        if job.state not in st.ACTIVE_JOB_STATES:
            raise ServiceError(409, f"job {job_id} has already {job.state}; there is nothing to cancel",
                               slug="job-finished")
        if not self.runner.cancel(job_id):
            job = self.store.get_job(job_id)
            if job.state in st.ACTIVE_JOB_STATES:  # the runner lost it (should not happen): record it
                self.store.job_finished_badly(job_id, state="cancelled", error=None)
            else:
                raise ServiceError(409, f"job {job_id} has already {job.state}; there is nothing to cancel",
                                   slug="job-finished")
        return self.store.get_job(job_id)

    # ------------------------------------------------------------------ models
    def get_model_row(self, model_id: str) -> st.ModelRow:
        try:
            return self.store.get_model(model_id)
        except st.NotFoundError as exc:
            raise ServiceError(404, str(exc), slug="not-found") from None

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

    def load_model(self, row: st.ModelRow) -> Any:
        """The library's Model for a ready row, from the cache or from its verified artifact."""
        cached = self._models.get(row.id)
        if cached is not None and cached[0] == row.sha256:
            return cached[1]
        from planshift import ModelFormatError
        from planshift import Model

        assert row.sha256 is not None
        try:
            data = self.store.read_artifact(row.sha256)
            with self._library_lock:
                model = Model.from_bytes(data)
        except (st.ArtifactCorruptError, ModelFormatError) as exc:
            log.error("artifact unreadable", extra={"model_id": row.id, "error": str(exc)})
            raise ServiceError(500, f"the stored model {row.id} cannot be used: {exc}", slug="artifact-corrupt") from None
        self._models.put(row.id, (row.sha256, model))
        return model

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
        row = self.ready_model_row(model_id)
        self.check_state(row, observation, joints, target)
        model = self.load_model(row)
        from planshift import plan as make_plan

        with self._library_lock:
            plan = make_plan(model, observation=observation, joints=joints,
                             target={int(k): v for k, v in target.items()})
            plan_dict = st.finite_json(plan.to_dict())
            controller = self._new_controller(model, plan)
        if not plan_dict.get("feasible", True):
            raise ServiceError(422, plan_dict.get("reason") or "the planner found no feasible plan",
                               slug="unreachable-target", reason=plan_dict.get("reason"))
        request = {"observation": observation, "joints": joints, "target": target}
        try:
            prow = self.store.create_plan(model_id=model_id, request=request, plan=plan_dict)
        except st.ConflictError as exc:  # deleted while we planned
            raise ServiceError(409, str(exc), slug="model-not-ready") from None
        self._controllers.put(prow.id, controller)
        return prow

    def get_plan(self, plan_id: str) -> st.PlanRow:
        try:
            return self.store.get_plan(plan_id)
        except st.NotFoundError as exc:
            raise ServiceError(404, str(exc), slug="not-found") from None

    @staticmethod
    def _new_controller(model: Any, plan: Any) -> tuple[threading.Lock, Any]:
        from planshift import Controller

        return threading.Lock(), Controller(model, plan)

    def step(self, plan_id: str, observation: list[float], joints: list[float]) -> dict[str, Any]:
        prow = self.get_plan(plan_id)
        row = self.ready_model_row(prow.model_id)
        self.check_state(row, observation, joints, None)
        entry = self._controllers.get(plan_id)
        if entry is None:
            # after a restart or an eviction: rebuild the plan deterministically from its request
            from planshift import plan as make_plan

            model = self.load_model(row)
            req = prow.request
            with self._library_lock:
                plan = make_plan(model, observation=req["observation"], joints=req["joints"],
                                 target={int(k): v for k, v in req["target"].items()})
                entry = self._new_controller(model, plan)
            self._controllers.put(plan_id, entry)
        lock, controller = entry
        with lock, self._library_lock:
            out = controller.step(observation, joints)
        return st.finite_json(dict(out))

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
