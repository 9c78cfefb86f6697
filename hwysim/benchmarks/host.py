"""How fast the machine itself runs at the moment, on fixed workloads that hwysim's changes never touch.

A shared host's speed swings 2-4x from hour to hour; these keys put a bench run's figures in context. When a
figure and the host keys move together between two runs, the host moved; when the figure moves alone, the
code did. `hwysim bench` measures them at its start, again just before the planner's keys (`_planner`) and at
its end (`_end`), since the host can change within one run.

Keys:
  host_sgemm_gflops_fp32            torch.mm of two (768, 768) float32 matrices on torch's threads (the planner's
                                    linear layers run on the same MKL), GFLOP/s
  host_memory_copy_gb_per_s         numpy copy of 64 MiB into a preallocated array, bytes read + written per s
                                    (the loader's image passes and a decision's image gather move tens of MB)
  host_numba_idm_vehicle_updates_per_s   a plain numba IDM ring road (64 envs x 51 vehicles, one lane, no lane
                                    changes, 20 ms Euler steps) on numba's threads: the simulator's shapes
                                    without its model, an upper bound for its one-step calls
Each is the median of its repeats after a warm-up.

And what the run ran on (`machine_info`, measured once, at the start): the machine's kind changes what every
figure means (the development machine is a Sapphire Rapids with AMX on some days, an AMD EPYC with AVX2 only or
with AVX-512 on others), so a run names it:
  host_cpu_model                    the CPU's model name, as `lscpu` shows it (/proc/cpuinfo)
  host_cpu_capability               the vector instruction set torch's CPU kernels dispatch to (DEFAULT, AVX2,
                                    AVX512, ...: torch.backends.cpu.get_cpu_capability())
  host_cpu_native_bf16              AVX512-BF16 or AMX-BF16 present (the bench's bf16 keys exist only then)
  host_cpus                         the CPUs this process may run on (os.sched_getaffinity)
  torch_version, numba_version, numpy_version

    python -m hwysim.benchmarks.host       (prints all of these as one JSON line)
"""
from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
from numba import njit, prange

from hwysim.benchmarks.timing import median_seconds

IDM_ENVS, IDM_VEHICLES = 64, 51
IDM_DT_S = 0.02


def measure_sgemm_gflops(n: int = 768, repeats: int = 15) -> float:
    import torch

    generator = torch.Generator().manual_seed(0)
    a = torch.rand(n, n, generator=generator)  # (n, n) float32
    b = torch.rand(n, n, generator=generator)
    out = torch.empty(n, n)
    seconds = median_seconds(lambda: torch.mm(a, b, out=out), repeats)
    return 2.0 * n ** 3 / seconds / 1e9


def measure_memory_copy_gb_per_s(mib: int = 64, repeats: int = 15) -> float:
    source = np.ones(mib * 2 ** 20 // 8)  # float64
    target = np.empty_like(source)
    seconds = median_seconds(lambda: np.copyto(target, source), repeats)
    return 2.0 * source.nbytes / seconds / 1e9


@njit(cache=True, parallel=True)
def _idm_ring_steps(x, v, length, gap_m, n_steps, dt):
    """n_steps IDM Euler steps of x, v (E, N) [m, m/s] on rings of length gap_m[e] [m]: vehicle i follows i + 1
    (the last the first), so the order never changes. Fixed parameters (desired speed 30 m/s, headway 1.5 s,
    s0 2 m, a 1.5 m/s^2, b 2 m/s^2)."""
    for e in prange(x.shape[0]):
        n = x.shape[1]
        for _ in range(n_steps):
            for i in range(n):
                j = i + 1 if i + 1 < n else 0
                ahead = x[e, j] - x[e, i] - length[e, j]
                if ahead < 0.0:
                    ahead += gap_m[e]
                ahead = max(ahead, 0.1)
                dv = v[e, i] - v[e, j]
                s_star = 2.0 + max(0.0, v[e, i] * 1.5 + v[e, i] * dv / (2.0 * np.sqrt(1.5 * 2.0)))
                acc = 1.5 * (1.0 - (v[e, i] / 30.0) ** 4 - (s_star / ahead) ** 2)
                v[e, i] = max(0.0, v[e, i] + acc * dt)
            for i in range(n):
                x[e, i] += v[e, i] * dt
                if x[e, i] >= gap_m[e]:
                    x[e, i] -= gap_m[e]


def measure_numba_idm_updates_per_s(n_steps: int = 200, repeats: int = 9) -> float:
    ring_m = np.full(IDM_ENVS, 3000.0)  # (E,) ring lengths [m]: 17 vehicles/km
    x = np.linspace(0.0, 3000.0, IDM_VEHICLES, endpoint=False)[None, :].repeat(IDM_ENVS, 0)  # (E, N) [m]
    v = np.full((IDM_ENVS, IDM_VEHICLES), 25.0)  # (E, N) [m/s]
    length = np.full((IDM_ENVS, IDM_VEHICLES), 4.5)  # (E, N) [m]
    seconds = median_seconds(lambda: _idm_ring_steps(x, v, length, ring_m, n_steps, IDM_DT_S), repeats)
    return IDM_ENVS * IDM_VEHICLES * n_steps / seconds


HOST_KEYS = ("host_sgemm_gflops_fp32", "host_memory_copy_gb_per_s", "host_numba_idm_vehicle_updates_per_s")


def measure_host(suffix: str = "") -> dict:
    """The HOST_KEYS, each name followed by `suffix` (e.g. "_end")."""
    figures = (measure_sgemm_gflops(), measure_memory_copy_gb_per_s(), measure_numba_idm_updates_per_s())
    return {key + suffix: figure for key, figure in zip(HOST_KEYS, figures)}


def cpu_model_name() -> str:
    """The CPU's model name as `lscpu` shows it (/proc/cpuinfo), or the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict:
    """The host_cpu_* keys and the library versions (module docstring)."""
    import numba
    import torch

    from hwysim.cpu import available_cpus
    from planner.precision import cpu_has_native_bf16

    return {"host_cpu_model": cpu_model_name(), "host_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "host_cpu_native_bf16": cpu_has_native_bf16(), "host_cpus": available_cpus(),
            "torch_version": torch.__version__, "numba_version": numba.__version__, "numpy_version": np.__version__}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.host", description=__doc__.splitlines()[0])
    parser.parse_args(argv)
    print(json.dumps({**machine_info(), **measure_host()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
