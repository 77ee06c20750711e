"""The local job runner: real spawned worker processes running small real job functions."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from service.jobs import JobSpec, LocalProcessRunner, QueueFullError

HERE = __name__  # the spawned worker imports this module by this name


# ----------------------------------------------------------------------------- job functions (run in the worker)
def ok_job(params, progress):
    progress("half", 0.5)
    return f"artifact-{params['n']}".encode(), {"summary": {"n": params["n"]}}


def sleep_job(params, progress):
    Path(params["pidfile"]).write_text(str(os.getpid()))
    k = 0
    while True:
        progress("sleeping", min(0.99, k / 1000))
        time.sleep(0.05)
        k += 1


def refuse_job(params, progress):
    from planshift.errors import InvalidInputError

    raise InvalidInputError("budget.babble_steps must be positive")


def crash_job(params, progress):
    os._exit(7)


def bug_job(params, progress):
    raise KeyError("oops")


# ----------------------------------------------------------------------------- helpers
class Recorder:
    def __init__(self):
        self.events = []
        self.cond = threading.Condition()

    def _add(self, *e):
        with self.cond:
            self.events.append(e)
            self.cond.notify_all()

    def on_started(self, job_id, pid):
        self._add("started", job_id, pid)

    def on_progress(self, job_id, stage, fraction):
        self._add("progress", job_id, stage, fraction)

    def on_succeeded(self, job_id, artifact, meta):
        self._add("succeeded", job_id, artifact, meta)

    def on_failed(self, job_id, error):
        self._add("failed", job_id, error)

    def on_cancelled(self, job_id):
        self._add("cancelled", job_id)

    def wait_for(self, kind, job_id, timeout=60):
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for e in self.events:
                    if e[0] == kind and e[1] == job_id:
                        return e
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {kind} event for {job_id}: {self.events}")
                self.cond.wait(left)


def wait_pidfile(path, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_text():
            return int(path.read_text())
        time.sleep(0.05)
    raise AssertionError(f"{path} never written")


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture()
def runner_factory():
    made = []

    def make(**kw):
        rec = Recorder()
        r = LocalProcessRunner(rec, **kw)
        made.append(r)
        return r, rec

    yield make
    for r in made:
        r.shutdown()


# ----------------------------------------------------------------------------- tests
def test_result_and_progress_come_back(runner_factory):
    runner, rec = runner_factory()
    runner.submit(JobSpec("j1", f"{HERE}:ok_job", {"n": 3}))
    _, _, artifact, meta = rec.wait_for("succeeded", "j1")
    assert artifact == b"artifact-3" and meta == {"summary": {"n": 3}}
    assert rec.wait_for("progress", "j1")[2:] == ("half", 0.5)
    assert runner.stats().running == 0


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("refuse_job", "budget.babble_steps must be positive"),
        ("crash_job", "exited unexpectedly (exit code 7)"),
        ("bug_job", "internal error in the learning worker (KeyError"),
        ("no_such_function", "internal error in the learning worker (AttributeError"),
    ],
)
def test_failures_become_one_sentence(runner_factory, target, expected):
    runner, rec = runner_factory()
    runner.submit(JobSpec("j", f"{HERE}:{target}", {}))
    error = rec.wait_for("failed", "j")[2]
    assert expected in error and "Traceback" not in error


def test_bounded_concurrency_queue_and_real_cancel(runner_factory, tmp_path):
    runner, rec = runner_factory(max_running=1, max_queued=1)
    pid_a, pid_b = tmp_path / "a.pid", tmp_path / "b.pid"
    runner.submit(JobSpec("a", f"{HERE}:sleep_job", {"pidfile": str(pid_a)}))
    runner.submit(JobSpec("b", f"{HERE}:sleep_job", {"pidfile": str(pid_b)}))
    with pytest.raises(QueueFullError):
        runner.submit(JobSpec("c", f"{HERE}:ok_job", {"n": 0}))
    assert (runner.stats().running, runner.stats().queued, runner.stats().full) == (1, 1, True)
    pa = wait_pidfile(pid_a)
    assert not pid_b.exists()  # b waits for a's slot
    assert runner.cancel("a") is True
    assert not alive(pa)  # really stopped when cancel returns
    rec.wait_for("cancelled", "a")
    pb = wait_pidfile(pid_b)  # b got the slot
    assert runner.cancel("b") is True and not alive(pb)
    assert runner.cancel("b") is False
    assert runner.stats().running == 0


def test_cancel_queued_job_never_starts(runner_factory, tmp_path):
    runner, rec = runner_factory(max_running=1, max_queued=2)
    runner.submit(JobSpec("a", f"{HERE}:sleep_job", {"pidfile": str(tmp_path / "a")}))
    runner.submit(JobSpec("b", f"{HERE}:ok_job", {"n": 1}))
    assert runner.cancel("b") is True
    rec.wait_for("cancelled", "b")
    runner.cancel("a")
    time.sleep(0.5)
    assert not any(e[0] == "started" and e[1] == "b" for e in rec.events)


def test_timeout_stops_the_worker(runner_factory, tmp_path):
    # room for the spawned interpreter to start on a loaded machine (at 1.5 s it sometimes had not)
    runner, rec = runner_factory(timeout_s=6.0)
    runner.submit(JobSpec("t", f"{HERE}:sleep_job", {"pidfile": str(tmp_path / "t")}))
    pid = wait_pidfile(tmp_path / "t")
    assert "timeout" in rec.wait_for("failed", "t", timeout=30)[2]
    assert not alive(pid)


def test_spawned_worker_does_not_inherit_listening_socket(runner_factory, tmp_path):
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    port = listener.getsockname()[1]
    runner, _ = runner_factory()
    runner.submit(JobSpec("s", f"{HERE}:sleep_job", {"pidfile": str(tmp_path / "s")}))
    wait_pidfile(tmp_path / "s")
    listener.close()
    again = socket.socket()
    again.bind(("127.0.0.1", port))  # would fail with EADDRINUSE had the worker inherited it
    again.close()


def test_worker_dies_with_a_killed_parent(tmp_path):
    pidfile = tmp_path / "w.pid"
    script = textwrap.dedent(f"""
        import sys, time
        sys.path[:0] = {sys.path!r}
        from service.jobs import JobSpec, LocalProcessRunner
        import {HERE}
        r = LocalProcessRunner({HERE}.Recorder())
        r.submit(JobSpec("x", "{HERE}:sleep_job", {{"pidfile": {str(pidfile)!r}}}))
        time.sleep(120)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script])
    try:
        worker = wait_pidfile(pidfile)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(worker)
    finally:
        parent.kill()
