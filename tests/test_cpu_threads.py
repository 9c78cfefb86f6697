"""The thread count (hwysim/cpu.py): the cap from the affinity mask and the environment, and the tuner's
decisions on injected timings (a fake clock driven by a model of the machine's speed at each thread count)."""

import os
import subprocess
import sys
from pathlib import Path

import numba
import pytest

from hwysim.cpu import FixedThreads, ThreadTuner, _positive_int, adaptive_enabled, thread_cap

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- the cap
def test_cap_is_the_cpus_when_nothing_is_set():
    assert thread_cap(2, {}) == 2
    assert thread_cap(16, {"UNRELATED": "1"}) == 16
    assert thread_cap(0, {}) == 1  # never below one


@pytest.mark.parametrize("name", ["NUMBA_NUM_THREADS", "OMP_NUM_THREADS"])
def test_environment_counts_cap_but_never_raise(name):
    assert thread_cap(8, {name: "3"}) == 3
    assert thread_cap(2, {name: "8"}) == 2  # more threads than CPUs: the affinity mask wins
    assert thread_cap(8, {name: "1"}) == 1


def test_both_overrides_the_smaller_wins():
    assert thread_cap(8, {"NUMBA_NUM_THREADS": "4", "OMP_NUM_THREADS": "2"}) == 2
    assert thread_cap(8, {"NUMBA_NUM_THREADS": "2", "OMP_NUM_THREADS": "4"}) == 2


def test_openmp_list_and_bad_values():
    assert _positive_int("4,2") == 4  # OMP_NUM_THREADS may list one count per nesting level
    assert thread_cap(8, {"OMP_NUM_THREADS": "3,1"}) == 3
    for bad in ("", "abc", "0", "-2"):
        assert thread_cap(8, {"OMP_NUM_THREADS": bad}) == 8, bad


def test_opt_out():
    assert adaptive_enabled({})
    assert adaptive_enabled({"HWYSIM_ADAPTIVE_THREADS": "1"})
    for off in ("0", "false", "OFF", "no"):
        assert not adaptive_enabled({"HWYSIM_ADAPTIVE_THREADS": off})


_AFFINITY_PROBE = """
import os, sys
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
import numba
from hwysim.cpu import available_cpus, numba_thread_cap, numba_thread_tuner, FixedThreads
before = numba.get_num_threads()
tuner = numba_thread_tuner()
during = numba.get_num_threads()
tuner.close()
print(available_cpus(), numba_thread_cap(), isinstance(tuner, FixedThreads), before, during,
      numba.get_num_threads())
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no affinity masks on this OS")
def test_affinity_mask_of_one_cpu_means_one_thread_and_no_tuning():
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS")}
    env.update(PYTHONPATH=str(REPO), NUMBA_NUM_THREADS="2")  # numba's own count ignores the mask
    out = subprocess.run([sys.executable, "-c", _AFFINITY_PROBE], env=env, cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    # one CPU, cap one, nothing to tune; numba at 2 threads before, 1 during the rollout, 2 again after
    assert out.stdout.split() == ["1", "1", "True", "2", "1", "2"]


# --------------------------------------------------------------------------- the tuner on a model machine
class Machine:
    """Fake clock: each tick's work takes work / rate(k, t) seconds, rate given per thread count and time."""

    def __init__(self, rate, noise=0.0):
        self.t, self.rate, self.noise, self.n = 0.0, rate, noise, 0
        self.time_at: dict[int, float] = {}
        self.set_calls: list[int] = []

    def clock(self):
        return self.t

    def set_threads(self, k):
        self.set_calls.append(k)

    def run(self, tuner, seconds, work=32.0):
        end = self.t + seconds
        tuner.tick(work)
        while self.t < end:
            k = tuner.threads
            self.n += 1
            jitter = 1.0 + self.noise * (((self.n * 7919) % 201) / 100.0 - 1.0)  # deterministic, +-noise
            dt = work / self.rate(k, self.t) * jitter
            self.t += dt
            self.time_at[k] = self.time_at.get(k, 0.0) + dt
            tuner.tick(work)

    def share(self, k):
        return self.time_at.get(k, 0.0) / sum(self.time_at.values())


