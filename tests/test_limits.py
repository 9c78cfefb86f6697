"""The memory estimates of hwysim/limits.py are lower bounds of what the code really allocates, no less: the
simulator state, the collection buffers and the memory limit's environment override."""
from __future__ import annotations

import tracemalloc

import numpy as np

from hwysim import limits


def test_sim_estimate_covers_a_real_batch_sim(train_track):
    from hwysim.observe import Observer
    from hwysim.sim import BatchSim

    n_envs, density = 16, 60.0
    tracemalloc.start()
    try:
        sim = BatchSim(train_track, n_envs, max_density_per_km=density)
        Observer(sim)
        used, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert sim.capacity == limits.sim_capacity(density, train_track.ref_length_m)
    estimate = limits.sim_bytes(n_envs, density, train_track.ref_length_m)
    assert used <= estimate <= 3 * used, (used, estimate)


def test_collect_estimate_covers_the_recorder_buffers():
    from hwysim.dataset.collect import EpisodeRecorder

    n_envs, steps = 4, 500
    recorder = EpisodeRecorder(n_envs, steps)
    allocated = sum(buffer.nbytes for buffer in recorder.buffers.values())
    estimate = limits.collect_bytes(n_envs, 2, steps)
    # the raw buffers of every environment plus the processed samples of the units in progress
    assert allocated < estimate
    assert estimate >= allocated + 2 * steps * (allocated / (n_envs * steps))


def test_memory_limit_override(monkeypatch):
    monkeypatch.setenv(limits.MEMORY_LIMIT_ENV, "2")
    assert limits.memory_limit_bytes() == 2 * 2 ** 30
    for bad in ("nan", "-1", "zero"):  # ignored: the default (80 % of physical memory) applies
        monkeypatch.setenv(limits.MEMORY_LIMIT_ENV, bad)
        assert limits.memory_limit_bytes() > 0
    monkeypatch.delenv(limits.MEMORY_LIMIT_ENV)
    assert limits.memory_limit_bytes() > 2 ** 28
    assert limits.format_bytes(3.2e9) == "3.2 GB" and np.isfinite(limits.train_bytes(256, 2))
