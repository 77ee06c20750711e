"""bench/generalisation.py: its targets follow the oracle, and a 3-scene run end to end (issue 12)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))

import generalisation as bench  # noqa: E402

from planshift.world.feasibility import Feasibility  # noqa: E402
from planshift.world.oracle import inverse  # noqa: E402
from planshift.world.scene import load_scene  # noqa: E402
from planshift.world.simulator import World  # noqa: E402


@pytest.fixture(scope="module")
def paper_targets():
    scene = load_scene("paper").with_overrides(permute=5)
    return scene, bench.draw_targets(scene, Feasibility(scene), 3, seed=0)


def test_paper_targets_span_the_feasible_range_and_the_infeasible_kinds(paper_targets):
    scene, targets = paper_targets
    by = {(t["group"], t["kind"]): [] for t in targets}
    for t in targets:
        by[(t["group"], t["kind"])].append(t)
    assert {k for k in by} == {("hand", "feasible"), ("hand", "arm_reach"), ("object1", "feasible"),
                               ("object1", "rail_limit"), ("object1", "push_chain"), ("object2", "feasible"),
                               ("object2", "rail_limit"), ("object2", "push_chain")}
    for group in ("hand", "object1", "object2"):
        fr = sorted(t["fraction"] for t in by[(group, "feasible")])
        assert len(fr) == 3 and fr[-1] >= 2 / 3 and fr[0] < 1 / 3, (group, fr)  # one per third, far end asked
    # the disc by hand (tests/test_feasibility.py): it moves only up, through the box, to ≈ 1.955
    for t in by[("object2", "feasible")]:
        assert 1.6 < t["true_target"]["3"] <= 1.955 - bench.MARGIN + 1e-3
        assert t["needs_tool"]
    for t in by[("object2", "push_chain")]:
        v = t["true_target"]["3"]
        assert v < 1.6 or v > 1.955 + bench.INFEASIBLE_MARGIN - 1e-3
    for t in by[("object1", "rail_limit")] + by[("object2", "rail_limit")]:
        (i, v), = t["true_target"].items()
        lo, hi = scene.objects[int(i) - 2].rail.limits
        assert v < lo - 0.04 or v > hi + 0.04
    # feasible hand targets: the true arm gets there; the infeasible one it does not
    world = World(scene)
    for t in by[("hand", "feasible")]:
        obs = world.reset(seed=t["episode"])
        p = [t["true_target"]["0"], t["true_target"]["1"]]
        assert inverse(scene, p, obs.theta)[1] < 1e-6 or min(
            inverse(scene, p, th)[1] for th in ([0.5, -1.0], [1.2, -2.0], [-0.8, -0.5])) < 1e-6
    t, = by[("hand", "arm_reach")]
    p = [t["true_target"]["0"], t["true_target"]["1"]]
    assert min(inverse(scene, p, th)[1] for th in ([0.5, -1.0], [1.2, -2.0], [-0.8, -0.5], [0.0, -0.1])) > 0.04
    # the observation-order target names the same variable as the true-order one
    perm = scene.observation.permutation  # observed y[i] is true y[perm[i]]
    assert perm != sorted(perm)
    for t in targets:
        assert len(t["target"]) == len(t["true_target"])
        for i, v in t["target"].items():
            assert t["true_target"][str(perm[int(i)])] == v


def test_summary_counts_and_slices():
    base = {"record": "target", "noise": 0.003, "joints": 3, "objects": 2, "needs_tool": False, "far": True}
    recs = [{**base, "group": "hand", "kind": "feasible", "outcome": "success"},
            {**base, "group": "object1", "kind": "feasible", "outcome": "refused", "reason": "target [1.2] is outside 3"},
            {**base, "group": "object1", "kind": "feasible", "outcome": "refused", "reason": "target [1.5] is outside 4"},
            {**base, "group": "object1", "kind": "rail_limit", "outcome": "refused"},
            {**base, "group": "object2", "kind": "push_chain", "outcome": "success"},
            {**base, "group": "hand", "kind": "arm_reach", "outcome": "crash", "reason": "boom"},
            {"record": "scene", "scene": "family-0", "family": True, "learn_s": 4.0, "learn_cpu_s": 2.0},
            {"record": "scene", "scene": "paper-0", "family": False, "learn_s": 2.0, "learn_cpu_s": 1.0}]
    s = bench.summarise(recs)
    row = s["slices"]["all"]
    assert (row["feasible"], row["success"], row["false_refusals"], row["infeasible"], row["correct_refusals"],
            row["wrong_successes"], row["crashes"]) == (3, 1, 2, 3, 1, 1, 1)
    assert s["slices"]["noise 0.003"] == row and s["slices"]["far third"]["feasible"] == 3
    assert s["not_reached_by_reason"] == {"refused: target [#] is outside #": 2}
    assert s["learn"]["cpu_ratio_family_to_paper"] == 2.0
    assert "| all | 3 | 1 | 33.3 | 2 | 0 | 3 | 1 | 0 | 1 | 1 |" in bench.markdown(s)
    assert s["slices"]["infeasible: push_chain"]["wrong_successes"] == 1
    assert bench.parse_range("0-2,7") == [0, 1, 2, 7] and bench.parse_range("") == []


@pytest.mark.slow
def test_three_scenes_end_to_end(tmp_path):
    """Learn on three family scenes (the issue's smoke run: one object; two, with a tool; scene 9), run their
    targets in DART, restart, summarise."""
    out = tmp_path / "runs.jsonl"
    cmd = [sys.executable, os.path.join(ROOT, "bench", "generalisation.py"), "--scenes", "0,3,9", "--targets", "1",
           "--paper-seeds", "", "--jobs", "2", "--out", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = [json.loads(line) for line in run.stdout.splitlines()]  # stdout is JSON lines only
    scenes = [r for r in lines if r["record"] == "scene"]
    targets = [r for r in lines if r["record"] == "target"]
    summary = lines[-1]
    assert summary["record"] == "summary" and sorted(summary["scenes"]) == ["family-0", "family-3", "family-9"]
    assert len(scenes) == 3 and all(s["learn_error"] is None and s["learn_s"] > 0 for s in scenes)
    assert any(s["tool_scene"] for s in scenes) and not all(s["tool_scene"] for s in scenes)
    assert {t["outcome"] for t in targets} <= {"success", "failed", "refused"}  # no crash
    assert {t["kind"] for t in targets} >= {"feasible", "rail_limit", "push_chain", "arm_reach"}
    assert all(t["outcome"] != "success" for t in targets if t["kind"] != "feasible")  # no wrong success
    for t in targets:
        if t["outcome"] == "success":
            assert t["final_error"] <= bench.SUCCESS_TOL
        if t["outcome"] == "refused":
            assert t["reason"]
    row = summary["slices"]["all"]
    assert row["feasible"] + row["infeasible"] == len(targets)
    assert row["success"] == sum(t["outcome"] == "success" for t in targets if t["kind"] == "feasible")
    # a restart finds every scene in the file and learns nothing again
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "start " not in again.stderr
    assert json.loads(again.stdout.splitlines()[-1])["slices"] == summary["slices"]
    merged = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "generalisation.py"), "--summarise", str(out)],
                            capture_output=True, text=True, timeout=300)
    assert json.loads(merged.stdout)["slices"] == summary["slices"]
    assert np.isfinite(summary["learn"]["family_median_cpu_s"])