QUIET = {1: 10_000.0, 2: 15_000.0}  # env-steps/s: collection, 6.4 s at two threads vs 9.6 s at one
BUSY = {1: 8_500.0, 2: 2_300.0}  # beside a busy process: 11.2 s at one thread, 41.4 s at two


def tuner_on(machine, cap=2, **kw):
    return ThreadTuner(cap, machine.set_threads, clock=machine.clock, **kw)


def test_quiet_machine_keeps_all_threads_and_probes_rarely():
    m = Machine(lambda k, t: QUIET[k], noise=0.1)
    tuner = tuner_on(m)
    m.run(tuner, 10.0)
    assert tuner.k == 2
    assert all(decision == "keep" for decision, _, _ in tuner.log)
    assert m.share(1) < 0.04  # time in the probes
    work_done = sum(m.time_at[k] * QUIET[k] for k in m.time_at)
    assert work_done / (10.0 * QUIET[2]) > 0.98  # what they cost: under 2 % of the quiet throughput
    assert all(1 <= k <= 2 for k in m.set_calls)


def test_busy_machine_drops_to_one_thread_quickly():
    m = Machine(lambda k, t: BUSY[k], noise=0.1)
    tuner = tuner_on(m)
    m.run(tuner, 10.0)
    assert tuner.k == 1
    assert tuner.log[0] == ("switch", 2, 1)
    assert m.time_at[2] < 0.4  # seconds at the slow count: the start and the probes back up (1 window each)
    work_done = sum(m.time_at[k] * BUSY[k] for k in m.time_at)
    assert work_done / (10.0 * BUSY[1]) > 0.97  # throughput close to always running the right count


def test_follows_the_load_as_it_comes_and_goes():
    def rate(k, t):
        return BUSY[k] if 5.0 <= t < 25.0 else QUIET[k]

    m = Machine(rate, noise=0.05)
    tuner = tuner_on(m)
    m.run(tuner, 5.0)
    assert tuner.k == 2
    m.time_at.clear()
    m.run(tuner, 20.0)  # the busy phase
    assert tuner.k == 1 and m.share(1) > 0.9
    m.time_at.clear()
    m.run(tuner, 20.0)  # quiet again: found by the probes upward (their interval is at most 64 windows)
    assert tuner.k == 2 and m.share(2) > 0.7


def test_no_switch_for_differences_within_the_margin():
    m = Machine(lambda k, t: {1: 10_000.0, 2: 10_300.0}[k], noise=0.0)
    tuner = tuner_on(m)
    m.run(tuner, 10.0)
    assert tuner.k == 2 and {d for d, _, _ in tuner.log} == {"keep"}
    assert tuner.interval == tuner.max_interval  # probes back off when they keep losing


def test_two_shards_side_by_side_settle_on_one_thread_each():
    # each process sees the other's threads: two threads each wait for descheduled threads
    m = Machine(lambda k, t: {1: 9_000.0, 2: 4_000.0}[k], noise=0.1)
    tuner = tuner_on(m)
    m.run(tuner, 10.0)
    assert tuner.k == 1


def test_more_cores_climbs_to_the_best_count():
    rates = {1: 10_000.0, 2: 18_000.0, 3: 24_000.0, 4: 22_000.0}
    m = Machine(lambda k, t: rates[k], noise=0.05)
    tuner = tuner_on(m, cap=4, start=1)
    m.run(tuner, 20.0)
    assert tuner.k == 3
    assert all(1 <= k <= 4 for k in m.set_calls)


def test_start_is_clamped_and_the_first_tick_only_starts_the_clock():
    m = Machine(lambda k, t: QUIET[k])
    tuner = tuner_on(m, cap=2, start=5)
    assert tuner.k == 2 and m.set_calls == [2]
    tuner.tick(1e9)  # first tick: no window yet, whatever the work
    assert tuner.recent == type(tuner.recent)() and tuner._work == 0.0


