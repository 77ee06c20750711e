"""A plan request for a model the service has loaded is one database transaction (issue 13), and the
database still has the last word.

* the plan path is one transaction (before: three — the model's row, the plan's insert, the plan
  read back), and the row it answers with is the row stored;
* a model deleted, or marked corrupt, by another process after this one cached it is answered from
  what the database holds now (404, 409 ``model-corrupt``), never planned on and stored;
* SQLite keeps its WAL between transactions (an idle connection held), and a write refused for want of
  space lets go of it, so that the failed write's space is free for the next one.

Real SQLite, the real paper model; the transactions are counted by SQLite's trace callback on
every connection taken from the pool.
"""
from __future__ import annotations

import os
import threading
import time

import pytest
import sqlalchemy as sa

from service import db
from service import store as st
from service.core import Core
from service.problems import ServiceError
from service.settings import Settings
from test_service_defects import tmpfs
from test_service_preload import _scene, _stored_model as stored_model

TARGET = {"0": 1.3, "1": 0.6}  # Task 1: the hand to [1.3, 0.6]


def _stored_model(store, data: bytes):
    return stored_model(store, data)[0]


@pytest.fixture(scope="module")
def artifact(paper_model):
    return paper_model.to_bytes()


@pytest.fixture(scope="module")
def state():
    from planshift.world.simulator import World

    obs = World("paper").reset(seed=0)
    return [float(v) for v in obs.y], [float(v) for v in obs.theta]


@pytest.fixture
def served(tmp_path, artifact):
    """(Core with two ready models loaded ahead, their rows, another process's Store on the same data)."""
    s = st.Store(tmp_path / "d").open()
    rows = [_stored_model(s, artifact), _stored_model(s, artifact)]
    s.close()
    core = Core(Settings(data_dir=tmp_path / "d"))
    other = st.Store(tmp_path / "d").open()
    try:
        assert core.preloaded.wait(120)
        yield core, rows, other
    finally:
        other.close()
        core.close()


def test_a_plan_on_a_loaded_model_is_one_statement_and_answers_the_row_stored(served, state):
    core, rows, _ = served
    ran = []  # what SQLite itself ran: the plan row goes to SQLite without SQLAlchemy's Connection
    sa.event.listen(core.store.engine, "checkout", lambda dbapi, *_: dbapi.set_trace_callback(ran.append))
    obs, joints = state
    prow = core.create_plan(rows[0].id, obs, joints, TARGET)
    # one autocommit statement, no BEGIN ... COMMIT: a thread holding SQLite's write lock between
    # those waited for the GIL while the loop planned, and the loop's own rows queued behind it
    writes = [sql for sql in ran if sql.split(None, 1)[0].upper() in ("BEGIN", "COMMIT", "INSERT", "UPDATE", "DELETE")]
    assert len(writes) == 1 and writes[0].startswith("INSERT INTO plans"), writes
    assert prow == core.store.get_plan(prow.id)


def test_a_model_deleted_or_marked_corrupt_elsewhere_is_answered_as_the_database_says(served, state):
    core, (kept, gone), other = served
    obs, joints = state
    for row in (kept, gone):
        core.create_plan(row.id, obs, joints, TARGET)  # both cached and planned on
    other.mark_corrupt(kept.id, kept.sha256, "its bytes were altered")
    plans = len(other.snapshot()["tables"]["plans"])
    with pytest.raises(ServiceError) as exc:
        core.create_plan(kept.id, obs, joints, TARGET)
    assert (exc.value.status, exc.value.slug) == (409, "model-corrupt")
    other.delete_model(gone.id)
    with pytest.raises(ServiceError) as exc:
        core.create_plan(gone.id, obs, joints, TARGET)
    assert (exc.value.status, exc.value.slug) == (404, "not-found")
    assert len(other.snapshot()["tables"]["plans"]) == plans - 1  # the deleted model's plan went with it; none added


def test_a_target_refused_on_a_model_gone_elsewhere_is_answered_as_the_database_says(served, state):
    """The refusal (422) is decided on the cached model before any database access: a model deleted or
    marked corrupt elsewhere meanwhile must still answer 404 / 409, not "unreachable target"."""
    core, (kept, gone), other = served
    obs, joints = state
    for row in (kept, gone):
        core.create_plan(row.id, obs, joints, TARGET)  # both cached
    other.mark_corrupt(kept.id, kept.sha256, "its bytes were altered")
    other.delete_model(gone.id)
    for row, answer in ((kept, (409, "model-corrupt")), (gone, (404, "not-found"))):
        with pytest.raises(ServiceError) as exc:
            core.create_plan(row.id, obs, joints, {"3": 3.0})  # the disc past its rail: refused
        assert (exc.value.status, exc.value.slug) == answer


