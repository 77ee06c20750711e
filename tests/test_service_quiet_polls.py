"""The service's log is about what happened, not about being asked (issue 15): polling a job logs
nothing at INFO; the job's state changes do."""
from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_polling_a_job_is_not_logged_at_info(tmp_path):
    from service.testing import LiveServer, learn_over_http

    budget = {"babble_steps": 300, "explore2_steps": 0, "explore3_steps": 0}
    with LiveServer(tmp_path / "data") as srv:
        _, seen = learn_over_http(srv.url, body={"scene": "paper", "seed": 0, "budget": budget})
        log = srv.log_tail(100000)
    assert len(seen) >= 2  # polled more than once
    lines = [json.loads(ln) for ln in log.splitlines() if ln.startswith("{")]
    polls = [ln for ln in lines if ln.get("msg") == "request" and ln.get("route") == "/v1/jobs/{job_id}"]
    assert polls == [], f"{len(polls)} poll lines at INFO"
    msgs = [ln["msg"] for ln in lines]
    assert "job started" in msgs and "job succeeded" in msgs
    posts = [ln for ln in lines if ln.get("msg") == "request" and ln.get("method") == "POST"]
    assert posts, "a request that changes something is still logged"
