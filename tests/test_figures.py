"""Figures (paper Figs 10–14) and the demo, on the session's shared paper model (conftest).

What is checked is that every figure is a real PNG of some substance for what that model learned,
and that the demo runs end to end on a saved model, solves the paper's three tasks on it and
returns a JSON-able summary (``bench/tasks.py`` measures the tasks over many seeds).
"""
from __future__ import annotations

import json
import struct

import pytest

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(data: bytes) -> tuple[int, int]:
    """Width and height from the IHDR chunk (the first chunk of every valid PNG)."""
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def assert_png(data: bytes, *, min_bytes: int = 15_000, min_px: int = 300) -> None:
    assert isinstance(data, bytes)
    assert data.startswith(PNG_SIGNATURE)
    assert data.rstrip(b"\x00").endswith(b"IEND\xaeB`\x82")  # not truncated
    assert len(data) >= min_bytes, f"PNG of {len(data)} bytes is suspiciously small"
    w, h = _png_size(data)
    assert w >= min_px and h >= min_px


@pytest.fixture(scope="module")
def model(paper_model):
    return paper_model


@pytest.fixture(scope="module")
def model_path(paper_model_path):
    return paper_model_path


@pytest.fixture(scope="module")
def task1(model):
    from planshift.planning.controller import rollout

    return rollout(model, target={0: 1.3, 1: 0.6}, seed=0)


def test_boundaries_png(model, tmp_path):
    from planshift.figures import boundaries_png

    path = tmp_path / "b.png"
    data = boundaries_png(model, path=path)
    assert_png(data)
    assert path.read_bytes() == data


def test_boundaries_png_with_missing_bins_uses_nearest(model):
    from planshift.figures import boundaries_png, hand_boundary, pick_bins

    b, data = hand_boundary(model)
    assert b is not None, "a 3000-step babble on paper touches the box"
    chosen = pick_bins(model, b, data, bins=[-5.0, 40.0])  # far outside any rail position
    assert len(chosen) == 2
    assert all(lab in b.curves for lab, _ in chosen)
    assert all(req is not None for _, req in chosen)  # both substituted, and the panel says so
    assert_png(boundaries_png(model, bins=["-50", "400"]))


def test_nodes_png(model):
    from planshift.figures import nodes_png

    assert_png(nodes_png(model))


def test_trajectory_png(model, task1):
    from planshift.figures import trajectory_png

    assert len(task1["trajectory"]) > 1
    assert_png(trajectory_png(model, task1, "Task 1"))


def test_trajectory_png_of_a_refused_task(model):
    from planshift.cli.demo import run_task
    from planshift.figures import trajectory_png

    r = run_task(model, {3: 3.0}, seed=0)  # the disc at 3.0 is beyond its rail: always refused
    assert r["refused"] and r["reason"]
    assert_png(trajectory_png(model, r, "refused"))


def test_figures_without_a_hand_boundary(model):
    """A model that never pushed anything still gets figures that say so."""
    import copy

    from planshift.figures import boundaries_png, nodes_png, overview_png

    bare = copy.copy(model)
    bare.boundaries = {}
    assert_png(boundaries_png(bare), min_bytes=5_000)
    assert_png(nodes_png(bare), min_bytes=5_000)
    assert_png(overview_png(bare, []), min_bytes=5_000)


def test_overview_png(model, task1):
    from planshift.figures import overview_png

    assert_png(overview_png(model, [("Task 1", task1)]), min_bytes=30_000)


def test_run_demo_on_a_saved_model(model_path, tmp_path):
    from planshift.cli.demo import run_demo

    out = run_demo(out_dir=tmp_path / "out", seed=0, model=str(model_path))
    json.dumps(out, allow_nan=False)  # what the CLI prints must be strict JSON
    assert [t["task"] for t in out["tasks"]] == ["Task 1", "Task 2", "Task 3"]
    for t in out["tasks"]:  # this model solves all three from seed 0's start (tests/test_tasks.py)
        assert t["success"] is True and not t["refused"], t
        assert {"final_error", "steps", "mode_sequence", "replans"} <= set(t)
        assert t["final_error"] <= 0.01
    assert [len(t["mode_sequence"]) for t in out["tasks"]] == [1, 2, 3]
    assert set(out["figures"]) == {"boundaries", "nodes", "task1", "task2", "task3", "overview"}
    assert "figure_errors" not in out
    for path in out["figures"].values():
        assert_png(open(path, "rb").read())
    assert out["model_path"] == str(model_path)
    assert "total_s" in out["learn"]["timings"]
