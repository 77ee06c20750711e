"""The service core's fair lock: one library call at a time, waiters served in arrival order.

Each test is built to fail on the locks FairLock replaces: a no-op context manager (nothing is
excluded) and ``threading.RLock`` (excludes, but the thread that releases can take it straight back
while others wait).  The short sleeps only give other threads the chance to run (they release the
GIL); nothing is timed.
"""
from __future__ import annotations

import threading
import time

from service.core import FairLock

SETTLE = 0.05  # long enough for a started thread to reach the lock and block on it


def _start_waiters(lock, n, log):
    """Start ``n`` threads, one after the other, each blocked on ``lock`` before the next starts."""
    started = []

    def worker(k):
        started.append(k)
        with lock:
            log.append(k)

    threads = []
    for k in range(n):
        t = threading.Thread(target=worker, args=(k,), daemon=True)
        t.start()
        threads.append(t)
        while len(started) <= k:
            time.sleep(0.001)
        time.sleep(SETTLE)
    return threads


def test_fair_lock_serves_in_arrival_order_and_a_releaser_cannot_barge():
    """The holder releases and at once asks again: it must queue behind everyone already waiting.

    A plain lock lets it straight back in (it holds the GIL, the waiters are asleep) — 'main' first.
    A no-op lock lets the waiters in while 'main' still holds it.
    """
    lock = FairLock()
    log: list = []
    lock.__enter__()
    threads = _start_waiters(lock, 5, log)
    inside_while_held = list(log)
    lock.__exit__(None, None, None)
    with lock:  # no sleep in between: a barging lock is taken back here
        log.append("main")
    for t in threads:
        t.join(5)
    assert not any(t.is_alive() for t in threads), "a waiter never got the lock"
    assert inside_while_held == [], "threads entered while the lock was held"
    assert log == [0, 1, 2, 3, 4, "main"]


def test_fair_lock_excludes():
    """Four threads each hold the lock 20 times across a sleep (which releases the GIL)."""
    lock = FairLock()
    inside: list = []
    peak = [0]
    entries = [0]

    def worker():
        for _ in range(20):
            with lock:
                inside.append(1)
                peak[0] = max(peak[0], len(inside))
                seen = entries[0]
                time.sleep(0.001)  # another thread runs now; with a broken lock it comes in
                entries[0] = seen + 1
                inside.pop()

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert not any(t.is_alive() for t in threads)
    assert peak[0] == 1
    assert entries[0] == 80  # no update lost across the sleep


def test_fair_lock_is_reentrant_and_released_only_by_the_outermost_exit():
    """Run in a thread, so a lock that is not re-entrant fails the test instead of hanging it."""
    lock = FairLock()
    got = threading.Event()
    released_early = []

    def other():
        with lock:
            got.set()

    def owner():
        with lock:
            with lock:
                pass
            t = threading.Thread(target=other, daemon=True)
            t.start()
            time.sleep(SETTLE)
            released_early.append(got.is_set())

    o = threading.Thread(target=owner, daemon=True)
    o.start()
    o.join(5)
    assert not o.is_alive(), "the owner deadlocked on its own lock (not re-entrant)"
    assert released_early == [False], "the inner exit released the lock"
    assert got.wait(5)
