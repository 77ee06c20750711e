"""Run the real thing for tests, benchmarks and smoke checks: the service, its workers, PostgreSQL and Redis.

    with LiveServer(data_dir, env={"PLANSHIFT_API_KEY": "k"}) as srv:
        httpx.get(srv.url + "/healthz")

The server is ``python -m service`` under uvicorn — the same code path as ``planshift serve`` and
the container — never an in-process test client; a worker is ``planshift worker``.
:class:`PostgresServer` and :class:`RedisServer` start the Debian packages' binaries on a free
loopback port with a temporary data directory (``initdb`` + ``pg_ctl``, as the ``postgres`` user
when run as root; ``redis-server --save ''``) and remove it when stopped.
"""
from __future__ import annotations

import glob
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


class LiveServer:
    def __init__(self, data_dir: str | os.PathLike[str], *, env: dict[str, str] | None = None,
                 port: int | None = None, startup_timeout: float = 60.0) -> None:
        self.data_dir = Path(data_dir)
        self.extra_env = dict(env or {})
        self.port = port or free_port()
        self.startup_timeout = startup_timeout
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = self.data_dir.parent / f"{self.data_dir.name}.server-{self.port}.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def store_target(self) -> str:
        """What :func:`service.store.snapshot_of` reads: the database URL, or the SQLite data directory."""
        return self.extra_env.get("PLANSHIFT_DATABASE_URL") or str(self.data_dir)

    def start(self) -> "LiveServer":
        self.data_dir.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "PLANSHIFT_DATA_DIR": str(self.data_dir), **self.extra_env}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port)],
            env=env, cwd=str(ROOT), stdout=self._log, stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited with {self.proc.returncode} on start:\n{self.log_tail()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"the service did not answer /healthz within {self.startup_timeout} s:\n{self.log_tail()}")

    def stop(self, *, kill: bool = False, timeout: float = 20.0) -> int | None:
        """SIGTERM (graceful) or SIGKILL; waits for the process and returns its exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        code = self.proc.returncode
        self.proc = None
        self._log.close()
        return code

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def log_tail(self, n: int = 60) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=kwargs.pop("timeout", 60.0), **kwargs)

    def __enter__(self) -> "LiveServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class LiveWorker:
    """``planshift worker`` in a subprocess (needs PLANSHIFT_DATABASE_URL and PLANSHIFT_QUEUE_URL in ``env``)."""

    def __init__(self, log_dir: str | os.PathLike[str], *, env: dict[str, str], name: str = "worker") -> None:
        self.env = dict(env)
        self.log_path = Path(log_dir) / f"{name}.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> "LiveWorker":
        env = {**os.environ, **self.env}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "planshift", "worker"], env=env, cwd=str(ROOT),
                                     stdout=self._log, stderr=subprocess.STDOUT)
        from redis import Redis
        from rq import Worker

        deadline = time.monotonic() + 60
        with Redis.from_url(self.env["PLANSHIFT_QUEUE_URL"]) as redis:
            while not any(w.pid == self.proc.pid for w in Worker.all(connection=redis)):  # registered with RQ
                self._check_start(deadline)
        return self

    def _check_start(self, deadline: float) -> None:
        assert self.proc is not None
        if self.proc.poll() is not None:
            raise RuntimeError(f"the worker exited with {self.proc.returncode}:\n{self.log_tail()}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the worker did not register with RQ in 60 s:\n{self.log_tail()}")
        time.sleep(0.1)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def stop(self, *, kill: bool = False, timeout: float = 30.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        code = self.proc.returncode
        self.proc = None
        self._log.close()
        return code

    def log_tail(self, n: int = 60) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def __enter__(self) -> "LiveWorker":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ----------------------------------------------------------------------------- PostgreSQL and Redis
def _pg_bindir() -> Path:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    if initdb:
        return Path(initdb).resolve().parent
    raise RuntimeError("PostgreSQL is not installed (apt-get install postgresql; .ci/run does it)")


class PostgresServer:
    """A throw-away PostgreSQL cluster on 127.0.0.1 (fsync off: these are tests, not durability checks)."""

    def __init__(self) -> None:
        self.port = free_port()
        self.dir = Path(tempfile.mkdtemp(prefix="planshift-pg-"))
        self.bindir = _pg_bindir()
        self.user: str | None = "postgres" if os.geteuid() == 0 else None
        if self.user:
            pw = pwd.getpwnam(self.user)  # initdb refuses to run as root
            os.chown(self.dir, pw.pw_uid, pw.pw_gid)
        self.started = False

    def _run(self, *args: str) -> None:
        proc = subprocess.run([str(self.bindir / args[0]), *args[1:]], user=self.user, capture_output=True,
                              text=True, timeout=120, cwd=str(self.dir))
        if proc.returncode != 0:
            raise RuntimeError(f"{args[0]} failed ({proc.returncode}): {proc.stderr[-2000:]}{self.log_tail()}")

    def start(self) -> "PostgresServer":
        data = self.dir / "data"
        self._run("initdb", "-D", str(data), "-A", "trust", "-U", "planshift", "-E", "UTF8", "--no-sync")
        opts = (f"-h 127.0.0.1 -p {self.port} -k {self.dir} -c fsync=off -c synchronous_commit=off"
                " -c full_page_writes=off -c max_connections=200")
        self._run("pg_ctl", "-D", str(data), "-l", str(self.dir / "server.log"), "-o", opts, "-w", "-t", "60", "start")
        self.started = True
        return self

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://planshift@127.0.0.1:{self.port}/{database}"

    def new_database(self, prefix: str = "t") -> str:
        """A fresh empty database; returns its URL."""
        import psycopg

        name = f"{prefix}_{os.urandom(5).hex()}"
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def log_tail(self, n: int = 30) -> str:
        try:
            return "\n" + "\n".join((self.dir / "server.log").read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def stop(self) -> None:
        if self.started:
            try:
                self._run("pg_ctl", "-D", str(self.dir / "data"), "-m", "immediate", "-w", "stop")
            finally:
                self.started = False
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> "PostgresServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class RedisServer:
    """A throw-away redis-server on 127.0.0.1 with persistence off."""

    def __init__(self) -> None:
        self.port = free_port()
        self.dir = Path(tempfile.mkdtemp(prefix="planshift-redis-"))
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> "RedisServer":
        exe = shutil.which("redis-server")
        if exe is None:
            raise RuntimeError("redis-server is not installed (apt-get install redis-server; .ci/run does it)")
        self._log = open(self.dir / "redis.log", "ab")
        self.proc = subprocess.Popen([exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no", "--dir", str(self.dir)],
                                     stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while True:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1) as s:
                    s.sendall(b"PING\r\n")
                    if s.recv(16).startswith(b"+PONG"):
                        return self
            except OSError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("redis-server did not start: " + (self.dir / "redis.log").read_text(errors="replace"))
            time.sleep(0.05)

    def url(self, db: int = 0) -> str:
        return f"redis://127.0.0.1:{self.port}/{db}"

    def flush(self) -> None:
        from redis import Redis

        with Redis.from_url(self.url()) as r:
            r.flushall()

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self.proc = None
            self._log.close()
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> "RedisServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ----------------------------------------------------------------------------- a learned model, once per process
_LEARNED: list[tuple[Path, str]] = []  # (stopped data dir, ready model id)


def learn_over_http(url: str, *, headers: dict[str, str] | None = None, body: dict[str, Any] | None = None,
                    timeout: float = 600.0) -> tuple[str, list[dict[str, Any]]]:
    """POST /v1/models and poll the job until it succeeds; returns the model id and every job state seen."""
    body = body or {"scene": "paper", "seed": 0}
    with httpx.Client(base_url=url, headers=headers or {}, timeout=60) as c:
        r = c.post("/v1/models", json=body)
        if r.status_code != 202:
            raise RuntimeError(f"POST /v1/models -> {r.status_code}: {r.text}")
        started = r.json()
        seen: list[dict[str, Any]] = []
        deadline = time.monotonic() + timeout
        while True:
            job = c.get(f"/v1/jobs/{started['job_id']}").json()
            seen.append(job)
            if job["state"] == "succeeded":
                return started["model_id"], seen
            if job["state"] in ("failed", "cancelled"):
                raise RuntimeError(f"learning {job['state']}: {job.get('error')}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"learning did not finish in {timeout} s: {job}")
            time.sleep(0.25)


def remember_learned(data_dir: str | os.PathLike[str], model_id: str) -> None:
    """Offer a *stopped* server's data directory holding a ready paper/seed-0 model to later callers."""
    _LEARNED.append((Path(data_dir), model_id))


def learned_data_dir(dest: str | os.PathLike[str]) -> str:
    """Fill ``dest`` with a data directory holding a ready paper/seed-0 model; return the model id.

    Copies one that an earlier test learned (see :func:`remember_learned`) or learns one now through
    a real server.  Learning takes ~20 s; copying the files of a stopped store is instant.
    """
    import shutil

    dest = Path(dest)
    for src, model_id in reversed(_LEARNED):
        if src.is_dir():
            shutil.copytree(src, dest)
            return model_id
    with LiveServer(dest) as srv:
        model_id, _ = learn_over_http(srv.url)
    remember_learned(dest, model_id)
    return model_id
