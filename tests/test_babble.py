"""Babbling: contact statistics, determinism, the log format and the CLI (issue 2)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from planshift.world.babble import Log, babble


def test_babbling_moves_the_box_on_every_seed(paper):
    moved = [babble(paper, 3000, seed).moved.sum(axis=0)[2] for seed in range(10)]
    assert min(moved) >= 10
    assert np.mean(moved) >= 30


def test_babble_is_deterministic_and_saves_without_pickle(tmp_path, paper):
    a, b = babble(paper, 300, 7), babble(paper, 300, 7)
    assert np.array_equal(a.y, b.y) and np.array_equal(a.u, b.u)
    a.save(tmp_path / "log.npz")
    c = Log.load(tmp_path / "log.npz")
    assert np.array_equal(c.y, a.y) and c.labels == a.labels
    assert len(np.unique(a.episode)) == 3
    assert np.all(np.abs(a.u) <= paper.max_joint_step + 1e-12)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "planshift", *args], capture_output=True, text=True, timeout=120)


def test_cli_babble_json():
    r = _cli("babble", "--scene", "paper", "--steps", "500", "--seed", "0", "--permute", "2", "--noise", "0.001")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["steps"] == 500 and len(out["moved"]) == 4
    assert sorted(out["observation_labels"]) == ["hand.x", "hand.y", "object1.q", "object2.q"]
    hand = [i for i, lab in enumerate(out["observation_labels"]) if lab.startswith("hand")]
    assert all(out["moved"][i] > 400 for i in hand)


@pytest.mark.parametrize("args", [
    ("babble", "--steps", "0"),
    ("babble", "--noise", "nan"),
    ("babble", "--scene", "nope"),
    ("scene", "show", "missing.json"),
])
def test_cli_bad_input_exits_2_without_traceback(args):
    r = _cli(*args)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1


def test_cli_scene_show(tmp_path):
    r = _cli("scene", "show", "paper")
    assert r.returncode == 0 and json.loads(r.stdout)["name"] == "paper"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**json.loads(r.stdout), "episode_length": -3}))
    r = _cli("scene", "show", str(bad))
    assert r.returncode == 2 and "episode_length" in r.stderr and "Traceback" not in r.stderr
