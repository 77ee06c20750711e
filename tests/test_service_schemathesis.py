"""schemathesis against the live OpenAPI schema of a real uvicorn process, with every check.

``st run http://127.0.0.1:PORT/openapi.json`` with a config file in which every check is enabled (the
default of schemathesis 4: the same set as ``--checks all``, which is not passed because a CLI flag
would override the per-operation exceptions below), the API key configured (so that
``ignored_auth`` is exercised), a ready model learned first (so that plans, steps, rollouts and
figures are reached with a real id, not only 404s), and these exceptions, each for a reason:

* ``use_after_free`` is off for ``/v1/jobs/{job_id}`` only: the issue specifies ``DELETE /v1/jobs/{id}``
  as *cancel*, and a cancelled job must stay readable (state ``cancelled``) so that a client polling
  it learns the outcome.  Models, which DELETE does remove, keep the check (and
  test_service_e2e checks 404 after delete).
* ``positive_data_acceptance`` is off for ``POST /v1/models`` only: a scene has cross-field rules that
  JSON Schema cannot state (one joint-limit pair and one posture angle per link, the observation
  permutation a permutation of 0..n-1, unique object names), so a schema-valid scene can rightly be
  refused with 422.  The negative side (``negative_data_rejection``) stays on.
* ``max_response_time`` is not set (learning runs in the background; the checks here are about
  correctness, latency is bench/service_load.py's job).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.testing import LiveServer

pytestmark = pytest.mark.slow

API_KEY = "schemathesis-key"


def _st() -> list[str]:
    exe = Path(sys.executable).parent / "st"
    if exe.exists():
        return [str(exe)]
    if shutil.which("st"):
        return ["st"]
    # a declared test dependency (pyproject [test]): missing means a broken set-up, not a skip
    pytest.fail("schemathesis is not installed: run the README's test command (make test)")


CONFIG = """
headers = {{ Authorization = "Bearer {key}" }}
seed = 7
workers = 1
request-timeout = 120

[generation]
max-examples = {examples}
database = "none"

[checks]
enabled = true

[[operations]]
include-path = "/v1/jobs/{{job_id}}"
checks.use_after_free.enabled = false

[[operations]]
include-path = "/v1/models"
include-method = "POST"
checks.positive_data_acceptance.enabled = false

[[operations]]
include-path-regex = "^/v1/models/\\\\{{model_id\\\\}}/(plans|rollouts|figures/\\\\{{name\\\\}})$"
parameters = {{ model_id = "{model_id}" }}
"""


def test_schemathesis_finds_no_failure(tmp_path, service_data_with_model):
    env = {
        "PLANSHIFT_API_KEY": API_KEY,
        "PLANSHIFT_MAX_CONCURRENT_JOBS": "1",
        "PLANSHIFT_MAX_QUEUED_JOBS": "1",
        "PLANSHIFT_MAX_BABBLE_STEPS": "3000",
        "PLANSHIFT_MAX_EXPLORE_STEPS": "200",
        "PLANSHIFT_MAX_ROLLOUT_STEPS": "60",
        "PLANSHIFT_LOG_LEVEL": "WARNING",
    }
    model_id = service_data_with_model(tmp_path / "data")  # a copy of the one learned once per run
    with LiveServer(tmp_path / "data", env=env) as srv:
        config = tmp_path / "schemathesis.toml"
        config.write_text(CONFIG.format(key=API_KEY, examples=15, model_id=model_id))
        cmd = [*_st(), "--config-file", str(config), "run", f"{srv.url}/openapi.json", "--no-color"]
        proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=420)
        out = proc.stdout + proc.stderr
        log_tail = srv.log_tail(40)
    assert proc.returncode == 0, out[-12000:] + "\n--- server log ---\n" + log_tail
    assert "No issues found" in out or " passed" in out, out[-3000:]
