"""Progress of a long build: a tqdm bar in a terminal; in a log file (stderr not a terminal, as in a benchmark
run's log) a plain line at every tenth instead of the bar's carriage-return frames. OFFRL_PROGRESS=1 forces
the bar, as it does for the scripts' training bar."""
from __future__ import annotations

import os
import sys
import time


def progress(n: int, desc: str, quiet: bool = False, unit: str = "step"):
    """range(n), reporting as it goes (nothing when quiet)."""
    if quiet:
        return range(n)
    if sys.stderr.isatty() or os.environ.get("OFFRL_PROGRESS") == "1":
        from tqdm import tqdm

        return tqdm(range(n), desc=desc, unit=unit, mininterval=1.0, file=sys.stderr)
    return _plain_lines(n, desc, unit)


def _plain_lines(n: int, desc: str, unit: str):
    t0, tenth = time.perf_counter(), max(n // 10, 1)
    for i in range(n):
        yield i
        if (i + 1) % tenth == 0 or i + 1 == n:
            rate = (i + 1) / max(time.perf_counter() - t0, 1e-9)
            print(f"{desc}: {i + 1}/{n} {unit}s, {rate:.0f} {unit}s/s", file=sys.stderr, flush=True)
