"""The HTML replay of a rollout, driven in a real headless Chromium (Debian's package), and served by the
real service with ``Accept: text/html``.

Chromium runs with playwright's Python driver against ``/usr/bin/chromium`` (no browser download):
the test loads the page offline, moves the step slider as a person would, and reads back what was
drawn — the hand circle's position, the objects' positions and the mode shown — and compares it with
the rollout's own data.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def model(paper_model):
    return paper_model  # the session's paper model (learn seed 0); the tests only read it


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not shutil.which("chromium"):
        pytest.fail("chromium is not installed: `apt-get install chromium` (make test and .ci/run do it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        yield b
        b.close()


def _open(browser, path, query=""):
    ctx = browser.new_context()
    ctx.route("**/*", lambda route: route.abort() if not route.request.url.startswith("file:") else route.continue_())
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("requestfailed", lambda r: errors.append(f"request to {r.url}"))
    page.goto(f"file://{path}{query}")
    return ctx, page, errors


def _drawn(page) -> dict:
    st = page.locator("#state")
    hand = page.locator("#hand")
    return {"step": int(st.get_attribute("data-step")),
            "hand": [float(hand.get_attribute("cx")), float(hand.get_attribute("cy"))],
            "objects": json.loads(st.get_attribute("data-objects")),
            "mode": page.locator("#mode").inner_text(),
            "arm_end": [float(v) for v in page.locator("#arm").get_attribute("points").split()[-1].split(",")]}


def _expected_mode(model, result, t):
    from planshift.figures.replay import _mode_text

    for k in range(t, -1, -1):
        m = result["mode_trajectory"][k]
        if m is not None:
            return _mode_text(model, m)
    return "-"


def test_replay_page_steps_and_draws_the_rollout(model, browser, tmp_path):
    from planshift import replay_html, rollout

    result = rollout(model, target={3: 1.9}, seed=0)
    assert result["success"]
    # the hand makes the planned contact: the box starts moving with the hand across the face where
    # via point 1 is (it used to clip the box's top corner on the way and push from there)
    first = next(t for t, m in enumerate(result["mode_trajectory"]) if m and len(m) > 1)
    via = result["plan"]["via_points"][0]
    lateral = np.array([-via["normal"][1], via["normal"][0]])
    hand_at = np.asarray(result["trajectory"][first - 1][:2])
    assert abs(float((hand_at - np.asarray(via["point"])) @ lateral)) < 0.03
    page_path = tmp_path / "replay.html"
    page_path.write_text(replay_html(model, result, title="Task 3"))
    ctx, page, errors = _open(browser, page_path)
    traj = np.asarray(result["trajectory"])
    n = len(traj)
    assert page.locator("#step").get_attribute("max") == str(n - 1)
    for t in (0, n // 3, 2 * n // 3, n - 1):
        page.locator("#step").fill(str(t))  # the slider, moved as a person moves it
        d = _drawn(page)
        assert d["step"] == t
        assert d["hand"] == pytest.approx(traj[t][:2].tolist(), abs=1e-9)
        assert d["objects"] == pytest.approx(traj[t][2:].tolist(), abs=1e-9)
        assert d["mode"] == _expected_mode(model, result, t)
        # the arm drawn from the joint angles ends at the hand
        assert d["arm_end"] == pytest.approx(traj[t][:2].tolist(), abs=2e-3)
    assert "object2" in d["mode"]  # by the end the disc is moving
    # via points and the target are drawn
    assert page.locator("path.via").count() == len(result["plan"]["via_points"])
    assert page.locator("path.target").count() == 1
    # play runs the steps forward by itself, pause stops it
    page.locator("#step").fill("0")
    page.locator("#play").click()
    page.wait_for_function("Number(document.getElementById('state').dataset.step) >= 5", timeout=20000)
    page.locator("#play").click()
    stopped = _drawn(page)["step"]
    page.wait_for_timeout(300)
    assert _drawn(page)["step"] == stopped and stopped >= 5
    assert page.locator("#play").inner_text() == "Play"
    assert errors == []
    ctx.close()
    # ?step=K opens the page there
    ctx, page, errors = _open(browser, page_path, f"?step={n // 2}")
    assert _drawn(page)["step"] == n // 2 and errors == []
    ctx.close()


@pytest.mark.slow
def test_the_service_serves_the_replay_as_html(browser, tmp_path, service_data_with_model):
    import httpx

    from service.testing import LiveServer

    data = tmp_path / "data"
    model_id = service_data_with_model(data)
    with LiveServer(data) as srv:
        body = {"target": {"2": 0.5}, "seed": 0}
        as_json = httpx.post(f"{srv.url}/v1/models/{model_id}/rollouts", json=body, timeout=300)
        assert as_json.status_code == 200 and as_json.headers["content-type"].startswith("application/json")
        as_html = httpx.post(f"{srv.url}/v1/models/{model_id}/rollouts", json=body, timeout=300,
                             headers={"Accept": "text/html,application/xhtml+xml;q=0.9,*/*;q=0.8"})
        assert as_html.status_code == 200 and as_html.headers["content-type"].startswith("text/html")
        bad = httpx.post(f"{srv.url}/v1/models/{model_id}/rollouts", json={"target": {"2": 9.0}},
                         headers={"Accept": "text/html"}, timeout=60)
        assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem+json")
    page_path = tmp_path / "served.html"
    page_path.write_text(as_html.text)
    traj = as_json.json()["trajectory"]
    ctx, page, errors = _open(browser, page_path)
    page.locator("#step").fill(str(len(traj) - 1))
    d = _drawn(page)
    assert d["hand"] == pytest.approx(traj[-1][:2], abs=1e-9) and d["objects"] == pytest.approx(traj[-1][2:], abs=1e-9)
    assert errors == []
    ctx.close()


def test_accept_negotiation():
    from service.routers.rollouts import wants_html

    assert wants_html("text/html")
    assert wants_html("text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8")
    assert not wants_html(None) and not wants_html("application/json") and not wants_html("*/*")
    assert not wants_html("application/json, text/html;q=0.5")
    assert not wants_html("text/html;q=0")
