"""The learning job, as run inside a spawned worker process (see :mod:`service.jobs`).

Receives JSON parameters, calls the library's public API and hands back the model's bytes and its
summary.  Nothing here is specific to HTTP.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from service.store import finite_json


def learn_job(params: dict[str, Any], progress: Callable[[str, float], None]) -> tuple[bytes, dict[str, Any]]:
    from planshift import learn
    from planshift import load_scene

    scene = load_scene(params["scene"])
    budget = params.get("budget") or None
    progress("starting", 0.0)
    model = learn(scene, seed=int(params.get("seed", 0)), budget=budget, progress=progress)
    data = model.to_bytes()
    return data, {"summary": finite_json(model.summary())}
