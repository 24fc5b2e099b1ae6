"""CPU threads that fit the machine: torch (and the numba kernels, which follow torch's count) get the cores
that other processes leave free at the start of a command, at least one, so that a busy machine never makes
a command slower than one thread would (two OpenMP threads on a core that another process also wants wait
for each other at every barrier: 1.2-30x slower, docs/performance.md, "Threads"). `--threads N` overrides.
"""

from __future__ import annotations

import os
import sys
import time


def cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0))


def busy_cores(samples: int = 5, interval: float = 0.01) -> int:
    """Cores other processes keep busy now: the median number of runnable tasks in /proc/loadavg over a few
    samples, less this process; 0 where /proc/loadavg is unavailable."""
    counts = []
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                running = int(f.read().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return 0
        counts.append(running - 1)  # this process is one of them
        if i + 1 < samples:
            time.sleep(interval)
    return max(0, sorted(counts)[len(counts) // 2])


def auto_threads() -> int:
    """The free cores (cores less busy_cores), at least 1."""
    return max(1, cores() - busy_cores())


def set_threads(threads: int | None) -> int:
    """Give torch (so the numba kernels) `threads` threads, at most cores(), or auto_threads() for None; returns
    the count. Before torch is imported this only sets OMP_NUM_THREADS, which torch reads when it loads: the
    import (about 1 s) then stays in the pruner's loading thread, beside SIFT."""
    n = min(threads, cores()) if threads else auto_threads()
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    else:
        os.environ["OMP_NUM_THREADS"] = str(n)
    return n
