"""The decorator of the simulator's hot-path kernels.

`hot_kernel` = `njit(cache=True, _nrt=False)`. Without the numba runtime, a call passes its array arguments
without atomic reference counting, which is most of the cost of a short kernel called per vehicle (the leader
search runs at less than half the time per vehicle this way; `hwysim bench` key sim_vehicle_updates_per_s). Such a kernel must
not allocate (no np.empty, no array results); views and scalars are fine. Kernels that allocate, and the
entry points called from Python, use plain `njit(cache=True)`.
"""
from numba import njit


def hot_kernel(function):
    return njit(cache=True, _nrt=False)(function)



# Threading layer of the prange kernels: numba's default (OpenMP where numba has it). OpenMP is several times
# faster than the workqueue layer on a quiet machine (`hwysim bench` key collect_samples_per_s), but when another
# process holds a core, every OpenMP parallel region waits for the descheduled thread. So the rollout loop
# chooses the thread count by measured speed (hwysim/cpu.py; key collect_samples_per_s_contended_fraction).
