"""The simulator's own step rate (no policy, no observation): `hwysim bench`'s sim_* keys and the simulator row
of hwysim.benchmarks.compare_speed. numpy and the simulator only, so it runs in another library's environment
(EnvPool's) with hwysim on PYTHONPATH."""
from __future__ import annotations

import statistics
import time

import numpy as np

from hwysim.sim import BatchSim
from hwysim.track import load_track

BENCH_ENVS = 256
BENCH_VEHICLES = 100  # per environment, ego included


def density_for(track, vehicles: int) -> float:
    """Density [veh/km] that puts `vehicles` (ego included) on the track."""
    return (vehicles - 1) / (track.ref_length_m / 1000.0)


def count_vehicle_steps(sim: BatchSim, steps_before: np.ndarray) -> int:
    return int(((sim.episodes.step - steps_before) * sim.episodes.count).sum())


def measure_step_rate(track_name: str = "train", n_envs: int = BENCH_ENVS, vehicles: int = BENCH_VEHICLES,
                      steps: int = 200, repeats: int = 5, seed: int = 0, steps_per_call: int = 10) -> dict:
    """Median vehicle-updates/s and env-steps/s over `repeats` runs of `steps` steps (after one warm-up run)."""
    track = load_track(track_name)
    density = density_for(track, vehicles)
    sim = BatchSim(track, n_envs, max_density_per_km=max(density, 35.0))
    sim.reset(np.arange(n_envs), np.full(n_envs, density), seed=seed)
    updates, env_steps = [], []
    for rep in range(repeats + 1):
        before = sim.episodes.step.copy()
        t0 = time.perf_counter()
        for _ in range(steps // steps_per_call):
            sim.step(n_substeps=steps_per_call)
        elapsed = time.perf_counter() - t0
        if rep == 0:
            continue  # warm-up
        updates.append(count_vehicle_steps(sim, before) / elapsed)
        env_steps.append(float((sim.episodes.step - before).sum()) / elapsed)
    return {
        "updates_per_s": statistics.median(updates),
        "env_steps_per_s": statistics.median(env_steps),
        "vehicles_per_env": float(sim.episodes.count.mean()),
    }
