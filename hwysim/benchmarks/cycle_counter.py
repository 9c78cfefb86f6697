"""The processor's cycle counter, readable inside numba kernels: for timing the parts of one compiled loop where
they run (hwysim/benchmarks/stages.py, `step_timed_in_stages`), which a timer called from Python cannot do.

On x86-64 `read_cycles()` is one `rdtsc` (LLVM's `llvm.readcyclecounter`): the time-stamp counter, which ticks at
a constant rate whatever the core's clock (`constant_tsc`, every x86-64 CPU of the last decade); a read costs
some 10-40 ns in a virtual machine. Elsewhere (AArch64 Linux traps the register LLVM reads there) `AVAILABLE` is
False and nothing here may be called.
"""
from __future__ import annotations

import platform
import time

from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

AVAILABLE = platform.machine().lower() in ("x86_64", "amd64")


@intrinsic
def read_cycles(typingctx):
    """() -> int64: the cycle counter now (in a kernel only; see AVAILABLE)."""
    def codegen(context, builder, signature, args):
        function = builder.module.declare_intrinsic("llvm.readcyclecounter",
                                                    fnty=ir.FunctionType(ir.IntType(64), []))
        return builder.call(function, [])
    return types.int64(), codegen


@njit(cache=True)
def _now() -> int:
    return read_cycles()


def ticks_per_second(seconds: float = 0.05) -> float:
    """The counter's rate, counted against time.perf_counter over `seconds` of sleep (its start and end reads
    each bracketed by the two clocks)."""
    _now()  # compiled (or loaded) before the interval
    t0, c0 = time.perf_counter(), _now()
    time.sleep(seconds)
    c1, t1 = _now(), time.perf_counter()
    return (c1 - c0) / (t1 - t0)
