"""hwysim/benchmarks/host.py: the host's reference workloads, whose IDM ring is checked like any kernel."""

import json
import math
import os

import numpy as np
import pytest

from hwysim.benchmarks.host import HOST_KEYS, _idm_ring_steps, machine_info, measure_host


def idm_ring_reference(x, v, length, ring_m, n_steps, dt):
    """The same IDM ring, written out one vehicle at a time in Python."""
    x, v = [list(row) for row in x], [list(row) for row in v]
    for e in range(len(x)):
        n = len(x[e])
        for _ in range(n_steps):
            for i in range(n):
                j = (i + 1) % n
                ahead = x[e][j] - x[e][i] - length[e][j]
                if ahead < 0.0:
                    ahead += ring_m[e]
                ahead = max(ahead, 0.1)
                s_star = 2.0 + max(0.0, v[e][i] * 1.5 + v[e][i] * (v[e][i] - v[e][j]) / (2.0 * math.sqrt(3.0)))
                acc = 1.5 * (1.0 - (v[e][i] / 30.0) ** 4 - (s_star / ahead) ** 2)
                v[e][i] = max(0.0, v[e][i] + acc * dt)
            for i in range(n):
                x[e][i] += v[e][i] * dt
                if x[e][i] >= ring_m[e]:
                    x[e][i] -= ring_m[e]
    return np.array(x), np.array(v)


def ring_state(n_envs=3, n_vehicles=12, seed=0):
    rng = np.random.default_rng(seed)
    ring_m = np.full(n_envs, 400.0)
    x = np.sort(rng.uniform(0.0, 400.0, (n_envs, n_vehicles)), axis=1)
    x[:, 1:] = np.maximum(x[:, 1:], x[:, :-1] + 6.0)  # at least a car length apart
    x %= 400.0
    x.sort(axis=1)
    v = rng.uniform(10.0, 30.0, (n_envs, n_vehicles))
    return x, v, np.full((n_envs, n_vehicles), 4.5), ring_m


def test_the_idm_ring_matches_its_reference():
    x, v, length, ring_m = ring_state()
    want_x, want_v = idm_ring_reference(x, v, length, ring_m, 300, 0.02)
    _idm_ring_steps(x, v, length, ring_m, 300, 0.02)
    np.testing.assert_allclose(v, want_v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(x, want_x, rtol=1e-12, atol=1e-9)


def test_nobody_drives_through_the_car_ahead_on_the_ring():
    """Dense ring (12 cars on 400 m): after 60 s of IDM every gap stays positive and speeds within [0, 30]."""
    x, v, length, ring_m = ring_state(seed=1)
    _idm_ring_steps(x, v, length, ring_m, 3000, 0.02)
    assert (v >= 0.0).all() and (v <= 30.0 + 1e-9).all()
    # vehicle i follows i + 1 (the last the first): bumper-to-bumper gaps, wrapped around the ring
    ahead = (np.roll(x, -1, axis=1) - x - np.roll(length, -1, axis=1)) % ring_m[:, None]
    assert (ahead > 1.0).all(), ahead.min()
    assert ahead.sum(axis=1) == pytest.approx(ring_m - length.sum(axis=1))  # no one overtook: gaps add up


def test_measure_host_gives_every_key_with_its_suffix():
    figures = measure_host("_end")
    assert sorted(figures) == sorted(key + "_end" for key in HOST_KEYS)
    assert all(math.isfinite(value) and value > 0.0 for value in figures.values())


def test_machine_info_names_the_cpu_kind_and_the_libraries():
    import numba
    import torch

    from planner.precision import cpu_has_native_bf16

    info = machine_info()
    assert sorted(info) == sorted(["host_cpu_model", "host_cpu_capability", "host_cpu_native_bf16", "host_cpus",
                                   "torch_version", "numba_version", "numpy_version"])
    assert isinstance(info["host_cpu_model"], str) and info["host_cpu_model"]
    assert info["host_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert info["host_cpu_native_bf16"] is cpu_has_native_bf16()
    assert 1 <= info["host_cpus"] <= (os.cpu_count() or 1)
    assert (info["torch_version"], info["numba_version"], info["numpy_version"]) == \
        (torch.__version__, numba.__version__, np.__version__)
    json.dumps(info)  # the bench prints it as JSON


def test_cpu_model_name_reads_proc_cpuinfo(tmp_path, monkeypatch):
    import hwysim.benchmarks.host as host

    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9R14\n")
    real_path = host.Path
    monkeypatch.setattr(host, "Path", lambda name: cpuinfo if name == "/proc/cpuinfo" else real_path(name))
    assert host.cpu_model_name() == "AMD EPYC 9R14"
