"""The service's defects found by testing it as an attacker and as an operator would, each against a real
uvicorn process (issue 14): every test here failed before its fix (see the issue's report).

* two servers on one SQLite data directory;
* /readyz's reason without internals; a full disk (a real, small tmpfs) reported as such;
* no trailing-slash redirect reflecting ``Host``; 401 before routing, method and body;
* an unauthenticated body is never read;
* deadlines for silent connections, half-sent heads and half-sent bodies;
* start-up on an unusable data directory: one line, exit 2;
* ``"seed": 1.0`` is the integer 1, as the schema says.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from service.testing import ROOT, LiveServer, free_port
from conftest import LONGEST_BUDGET

API_KEY = "defect-key"


def problem(r: httpx.Response, status: int, slug: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["detail"].endswith(".") and "Traceback" not in r.text
    if slug:
        assert body["type"] == f"urn:planshift:problem:{slug}", body
    return body


def raw(port: int, data: bytes, *, timeout: float = 10.0) -> bytes:
    """Send ``data`` on a fresh connection and read until the server closes it (or ``timeout`` passes)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        if data:
            s.sendall(data)
        out = b""
        while True:
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                raise AssertionError(f"the server kept the connection open for {timeout} s; got {out[:200]!r}")
            if not chunk:
                return out
            out += chunk


def run_service(data_dir: Path, *extra: str, env: dict | None = None) -> subprocess.CompletedProcess:
    e = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "service", "--port", str(free_port()), "--data-dir", str(data_dir),
                           *extra], env=e, cwd=str(ROOT), capture_output=True, text=True, timeout=120)


def assert_one_line_exit_2(proc: subprocess.CompletedProcess, *words: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("planshift: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@contextmanager
def tmpfs(path: Path, size: str):
    """A small real file system (tmpfs) mounted at ``path`` (needs root, as CI has)."""
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.fail("this test mounts a small tmpfs and needs root (CI runs as root)")
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(path)], check=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


# ----------------------------------------------------------------------------- one data directory, one server
def test_second_server_on_a_data_directory_is_refused_and_the_first_keeps_its_job(tmp_path):
    with LiveServer(tmp_path / "data") as first, first.client() as c:
        started = c.post("/v1/models", json={"scene": "paper", "seed": 3, "budget": LONGEST_BUDGET}).json()
        proc = run_service(tmp_path / "data")
        assert_one_line_exit_2(proc, "another planshift service", f"pid {first.pid}")
        job = c.get(f"/v1/jobs/{started['job_id']}").json()
        assert job["state"] in ("queued", "running") and job["error"] is None  # not 'interrupted'
        assert c.delete(f"/v1/jobs/{started['job_id']}").json()["state"] == "cancelled"
    # the lock goes with its process: the directory can be served again
    with LiveServer(tmp_path / "data") as again, again.client() as c:
        assert c.get(f"/v1/jobs/{started['job_id']}").json()["state"] == "cancelled"


# ----------------------------------------------------------------------------- start-up refusals
def test_data_directory_that_is_a_file_is_one_line_and_exit_2(tmp_path):
    f = tmp_path / "not-a-dir"
    f.write_text("x")
    assert_one_line_exit_2(run_service(f), "not a directory")


def test_read_only_data_directory_is_one_line_and_exit_2(tmp_path):
    with tmpfs(tmp_path / "ro", "4m") as d:
        subprocess.run(["mount", "-o", "remount,ro", str(d)], check=True)
        assert_one_line_exit_2(run_service(d / "data"), "not usable", "Read-only file system")


def test_unreachable_database_and_bad_settings_are_one_line_and_exit_2(tmp_path):
    url = f"postgresql://nobody@127.0.0.1:{free_port()}/none"
    assert_one_line_exit_2(run_service(tmp_path / "d", env={"PLANSHIFT_DATABASE_URL": url}), "database")
    assert_one_line_exit_2(run_service(tmp_path / "d", env={"PLANSHIFT_MAX_JOINTS": "x"}), "PLANSHIFT_MAX_JOINTS")
    queue_on_sqlite = {"PLANSHIFT_QUEUE_URL": "redis://127.0.0.1:1/0"}
    assert_one_line_exit_2(run_service(tmp_path / "d", env=queue_on_sqlite), "PLANSHIFT_DATABASE_URL")


# ----------------------------------------------------------------------------- auth first
@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("keyed") / "data", env={"PLANSHIFT_API_KEY": API_KEY}) as srv:
        yield srv


def test_no_trailing_slash_redirect_and_401_before_routing(keyed):
    with keyed.client(follow_redirects=False) as c:
        r = c.get("/v1/models/", headers={"Host": "evil.example"})
        problem(r, 401, "unauthorized")
        assert "location" not in r.headers
        r = c.get("/v1/models/", headers={"Host": "evil.example", "Authorization": f"Bearer {API_KEY}"})
        problem(r, 404)  # no redirect for a client with the key either
        assert "location" not in r.headers and "evil.example" not in r.text
        r = c.put("/v1/models", json={})
        problem(r, 401, "unauthorized")
        assert "allow" not in r.headers  # the route table is not disclosed
        problem(c.post("/v1/models", content=b"{not json", headers={"content-type": "application/json"}), 401)
        problem(c.get("/v2/anything"), 401)
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200


