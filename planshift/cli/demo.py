"""``planshift demo``: the paper's Section IV end to end, in one call.

Learn on the ``paper`` scene (3000 + 200 + 200 steps), run the three tasks of
Section IV closed loop in DART, print a table of results, and write figures
like the paper's Figs 10–14.  Progress and the table go to stderr (for the
person at the terminal); the return value is a JSON-able summary (what the CLI
prints on stdout).

A task the planner refuses is a row with its reason and a figure of the start
state with the target, never an exception: the demo must always finish and
say what happened.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np

from planshift.errors import PlanshiftError, UnreachableTargetError

#: The three tasks of paper Section IV, as targets by index into y (the paper scene's order).
TASKS: list[tuple[str, str, dict[int, float]]] = [
    ("Task 1", "hand to [1.3, 0.6]", {0: 1.3, 1: 0.6}),
    ("Task 2", "box (object 1) to q1 = 0.5", {2: 0.5}),
    ("Task 3", "disc (object 2) to q2 = 1.9", {3: 1.9}),
]


@contextlib.contextmanager
def stdout_to_stderr():
    """Send whatever native code writes to stdout (fd 1) to stderr while the block runs.

    stdout carries the demo's JSON; OSQP 1.x prints "Polishing not needed ..." from C
    even with verbose off, which would corrupt it.  Python's own ``sys.stdout`` is
    flushed first so nothing already written is reordered.
    """
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real stdout (captured, embedded): nothing to guard
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        os.dup2(sys.stderr.fileno(), fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


_QUIET = {"on": False}


def _say(text: str) -> None:
    if _QUIET["on"]:
        return
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _refused_result(model, target: dict[int, float], seed: int, reason: str, *, refused: bool) -> dict:
    """What the figure needs for a task that did not run: the start state and the target."""
    from planshift.world.simulator import World

    world = World(model.scene)
    obs = world.reset(seed=seed)
    perm = np.array(world.scene.observation.permutation or list(range(world.scene.n_observations)))
    return {"success": False, "refused": refused, "reason": reason,
            "target": {str(k): v for k, v in target.items()},
            "trajectory": [obs.y_true[perm].tolist()], "plan": {"via_points": []}}


def run_task(model, target: dict[int, float], seed: int) -> dict:
    """One task closed loop; a refusal or a planner/solver error becomes a result with a reason."""
    from planshift.planning.controller import rollout

    try:
        r = rollout(model, target=target, seed=seed)
        r["refused"] = False
        return r
    except UnreachableTargetError as exc:
        return _refused_result(model, target, seed, exc.reason, refused=True)
    except PlanshiftError as exc:  # e.g. a solver that failed: report it, keep the demo going
        return _refused_result(model, target, seed, f"error: {exc}", refused=False)


def _row(name: str, what: str, target: dict[int, float], r: dict) -> dict:
    row = {"task": name, "description": what, "target": {str(k): v for k, v in target.items()},
           "success": bool(r.get("success")), "refused": bool(r.get("refused"))}
    if r.get("refused") or "steps" not in r:
        row["reason"] = r.get("reason")
        return row
    row.update({"final_error": float(r["final_error"]), "steps": int(r["steps"]),
                "mode_sequence": r["mode_sequence"], "planned_mode_sequence": r.get("planned_mode_sequence"),
                "replans": int(r["replans"]), "reason": r.get("reason"),
                "via_points": [v["point"] for v in (r.get("plan") or {}).get("via_points", [])]})
    return row


def _modes_text(seq: list[list[int]], limit: int = 6) -> str:
    """``0 → 0+1 → 0+1+2``; a long back-and-forth is cut, with the number of changes."""
    parts = ["+".join(map(str, m)) for m in seq]
    if len(parts) <= limit:
        return " → ".join(parts) or "-"
    return " → ".join(parts[:limit]) + f" → … ({len(parts)} mode changes)"


def _table(rows: list[dict]) -> str:
    head = f"{'task':<7} {'target':<28} {'result':<8} {'error':>8} {'steps':>6} {'replans':>7}  modes (groups moving)"
    lines = [head, "-" * len(head)]
    for r in rows:
        if r["refused"] or "steps" not in r:
            lines.append(f"{r['task']:<7} {r['description']:<28} {'refused' if r['refused'] else 'error':<8} "
                         f"{'':>8} {'':>6} {'':>7}  {r.get('reason')}")
            continue
        modes = _modes_text(r["mode_sequence"])
        lines.append(f"{r['task']:<7} {r['description']:<28} {'ok' if r['success'] else 'FAILED':<8} "
                     f"{r['final_error']:8.4f} {r['steps']:6d} {r['replans']:7d}  {modes}"
                     + (f"  ({r['reason']})" if r.get("reason") and not r["success"] else ""))
    return "\n".join(lines)


def run_demo(out_dir="out", seed: int = 0, *, model=None, budget=None, quiet: bool = False) -> dict:
    """Learn on ``paper``, run Tasks 1–3, write the figures; return a JSON-able summary.

    Parameters
    ----------
    out_dir : directory for the PNGs (and ``model.npz`` when the demo learned the model).
    seed : seed of learning and of the tasks' initial state.
    model : skip learning: a :class:`planshift.learning.model.Model` or a path to a saved one.
    budget : learning budget (see :func:`planshift.learning.protocol.learn`); default the paper's.
    quiet : no progress bar, table or messages on stderr.

    Returns
    -------
    dict with ``scene``, ``seed``, ``model_path``, ``learn`` (groups, modes, transitions, timings),
    ``tasks`` (one row per task: success, final_error, steps, mode_sequence, replans — or the
    refusal reason) and ``figures`` (name -> path).
    """
    from planshift import figures
    from planshift.cli.progress import LearnBar
    from planshift.learning.protocol import learn
    from planshift.learning.model import Model

    _QUIET["on"] = quiet
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model_path = None
    if model is None:
        _say(f"planshift demo: learning on the paper scene, seed {seed}")
        with stdout_to_stderr(), LearnBar(quiet=quiet) as bar:
            model = learn("paper", seed=seed, budget=budget, progress=bar)
        model_path = str(out / "model.npz")
        model.save(model_path)
        _say(f"  learned in {model.timings.get('total_s', time.perf_counter() - t0):.1f} s; model saved to {model_path}")
    elif not isinstance(model, Model):
        model_path = str(model)
        model = Model.load(model_path)
        _say(f"planshift demo: using the model {model_path}")
    summary = model.summary()
    _say(f"  groups {summary['groups']}, transitions {summary['transitions']}")

    rows, results = [], []
    for name, what, target in TASKS:
        t = time.perf_counter()
        _say(f"running {name}: {what} …")
        r = run_task(model, target, seed)
        results.append((name, what, r))
        rows.append({**_row(name, what, target, r), "wall_s": round(time.perf_counter() - t, 3)})
    _say("")
    _say(_table(rows))
    _say("")

    figs: dict[str, str] = {}
    errors: dict[str, str] = {}

    def make(name: str, fn, *args) -> None:
        path = out / f"{name}.png"
        try:
            fn(*args, path=path)
            figs[name] = str(path)
        except Exception as exc:  # a figure must not cost the person the results above
            errors[name] = f"{type(exc).__name__}: {exc}"
            _say(f"  figure {name} failed: {errors[name]}")

    make("boundaries", figures.boundaries_png, model)
    make("nodes", figures.nodes_png, model)
    for k, (name, what, r) in enumerate(results, start=1):
        make(f"task{k}", figures.trajectory_png, model, r, f"{name}: {what} (seed {seed})")
    make("overview", figures.overview_png, model, [(f"{n}: {w}", r) for n, w, r in results])
    _say("figures: " + ", ".join(figs.values()))

    out_summary = {
        "scene": model.scene.name,
        "seed": seed,
        "model_path": model_path,
        "learn": {"groups": summary["groups"], "transitions": summary["transitions"],
                  "timings": dict(model.timings)},
        "tasks": rows,
        "figures": figs,
        "total_s": round(time.perf_counter() - t0, 3),
    }
    if errors:
        out_summary["figure_errors"] = errors
    return out_summary
