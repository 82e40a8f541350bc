"""Timing helper shared by the bench scripts: the best of repeated runs (the least disturbed by load)."""
import time


def best(fn, repeat: int):
    """-> (fastest wall seconds over ``repeat`` calls of ``fn``, the last call's result)."""
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out
