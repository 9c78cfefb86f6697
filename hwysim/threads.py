"""Run a nogil numba kernel over contiguous ranges of environments on a few threads.

For kernels whose `parallel=True` version compiles slowly. Each call costs about 100 us of thread hand-off,
so the simulator's step (about 1 ms per batch) uses numba's prange instead. Items must be independent, so
results do not depend on the thread count. The count is numba's for the calling thread (numba.get_num_threads():
`NUMBA_NUM_THREADS` at most, lowered at runtime by the rollout's thread tuner, hwysim/cpu.py).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numba

_pool: ThreadPoolExecutor | None = None


def thread_count() -> int:
    return max(1, int(numba.get_num_threads()))


def _executor() -> ThreadPoolExecutor:
    global _pool
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=max(1, int(numba.config.NUMBA_NUM_THREADS)),
                                   thread_name_prefix="hwysim")
    return _pool


def run_ranges(kernel, n_items: int, *args) -> None:
    """Call kernel(*args, start, stop) over [0, n_items) split into one contiguous range per thread."""
    n_threads = min(thread_count(), n_items)
    if n_threads <= 1:
        kernel(*args, 0, n_items)
        return
    bounds = [n_items * t // n_threads for t in range(n_threads + 1)]
    futures = [_executor().submit(kernel, *args, bounds[t], bounds[t + 1]) for t in range(1, n_threads)]
    kernel(*args, bounds[0], bounds[1])  # the calling thread takes the first range
    for future in futures:
        future.result()
