"""The ``planshift`` command line: one entry point, one subcommand per job.

Every command prints JSON on stdout (progress goes to stderr).  Bad input —
a scene that does not validate, a missing file, a malformed target — exits
with status 2 and one sentence on stderr, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Callable

from planshift.errors import InvalidInputError, PlanshiftError

_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}

#: What observation indices mean, for every --help that takes one (plan, run, learn).
INDICES_HELP = (
    "Observation indices: I in I=V is the position of a variable in the observation vector y that\n"
    "the world reports, in the scene's order (after --permute).  `planshift scene show SCENE` prints\n"
    "the scene; the `observation_labels` list that `learn` and `inspect` print names each index.\n"
    "In the paper scene: 0 = hand x, 1 = hand y, 2 = box position q1 (object1), 3 = disc position\n"
    "q2 (object2); a target names every variable of one group (the hand needs 0 and 1).")


class _Help(argparse.RawDescriptionHelpFormatter):
    """Keeps the epilogs' line breaks and adds "(default: X)" to every option that has one."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or "default:" in text or not action.option_strings:
            return text
        if action.default is None or action.default is argparse.SUPPRESS or isinstance(action.default, bool):
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Help)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # argparse prints usage + exits 2; keep it to one sentence
        sys.stderr.write(f"planshift: {message}\n")
        raise SystemExit(2)


