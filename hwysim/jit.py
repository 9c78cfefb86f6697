"""The decorator of the simulator's hot-path kernels.

`hot_kernel` = `njit(cache=True, _nrt=False)`. Without the numba runtime, a call passes its array arguments
without atomic reference counting; measured on the leader search, 44 -> 18 ns per vehicle. Such a kernel must
not allocate (no np.empty, no array results); views and scalars are fine. Kernels that allocate, and the
entry points called from Python, use plain `njit(cache=True)`.
"""
from numba import njit


def hot_kernel(function):
    return njit(cache=True, _nrt=False)(function)
