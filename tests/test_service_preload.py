"""Models are loaded ahead of their first plan (issue 13), and SQLite's plan path does not wait on the disk.

* after a restart: the service's Core loads the ready models before it serves anything;
* embedded form: a learn job's artifact is loaded before the job is marked succeeded;
* queue form (real PostgreSQL + redis; the model stored as a worker stores it): the job poll that
  sees the job succeeded loads it, and a replica nobody polls loads it by itself;
* SQLite: plan rows commit with synchronous=NORMAL and every other write FULL.

Each assertion reads the Core's model cache: that the load has happened, not how long it took (speed
is measured in bench/service_load.py).
"""
from __future__ import annotations

import time

import pytest

from service import store as st
from service.core import Core, StoreJobEvents
from service.settings import Settings

def _scene():
    from planshift.world.scene import load_scene

    return load_scene("paper").model_dump()


def _stored_model(store, data: bytes):
    """A ready model whose artifact is ``data``, written as a learning worker writes it."""
    m, j = store.create_learning(scene=_scene(), scene_name="paper", seed=0, budget=None, runner="local",
                                 max_running=4, max_queued=8)
    store.job_started(j.id, None)
    store.job_succeeded(j.id, data=data, summary={})
    return store.get_model(m.id), j


def _cached(core, model_id):
    entry = core._models.get(model_id)
    return entry is not None and entry[0] == core.store.get_model(model_id).sha256


@pytest.fixture(scope="module")
def artifact(paper_model):
    return paper_model.to_bytes()


def test_a_restarted_service_has_its_ready_models_loaded(tmp_path, artifact):
    s = st.Store(tmp_path / "d").open()
    row, _ = _stored_model(s, artifact)
    s.close()
    core = Core(Settings(data_dir=tmp_path / "d"))
    try:
        assert core.preloaded.wait(120)  # in a thread: the server answers meanwhile
        assert _cached(core, row.id)
        assert core.readiness()["preloading"] is False
    finally:
        core.close()


def test_an_embedded_jobs_model_is_loaded_before_it_is_ready(tmp_path, artifact):
    core = Core(Settings(data_dir=tmp_path / "d"))
    try:
        m, j = core.store.create_learning(scene=_scene(), scene_name="paper", seed=0, budget=None,
                                          runner="local", max_running=4, max_queued=8)
        core.store.job_started(j.id, None)
        seen = []
        events = core.runner.events  # the service's own: what the runner calls when a worker's result arrives
        assert isinstance(events, StoreJobEvents)
        real = events.store.job_succeeded

        def watch(job_id, **kw):  # what the cache holds at the moment the job is marked succeeded
            seen.append(core._models.get(m.id) is not None)
            return real(job_id, **kw)

        events.store.job_succeeded = watch
        try:
            events.on_succeeded(j.id, artifact, {"summary": {}})
        finally:
            events.store.job_succeeded = real
        assert seen == [True]
        assert _cached(core, m.id)
    finally:
        core.close()


@pytest.mark.slow
def test_queue_form_replicas_load_a_model_a_worker_stored(postgres, redis_server, tmp_path, artifact):
    url = postgres.new_database()
    polled = Core(Settings(data_dir=tmp_path / "a", database_url=url, queue_url=redis_server.url(), preload_poll_s=0))
    other = Core(Settings(data_dir=tmp_path / "b", database_url=url, queue_url=redis_server.url(), preload_poll_s=0.2))
    try:
        row, job = _stored_model(polled.store, artifact)  # as the worker's process does
        assert not _cached(polled, row.id)  # this replica does not poll: nothing yet
        assert polled.get_job(job.id).state == "succeeded"
        assert _cached(polled, row.id)  # the poll that saw it done loaded it
        deadline = time.monotonic() + 30
        while not _cached(other, row.id) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _cached(other, row.id)  # the replica nobody asked loaded it by itself
    finally:
        polled.close()
        other.close()


def test_sqlite_commits_plan_rows_without_waiting_for_the_disk(tmp_path):
    s = st.Store(tmp_path / "d").open()
    try:
        row, _ = _stored_model(s, b"not a model, only bytes")
        s.create_plan(model_id=row.id, request={"target": {}}, plan={"feasible": True})
        with s._tx(redoable=True) as c:
            assert c.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
        with s._tx() as c:
            assert c.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
    finally:
        s.close()
