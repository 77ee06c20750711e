"""The service's store on both databases (SQLite and a real PostgreSQL): artifacts as checksummed rows,
one transaction per finished model, crash recovery, step state, migrations, the write bound (no HTTP here)."""
from __future__ import annotations

import hashlib
import sqlite3

import pytest
import sqlalchemy as sa

from service import db
from service import store as st


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request):
    return request.param


@pytest.fixture()
def url(backend, store_env, tmp_path):
    return store_env(backend).get("PLANSHIFT_DATABASE_URL")


@pytest.fixture()
def store(tmp_path, url):
    s = st.Store(tmp_path / "data", url).open()
    yield s
    s.close()


def _learning(store, seed=0, **kw):
    return store.create_learning(scene={"name": "x", "arm": {"links": [1.0, 1.0]}, "objects": []},
                                 scene_name="x", seed=seed, budget={"babble_steps": 10}, **kw)


def _succeed(store, job, data):
    store.job_started(job.id, None)
    return store.job_succeeded(job.id, data=data, summary={})


def test_sqlite_is_wal_with_full_sync(tmp_path):
    s = st.Store(tmp_path / "d").open()
    with s.engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
    s.close()


def test_schema_is_migrated_to_the_newest_revision(store):
    assert store.revision == db.head_revision() == "0002"
    with store.engine.connect() as c:
        assert set(sa.inspect(c).get_table_names()) >= {"models", "jobs", "plans", "plan_states", "artifacts",
                                                         "alembic_version"}


def test_model_and_artifact_commit_together_and_are_verified(store):
    model, job = _learning(store)
    assert (model.state, job.state) == ("learning", "queued")
    assert store.job_started(job.id, 1234) is True and store.job_started(job.id, 1) is False
    store.job_progress(job.id, "babble", 0.25)
    assert store.get_job(job.id).progress == 0.25
    data = bytes(range(256)) * 64
    sha = store.job_succeeded(job.id, data=data, summary={"groups": [[0, 1]], "nan": float("nan")})
    assert sha == hashlib.sha256(data).hexdigest()
    m = store.get_model(model.id)
    assert (m.state, m.sha256, m.size, m.summary) == ("ready", sha, len(data), {"groups": [[0, 1]], "nan": None})
    assert store.read_artifact(sha) == data
    assert store.get_job(job.id).state == "succeeded"
    assert store.job_finished_badly(job.id, state="cancelled", error=None) is False


