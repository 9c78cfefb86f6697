"""How many threads numba uses, on a machine that may be doing something else too.

numba's OpenMP parallel regions wait for every thread of the team, so beside a busy process a descheduled
thread stalls each region: all threads are fastest on a quiet machine and much slower on a busy one, where
fewer threads win. No fixed count is right for both, so the count is chosen by measuring the work itself
(the bench keys collect_samples_per_s_contended_fraction and collect_two_shards_fraction of `hwysim bench`
show the effect; docs/results/performance.md has the figures):

- `thread_cap`: at most the CPUs this process may run on (os.sched_getaffinity), capped by NUMBA_NUM_THREADS and
  OMP_NUM_THREADS where the user set them.
- `ThreadTuner`: runs at k threads and now and then probes a neighbour (k-1 or k+1) over a few short windows of
  real work, keeping the faster. A quiet machine stays at all threads; a busy one drops to one within a fraction
  of a second. Results do not depend on the thread count (every kernel splits independent environments), so the
  count may change at any step. `numba_thread_tuner()` is the one the rollout loop uses.

torch is not tuned: its CPU kernels are not bit-identical across thread counts, so training and evaluation keep
torch's count fixed for a run; its OpenMP runtime gets a short spin instead (hwysim/torch_openmp.py).

HWYSIM_ADAPTIVE_THREADS=0 turns the tuner off (numba then keeps its own count, NUMBA_NUM_THREADS or all cores).
"""
from __future__ import annotations

import os
import statistics
import time
from collections import deque
from typing import Callable, Mapping

import numba


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask; taskset, cgroup cpusets), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity (macOS)
        return max(1, os.cpu_count() or 1)


def _positive_int(text: str | None) -> int | None:
    """The first entry of an OpenMP-style count ("4" or "4,2"), or None when absent or not a positive integer."""
    if text is None:
        return None
    try:
        value = int(text.split(",")[0].strip())
    except ValueError:
        return None
    return value if value >= 1 else None


def thread_cap(cpus: int, environ: Mapping[str, str]) -> int:
    """Most threads worth using: `cpus`, capped by NUMBA_NUM_THREADS and OMP_NUM_THREADS when set (>= 1)."""
    cap = max(1, int(cpus))
    for name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS"):
        value = _positive_int(environ.get(name))
        if value is not None:
            cap = min(cap, value)
    return cap


def adaptive_enabled(environ: Mapping[str, str]) -> bool:
    return environ.get("HWYSIM_ADAPTIVE_THREADS", "1").strip().lower() not in ("0", "false", "no", "off")


