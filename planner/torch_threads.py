"""torch's CPU thread count changed for a block of work, with MKL's own thread choice given back afterwards.

`torch.set_num_threads(n)` does more than set torch's OpenMP thread count: it also pins MKL to n threads for every
call (`mkl_set_num_threads_local(n)`) and turns MKL's dynamic adjustment off (`mkl_set_dynamic(0)`). A process that
never sets torch's thread count keeps MKL's defaults, where MKL picks the threads per call itself and runs the
small matrix products of the small planner preset on fewer of them, which trains it faster. So code that only
needs another count for a while should not leave a training or deciding process pinned: `torch_threads` sets the
count for a block and, after it, puts back the count and MKL's defaults. That recovers most of the speed, not
all (a process that called `torch.set_num_threads` at all, even to the count it had, trained slower than one
that never did, for reasons not found), so work that must leave a process as it found it runs in a process of
its own, as `hwysim bench` measures a DataLoader worker's job (hwysim/benchmarks/training.py). The measurements
are on docs/results/performance-log.md.
"""
from __future__ import annotations

import ctypes
import functools
import os
from contextlib import contextmanager

import torch

__all__ = ["torch_threads", "restore_mkl_thread_choice"]


@functools.cache
def _torch_mkl() -> ctypes.CDLL | None:
    """torch's CPU library, where it carries MKL's service functions (the Linux and Windows x86 wheels); else None."""
    if not torch.backends.mkl.is_available():
        return None
    lib_dir = os.path.join(os.path.dirname(torch.__file__), "lib")
    for name in ("libtorch_cpu.so", "torch_cpu.dll"):
        path = os.path.join(lib_dir, name)
        if not os.path.exists(path):
            continue
        try:
            lib = ctypes.CDLL(path)  # already loaded by `import torch`: the same handle, nothing loads again
        except OSError:
            return None
        if hasattr(lib, "MKL_Set_Dynamic") and hasattr(lib, "MKL_Set_Num_Threads_Local"):
            lib.MKL_Set_Dynamic.argtypes = [ctypes.c_int]
            lib.MKL_Set_Num_Threads_Local.argtypes = [ctypes.c_int]
            lib.MKL_Set_Num_Threads_Local.restype = ctypes.c_int
            return lib
    return None


def restore_mkl_thread_choice() -> bool:
    """Give MKL back its defaults (no per-thread count, dynamic adjustment on); False where torch has no MKL."""
    lib = _torch_mkl()
    if lib is None:
        return False
    lib.MKL_Set_Num_Threads_Local(0)  # 0: this thread follows MKL's global count again
    lib.MKL_Set_Dynamic(1)
    return True


@contextmanager
def torch_threads(n: int):
    """torch.set_num_threads(n) inside the block; afterwards the count found before and MKL's defaults."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
        restore_mkl_thread_choice()