def test_fixed_threads_has_the_same_interface():
    fixed = FixedThreads(3)
    fixed.tick(10)
    fixed.close()
    assert fixed.threads == 3 and fixed.log == []


# --------------------------------------------------------------------------- numba's count
@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs NUMBA_NUM_THREADS >= 2")
def test_numba_tuner_sets_and_restores_numba_threads():
    from hwysim.cpu import NumbaThreadTuner
    from hwysim.threads import thread_count

    before = numba.get_num_threads()
    tuner = NumbaThreadTuner(2, start=1)
    assert numba.get_num_threads() == 1 and thread_count() == 1  # the raster's ranges follow
    tuner.close()
    assert numba.get_num_threads() == before


# --------------------------------------------------------------------------- OpenMP wait policies
_WAIT_PROBE = """
import os
import numpy as np
import hwysim.sim  # import hwysim: torch's libgomp is loaded with a short spin here
assert "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ
sim = hwysim.sim.BatchSim(hwysim.track.load_track("train"), 2)  # numba's OpenMP layer loads at the first kernels
sim.reset(np.arange(2), np.full(2, 20.0), seed=0)
sim.step()
import torch
torch.ones(100_000).sum()
print(sorted(line.split()[-1] for line in open("/proc/self/maps") if "libgomp" in line and "r-xp" in line))
"""


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc/self/maps")
def test_torch_openmp_spins_briefly_and_numba_keeps_the_default():
    from hwysim.torch_openmp import TORCH_SPIN_COUNT

    pytest.importorskip("torch")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env.update(PYTHONPATH=str(REPO), OMP_DISPLAY_ENV="VERBOSE", NUMBA_NUM_THREADS="2", OMP_NUM_THREADS="2")
    out = subprocess.run([sys.executable, "-c", _WAIT_PROBE], env=env, cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    spins = [line.split("=")[1].strip() for line in (out.stdout + out.stderr).splitlines()
             if "GOMP_SPINCOUNT" in line]
    assert spins == [f"'{TORCH_SPIN_COUNT}'", "'300000'"], spins  # torch's copy first, then numba's (default)
    libraries = out.stdout.strip().splitlines()[-1]
    assert "torch/lib/libgomp" in libraries and "libgomp.so.1.0.0" in libraries  # two copies


def test_a_users_wait_policy_is_left_alone():
    from hwysim.torch_openmp import preload_torch_openmp

    assert preload_torch_openmp({"OMP_WAIT_POLICY": "ACTIVE"}) is None
    assert preload_torch_openmp({"GOMP_SPINCOUNT": "1000"}) is None


def test_numba_cap_follows_the_environment(monkeypatch):
    from hwysim.cpu import numba_thread_cap, numba_thread_tuner

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert numba_thread_cap() == 1
    before = numba.get_num_threads()
    tuner = numba_thread_tuner()
    assert isinstance(tuner, FixedThreads) and tuner.threads == 1
    tuner.close()
    assert numba.get_num_threads() == before
    monkeypatch.delenv("OMP_NUM_THREADS")
    monkeypatch.setenv("HWYSIM_ADAPTIVE_THREADS", "0")
    tuner = numba_thread_tuner()
    assert isinstance(tuner, FixedThreads) and tuner.threads == before == numba.get_num_threads()


def test_noisy_machine_at_one_thread_backs_off_its_probes():
    # rates jumping by +-40 % from window to window (other processes come and go): no probe storm
    m = Machine(lambda k, t: BUSY[k], noise=0.4)
    tuner = tuner_on(m)
    m.run(tuner, 20.0)
    assert tuner.k == 1
    assert tuner.n_probes <= 20  # 25 ms windows, intervals doubling to 64 windows: ~13 probes in 20 s
    assert m.share(2) < 0.03
