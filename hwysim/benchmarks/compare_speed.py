"""hwysim's Gymnasium vector env against EnvPool's C++ highway-v0 and highway-env, in one run, same settings.

    python -m hwysim.benchmarks.compare_speed [--seconds 10] [--json]

Settings (the same for every library): 50 Hz simulation, a decision every 0.1 s (5
simulation steps per environment step), about 50 vehicles per environment, random discrete actions.
hwysim: HighwayVectorEnv with 64 and 256 environments (object-list observation); EnvPool: `highway-v0`,
64 environments on as many threads as numba uses; highway-env: one `highway-v0` (Python). Each library is
measured only if it imports (envpool 1.2.5 and highway-env need their own environment: pip install
envpool==1.2.5 highway-env). Prints environment-steps/s and vehicle-updates/s per library.
"""
from __future__ import annotations

import argparse
import json
import time

import numba
import numpy as np


def _timed(step, seconds: float, per_call: int) -> float:
    step()  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n * per_call / (time.perf_counter() - t0)


def hwysim_rates(n_envs: int, seconds: float) -> dict:
    from hwysim.benchmarks.gym import _config  # lazy: the gym extra, only when hwysim is measured
    from hwysim.gym import HighwayVectorEnv

    envs = HighwayVectorEnv(n_envs, _config("train"))
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    rate = _timed(lambda: envs.step(rng.integers(0, 5, n_envs)), seconds, n_envs)
    vehicles = float(envs.sim.episodes.count.mean())
    return {"env_steps_per_s": rate, "vehicle_updates_per_s": rate * 5 * vehicles, "vehicles": vehicles}


def envpool_rates(n_envs: int, threads: int, seconds: float) -> dict:
    import envpool  # lazy: measured only where it imports (its own environment)

    env = envpool.make("highway-v0", env_type="gymnasium", num_envs=n_envs, num_threads=threads,
                       simulation_frequency=50, policy_frequency=10, vehicles_count=50, duration=10_000,
                       max_episode_steps=100_000)
    env.reset()
    rng = np.random.default_rng(0)
    rate = _timed(lambda: env.step(rng.integers(0, 5, n_envs)), seconds, n_envs)
    return {"env_steps_per_s": rate, "vehicle_updates_per_s": rate * 5 * 51, "vehicles": 51}


def highway_env_rates(seconds: float) -> dict:
    import gymnasium  # lazy: measured only where highway-env imports
    import highway_env  # noqa: F401  registers highway-v0

    env = gymnasium.make("highway-v0", config={"simulation_frequency": 50, "policy_frequency": 10,
                                                "vehicles_count": 50, "duration": 10_000})
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step():
        _, _, terminated, truncated, _ = env.step(int(rng.integers(0, 5)))
        if terminated or truncated:
            env.reset()

    rate = _timed(step, seconds, 1)
    vehicles = len(env.unwrapped.road.vehicles)
    return {"env_steps_per_s": rate, "vehicle_updates_per_s": rate * 5 * vehicles, "vehicles": vehicles}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.compare_speed", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="timed seconds per measurement")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    threads = int(numba.config.NUMBA_NUM_THREADS)
    runs = {"hwysim_64_envs": lambda: hwysim_rates(64, args.seconds),
            "hwysim_256_envs": lambda: hwysim_rates(256, args.seconds),
            f"envpool_64_envs_{threads}_threads": lambda: envpool_rates(64, threads, args.seconds),
            "highway_env": lambda: highway_env_rates(args.seconds)}
    results = {}
    for name, run in runs.items():
        try:
            results[name] = run()
        except ImportError as exc:
            results[name] = {"skipped": f"not installed ({exc.name})"}
        print(name, json.dumps(results[name]), flush=True)
    if args.json:
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
