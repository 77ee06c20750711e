"""``planshift plan``, ``planshift run`` and ``planshift demo``."""
from __future__ import annotations

import argparse
import sys

from planshift.cli.main import (INDICES_HELP, NOISE_HELP, PERMUTE_HELP, _finite_float, _noise, _seed, emit,
                                scene_from_args, writable_path)
from planshift.errors import InvalidInputError, UnreachableTargetError


def _targets(items: list[str]) -> dict[int, float]:
    out: dict[int, float] = {}
    for item in items:
        idx, sep, val = item.partition("=")
        if not sep:
            raise InvalidInputError(f"--target {item!r} must look like INDEX=VALUE, e.g. 3=1.9")
        try:
            i = int(idx)
        except ValueError:
            raise InvalidInputError(f"--target index {idx!r} is not an integer") from None
        try:
            out[i] = _finite_float(val)
        except argparse.ArgumentTypeError as exc:
            raise InvalidInputError(f"--target value: {exc}") from None
    return out


def _checked_targets(items: list[str], model) -> dict[int, float]:
    """Targets whose indices exist in the model's observation vector (one sentence naming --target)."""
    out = _targets(items)
    n = model.scene.n_observations
    for i in out:
        if not 0 <= i < n:
            raise InvalidInputError(f"--target index {i} is outside the observation vector: indices run 0..{n - 1} "
                                    "(see `planshift scene show` or observation_labels)")
    return out


def _scene(args, model):
    if args.scene is None and args.permute is None and args.noise is None:
        return model.scene
    if args.scene is None:
        args.scene = model.scene
    return scene_from_args(args)


def _cmd_plan(args: argparse.Namespace) -> int:
    from planshift.learning.model import Model
    from planshift.planning.planner import plan
    from planshift.world.simulator import World

    model = Model.load(args.model)
    target = _checked_targets(args.target, model)
    world = World(_scene(args, model))
    obs = world.reset(seed=args.seed)
    try:
        p = plan(model, observation=obs.y, joints=obs.theta, target=target)
    except UnreachableTargetError as exc:
        emit({"feasible": False, "reason": exc.reason})
        sys.stderr.write(f"planshift: {exc.reason}\n")
        return 2
    emit({**p.to_dict(), "observation": obs.y.tolist(), "joints": obs.theta.tolist()})
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from planshift.planning.controller import rollout
    from planshift.learning.model import Model

    if args.html:
        writable_path(args.html, "--html")
    model = Model.load(args.model)
    target = _checked_targets(args.target, model)
    try:
        r = rollout(model, target=target, seed=args.seed, scene=_scene(args, model))
    except UnreachableTargetError as exc:
        emit({"success": False, "feasible": False, "reason": exc.reason})
        sys.stderr.write(f"planshift: {exc.reason}\n")
        return 2
    if args.html:
        from planshift.figures.replay import replay_html

        with open(args.html, "w", encoding="utf-8") as f:
            what = ", ".join(f"y[{k}] = {v:g}" for k, v in sorted(target.items()))
            f.write(replay_html(model, r, title=f"planshift run: target {what} (seed {args.seed})"))
        sys.stderr.write(f"planshift: replay written to {args.html}\n")
    if not args.trajectory:
        for key in ("trajectory", "joint_trajectory", "mode_trajectory"):
            r.pop(key, None)
    emit(r)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from planshift.cli.demo import run_demo

    emit(run_demo(out_dir=args.out, seed=args.seed, quiet=args.quiet))
    return 0


PLAN_EPILOG = INDICES_HELP + """

Output of plan: `group` (the target's group), `target_mode` and `mode_sequence` (the modes the plan
passes through, each as the groups that move in it), `transition_sequence` (tau of paper III-G),
`g` (g-dagger of Alg. II: one [s_label, y_label] pair per transition; s_label "cC:S" is component C
of the boundary curve and the node S nearest the contact, y_label the bin of the pushed group's
value, round(value / 0.1), e.g. "7" for 0.65..0.75; `g_explained` spells each out), `via_points` (the contact point on each
boundary and its push normal), `predicted` (each mode's planned motion of its moving group: from,
to and length), `reach_relaxed` / `reach_distance` (whether a neighbouring bin's reachable region
was used, and how far the target is from the nearest point reached during learning)."""


def _model_parser(sub, name: str, help_: str, description: str):
    p = sub.add_parser(name, help=help_, description=description, epilog=PLAN_EPILOG)
    p.add_argument("--model", required=True, metavar="FILE", help="a model file written by `planshift learn --out`")
    p.add_argument("--target", action="append", required=True, metavar="I=V",
                   help="target value V for observation index I (repeat for every variable of the group, "
                        "e.g. --target 0=1.3 --target 1=0.6)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the scene's initial state (world reset)")
    p.add_argument("--scene", default=None, metavar="NAME|FILE",
                   help="override the model's scene (default: the one it learned on)")
    p.add_argument("--permute", type=int, default=None, metavar="K", help=PERMUTE_HELP)
    p.add_argument("--noise", type=_noise, default=None, metavar="SIGMA", help=NOISE_HELP)
    return p


def register(sub) -> None:
    _model_parser(sub, "plan", "plan through modes for a target",
                  "Plan from the scene's initial state (reset with --seed) to a target: the mode sequence, "
                  "the via points and the predicted motion; nothing moves.").set_defaults(func=_cmd_plan)
    r = _model_parser(sub, "run", "plan and execute in DART, closed loop",
                      "Plan and execute closed loop in the DART world; prints success, the final error, the "
                      "steps, the modes passed through and the re-plans.")
    r.add_argument("--trajectory", action="store_true",
                   help="include the observed trajectory (and the joint angles and modes of every step)")
    r.add_argument("--html", default=None, metavar="FILE",
                   help="also write an HTML replay of the run there (one self-contained page, works offline)")
    r.set_defaults(func=_cmd_run)
    d = sub.add_parser("demo", help="learn on `paper`, run the three tasks, write figures",
                       description="The paper's Section IV end to end: learn on the paper scene, run Tasks 1-3 "
                                   "closed loop, print a table, write figures like Figs 10-14.")
    d.add_argument("--out", default="out", metavar="DIR", help="directory for the figures and the model")
    d.add_argument("--seed", type=_seed, default=0, help="seed of learning and of the tasks' initial state")
    d.add_argument("--quiet", action="store_true", help="no progress bar or table on stderr")
    d.set_defaults(func=_cmd_demo)
