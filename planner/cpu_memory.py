"""Keep freed memory inside a CPU training process (glibc's malloc), so that big tensors stop costing page faults.

PyTorch's CPU allocator hands every tensor's memory back to malloc when the tensor is freed, and glibc's malloc
serves a block above its mmap threshold (32 MB at most) with a fresh mmap and unmaps it again on free. A
training step of the `paper` preset allocates and frees tensors of up to 82 MB every step (the ResNet stem's
(256, 64, 50, 25) activations and their gradients), so each step faults their pages in again: tens of
thousands of minor page faults per forward and backward pass as glibc ships, none once this has run. The paper
preset trains a few per cent faster with it, for a somewhat higher peak memory (`hwysim bench` key
train_samples_per_s_paper_cpu); the small preset's tensors are small and gain nothing measurable.

`keep_freed_memory` turns mmap off for malloc (M_MMAP_MAX = 0, so every block comes from the heap) and keeps up
to 2 GiB of freed memory at the heap's top instead of returning it (M_TRIM_THRESHOLD), so a step reuses the
previous step's pages. PyTorch's own CPU tuning guide reaches the same by preloading jemalloc or tcmalloc; this
needs no extra library. The cost: the process keeps its peak heap for its lifetime (a training process holds it
anyway). `hwysim train` calls it on a CPU, and the training benchmark does the same (hwysim/benchmarks/training.py;
`hwysim bench` measures the decision rate after it, in the same process).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1  # glibc's <malloc.h> parameter numbers
M_MMAP_MAX = -4
KEPT_FREE_BYTES = 2**31 - 1  # mallopt takes a C int: the most freed memory the heap's top keeps (2 GiB)


def keep_freed_memory() -> bool:
    """Make this process's malloc reuse freed memory instead of returning it to the system; True if applied.

    A no-op returning False where malloc is not glibc's (macOS, Windows, musl). Process-wide and not undone.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return False
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, KEPT_FREE_BYTES))