def test_unauthenticated_body_is_not_read(keyed):
    """Only the head of a 900 kB upload is sent: the 401 comes back without the server waiting for the rest."""
    head = (b"POST /v1/models HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 900000\r\n\r\n" + b"{" + b" " * 99)
    out = raw(keyed.port, head, timeout=8.0)
    assert out.startswith(b"HTTP/1.1 401 "), out[:300]
    assert b"connection: close" in out.lower()


# ----------------------------------------------------------------------------- deadlines
@pytest.fixture(scope="module")
def strict_timeouts(tmp_path_factory):
    env = {"PLANSHIFT_HEADER_TIMEOUT_S": "1", "PLANSHIFT_BODY_TIMEOUT_S": "1", "PLANSHIFT_KEEP_ALIVE_S": "1"}
    with LiveServer(tmp_path_factory.mktemp("timeouts") / "data", env=env) as srv:
        yield srv


@pytest.mark.parametrize("sent", [
    b"",                                                  # silent from the start
    b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ",      # half a head
])
def test_incomplete_heads_are_closed(strict_timeouts, sent):
    assert raw(strict_timeouts.port, sent, timeout=10.0) == b""


def test_incomplete_body_gets_408_and_is_closed(strict_timeouts):
    head = b"POST /v1/models HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{"
    out = raw(strict_timeouts.port, head, timeout=10.0)
    assert out.startswith(b"HTTP/1.1 408 "), out[:300]
    assert b"did not arrive within 1 s" in out


def test_idle_keep_alive_connection_is_closed_after_a_response(strict_timeouts):
    out = raw(strict_timeouts.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", timeout=10.0)
    assert out.startswith(b"HTTP/1.1 200 ")


# ----------------------------------------------------------------------------- integers as decimals
def test_integral_decimals_are_integers(tmp_path):
    with LiveServer(tmp_path / "data") as srv, srv.client() as c:
        schema = c.get("/openapi.json").json()["components"]["schemas"]["ModelCreate"]["properties"]["seed"]
        assert schema["type"] == "integer"
        r = c.post("/v1/models", json={"scene": "paper", "seed": 1.0, "budget": {"babble_steps": 3000.0}})
        assert r.status_code == 202, r.text
        model = c.get(f"/v1/models/{r.json()['model_id']}").json()
        assert model["seed"] == 1 and model["budget"] == {"babble_steps": 3000}
        c.delete(f"/v1/jobs/{r.json()['job_id']}")
        problem(c.post("/v1/models", json={"scene": "paper", "seed": 1.5}), 422, "validation-error")
        problem(c.post("/v1/models", json={"scene": "paper", "seed": True}), 422, "validation-error")


# ----------------------------------------------------------------------------- a full disk
def _fill(d: Path, leave: int) -> Path:
    """Fill the file system of ``d`` until ``leave`` bytes are free (or as near as the fs lets us)."""
    filler = d / "filler"
    free = os.statvfs(d).f_bavail * os.statvfs(d).f_frsize
    with open(filler, "wb") as f:
        left = max(0, free - leave)
        block = b"\0" * (1 << 20)
        while left > 0:
            try:
                f.write(block[: min(left, len(block))])
            except OSError:
                break
            left -= min(left, len(block))
    return filler


@pytest.mark.slow
def test_full_disk_is_reported_by_readyz_requests_and_the_job(tmp_path):
    with tmpfs(tmp_path / "small", "48m") as mnt:
        data = mnt / "data"
        with LiveServer(data) as srv, srv.client() as c:
            started = c.post("/v1/models", json={"scene": "paper", "seed": 0}).json()
            deadline = time.monotonic() + 900  # a default learn; slow on a loaded 2-core machine
            while c.get(f"/v1/jobs/{started['job_id']}").json()["state"] == "queued":
                assert time.monotonic() < deadline
                time.sleep(0.2)
            filler = _fill(mnt, leave=96 * 1024)  # room for a row update, not for a 300 kB model

            r = c.get("/readyz")
            body = problem(r, 503, "not-ready")
            assert "full" in body["detail"]
            for internal in (str(data), str(mnt), str(srv.pid), "Errno", "Thread", "/"):
                assert internal not in body["detail"], body["detail"]

            r = c.post("/v1/models", json={"scene": "paper", "seed": 1})
            assert problem(r, 507, "storage-full")["detail"].startswith("The service's storage is full")

            while (job := c.get(f"/v1/jobs/{started['job_id']}").json())["state"] in ("queued", "running"):
                assert time.monotonic() < deadline, job
                time.sleep(0.5)
            assert job["state"] == "failed" and job["error"].startswith("storage full"), job
            model = c.get(f"/v1/models/{started['model_id']}").json()
            assert model["state"] == "failed" and model["checksum"] is None  # no half-written model

            filler.unlink()
            ready_by = time.monotonic() + 60
            while c.get("/readyz").status_code != 200:  # the 30 s memory of the last refused write
                assert time.monotonic() < ready_by
                time.sleep(1)
