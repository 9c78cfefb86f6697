"""The decorator of the simulator's hot-path kernels.

`hot_kernel` = `njit(cache=True, _nrt=False)`. Without the numba runtime, a call passes its array arguments
without atomic reference counting; measured on the leader search, 44 -> 18 ns per vehicle. Such a kernel must
not allocate (no np.empty, no array results); views and scalars are fine. Kernels that allocate, and the
entry points called from Python, use plain `njit(cache=True)`.
"""
import os

import numba
from numba import njit


def hot_kernel(function):
    return njit(cache=True, _nrt=False)(function)


# Threading layer of the prange kernels. On a shared machine another process often holds one of the cores;
# with the OpenMP layer every parallel region then waits for the descheduled thread (measured here with one
# core busy: 3.6-4.9 ms per region vs 0.74-1.0 ms with the workqueue layer and 0.79-1.34 ms on one thread).
# The workqueue layer degrades gracefully. A user's NUMBA_THREADING_LAYER setting wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"
