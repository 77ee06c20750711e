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


def test_a_log_line_is_one_json_object_whatever_its_extra_fields():
    """The JSON formatter (orjson on the request path) writes every record as one JSON line: numpy
    values as numbers, NaN as null, a non-string key as its text, an unknown object as its str(),
    and an integer beyond 64 bits (which orjson refuses) by the stdlib's encoder, never an error."""
    import logging

    import numpy as np

    from service.logs import JsonFormatter

    fmt = JsonFormatter()
    rec = logging.LogRecord("planshift.access", logging.INFO, __file__, 1, "request %s", ("x",), None)
    rec.__dict__.update({"status": np.int64(201), "ms": np.float64(1.5), "bad": float("nan"), "by_key": {3: "a"},
                         "thing": object()})
    line = fmt.format(rec)
    assert "\n" not in line
    out = json.loads(line)
    assert out["msg"] == "request x" and out["level"] == "info" and out["logger"] == "planshift.access"
    assert out["status"] == 201 and out["ms"] == 1.5 and out["bad"] is None and out["by_key"] == {"3": "a"}
    assert out["thing"].startswith("<object object")
    assert "exc" not in out and "args" not in out and "levelno" not in out  # the record's own fields are not extras
    rec.__dict__["huge"] = 2 ** 70
    assert json.loads(fmt.format(rec))["huge"] == 2 ** 70