def test_sqlite_keeps_its_wal_between_transactions_and_gives_a_full_disks_space_back(tmp_path):
    """With one idle connection held, closing a transaction's connection does not checkpoint and delete
    the WAL (which the next write would create again); a write refused for want of space lets go of it,
    so the space the failed write took is free again for the next one (a small real tmpfs; root, as CI)."""
    s = st.Store(tmp_path / "d").open()
    try:
        row = _stored_model(s, b"a model's bytes")
        s.create_plan(model_id=row.id, request={"target": {}}, plan={"feasible": True})
        assert (tmp_path / "d" / "planshift.sqlite3-wal").exists()
    finally:
        s.close()
    with tmpfs(tmp_path / "small", "8m") as mnt:
        s = st.Store(mnt / "d").open()
        try:
            row = _stored_model(s, b"a model's bytes")
            m, j = s.create_learning(scene=_scene(), scene_name="paper", seed=1, budget=None)
            s.job_started(j.id, None)
            _fill(mnt, leave=96 * 1024)
            before = _free(mnt)
            with pytest.raises(sa.exc.OperationalError) as exc:
                s.job_succeeded(j.id, data=os.urandom(300_000), summary={})  # a model that does not fit
            assert db.is_disk_full(exc.value)
            assert _free(mnt) >= before  # the space the failed write took in the WAL was given back
            assert s.job_finished_badly(j.id, state="failed", error="storage full")
            s.create_plan(model_id=row.id, request={"target": {}}, plan={"feasible": True})  # and it serves on
        finally:
            s.close()


def _free(path) -> int:
    v = os.statvfs(path)
    return v.f_bavail * v.f_frsize


def _fill(mnt, leave: int):
    """A file filling ``mnt`` up to ``leave`` bytes."""
    filler = mnt / "filler"
    with open(filler, "wb") as f:
        left = _free(mnt) - leave
        while left > 0:
            try:
                f.write(b"\0" * min(left, 1 << 16))
                f.flush()
            except OSError:
                break
            left -= min(left, 1 << 16)
    return filler


def test_the_plan_response_is_the_document_its_response_model_made(served, state):
    """The route writes the plan's response with orjson from the stored row (service.routers.plans.document):
    the same document, field for field and in the same order, that ``PlanPublic(...).model_dump_json()``
    made before, and one the response model validates -- on a plan as planned and on one read back."""
    import json

    from service.routers.plans import document
    from service.schemas import PlanPublic

    core, rows, _ = served
    obs, joints = state
    for target in (TARGET, {"2": 1}):  # Task 1; and a target given as an integer (the response has floats)
        made = core.create_plan(rows[0].id, obs, joints, target)
        for row in (made, core.store.get_plan(made.id)):
            p = row.plan
            before = PlanPublic(id=row.id, model_id=row.model_id, feasible=bool(p.get("feasible", True)),
                                mode_sequence=list(p.get("mode_sequence") or []),
                                via_points=list(p.get("via_points") or []), plan=p, target=row.request["target"],
                                created_at=row.created_at, step_url=f"/v1/plans/{row.id}/step")
            body = document(row, 201).body
            assert list(json.loads(body)) == list(PlanPublic.model_fields)
            assert json.loads(body) == json.loads(before.model_dump_json(by_alias=True))
            assert {type(v) for v in json.loads(body)["target"].values()} == {float}  # as the model writes them
            assert PlanPublic.model_validate_json(body) == before


def test_the_event_loops_plan_rows_are_written_on_the_held_connection(tmp_path):
    """``wait=False`` (the event loop's writes) goes to the connection the store holds open for the WAL,
    set up once for it (no busy wait, NORMAL), not to one checked out of the pool; with that connection
    another thread's, to the pool as before; and released, it goes back to the pool as the pool's others are
    (a busy timeout again: a pool thread's write must wait for the lock, not fail at once)."""
    s = st.Store(tmp_path / "d").open()
    try:
        row = _stored_model(s, b"a model's bytes")
        checkouts = []  # by this thread (the checkpoint thread takes its own: service.db.WalCheckpointer)
        me = threading.get_ident()
        sa.event.listen(s.engine, "checkout", lambda *_: threading.get_ident() == me and checkouts.append(1))
        made = s.create_plan(model_id=row.id, request={"target": {"0": 1.0}}, plan={"feasible": True}, wait=False)
        assert checkouts == [] and s.get_plan(made.id) == made
        checkouts.clear()
        held = s._wal.conn.driver_connection
        assert held.execute("PRAGMA busy_timeout").fetchone()[0] == 0
        while s.checkpointer.running:  # the checkpoint thread the first commit started holds the write lock
            time.sleep(0.01)
        with s._wal._lock:  # another thread on it: a pooled connection writes the row
            s.create_plan(model_id=row.id, request={"target": {"0": 1.0}}, plan={"feasible": True}, wait=False)
        assert len(checkouts) == 1 and len(s.snapshot()["tables"]["plans"]) == 2
        s._release_wal()
        assert held.execute("PRAGMA busy_timeout").fetchone()[0] == db.SQLITE_BUSY_TIMEOUT_MS
        assert held.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL, as the pool's connections
    finally:
        s.close()
