"""Median and percentiles of small 1-D arrays, equal bit for bit to numpy's (linear method).

The planner takes a few medians and percentiles of a few hundred contacts per via point;
``np.percentile`` and ``np.median`` spend ~50–150 µs each on argument handling for that
(measured in bench/README.md's plan section), against ~5 µs for the sort they need.  These
are the same arithmetic on one sort, for finite 1-D input only.
"""
from __future__ import annotations

import numpy as np


def median(x: np.ndarray) -> float:
    """``float(np.median(x))`` for a finite, non-empty 1-D array."""
    s = np.sort(x)
    n = len(s)
    h = n // 2
    return float(s[h]) if n % 2 else float((s[h - 1] + s[h]) / 2.0)


def percentiles(x: np.ndarray, qs) -> list[float]:
    """``[float(np.percentile(x, q)) for q in qs]`` (linear interpolation), one sort for all."""
    s = np.sort(x)
    n = len(s)
    out = []
    for q in qs:
        v = (q / 100) * (n - 1)
        i = int(np.floor(v))
        j = min(i + 1, n - 1)
        t = v - i
        d = s[j] - s[i]
        # numpy's _lerp: from the nearer end, so that t = 1 gives b exactly
        out.append(float(s[i] + d * t) if t < 0.5 else float(s[j] - d * (1 - t)))
    return out