def test_a_cancelled_job_stores_nothing(store):
    model, job = _learning(store)
    store.job_started(job.id, None)
    assert store.job_finished_badly(job.id, state="cancelled", error=None)
    assert store.job_succeeded(job.id, data=b"late result", summary={}) is None
    assert store.snapshot()["artifacts"] == [] and store.get_model(model.id).state == "cancelled"


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_damaged_artifact_is_never_served(store, damage):
    _, job = _learning(store)
    data = bytes(range(256)) * 64
    sha = _succeed(store, job, data)
    with store.engine.begin() as c:
        if damage == "flip":
            c.execute(db.artifacts.update().values(data=b"\xff" + data[1:]))
        elif damage == "truncate":
            c.execute(db.artifacts.update().values(data=data[: len(data) // 2]))
        else:
            c.execute(db.artifacts.delete())
    with pytest.raises(st.ArtifactCorruptError):
        store.read_artifact(sha)


def test_mark_corrupt_only_a_ready_model_with_that_artifact(store):
    m, job = _learning(store)
    sha = _succeed(store, job, b"abc")
    store.mark_corrupt(m.id, "0" * 64, "wrong sha: nothing happens")
    assert store.get_model(m.id).state == "ready"
    store.mark_corrupt(m.id, sha, "artifact does not match its checksum")
    row = store.get_model(m.id)
    assert (row.state, row.error) == ("corrupt", "artifact does not match its checksum")
    assert store.model_counts()["corrupt"] == 1


def test_restart_marks_local_active_jobs_interrupted(tmp_path, url):
    s = st.Store(tmp_path / "d", url).open()
    m1, j1 = _learning(s)
    m2, j2 = _learning(s, seed=1)
    s.job_started(j2.id, 99)
    m3, j3 = _learning(s, seed=2)
    _succeed(s, j3, b"kept")
    m4, j4 = _learning(s, seed=3, runner="rq")  # RQ's to recover, not the server's
    s.close()

    s = st.Store(tmp_path / "d", url).open()
    assert s.recovered == {"interrupted_jobs": 2}
    for j, m in ((j1, m1), (j2, m2)):
        assert (s.get_job(j.id).state, s.get_job(j.id).error) == ("failed", "interrupted")
        assert s.get_model(m.id).state == "failed"
    assert s.get_model(m3.id).state == "ready" and s.read_artifact(s.get_model(m3.id).sha256) == b"kept"
    assert s.get_job(j4.id).state == "queued"
    s.close()


def test_delete_keeps_shared_artifact_and_removes_plans_and_state(store):
    ids = []
    for seed in (0, 1):
        m, j = _learning(store, seed)
        sha = _succeed(store, j, b"same bytes")
        ids.append(m.id)
    p = store.create_plan(model_id=ids[0], request={"target": {"3": 1.9}}, plan={"feasible": True})
    assert store.save_plan_state(p.id, 0, {"steps": 1})
    store.delete_model(ids[0])
    snap = store.snapshot()
    assert snap["tables"]["plans"] == [] and snap["tables"]["plan_states"] == []
    assert snap["artifacts"] == [(sha, 10)]
    store.delete_model(ids[1])
    assert store.snapshot()["artifacts"] == []
    with pytest.raises(st.NotFoundError):
        store.delete_model(ids[1])


def test_learning_model_cannot_be_deleted(store):
    m, _ = _learning(store)
    with pytest.raises(st.ConflictError):
        store.delete_model(m.id)


def test_plan_state_versions_refuse_a_second_writer(store):
    m, j = _learning(store)
    _succeed(store, j, b"x")
    p = store.create_plan(model_id=m.id, request={}, plan={"feasible": True})
    assert store.get_plan_state(p.id) == (0, None)
    assert store.save_plan_state(p.id, 0, {"k": 1}) is True
    assert store.save_plan_state(p.id, 0, {"k": "lost"}) is False  # another replica stored step 1 first
    assert store.save_plan_state(p.id, 1, {"k": 2}) is True
    assert store.save_plan_state(p.id, 1, {"k": "lost"}) is False
    assert store.get_plan_state(p.id) == (2, {"k": 2})


def test_active_job_bound_is_counted_in_the_database(tmp_path, url):
    a = st.Store(tmp_path / "d", url).open()
    b = st.Store(tmp_path / "d", url).open(recover=False)  # a second process on the same database
    bound = {"max_running": 1, "max_queued": 1}
    _learning(a, 0, **bound)
    _learning(b, 1, **bound)
    with pytest.raises(st.QueueFullError) as e:
        _learning(a, 2, **bound)
    assert (e.value.running, e.value.queued) == (0, 2)
    a.close()
    b.close()


def test_store_refuses_unknown_schema_revision(tmp_path, url):
    st.Store(tmp_path / "d", url).open().close()
    engine = db.make_engine(url or db.default_url(tmp_path / "d"))
    with engine.begin() as c:
        c.execute(sa.text("UPDATE alembic_version SET version_num = '9999'"))
    engine.dispose()
    with pytest.raises(st.StoreError, match="schema revision '9999'"):
        st.Store(tmp_path / "d", url).open()


LEGACY_SCHEMA = """
CREATE TABLE models (id TEXT PRIMARY KEY, state TEXT NOT NULL, scene TEXT NOT NULL, scene_name TEXT NOT NULL,
  seed INTEGER NOT NULL, budget TEXT, job_id TEXT NOT NULL, sha256 TEXT, size INTEGER, summary TEXT, error TEXT,
  created_at REAL NOT NULL, updated_at REAL NOT NULL);
CREATE TABLE jobs (id TEXT PRIMARY KEY, model_id TEXT NOT NULL, state TEXT NOT NULL, progress REAL NOT NULL DEFAULT 0,
  stage TEXT, error TEXT, worker_pid INTEGER, created_at REAL NOT NULL, started_at REAL, finished_at REAL);
CREATE TABLE plans (id TEXT PRIMARY KEY, model_id TEXT NOT NULL, request TEXT NOT NULL, plan TEXT NOT NULL,
  created_at REAL NOT NULL);
PRAGMA user_version=1;
"""


def test_a_data_directory_of_the_first_service_is_migrated(tmp_path):
    """Schema 1 (before Alembic) kept artifacts as files: they are verified and moved into the database."""
    d = tmp_path / "d"
    (d / "artifacts" / "ab").mkdir(parents=True)
    data = b"an old model"
    sha = hashlib.sha256(data).hexdigest()
    (d / "artifacts" / sha[:2]).mkdir(exist_ok=True)
    (d / "artifacts" / sha[:2] / f"{sha}.bin").write_bytes(data)
    conn = sqlite3.connect(d / "planshift.sqlite3")
    conn.executescript(LEGACY_SCHEMA)
    conn.execute("INSERT INTO models VALUES ('mdl_old','ready','{}','paper',0,NULL,'job_old',?,?,'{}',NULL,1,1)",
                 (sha, len(data)))
    conn.execute("INSERT INTO jobs VALUES ('job_old','mdl_old','succeeded',1,'done',NULL,NULL,1,1,1)")
    conn.commit()
    conn.close()
    s = st.Store(d).open()
    assert s.revision == "0002"
    assert s.get_model("mdl_old").state == "ready" and s.read_artifact(sha) == data
    assert s.get_job("job_old").runner == "local"
    s.close()


def test_disk_full_is_recognised_from_each_engine():
    assert db.is_disk_full(sqlite3.OperationalError("database or disk is full"))
    assert db.is_disk_full(OSError(28, "No space left on device"))
    assert not db.is_disk_full(sqlite3.OperationalError("database is locked"))


def test_strict_json_refuses_nan():
    with pytest.raises(ValueError):
        st.dumps({"x": float("inf")})
    assert st.finite_json({"a": (1.0, float("-inf"))}) == {"a": [1.0, None]}


def test_the_plan_rows_fast_json_is_what_strict_json_of_finite_json_wrote():
    """The plan row's and its response's JSON (orjson, service.jsontext.fast_dumps) reads back as
    ``dumps(finite_json(...))`` did: NaN and inf null, tuples and numpy values arrays and numbers,
    non-string keys strings, keys sorted."""
    import json

    import numpy as np

    from service import jsontext

    for obj in ({"b": [1.5, float("nan")], "a": (1, float("-inf"))},
                {"x": np.array([[1.0, np.nan], [2.0, 3.0]]), "n": np.float64(0.25), "k": np.int64(7)},
                {3: {"z": True, 1: None}, "s": "é"}):
        text = jsontext.fast_dumps(obj).decode()
        assert json.loads(text) == json.loads(st.dumps(st.finite_json(obj)))
        assert list(json.loads(text)) == sorted(json.loads(text))
