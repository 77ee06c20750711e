"""What a newcomer meets at the command line (issue 15): help, --version, one-sentence exit-2 errors,
learning from a babbling log, progress on stderr.

Every command runs as a real process (``python -m planshift``), as a user would run it.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np
import pytest


def cli(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "planshift", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


class _Done:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


@pytest.fixture
def inproc(capfd):
    """Run the CLI in this process (no interpreter start-up per call); stdout and stderr as a process's."""
    from planshift.cli.main import main

    def run(*args):
        capfd.readouterr()
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:  # argparse's errors
            rc = exc.code
        out, err = capfd.readouterr()
        return _Done(rc, out, err)

    return run


def one_sentence(r) -> str:
    """The run failed with status 2 and exactly one line on stderr, no traceback; returns that line."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert lines[0].startswith("planshift: ")
    return lines[0]


@pytest.fixture(scope="module")
def model_file(paper_model_path):
    """The paper model (default budget, learn seed 0, shared with the session): hand, box and disc,
    so that chains of three are planned."""
    return paper_model_path


# -- help ---------------------------------------------------------------------------------------
def _all_parsers():
    from planshift.cli.main import build_parser

    todo = [("planshift", build_parser())]
    while todo:
        name, p = todo.pop()
        yield name, p
        for a in p._actions:
            if a.__class__.__name__ == "_SubParsersAction":
                todo += [(f"{name} {k}", sp) for k, sp in a.choices.items()]


def test_every_option_has_help_and_shows_its_default():
    for name, p in _all_parsers():
        text = p.format_help()
        for a in p._actions:
            if not a.option_strings or a.help == "==SUPPRESS==":
                continue
            assert a.help, f"{name} {a.option_strings} has no help text"
            if a.default not in (None, False) and not isinstance(a.default, bool) and a.default != "==SUPPRESS==":
                assert f"default: {a.default}" in " ".join(text.split()), f"{name} {a.option_strings}: default not shown"


def test_help_names_the_budget_keys_and_what_indices_mean():
    from planshift.learning.protocol import Budget

    helps = {name: " ".join(p.format_help().split()) for name, p in _all_parsers()}
    for k, (lo, hi) in Budget.LIMITS.items():
        assert f"{k} (default {getattr(Budget(), k)}, {lo}..{hi})" in helps["planshift learn"]
    for cmd in ("plan", "run", "learn"):
        assert "planshift scene show" in helps[f"planshift {cmd}"] and "observation_labels" in helps[f"planshift {cmd}"]
    assert "g-dagger" in helps["planshift plan"]
    assert cli("plan", "--help").returncode == 0


def test_version():
    import planshift

    r = cli("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"planshift {planshift.__version__}"


# -- serve: checked before anything is created -------------------------------------------------------
@pytest.mark.parametrize("port", ["99999", "-1", "0", "http"])
def test_serve_bad_port(tmp_path, port):
    line = one_sentence(cli("serve", "--port", port, cwd=tmp_path))
    assert "--port" in line
    assert not (tmp_path / "planshift-data").exists()


def test_serve_port_in_use(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = one_sentence(cli("serve", "--host", "127.0.0.1", "--port", port, cwd=tmp_path))
    assert f"port {port}" in line and "already in use" in line
    assert not (tmp_path / "planshift-data").exists()


# -- learn -------------------------------------------------------------------------------------
def test_budget_not_json_names_the_option(inproc):
    line = one_sentence(inproc("learn", "--budget", "babble_steps=300"))
    assert "--budget" in line and "JSON" in line


def test_budget_limits_agree_with_what_learning_needs(inproc):
    """The stated lower limit of babble_steps is the one that works: below it is refused with that
    range, at it learning finds the robot (100 and 200 steps used to pass the check, then fail)."""
    from planshift.learning.protocol import Budget, learn

    lo, _ = Budget.LIMITS["babble_steps"]
    for bad in (0, 100, lo - 1):
        line = one_sentence(inproc("learn", "--budget", json.dumps({"babble_steps": bad})))
        assert f"[{lo}, " in line
    model = learn("paper", seed=0, budget={"babble_steps": lo, "explore2_steps": 0, "explore3_steps": 0})
    assert model.groups and model.groups[0] == [0, 1]


def test_a_short_log_says_the_warm_up_is_missing():
    from planshift.errors import PlanshiftError
    from planshift.learning.protocol import learn
    from planshift.world.babble import babble

    with pytest.raises(PlanshiftError, match="warm-up"):
        learn(None, log=babble("paper", steps=150, seed=0), explore=False)


def test_out_is_checked_before_learning(tmp_path, inproc):
    r = inproc("learn", "--out", tmp_path / "missing" / "m.npz")
    line = one_sentence(r)
    assert "does not exist" in line and str(tmp_path / "missing") in line
    assert "learn:" not in r.stderr  # no progress bar: nothing was learned first


@pytest.mark.parametrize("content", [b"hello, this is text\n", b'{"groups": [[0, 1]]}', b"\x93NUMPY\x01\x00"])
def test_a_non_model_file_says_so_without_pickle_advice(tmp_path, content, inproc):
    path = tmp_path / "m.npz"
    path.write_bytes(content)
    for cmd in (("plan", "--model", path, "--target", "3=1.9"), ("inspect", path)):
        line = one_sentence(inproc(*cmd))
        assert "not a planshift model" in line
        assert "pickle" not in line.lower()


@pytest.mark.slow
def test_learn_from_a_babbling_log(tmp_path):
    log = tmp_path / "log.npz"
    r = cli("babble", "--scene", "paper", "--steps", 1500, "--seed", 0, "--out", log)
    assert r.returncode == 0, r.stderr
    only = cli("learn", "--log", log, "--quiet", "--out", tmp_path / "m.npz")
    assert only.returncode == 0, only.stderr
    assert only.stderr == ""  # --quiet silences the progress (test_progress_is_on_stderr… shows it loud)
    s = json.loads(only.stdout)
    assert s["groups"][:2] == [[0, 1], [2]]  # the hand and the box, from the log alone
    assert s["steps"] == {"babble": 1500, "explore2": 0, "explore3": 0, "frontier": 0} and s["source"] == "log only"
    explored = cli("learn", "--log", log, "--scene", "paper", "--quiet",
                   "--budget", json.dumps({"explore2_steps": 100, "explore3_steps": 100}))
    assert explored.stderr == ""
    explored = json.loads(explored.stdout)
    assert explored["steps"] == {"babble": 1500, "explore2": 100, "explore3": 100, "frontier": 150}
    assert explored["source"] == "log + exploration"
    # the model learned from the log alone plans for the box
    plan = cli("plan", "--model", tmp_path / "m.npz", "--target", "2=0.5")
    assert plan.returncode == 0 and json.loads(plan.stdout)["feasible"], plan.stderr
    # what is not a log
    (tmp_path / "t.npz").write_text("text")
    assert "not a planshift babbling log" in one_sentence(cli("learn", "--log", tmp_path / "t.npz"))
    assert "babbling log" in one_sentence(cli("plan", "--model", log, "--target", "2=0.5"))


def test_log_format_round_trip_and_validation(tmp_path):
    from planshift.errors import InvalidInputError
    from planshift.world.babble import Log, babble

    log = babble("paper", steps=120, seed=1)
    log.save(tmp_path / "a.npz")
    back = Log.load(tmp_path / "a.npz")
    assert np.array_equal(back.y, log.y) and back.scene == log.scene and back.labels == log.labels
    with np.load(tmp_path / "a.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "calibration_y"}
    np.savez(tmp_path / "b.npz", **arrays)
    with pytest.raises(InvalidInputError, match="calibration_y"):
        Log.load(tmp_path / "b.npz")


def test_progress_is_on_stderr(tmp_path):
    """(--quiet silencing it is asserted on the learns of test_learn_from_a_babbling_log.)"""
    budget = json.dumps({"babble_steps": 300, "explore2_steps": 0, "explore3_steps": 0})
    loud = cli("learn", "--budget", budget)
    assert loud.returncode == 0 and "learn: fit" in loud.stderr and "100%" in loud.stderr
    json.loads(loud.stdout)  # stdout stays pure JSON


def test_progress_fractions_move_monotonically_inside_the_fits(paper_progress):
    """What the session's default-budget paper learn reported (tests/conftest.py: one learn per run)."""
    seen = paper_progress
    assert seen, "the learn reported no progress"
    fr = [f for _, f in seen]
    assert fr[0] == 0.0 and fr[-1] == 1.0 and all(b >= a for a, b in zip(fr, fr[1:]))
    # the second fit is the longest phase: its fraction moves inside it, not only at its ends
    stages = [s for s, _ in seen]
    second = stages.index("explore2") + 1
    inside = {round(f, 4) for s, f in seen[second:] if s == "fit"}
    assert len(inside) >= 4, inside
    # and nowhere does it jump: the SVM search reports each sigma, the curves each bin
    assert max(b - a for a, b in zip(fr, fr[1:])) < 0.1


