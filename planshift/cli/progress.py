"""Progress bars on stderr (tqdm) for the commands that take a while: learn, demo, the benchmarks.

stdout carries each command's JSON, so bars only ever go to stderr; ``--quiet`` turns them off.
"""
from __future__ import annotations

import sys

from tqdm import tqdm


class LearnBar:
    """A ``progress(stage, fraction)`` callback (see :func:`planshift.learning.protocol.learn`) drawn
    as one bar with the current phase, the elapsed time and an estimate of the time left.

    Use as a context manager; with ``quiet`` it draws nothing.
    """

    def __init__(self, *, quiet: bool = False, label: str = "learn") -> None:
        self.quiet, self.label = quiet, label
        self.bar = None

    def __enter__(self) -> "LearnBar":
        if not self.quiet:
            self.bar = tqdm(total=1000, file=sys.stderr, mininterval=0.25, dynamic_ncols=True,
                            desc=self.label, leave=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]")
        return self

    def __call__(self, stage: str, fraction: float) -> None:
        if self.bar is None:
            return
        n = int(round(1000 * min(max(float(fraction), 0.0), 1.0)))
        desc = f"{self.label}: {stage}"
        if desc != self.bar.desc:
            self.bar.set_description_str(desc, refresh=False)
        if n > self.bar.n:
            self.bar.update(n - self.bar.n)
        else:
            self.bar.refresh()

    def __exit__(self, *exc) -> bool:
        if self.bar is not None:
            self.bar.close()
        return False


def steps(iterable, *, total: int | None = None, desc: str = "", quiet: bool = False):
    """``iterable`` with a tqdm bar on stderr (for benchmark loops); plain when ``quiet``."""
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, disable=quiet, dynamic_ncols=True,
                mininterval=0.5)
