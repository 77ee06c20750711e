"""The plan route answers on the event loop only when nothing there has to wait (issue 13).

* :meth:`service.core.FairLock.acquire_now` takes the library lock only when that needs no wait;
* ``Core.create_plan_now`` plans and stores on the calling thread when it can, and otherwise hands
  back what is left, for the thread pool: with the library lock held by another thread it does not
  plan, with SQLite's write lock held by another connection it does not wait for it (and stores
  nothing until the rest is run), and a refusal is answered as :meth:`create_plan` answers it;
* :class:`service.db.WalCheckpointer` checkpoints in a thread ahead of the commits' own
  auto-checkpoint: the WAL stays within twice SQLite's threshold, on a busy machine too; its
  checkpoint never waits for a writer's lock, measures the frames a commit writes from a reset, and
  truncates a WAL a burst grew past the limit.

Real SQLite, the real paper model, real threads.
"""
from __future__ import annotations

import os
import sqlite3
import threading
import time

import pytest

from planshift import UnreachableTargetError
from service import db, work
from service import store as st
from service.core import FairLock
from service.problems import ServiceError
from service.store import PlanRow
from test_service_plan_path import TARGET, _stored_model, artifact, served, state  # noqa: F401 - fixtures


def test_acquire_now_takes_the_lock_only_without_a_wait():
    lock = FairLock()
    assert lock.acquire_now() and lock.acquire_now()  # free, then re-entrant
    lock.__exit__(None, None, None)
    lock.__exit__(None, None, None)
    held, release, queued = threading.Event(), threading.Event(), threading.Event()

    def holder() -> None:
        with lock:
            held.set()
            release.wait(10)

    def waiter() -> None:
        queued.set()
        with lock:
            pass

    threads = [threading.Thread(target=holder)]
    threads[0].start()
    assert held.wait(10)
    assert not lock.acquire_now()  # another thread holds it
    threads.append(threading.Thread(target=waiter))
    threads[1].start()
    assert queued.wait(10)
    release.set()
    threads[0].join(10)
    threads[1].join(10)
    assert lock.acquire_now()  # free again, and nobody left waiting
    lock.__exit__(None, None, None)


def test_the_plan_is_made_here_only_when_nothing_has_to_wait(served, state):
    core, (row, _), other = served
    obs, joints = state
    core._plan_seconds.pop(row.id)  # a plan of unknown cost (the model's first) runs in the pool
    first = core.create_plan_now(row.id, obs, joints, TARGET)
    assert callable(first) and isinstance(first(), PlanRow)
    # a model's first plan is its slowest (its caches fill): on a loaded machine it may cost more than
    # INLINE_PLAN_MAX_S, and then its next plans go to the pool too, until the cost has decayed
    for _ in range(8):
        if core._plan_seconds.get(row.id) <= work.INLINE_PLAN_MAX_S:
            break
        core.create_plan(row.id, obs, joints, TARGET)
    # and the plans' commits start the WAL's checkpoint in a thread (the first commits of a store, one
    # each): while it copies it holds SQLite's write lock, and a plan row then goes to the pool
    # rather than wait (a CI run met it there) -- nothing may be running that the row would wait for
    _checkpoint_done(core.store)
    now = core.create_plan_now(row.id, obs, joints, TARGET)
    assert isinstance(now, PlanRow) and other.get_plan(now.id) == now

    # the library lock held elsewhere (a rollout, say): not planned here, planned when the rest runs
    held, release = threading.Event(), threading.Event()

    def rollout() -> None:
        with core._library_lock:
            held.set()
            release.wait(30)

    t = threading.Thread(target=rollout)
    t.start()
    assert held.wait(10)
    try:
        t0 = time.monotonic()
        rest = core.create_plan_now(row.id, obs, joints, TARGET)
        assert callable(rest) and time.monotonic() - t0 < 1.0
    finally:
        release.set()
        t.join(10)
    assert isinstance(rest(), PlanRow)

    # SQLite's write lock held by another connection: planned, but not stored, and no wait for it
    plans = len(other.snapshot()["tables"]["plans"])
    writer = sqlite3.connect(core.store.data_dir / "planshift.sqlite3", isolation_level=None)
    try:
        writer.execute("BEGIN IMMEDIATE")
        t0 = time.monotonic()
        rest = core.create_plan_now(row.id, obs, joints, TARGET)
        assert callable(rest) and time.monotonic() - t0 < 1.0  # not the 30 s busy timeout
        writer.execute("ROLLBACK")
    finally:
        writer.close()
    assert len(other.snapshot()["tables"]["plans"]) == plans
    stored = rest()
    assert other.get_plan(stored.id) == stored

    # a refusal is answered in the pool, as create_plan answers it: 422, or what the database says
    rest = core.create_plan_now(row.id, obs, joints, {"3": 3.0})  # the disc past its rail
    with pytest.raises(UnreachableTargetError):  # a 422
        rest()
    other.mark_corrupt(row.id, row.sha256, "its bytes were altered")
    rest = core.create_plan_now(row.id, obs, joints, {"3": 3.0})
    with pytest.raises(ServiceError) as exc:
        rest()
    assert (exc.value.status, exc.value.slug) == (409, "model-corrupt")


