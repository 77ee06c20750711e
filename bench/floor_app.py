"""The floor of ``bench/service_load.py``: a minimal FastAPI app with one POST route, under the service's uvicorn.

    python bench/floor_app.py --port 8123

The route has the service's plan path (``POST /v1/models/{model_id}/plans``) and request body
(observation, joints, target: a pydantic model) and answers 201 with a small JSON document, doing no
work.  uvicorn runs it with the settings ``service.main.serve`` uses (the header-deadline h11
protocol, keep-alive, no access log, no server header), so what the service costs beyond this is
its own: the library's plan, storing the plan row, the middleware and the problem handlers.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fastapi import FastAPI  # noqa: E402
from pydantic import BaseModel  # noqa: E402


class PlanRequest(BaseModel):
    observation: list[float]
    joints: list[float]
    target: dict[str, float]


app = FastAPI()


@app.post("/v1/models/{model_id}/plans", status_code=201)
async def create_plan(model_id: str, body: PlanRequest) -> dict:
    # async, like the service's route (which plans on the event loop when nothing has to wait): a
    # sync one goes through the thread pool, and that hop made this floor ~20 % slower (1 client)
    return {"id": "pln_floor", "model_id": model_id, "feasible": True, "n": len(body.observation)}


def main() -> None:
    import uvicorn

    from service import logs
    from service.http import protocol_class
    from service.settings import Settings

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, required=True)
    a = p.parse_args()
    s = Settings()
    log_config = logs.config("WARNING", s.log_format)
    uvicorn.run(app, host=a.host, port=a.port, log_config=log_config, access_log=False,
                timeout_graceful_shutdown=10, server_header=False, timeout_keep_alive=s.keep_alive_s,
                http=protocol_class(s.header_timeout_s))


if __name__ == "__main__":
    main()
