"""``planshift serve`` (the HTTP service, FastAPI under uvicorn) and ``planshift worker`` (an RQ worker for
the service's learning jobs); both are in service/, imported only when run.

The port and the address are checked before anything is created (the data directory, the
database): a bad port or one already in use is one sentence and exit status 2.
"""
from __future__ import annotations

import argparse
import errno
import socket
import sys

from planshift.errors import InvalidInputError


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a TCP port; ports run from 1 to 65535")
    return v


def check_bindable(host: str, port: int) -> None:
    """Bind (host, port) the way uvicorn will, and release it; InvalidInputError if that fails."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror:
        raise InvalidInputError(f"--host {host!r} is not an address of this machine or a resolvable name") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: TIME_WAIT is no conflict
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise InvalidInputError(f"port {port} on {host} is already in use; stop what listens there "
                                        "or choose another --port") from None
            if exc.errno == errno.EACCES:
                raise InvalidInputError(f"no permission to listen on port {port} (ports below 1024 need root)") from None
            raise InvalidInputError(f"cannot listen on {host}:{port}: {exc.strerror}") from None


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the HTTP service",
                       description="The planshift HTTP service (FastAPI under uvicorn): learning jobs, models, "
                                   "plans, closed-loop steps and rollouts.  OpenAPI at /openapi.json, docs at /docs.",
                       epilog="Settings are environment variables PLANSHIFT_* (see the README's service section).")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (0.0.0.0: every interface; keep 127.0.0.1 unless an API key is set)")
    p.add_argument("--port", type=_port, default=8000, help="TCP port to listen on, 1..65535")
    p.add_argument("--data-dir", default=None, metavar="DIR",
                   help="where models and jobs are stored (default: $PLANSHIFT_DATA_DIR or ./planshift-data)")
    p.set_defaults(func=_serve)

    w = sub.add_parser("worker", help="run a worker for the service's learning jobs (needs PLANSHIFT_QUEUE_URL)")
    w.add_argument("--metrics-port", type=int, default=None,
                   help="serve this worker's Prometheus metrics on this port (default: $PLANSHIFT_METRICS_PORT)")
    w.add_argument("--burst", action="store_true", help="work until the queue is empty, then exit")
    w.set_defaults(func=_worker)


def _refuse(exc: Exception) -> int:
    sys.stderr.write(f"planshift: {exc}\n")
    return 2


def _serve(args) -> int:
    check_bindable(args.host, args.port)
    from service.core import StartupError
    from service.main import serve

    try:
        serve(args.host, args.port, args.data_dir)
    except StartupError as exc:
        return _refuse(exc)
    return 0


def _worker(args) -> int:
    from service.core import StartupError
    from service.worker import main as worker_main

    try:
        worker_main(metrics_port=args.metrics_port, burst=args.burst)
    except StartupError as exc:
        return _refuse(exc)
    return 0