def test_a_model_whose_plans_are_slow_is_planned_in_the_pool_until_they_are_fast_again(served, state, monkeypatch):
    """A plan as slow as 32 s would hold every other request for that long on the loop: the model's
    next plans go to the pool, and come back to the loop once its plans' cost has decayed below
    INLINE_PLAN_MAX_S (halved per plan: five plans from 32 s to a bound of 1 s, set here so that the
    real plans, a few ms, stay below it on a busy machine too)."""
    import service.work

    monkeypatch.setattr(service.work, "INLINE_PLAN_MAX_S", 1.0)
    INLINE_PLAN_MAX_S = service.work.INLINE_PLAN_MAX_S
    core, (row, _), other = served
    obs, joints = state
    core._plan_seconds.put(row.id, 32.0)
    pooled = 0
    while not isinstance(rest := core.create_plan_now(row.id, obs, joints, TARGET), PlanRow):
        assert isinstance(rest(), PlanRow)
        pooled += 1
        assert pooled < 20
    assert pooled >= 5 and core._plan_seconds.get(row.id) <= INLINE_PLAN_MAX_S
    assert other.get_plan(rest.id) == rest


def _wal_bound(s) -> int:
    """Twice SQLite's auto-checkpoint threshold, in bytes of WAL frames."""
    frame = 24 + s._wal.conn.cursor().execute("PRAGMA page_size").fetchone()[0]
    pages = s._wal.conn.cursor().execute("PRAGMA wal_autocheckpoint").fetchone()[0]
    return 2 * pages * frame


def _checkpoint_done(s, timeout: float = 30.0) -> None:
    """Wait for the checkpoint thread a commit may have started (it is never two at a time)."""
    deadline = time.monotonic() + timeout
    while s.checkpointer.running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not s.checkpointer.running


def _plan_row(s, row, wait=False) -> None:
    s.create_plan(model_id=row.id, request={"target": {}}, plan={"feasible": True}, sha256=row.sha256, wait=wait)


def test_inline_commits_are_checkpointed_in_a_thread_and_the_wal_stays_bounded(tmp_path):
    s = st.Store(tmp_path / "d").open()
    wal = tmp_path / "d" / "planshift.sqlite3-wal"
    try:
        row = _stored_model(s, b"a model's bytes")
        largest = 0
        for _ in range(1500):
            for wait in (False, True):  # as the plan route does: the thread pool's write waits
                try:
                    _plan_row(s, row, wait)
                    break
                except db.SQLiteBusy:  # a checkpoint holds the write lock
                    pass
            largest = max(largest, os.path.getsize(wal))
        _checkpoint_done(s)
        # ~3.6 WAL frames a plan row: 1,500 of them would be ~5,400 frames without a checkpoint; the
        # thread runs one at half the auto-checkpoint's 1,000 (every ~140 commits)
        assert s.checkpointer.done >= 4
        assert largest <= _wal_bound(s)  # during the burst, not only after it
    finally:
        s.close()


def test_a_checkpoint_does_not_wait_for_a_writer_that_holds_the_lock(tmp_path):
    """Waiting for the write lock, a RESTART holds SQLite's checkpoint lock, and the commits' own
    auto-checkpoint cannot run meanwhile: the WAL grew to 13 MB in CI.  The thread's checkpoint gives
    up after its tries, and says it did not reset the WAL."""
    s = st.Store(tmp_path / "d").open()
    writer = sqlite3.connect(tmp_path / "d" / "planshift.sqlite3", isolation_level=None)
    try:
        row = _stored_model(s, b"a model's bytes")
        _plan_row(s, row)
        _checkpoint_done(s)
        writer.execute("BEGIN IMMEDIATE")  # SQLite's write lock, as a commit in flight holds it
        started = time.monotonic()
        s.checkpointer._run()
        assert time.monotonic() - started < 5  # the pool's busy timeout is 30 s
        assert s.checkpointer._reset_at is None
        writer.execute("ROLLBACK")
        s.checkpointer._run()
        assert s.checkpointer._reset_at == s.checkpointer.total
    finally:
        writer.close()
        s.close()


def test_a_checkpoint_measures_the_frames_per_commit_from_a_reset(tmp_path):
    s = st.Store(tmp_path / "d").open()
    try:
        row = _stored_model(s, b"a model's bytes")
        ck = s.checkpointer
        _checkpoint_done(s)
        ck.every = 10**9  # no thread: the checkpoints below are run here
        ck._run()  # resets the WAL
        for _ in range(100):
            _plan_row(s, row)
        ck._run()
        pages = s._wal.conn.cursor().execute("PRAGMA wal_autocheckpoint").fetchone()[0]
        # a plan row writes its table's page and its indexes' (and no more: it is small): 2-6 frames
        assert pages / 6 / 2 <= ck.every <= pages / 2 / 2
    finally:
        s.close()


def test_a_wal_a_burst_grew_past_the_limit_is_truncated_by_the_next_checkpoint(tmp_path):
    """A reader's snapshot keeps every checkpoint from resetting the WAL, which grows on; SQLite would
    cut it back only at the next write after a reset, which an idle service may never make."""
    s = st.Store(tmp_path / "d").open()
    wal = tmp_path / "d" / "planshift.sqlite3-wal"
    reader = sqlite3.connect(tmp_path / "d" / "planshift.sqlite3", isolation_level=None)
    try:
        row = _stored_model(s, b"a model's bytes")
        reader.execute("BEGIN")
        reader.execute("SELECT count(*) FROM plans").fetchone()  # a read snapshot: the WAL cannot reset
        while os.path.getsize(wal) <= _wal_bound(s):
            _plan_row(s, row, wait=True)
        reader.execute("COMMIT")
        _checkpoint_done(s)
        s.checkpointer._run()
        assert os.path.getsize(wal) <= _wal_bound(s)
    finally:
        reader.close()
        s.close()
