"""The learning job itself (run by the in-process runner's spawned workers and by RQ work horses), and
the ``planshift worker`` entry point.

``learn_job`` receives JSON parameters, calls the library's public API and hands back the model's
bytes and its summary.  Nothing here is specific to HTTP.
"""
from __future__ import annotations

import logging.config
from collections.abc import Callable
from typing import Any

from service.store import finite_json


def learn_job(params: dict[str, Any], progress: Callable[[str, float], None]) -> tuple[bytes, dict[str, Any]]:
    from planshift import learn, load_scene

    scene = load_scene(params["scene"])
    budget = params.get("budget") or None
    progress("starting", 0.0)
    model = learn(scene, seed=int(params.get("seed", 0)), budget=budget, progress=progress)
    data = model.to_bytes()
    return data, {"summary": finite_json(model.summary())}


def main(*, metrics_port: int | None = None, burst: bool = False) -> None:
    """``planshift worker``: an RQ worker on PLANSHIFT_QUEUE_URL storing into PLANSHIFT_DATABASE_URL.

    Raises
    ------
    StartupError : the settings, the database or the queue cannot be used (one sentence).
    """
    from service import logs, metrics
    from service.core import StartupError
    from service.main import load_settings
    from service.queue import run_worker

    overrides = {"metrics_port": metrics_port} if metrics_port is not None else {}
    settings = load_settings(**overrides)
    logging.config.dictConfig(logs.config(settings.log_level, settings.log_format))
    metrics.get()
    try:
        run_worker(settings, burst=burst)
    except ValueError as exc:
        raise StartupError(str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - a database or queue that cannot be reached: one sentence
        from service import db

        if isinstance(exc, StartupError):
            raise
        orig = getattr(exc, "orig", None) or exc
        what = "the database" if "sqlalchemy" in type(exc).__module__ else "the queue"
        if db.is_disk_full(exc):
            raise StartupError("the database's storage is full") from None
        raise StartupError(f"{what} cannot be used ({type(orig).__name__}: {str(orig).strip().splitlines()[0] if str(orig).strip() else ''})") from None
