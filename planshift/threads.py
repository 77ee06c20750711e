"""One BLAS thread for learning's small dense algebra (issue 13).

Learning multiplies matrices of a few hundred rows (kernel blocks, the Nystroem
features of the boundary SVM, the mapping fits), where OpenBLAS's threads cost
more than they save, and on a busy machine they spin: a paper learn took 27.1 s
of CPU with the default two threads against 19.7 s with one, in the same
period (bench/README.md).  One thread also makes a learned model's bits
independent of the machine's core count.
"""
from __future__ import annotations

import functools

from threadpoolctl import threadpool_limits


def serial_blas(fn):
    """Run ``fn`` with BLAS limited to one thread (restored afterwards)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapper
