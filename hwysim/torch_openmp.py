"""torch's OpenMP runtime loaded with a short spin, before numba's loads (run by `import hwysim`).

torch's CPU threads wait for work by spinning GOMP_SPINCOUNT iterations, then sleeping. libgomp's default
(300,000) lets a thread spin through its time slice while its partner is descheduled by another process, so
training beside a busy process slows many times over; a passive wait (0) wakes a sleeping thread for each of
the thousands of small parallel regions of a training step and slows a quiet machine. TORCH_SPIN_COUNT is the
largest spin that keeps training beside one busy process at a useful share of its quiet speed (`hwysim bench`
key train_samples_per_s_small_cpu_contended_fraction; docs/results/performance-log.md). torch and numba load
separate copies of libgomp, each reading GOMP_SPINCOUNT once when it loads, so torch's copy gets the short spin
and numba's keeps the default. Nothing here imports torch or numba.
"""
from __future__ import annotations

import ctypes
import glob
import importlib.util
import os
import sys

TORCH_SPIN_COUNT = 3000  # GOMP_SPINCOUNT of torch's OpenMP threads (see the module docstring)


def preload_torch_openmp(environ=os.environ) -> str | None:
    """Load torch's OpenMP runtime now, with GOMP_SPINCOUNT=TORCH_SPIN_COUNT, unless the user chose a policy.

    libgomp reads its settings once, when it loads. torch ships its own copy (torch/lib/libgomp.so.1) and numba's
    OpenMP layer loads the system one (libgomp.so.1.0.0); whichever loads first with the soname libgomp.so.1
    serves torch too. So this runs at `import hwysim`, before any numba parallel region: torch's copy loads
    with the short spin, the variable is removed again right after, and numba's copy (loaded later under its own name)
    and child processes keep the default. Nothing is imported from torch (a few ms, no torch start-up); does
    nothing when torch is already imported, not installed, or ships no libgomp. Returns the library loaded.
    """
    if "torch" in sys.modules or "OMP_WAIT_POLICY" in environ or "GOMP_SPINCOUNT" in environ:
        return None
    try:
        spec = importlib.util.find_spec("torch")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    libraries = sorted(glob.glob(os.path.join(list(spec.submodule_search_locations)[0], "lib", "libgomp*.so*")))
    if not libraries:
        return None
    environ["GOMP_SPINCOUNT"] = str(TORCH_SPIN_COUNT)
    try:
        ctypes.CDLL(libraries[0])
    except OSError:
        return None
    finally:
        environ.pop("GOMP_SPINCOUNT", None)
    return libraries[0]
