"""The service's store: durable, content-addressed artifacts and crash recovery (no HTTP here)."""
from __future__ import annotations

import hashlib
import sqlite3

import pytest

from service import store as st


@pytest.fixture()
def store(tmp_path):
    s = st.Store(tmp_path / "data").open()
    yield s
    s.close()


def _learning(store, seed=0):
    return store.create_learning(scene={"name": "x", "arm": {"links": [1.0, 1.0]}, "objects": []},
                                 scene_name="x", seed=seed, budget={"babble_steps": 10})


def test_sqlite_is_wal_with_full_sync(store):
    assert store.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert store.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_artifact_is_content_addressed_and_verified(store):
    data = b"model bytes" * 1000
    sha = store.put_artifact(data)
    assert sha == hashlib.sha256(data).hexdigest()
    path = store.artifact_path(sha)
    assert path.read_bytes() == data and path.parent.name == sha[:2]
    assert store.put_artifact(data) == sha  # same content, same file
    assert store.read_artifact(sha) == data
    assert list(store.tmp_dir.iterdir()) == []


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete"])
def test_damaged_artifact_is_never_served(store, damage):
    data = bytes(range(256)) * 64
    sha = store.put_artifact(data)
    path = store.artifact_path(sha)
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        path.write_bytes(b"\xff" + data[1:])
    else:
        path.unlink()
    with pytest.raises(st.ArtifactCorruptError):
        store.read_artifact(sha)


def test_job_lifecycle_commits_row_only_after_artifact(store):
    model, job = _learning(store)
    assert (model.state, job.state) == ("learning", "queued")
    store.job_started(job.id, 1234)
    store.job_progress(job.id, "babble", 0.25)
    assert store.get_job(job.id).progress == 0.25
    with pytest.raises(st.ArtifactCorruptError):  # no file, no row
        store.job_succeeded(job.id, sha256="0" * 64, size=1, summary={})
    assert store.get_job(job.id).state == "running"
    sha = store.put_artifact(b"abc")
    store.job_succeeded(job.id, sha256=sha, size=3, summary={"groups": [[0, 1]], "nan": float("nan")})
    m = store.get_model(model.id)
    assert (m.state, m.sha256, m.summary) == ("ready", sha, {"groups": [[0, 1]], "nan": None})
    assert store.get_job(job.id).state == "succeeded"
    assert store.job_finished_badly(job.id, state="cancelled", error=None) is False


def test_restart_marks_active_jobs_interrupted_and_cleans_up(tmp_path):
    s = st.Store(tmp_path / "d").open()
    m1, j1 = _learning(s)
    m2, j2 = _learning(s, seed=1)
    s.job_started(j2.id, 99)
    m3, j3 = _learning(s, seed=2)
    sha = s.put_artifact(b"kept")
    s.job_started(j3.id, 98)
    s.job_succeeded(j3.id, sha256=sha, size=4, summary={})
    orphan = s.put_artifact(b"written, but the row never committed")
    (s.tmp_dir / "half-written.tmp").write_bytes(b"partial")
    s.close()

    s = st.Store(tmp_path / "d").open()
    assert s.recovered == {"interrupted_jobs": 2, "temp_files": 1, "orphan_artifacts": 1}
    for j, m in ((j1, m1), (j2, m2)):
        assert (s.get_job(j.id).state, s.get_job(j.id).error) == ("failed", "interrupted")
        assert s.get_model(m.id).state == "failed"
    assert s.get_model(m3.id).state == "ready" and s.read_artifact(sha) == b"kept"
    assert not s.artifact_path(orphan).exists()
    assert list(s.tmp_dir.iterdir()) == []
    s.close()


def test_delete_keeps_shared_artifact(store):
    sha = store.put_artifact(b"same bytes")
    ids = []
    for seed in (0, 1):
        m, j = _learning(store, seed)
        store.job_started(j.id, None)
        store.job_succeeded(j.id, sha256=sha, size=10, summary={})
        ids.append(m.id)
    store.create_plan(model_id=ids[0], request={"target": {"3": 1.9}}, plan={"feasible": True})
    store.delete_model(ids[0])
    assert store.artifact_path(sha).exists()
    assert store.snapshot()["tables"]["plans"] == []
    store.delete_model(ids[1])
    assert not store.artifact_path(sha).exists()
    with pytest.raises(st.NotFoundError):
        store.delete_model(ids[1])


def test_learning_model_cannot_be_deleted(store):
    m, _ = _learning(store)
    with pytest.raises(st.ConflictError):
        store.delete_model(m.id)


def test_store_refuses_unknown_schema_version(tmp_path):
    d = tmp_path / "d"
    st.Store(d).open().close()
    conn = sqlite3.connect(d / "planshift.sqlite3")
    conn.execute("PRAGMA user_version=99")
    conn.close()
    with pytest.raises(st.StoreError, match="schema version 99"):
        st.Store(d).open()


def test_strict_json_refuses_nan():
    with pytest.raises(ValueError):
        st.dumps({"x": float("inf")})
    assert st.finite_json({"a": (1.0, float("-inf"))}) == {"a": [1.0, None]}
