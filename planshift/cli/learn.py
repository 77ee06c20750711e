"""``planshift learn`` and ``planshift inspect``."""
from __future__ import annotations

import argparse
import json
import sys

from planshift.cli.main import add_world_options, emit, scene_from_args


def _progress_printer():
    last = {"stage": None}

    def report(stage: str, fraction: float) -> None:
        if stage != last["stage"]:
            sys.stderr.write(f"[{fraction * 100:5.1f}%] {stage}\n")
            sys.stderr.flush()
            last["stage"] = stage

    return report


def _cmd_learn(args: argparse.Namespace) -> int:
    from planshift.learning.protocol import learn

    budget = json.loads(args.budget) if args.budget else None
    if budget is not None and not isinstance(budget, dict):
        from planshift.errors import InvalidInputError

        raise InvalidInputError("--budget must be a JSON object")
    model = learn(scene_from_args(args), seed=args.seed, budget=budget,
                  progress=None if args.quiet else _progress_printer())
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


def register(sub) -> None:
    p = sub.add_parser("learn", help="run the learning protocol (paper IV) and save the model")
    add_world_options(p)
    p.add_argument("--out", default=None, help="model file to write (.npz)")
    p.add_argument("--budget", default=None, help='JSON, e.g. \'{"babble_steps": 3000, "explore2_steps": 200}\'')
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_cmd_learn)
    q = sub.add_parser("inspect", help="print the learned-structure summary of a saved model")
    q.add_argument("model")
    q.set_defaults(func=_cmd_inspect)