def writable_path(path: str, option: str = "--out") -> str:
    """``path`` if a file can be written there; otherwise InvalidInputError, before any work is done."""
    p = Path(path)
    if p.is_dir():
        raise InvalidInputError(f"{option} {path} is a directory; give a file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InvalidInputError(f"{option} {path}: the directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InvalidInputError(f"{option} {path}: the directory {parent} is not writable")
    return path


def _join_dash_values(argv: list[str], options: tuple[str, ...] = ("--target",)) -> list[str]:
    """``--target -1=1.0`` as ``--target=-1=1.0``: argparse takes a value starting with '-' for an
    option, so a negative index would be reported as a missing argument instead of a bad index."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in options and i + 1 < len(argv) and argv[i + 1].startswith("-") and "=" in argv[i + 1]:
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return v


def _noise(text: str) -> float:
    v = _finite_float(text)
    if not 0 <= v <= 1:
        raise argparse.ArgumentTypeError("noise sigma must be in [0, 1]")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is negative; seeds are integers >= 0")
    return v


PERMUTE_HELP = ("shuffle the observation order with a permutation drawn with seed K "
                "(see `observation_labels` in the output for the order used)")
NOISE_HELP = "standard deviation of Gaussian noise added to every observed variable, in [0, 1]"


def add_world_options(p: argparse.ArgumentParser, *, scene_default: str | None = "paper") -> None:
    """The options of every command that builds a world (issue 2)."""
    p.add_argument("--scene", default=scene_default, metavar="NAME|FILE",
                   help="preset name (paper) or scene JSON file" + ("" if scene_default else " (default: paper)"))
    p.add_argument("--seed", type=_seed, default=0, help="seed of every random choice")
    p.add_argument("--permute", type=int, default=None, metavar="K", help=PERMUTE_HELP)
    p.add_argument("--noise", type=_noise, default=None, metavar="SIGMA", help=NOISE_HELP)


def scene_from_args(args: argparse.Namespace):
    from planshift.world.scene import load_scene

    scene = load_scene(args.scene)
    if args.permute is not None or args.noise is not None:
        scene = scene.with_overrides(permute=args.permute, noise=args.noise)
    return scene


class native_stdout_to_stderr:
    """Route file descriptor 1 to stderr while solvers run: OSQP's C code prints
    ("Polishing not needed ...") straight to fd 1, which would corrupt the JSON on stdout."""

    def __enter__(self):
        sys.stdout.flush()
        self._saved = os.dup(1)
        os.dup2(2, 1)
        emit.fd = self._saved
        return self

    def __exit__(self, *exc):
        sys.stdout.flush()
        emit.fd = None
        os.dup2(self._saved, 1)
        os.close(self._saved)
        return False


def emit(obj) -> None:
    text = json.dumps(obj, indent=None, allow_nan=False) + "\n"
    saved = getattr(emit, "fd", None)
    if saved is not None:  # fd 1 is routed to stderr: write the result to the real stdout
        os.write(saved, text.encode())
    else:
        sys.stdout.write(text)
        sys.stdout.flush()


# -- scene -----------------------------------------------------------------------------
def _cmd_scene_show(args: argparse.Namespace) -> int:
    from planshift.world.scene import load_scene

    emit(load_scene(args.spec).model_dump())
    return 0


def _cmd_scene_random(args: argparse.Namespace) -> int:
    from planshift.world.family import random_scene

    if args.seed < 0:
        raise PlanshiftError("--seed must be a non-negative integer")
    emit(random_scene(args.seed).model_dump())
    return 0


# -- babble ---------------------------------------------------------------------------
def _cmd_babble(args: argparse.Namespace) -> int:
    from planshift.world.babble import babble

    if args.steps < 1:
        raise PlanshiftError("--steps must be a positive integer")
    if args.out:
        writable_path(args.out)
    log = babble(scene_from_args(args), steps=args.steps, seed=args.seed)
    if args.out:
        log.save(args.out)
    emit(log.summary())
    return 0


def build_parser() -> argparse.ArgumentParser:
    from planshift import __version__

    parser = _Parser(prog="planshift", description="Planning-space shift learning: learn modes, plan through them.",
                     epilog="Every command prints JSON on stdout; progress goes to stderr.  Bad input exits with\n"
                            "status 2 and one sentence on stderr.  `planshift COMMAND --help` describes a command.")
    parser.add_argument("--version", action="version", version=f"planshift {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")

    scene = sub.add_parser("scene", help="scenes")
    scene_sub = scene.add_subparsers(dest="scene_command", required=True, parser_class=_Parser)
    show = scene_sub.add_parser("show", help="print a validated scene as JSON")
    show.add_argument("spec", help="preset name (paper) or a scene JSON file")
    show.set_defaults(func=_cmd_scene_show)
    rnd = scene_sub.add_parser("random", help="print a random well-formed scene of the family (issue 12) as JSON")
    rnd.add_argument("--seed", type=int, default=0, help="which scene of the family (a non-negative integer)")
    rnd.set_defaults(func=_cmd_scene_random)

    b = sub.add_parser("babble", help="babble in the world and print a JSON summary",
                       description="Motor babbling (paper IV step 1): random correlated joint motion from "
                                   "postures near the objects, with a reset every episode.",
                       epilog="The log (--out) is an .npz of plain arrays (theta, y, u, episode, calibration_y,\n"
                              "moved, labels, scene; the Log class in planshift/world/babble.py documents it).\n"
                              "`planshift learn --log FILE` learns from it.")
    add_world_options(b)
    b.add_argument("--steps", type=int, default=3000, help="control steps to babble (the paper: 3000)")
    b.add_argument("--out", default=None, metavar="FILE", help="write the log there as .npz")
    b.set_defaults(func=_cmd_babble)

    for register in _extensions():
        register(sub)
    return parser


def _extensions():
    """Subcommands defined next to the code they drive (learn, plan, run, demo, serve)."""
    import importlib
    import importlib.util

    out = []
    for name in ("planshift.cli.learn", "planshift.cli.plan", "planshift.cli.serve"):
        if importlib.util.find_spec(name) is not None:  # a real import error must surface
            out.append(importlib.import_module(name).register)
    return out


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_dash_values(list(sys.argv[1:] if argv is None else argv)))
    try:
        with native_stdout_to_stderr() if getattr(args, "quiet_native", True) else _null():
            return int(args.func(args) or 0)
    except PlanshiftError as exc:
        sys.stderr.write(f"planshift: {exc}\n")
        return 2
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"planshift: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("planshift: interrupted\n")
        return 130

