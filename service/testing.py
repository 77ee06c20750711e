"""Run the real service in a subprocess on a free loopback port (tests, benchmarks, smoke checks).

    with LiveServer(data_dir, env={"PLANSHIFT_API_KEY": "k"}) as srv:
        httpx.get(srv.url + "/healthz")

The server is ``python -m service`` under uvicorn — the same code path as ``planshift serve`` and
the container — never an in-process test client.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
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