# -- plan and run -------------------------------------------------------------------------------------
def test_negative_target_index_is_a_bad_index(model_file):
    line = one_sentence(cli("plan", "--model", model_file, "--target", "-1=1.0"))  # a real argv
    assert "index -1" in line and "expected one argument" not in line


def test_unreachable_reasons_give_values_and_say_why(model_file, inproc):
    rail = one_sentence(inproc("plan", "--model", model_file, "--target", "3=3.0"))
    assert "y[3] = 3.000" in rail and "rail" in rail and "[3]" not in rail.replace("y[3]", "")
    below = one_sentence(inproc("plan", "--model", model_file, "--target", "2=-1"))
    assert "rail" in below and "y[2] = -1.000" in below
    behind = one_sentence(inproc("plan", "--model", model_file, "--target", "3=1.3"))
    assert "behind where pushing can take" in behind and "y[3] = 1.300" in behind


def test_predicted_motion_of_each_mode_starts_where_its_group_is(model_file, inproc):
    r = inproc("plan", "--model", model_file, "--target", "3=1.9")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    y = out["observation"]
    for seg in out["predicted"]:
        from_, to = np.array(seg["from"]), np.array(seg["to"])
        assert len(from_) == len(to)  # the box's motion is one-dimensional, like the box
        assert seg["length"] == pytest.approx(float(np.linalg.norm(to - from_)))
    box = out["predicted"][1]
    assert box["group"] == 1 and box["from"] == [y[2]]
    # g is spelt out: each pair's boundary, curve node and the values of the pushed group's bin
    for pair, ex, via in zip(out["g"], out["g_explained"], out["via_points"]):
        assert ex["boundary"] == via["boundary"] and ex["pushed_bin"] == pair[1]
        assert pair[0] == f"c{ex['curve_component']}:{ex['curve_node']}"
    lo, hi = out["g_explained"][0]["pushed_values"][0]
    assert (lo + hi) / 2 == pytest.approx(0.1 * int(out["g"][0][1]))  # bin "9" covers 0.85..0.95
    if not out["reach_relaxed"]:
        assert lo <= y[2] < hi  # the box's bin holds where the box is


def test_run_writes_an_html_replay(model_file, tmp_path, inproc):
    page = tmp_path / "replay.html"
    r = inproc("run", "--model", model_file, "--target", "2=0.5", "--html", page)
    assert r.returncode == 0, r.stderr
    text = page.read_text()
    assert text.startswith("<!doctype html>") and "http://" not in text.replace("http://www.w3.org/2000/svg", "")
    assert "trajectory" not in json.loads(r.stdout)  # only with --trajectory
    line = one_sentence(inproc("run", "--model", model_file, "--target", "2=0.5", "--html", tmp_path / "no" / "r.html"))
    assert "--html" in line
