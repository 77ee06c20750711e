"""``planshift plan``, ``planshift run`` and ``planshift demo``."""
from __future__ import annotations

import argparse
import sys

from planshift.cli.main import _finite_float, emit, scene_from_args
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
    world = World(_scene(args, model))
    obs = world.reset(seed=args.seed)
    try:
        p = plan(model, observation=obs.y, joints=obs.theta, target=_targets(args.target))
    except UnreachableTargetError as exc:
        emit({"feasible": False, "reason": exc.reason})
        sys.stderr.write(f"planshift: {exc.reason}\n")
        return 2
    emit({**p.to_dict(), "observation": obs.y.tolist(), "joints": obs.theta.tolist()})
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from planshift.planning.controller import rollout
    from planshift.learning.model import Model

    model = Model.load(args.model)
    try:
        r = rollout(model, target=_targets(args.target), seed=args.seed, scene=_scene(args, model))
    except UnreachableTargetError as exc:
        emit({"success": False, "feasible": False, "reason": exc.reason})
        sys.stderr.write(f"planshift: {exc.reason}\n")
        return 2
    if not args.trajectory:
        r.pop("trajectory")
    emit(r)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from planshift.cli.demo import run_demo

    emit(run_demo(out_dir=args.out, seed=args.seed))
    return 0


def _model_parser(sub, name: str, help_: str):
    p = sub.add_parser(name, help=help_)
    p.add_argument("--model", required=True, help="a model file written by planshift learn")
    p.add_argument("--target", action="append", required=True, metavar="I=V",
                   help="target value V for observation index I (repeat for a group of several variables)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene's initial state")
    p.add_argument("--scene", default=None, help="override the model's scene (default: the one it learned on)")
    p.add_argument("--permute", type=int, default=None, metavar="K")
    p.add_argument("--noise", type=float, default=None, metavar="SIGMA")
    return p


def register(sub) -> None:
    _model_parser(sub, "plan", "plan through modes for a target").set_defaults(func=_cmd_plan)
    r = _model_parser(sub, "run", "plan and execute in DART, closed loop")
    r.add_argument("--trajectory", action="store_true", help="include the observed trajectory")
    r.set_defaults(func=_cmd_run)
    d = sub.add_parser("demo", help="learn on `paper`, run the three tasks, write figures")
    d.add_argument("--out", default="out", help="directory for the figures")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)
