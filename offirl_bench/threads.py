"""How many torch threads to use: a fixed number, or ``auto``, which follows the cores other processes leave free.

Measured on the 2-core development machine (``python /tmp/threads_bench.py``-style runs of ``offirl-bench bench``'s
COMBO-learner and dynamics steps, in the note of issue 15): quiet, 2 threads ran 1.5x faster than 1; beside one
competing CPU-bound process, 2 threads collapsed to 0.1-0.2x of 1 thread, because torch's worker threads wait on
each other whenever the scheduler parks one of them. So ``auto`` uses every core that the other processes leave
idle, at least one, and looks again every few seconds (from the main thread, at a progress-bar update): it never
runs more threads than there are free cores, and it takes the second core back when the other process ends.

The free cores are measured without waiting: between two looks, the machine's busy CPU time (``/proc/stat``) less
this process's own CPU time is what the other processes used.
"""

from __future__ import annotations

import os
import time

from tqdm import tqdm

from offirl_bench.errors import UserError

LOOK_EVERY_S = 5.0
"""Seconds between two looks at the other processes' load."""


def parse_threads(raw: str) -> int | None:
    """``auto`` (``None``) or a whole number of threads of at least 1; anything else is a one-line error."""
    if raw == "auto":
        return None
    try:
        threads = int(raw)
    except ValueError:
        threads = 0
    if threads < 1:
        raise UserError(f"--threads takes auto or a whole number >= 1, got {raw!r}")
    return threads


class ThreadPolicy:
    """Sets torch's thread count: ``fixed`` threads, or (``fixed=None``) the free cores, looked at again and again."""

    def __init__(self, fixed: int | None = None, cores: int | None = None):
        self.fixed = fixed
        self.cores = cores or os.cpu_count() or 1
        self._last = _cpu_times()

    def start(self) -> int:
        """Apply the policy now; the thread count chosen."""
        return self._set(self.fixed or self._free_cores(window_s=0.25))

    def adapt(self) -> None:
        """Under ``auto``, follow the free cores (at most once every :data:`LOOK_EVERY_S` seconds)."""
        if self.fixed is None and time.monotonic() - self._last[0] >= LOOK_EVERY_S:
            self._set(self._free_cores())

    def _free_cores(self, window_s: float = 0.0) -> int:
        if window_s:
            self._last = _cpu_times()
            time.sleep(window_s)
        now = _cpu_times()
        wall = now[0] - self._last[0]
        others = ((now[1] - self._last[1]) - (now[2] - self._last[2])) / wall if wall > 0 else 0.0
        self._last = now
        return max(1, min(self.cores, int(self.cores - others + 0.3)))

    @staticmethod
    def _set(threads: int) -> int:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        return threads


def _cpu_times() -> tuple[float, float, float]:
    """(monotonic wall seconds, the machine's busy CPU seconds, this process's CPU seconds)."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
        ticks = os.sysconf("SC_CLK_TCK")
        busy = (sum(fields[:8]) - fields[3] - fields[4]) / ticks  # all but idle and iowait
    except (OSError, ValueError, IndexError):
        busy = 0.0
    own = sum(os.times()[:2])
    return time.monotonic(), busy, own


_policy = ThreadPolicy(fixed=1)


def use_threads(fixed: int | None) -> int:
    """Make ``fixed`` threads (or ``auto`` for ``None``) the process's policy; the thread count chosen now."""
    global _policy
    _policy = ThreadPolicy(fixed)
    return _policy.start()


def adapt_threads() -> None:
    """Let an ``auto`` policy look at the free cores again (cheap; called at progress-bar updates)."""
    _policy.adapt()


class ProgressBar(tqdm):
    """A tqdm bar whose updates also let the thread policy follow the load."""

    def update(self, n=1):
        adapt_threads()
        return super().update(n)