class ThreadTuner:
    """Keeps the faster thread count, measured on the caller's own work.

    Call `tick(work)` once per unit of work done (the rollout loop: once per step, work = environments that
    stepped). Time between ticks is grouped into windows of at least `window_s` seconds; each window gives a
    rate (work per second) at the count in effect. After the first two windows, then every `interval` windows,
    the tuner runs `probe_windows` windows at a neighbouring count and switches if the best of them beats the
    best of the last two windows at the current count by more than `margin` (a first probe window below
    `abort_below` x that ends the probe at once). A probe that loses doubles the interval (up to
    `max_interval`), so a settled choice costs little; a switch, or two windows in a row below `drop` x the
    recent median at more than one thread (the load changed), shortens it again. `clock` and `set_threads`
    are injected, so the decisions are testable.
    """

    def __init__(self, cap: int, set_threads: Callable[[int], None], start: int | None = None,
                 clock: Callable[[], float] = time.perf_counter, window_s: float = 0.025, probe_windows: int = 2,
                 first_interval: int = 8, max_interval: int = 64, margin: float = 0.05, drop: float = 0.5,
                 abort_below: float = 0.7):
        self.cap = max(1, int(cap))
        self.k = min(max(1, int(start if start is not None else self.cap)), self.cap)
        self.set_threads, self.clock = set_threads, clock
        self.window_s, self.probe_windows, self.margin, self.drop = window_s, probe_windows, margin, drop
        self.abort_below = abort_below
        self.first_interval, self.max_interval = first_interval, max_interval
        self.interval = first_interval
        self.windows_left = 2  # the first probe as soon as two windows give a baseline: a bad start costs little
        self.recent: deque[float] = deque(maxlen=8)  # rates of the latest windows at self.k
        self.low_windows = 0
        self.probe_target: int | None = None
        self.probe_rates: list[float] = []
        self.baseline = 0.0
        self.n_probes = 0
        self.log: list[tuple[str, int, int]] = []  # ("switch"|"keep", from, to) per finished probe
        self._t_window: float | None = None
        self._work = 0.0
        self.set_threads(self.k)

    @property
    def threads(self) -> int:
        """The count in effect now (the probe's while probing)."""
        return self.probe_target if self.probe_target is not None else self.k

    def tick(self, work: float = 1.0) -> None:
        now = self.clock()
        if self._t_window is None:  # the first tick only starts the clock
            self._t_window = now
            return
        self._work += work
        elapsed = now - self._t_window
        if elapsed < self.window_s:
            return
        rate = self._work / elapsed
        self._t_window, self._work = now, 0.0
        if self.probe_target is None:
            self._window_at_k(rate)
        else:
            self._window_probing(rate)

    def _candidates(self) -> list[int]:
        return [k for k in (self.k - 1, self.k + 1) if 1 <= k <= self.cap]

    def _window_at_k(self, rate: float) -> None:
        # slower than lately: the machine got busier; fewer threads may help (at one thread nothing would)
        if self.k > 1 and len(self.recent) >= 3 and rate < self.drop * statistics.median(self.recent):
            self.low_windows += 1
        else:
            self.low_windows = 0
        self.recent.append(rate)
        if self.low_windows >= 2:  # look again soon
            self.low_windows = 0
            self.interval = self.first_interval
            self.windows_left = min(self.windows_left, 0)
        self.windows_left -= 1
        candidates = self._candidates()
        if self.windows_left > 0 or not candidates or len(self.recent) < 2:
            return
        self.baseline = max(list(self.recent)[-2:])
        self.probe_target = candidates[self.n_probes % len(candidates)]
        self.n_probes += 1
        self.probe_rates = []
        self.set_threads(self.probe_target)

    def _window_probing(self, rate: float) -> None:
        self.probe_rates.append(rate)
        clearly_slower = rate < self.abort_below * self.baseline  # a losing probe ends after one window
        if len(self.probe_rates) < self.probe_windows and not clearly_slower:
            return
        target, self.probe_target = self.probe_target, None
        if max(self.probe_rates) > self.baseline * (1.0 + self.margin):
            self.log.append(("switch", self.k, target))
            self.k = target
            self.recent = deque(self.probe_rates, maxlen=self.recent.maxlen)
            self.interval = self.first_interval
        else:
            self.log.append(("keep", self.k, target))
            self.set_threads(self.k)
            self.interval = min(self.interval * 2, self.max_interval)
        self.low_windows = 0
        self.windows_left = self.interval


class FixedThreads:
    """The tuner's interface when there is nothing to choose (one CPU, or HWYSIM_ADAPTIVE_THREADS=0).

    With `set_threads`, the count is set on creation and `restore` set again by close()."""

    def __init__(self, threads: int, set_threads: Callable[[int], None] | None = None, restore: int | None = None):
        self.k = threads
        self.log: list = []
        self._set, self._restore = set_threads, restore
        if set_threads is not None:
            set_threads(threads)

    @property
    def threads(self) -> int:
        return self.k

    def tick(self, work: float = 1.0) -> None:
        pass

    def close(self) -> None:
        if self._set is not None and self._restore is not None:
            self._set(self._restore)


_numba_choice: int | None = None  # the count the last rollout settled on in this process: the next starts there


class NumbaThreadTuner(ThreadTuner):
    """ThreadTuner over numba.set_num_threads (the calling thread's count); close() restores the count it found."""

    def __init__(self, cap: int, start: int | None = None, **kwargs):
        self._restore = numba.get_num_threads()
        if start is None:
            start = _numba_choice if _numba_choice is not None else cap
        super().__init__(cap, numba.set_num_threads, start=min(start, cap), **kwargs)

    def close(self) -> None:
        global _numba_choice
        _numba_choice = self.k
        self.set_threads(self._restore)


def numba_thread_cap() -> int:
    return min(thread_cap(available_cpus(), os.environ), int(numba.config.NUMBA_NUM_THREADS))


def numba_thread_tuner() -> ThreadTuner | FixedThreads:
    """The tuner the rollout loop ticks once per step; FixedThreads when there is nothing to choose."""
    current = numba.get_num_threads()
    if not adaptive_enabled(os.environ):
        return FixedThreads(current)  # numba's own count, untouched
    cap = numba_thread_cap()
    if cap <= 1:  # e.g. an affinity mask of one CPU: numba's default count would still be all cores
        return FixedThreads(1, numba.set_num_threads, restore=current)
    return NumbaThreadTuner(cap)
