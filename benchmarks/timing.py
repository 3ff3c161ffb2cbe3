"""CPU time and peak memory for the benchmark scripts, counting child processes: fTetWild runs in
a fresh child process per call (cfd.tetwild_process), which `time.process_time()` and
RUSAGE_SELF do not see.

    from timing import cpu_seconds, peak_rss_mb      # benchmarks/ is on sys.path of its scripts
"""
from __future__ import annotations

import resource


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its finished (waited-for) children."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def peak_rss_mb() -> float:
    """Peak resident memory (MB) of this process or of its largest finished child (Linux: KiB units)."""
    return max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024.0
