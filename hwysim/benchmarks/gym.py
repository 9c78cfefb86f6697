"""Speed of the Gymnasium environments (keys of `hwysim bench`), random actions, after warm-up.

  gym_vector_env_steps_per_s        HighwayVectorEnv, 256 environments, a decision every 0.1 s (5 steps of
                                    20 ms), object-list observation (ego + objects + mask), random meta-actions,
                                    ~50 vehicles per environment (train track, 14.1 veh/km)
  gym_vector_vehicle_updates_per_s  the same run in vehicle-updates (env steps x 5 x vehicles)
  gym_single_env_steps_per_s        HighwayEnv, one environment, the same settings (Python overhead per call)
"""
from __future__ import annotations

import json
import statistics
import time

import numpy as np

from hwysim.gym import EnvConfig, HighwayEnv, HighwayVectorEnv  # the `gym` extra: the suite skips this without it
from hwysim.track import load_track

BENCH_GYM_ENVS = 256
BENCH_GYM_VEHICLES = 50  # per environment, ego included


def _config(track_name: str):
    density = (BENCH_GYM_VEHICLES - 1) / (load_track(track_name).ref_length_m / 1000.0)
    return EnvConfig(track=track_name, density_min=density, density_max=density, decision_period_s=0.1,
                     observation=("ego", "objects"))


def _median_rate(step, n_calls: int, per_call: int, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n_calls):
            step()
        rates.append(n_calls * per_call / (time.perf_counter() - t0))
    return statistics.median(rates)


def measure_gym(quick: bool = False, track_name: str = "train") -> dict:
    config = _config(track_name)
    calls, repeats = (20, 3) if quick else (60, 5)
    envs = HighwayVectorEnv(BENCH_GYM_ENVS, config)
    envs.reset(seed=0)
    envs.action_space.seed(0)
    actions = [envs.action_space.sample() for _ in range(8)]
    k = iter(range(10 ** 9))
    step = lambda: envs.step(actions[next(k) % 8])  # noqa: E731
    _median_rate(step, 5, 1, 1)  # warm-up (compiles on a cold cache)
    vector = _median_rate(step, calls, BENCH_GYM_ENVS, repeats)
    vehicles = float(envs.sim.episodes.count.mean())
    envs.close()
    env = HighwayEnv(config)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def single_step():
        _, _, terminated, truncated, _ = env.step(int(rng.integers(0, 5)))
        if terminated or truncated:
            env.reset()

    _median_rate(single_step, 20, 1, 1)
    single = _median_rate(single_step, 10 * calls, 1, repeats)
    env.close()
    return {"gym_vector_env_steps_per_s": vector,
            "gym_vector_vehicle_updates_per_s": vector * config.decision_steps * vehicles,
            "gym_single_env_steps_per_s": single}


if __name__ == "__main__":
    print(json.dumps(measure_gym()))
