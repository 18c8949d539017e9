"""Shared pieces of the benchmarks: the bunny scene, timing, tables."""
from __future__ import annotations

import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "examples"))

from render_bunny import bunny_scene  # noqa: E402


def best_time(fn, repeat=5, warmup=1):
    """Minimum wall time of fn() over `repeat` runs after `warmup` runs (seconds)."""
    return interleaved_times({"f": fn}, repeat, warmup)["f"]


def interleaved_times(fns: dict, repeat=15, warmup=1) -> dict:
    """Minimum wall time of each function, the runs interleaved (a, b, a, b, ...)
    so that load on this noisy machine hits all of them alike. The minimum is
    the least disturbed run; ratios of minima are the figures reported."""
    for _ in range(warmup):
        for f in fns.values():
            f()
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: min(v) for k, v in times.items()}


def markdown_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(out)


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


__all__ = ["bunny_scene", "best_time", "interleaved_times", "markdown_table", "peak_rss_mb", "np"]
