"""``planshift learn`` and ``planshift inspect``."""
from __future__ import annotations

import argparse
import json

from planshift.cli.main import INDICES_HELP, add_world_options, emit, scene_from_args, writable_path
from planshift.cli.progress import LearnBar
from planshift.errors import InvalidInputError


def _budget(text: str | None) -> dict | None:
    if not text:
        return None
    try:
        budget = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"--budget is not JSON ({exc.msg} at character {exc.pos}); "
                                'give an object such as \'{"babble_steps": 3000}\'') from None
    if not isinstance(budget, dict):
        raise InvalidInputError("--budget must be a JSON object, e.g. '{\"babble_steps\": 3000}'")
    return budget


def _cmd_learn(args: argparse.Namespace) -> int:
    from planshift.learning.budget import Budget

    budget = _budget(args.budget)
    Budget.parse(budget)  # a bad budget is told before anything runs, or is imported
    from planshift.learning.protocol import learn
    from planshift.world.babble import Log

    if args.out:
        writable_path(args.out)  # before minutes of learning, not after
    log = None
    if args.log:
        if args.permute is not None or args.noise is not None:
            raise InvalidInputError("--permute and --noise do not apply to --log: the log was recorded with its own")
        log = Log.load(args.log)
        if args.scene is None and log.scene is None:
            raise InvalidInputError(f"the log {args.log} records no scene; give --scene for the arm and objects it shows")
        scene = scene_from_args(args) if args.scene is not None else None
        explore = args.scene is not None and not args.no_explore
    else:
        if args.no_explore:
            raise InvalidInputError("--no-explore applies only with --log")
        args.scene = args.scene or "paper"
        scene, explore = scene_from_args(args), True
    with LearnBar(quiet=args.quiet) as bar:
        model = learn(scene, seed=args.seed, budget=budget, progress=bar, log=log, explore=explore)
    if args.out:
        model.save(args.out)
    summary = model.summary()
    summary["observation_labels"] = model.scene.observation_labels()  # ground truth, for people and tests
    emit(summary)
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from planshift.learning.model import Model

    model = Model.load(args.model)
    summary = model.summary()
    summary["observation_labels"] = model.scene.observation_labels()
    emit(summary)
    return 0


def _budget_help() -> str:
    from planshift.learning.budget import Budget

    keys = ", ".join(f"{k} (default {getattr(Budget(), k)}, {lo}..{hi})" for k, (lo, hi) in Budget.LIMITS.items())
    return f"JSON object of steps per phase; keys: {keys}"


LEARN_EPILOG = """\
The protocol (paper IV): 1. babble and discover groups and modes; 2. fit the mappings, the SVM of
every boundary and its curves; 3. explore mode 2; 4. refit; 5. explore modes 2 and 3, then build
the reach database.

--log FILE learns from a babbling log written by `planshift babble --out FILE` instead of
babbling (step 1).  Exploration (steps 3-5) needs a world to act in: it runs in the DART world of
--scene when --scene is given, and not at all otherwise (or with --no-explore) -- the model then
knows only what the log shows (usually the hand and the box, not the disc).  Without --scene the
model's scene is the one the log records.

""" + INDICES_HELP


def register(sub) -> None:
    p = sub.add_parser("learn", help="run the learning protocol (paper IV) and save the model",
                       description="Learn groups, modes, boundaries, mappings and reachable regions.",
                       epilog=LEARN_EPILOG)
    add_world_options(p, scene_default=None)
    p.add_argument("--out", default=None, metavar="FILE", help="model file to write (.npz)")
    p.add_argument("--budget", default=None, metavar="JSON", help=_budget_help())
    p.add_argument("--log", default=None, metavar="FILE",
                   help="learn from this babbling log (from `planshift babble --out`) instead of babbling")
    p.add_argument("--no-explore", action="store_true",
                   help="with --log and --scene: learn from the log alone, no exploration in the world")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=_cmd_learn)
    q = sub.add_parser("inspect", help="print the learned-structure summary of a saved model",
                       epilog=INDICES_HELP)
    q.add_argument("model", help="a model file written by `planshift learn --out`")
    q.set_defaults(func=_cmd_inspect)
