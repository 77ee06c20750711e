"""The service core's fair lock: one library call at a time, waiters served in arrival order."""
from __future__ import annotations

import threading
import time

from service.core import FairLock


def test_fair_lock_serves_in_arrival_order_and_is_reentrant():
    lock = FairLock()
    order = []
    started = []

    def worker(k):
        started.append(k)
        with lock:
            with lock:  # re-entrant
                order.append(k)

    with lock:
        threads = []
        for k in range(6):
            t = threading.Thread(target=worker, args=(k,))
            t.start()
            threads.append(t)
            while len(started) <= k:  # make arrival order deterministic
                time.sleep(0.001)
            time.sleep(0.02)
    for t in threads:
        t.join(5)
    assert order == list(range(6))


def test_fair_lock_excludes():
    lock = FairLock()
    inside = []
    peak = [0]

    def worker():
        for _ in range(50):
            with lock:
                inside.append(1)
                peak[0] = max(peak[0], len(inside))
                inside.pop()

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert peak[0] == 1
