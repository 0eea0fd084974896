"""Threads for the per-frame work OpenCV does outside the path tracer.

Between two path-traced frames the process compresses a frame's PNGs one after the other while the renderer's
threads wait; OpenCV releases the GIL while it compresses, so a few Python threads spread that work over the cores the
renderer leaves idle then. Results are the same bytes as one thread's."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

MAX_THREADS = 4  # a frame has 4 to 8 PNGs, the largest (RGB) a third of the work or more


def cpu_cores() -> int:
    """Cores this process may run on (the affinity mask, which batch schedulers set), else os.cpu_count()."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return os.cpu_count() or 1


def thread_map(f, items) -> list:
    """[f(x) for x in items], run on up to min(cores, MAX_THREADS) threads (inline for one item or one core); the
    first exception raised by f is raised here."""
    items = list(items)
    n = min(len(items), cpu_cores(), MAX_THREADS)
    if n <= 1:
        return [f(x) for x in items]
    # a pool per call, not per process: a forked worker (multiprocessing, Ray) inherits no live threads
    with ThreadPoolExecutor(n) as ex:
        return list(ex.map(f, items))

