"""hwysim's Gymnasium vector env against EnvPool's C++ highway-v0 and highway-env, in one run, same settings.

    python -m hwysim.benchmarks.compare_speed [--seconds 10] [--rounds 1] [--json]

Settings (the same for every library): 50 Hz simulation, a decision every 0.1 s (5
simulation steps per environment step), about 50 vehicles per environment, random discrete actions.
hwysim: HighwayVectorEnv with 64 and 256 environments (object-list observation), and the bare simulator
(BatchSim, 64 environments x 51 vehicles, one `step()` per 20 ms step as a policy loop calls it, no
observation); EnvPool: `highway-v0`, 64 environments on as many threads as numba uses; highway-env: one
`highway-v0` (Python). Each library is measured only if it imports (envpool 1.2.5 and highway-env need their
own environment: pip install envpool==1.2.5 highway-env, with hwysim on PYTHONPATH). Prints
environment-steps/s and vehicle-updates/s per library, then hwysim's ratios to EnvPool: the vector env's
env-steps/s (`gym_vector_env_steps_per_s` against EnvPool's) and the bare simulator's vehicle-updates/s
(`sim_vehicle_updates_per_s_one_step_calls` at 64 x 51 against EnvPool's 64 x 51).

On a shared host whose speed swings within a minute, a ratio of two figures measured seconds apart moves with
the swing: `--rounds N` measures every library N times in turn and prints each round's ratios and their
median (with the range) over the rounds.
"""
from __future__ import annotations

import argparse
import json
import statistics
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


def hwysim_sim_rates(seconds: float) -> dict:
    from hwysim.benchmarks.sim_rate import measure_step_rate

    steps = max(50, int(seconds * 50))  # about `seconds` per repeat at ~10 M vehicle-updates/s
    rate = measure_step_rate("train", n_envs=64, vehicles=51, steps=steps, repeats=3, steps_per_call=1)
    return {"env_steps_per_s": rate["env_steps_per_s"], "vehicle_updates_per_s": rate["updates_per_s"],
            "vehicles": rate["vehicles_per_env"]}


def ratios(results: dict) -> dict:
    """hwysim's figures over EnvPool's of the same run (empty where either was not measured)."""
    pool = next((v for k, v in results.items() if k.startswith("envpool") and "skipped" not in v), None)
    if pool is None:
        return {}
    out = {}
    for name, key in (("hwysim_64_envs", "env_steps_per_s"), ("hwysim_256_envs", "env_steps_per_s"),
                      ("hwysim_sim_64x51_one_step_calls", "vehicle_updates_per_s")):
        if "skipped" not in results.get(name, {"skipped": ""}):
            out[f"{name}_over_envpool_{key}"] = results[name][key] / pool[key]
    return out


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


def median_ratios(rounds: list[dict]) -> dict:
    """{ratio name: (median, lowest, highest)} over the rounds' ratios (ratios() of each round)."""
    per_round = [ratios(results) for results in rounds]
    names = [name for name in per_round[0] if all(name in r for r in per_round)] if per_round else []
    return {name: (statistics.median(r[name] for r in per_round), min(r[name] for r in per_round),
                   max(r[name] for r in per_round)) for name in names}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.compare_speed", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="timed seconds per measurement")
    p.add_argument("--rounds", type=int, default=1, help="measure every library this many times in turn; "
                                                         "each round's ratios and their median are printed")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error(f"--rounds must be a positive integer, got {args.rounds}")
    threads = int(numba.config.NUMBA_NUM_THREADS)
    runs = {"hwysim_64_envs": lambda: hwysim_rates(64, args.seconds),
            "hwysim_256_envs": lambda: hwysim_rates(256, args.seconds),
            "hwysim_sim_64x51_one_step_calls": lambda: hwysim_sim_rates(args.seconds),
            f"envpool_64_envs_{threads}_threads": lambda: envpool_rates(64, threads, args.seconds),
            "highway_env": lambda: highway_env_rates(args.seconds)}
    rounds = []
    for k in range(args.rounds):
        results = {}
        for name, run in runs.items():
            try:
                results[name] = run()
            except ImportError as exc:
                results[name] = {"skipped": f"not installed ({exc.name})"}
            print(name if args.rounds == 1 else f"round {k} {name}", json.dumps(results[name]), flush=True)
        for name, value in ratios(results).items():
            print(f"{name}: {value:.2f}x" if args.rounds == 1 else f"round {k} {name}: {value:.2f}x", flush=True)
        results["ratios"] = ratios(results)
        rounds.append(results)
    results = rounds[-1]
    if args.rounds > 1:
        results["rounds"] = rounds[:-1] + [dict(results)]
        results["ratios_median"] = median_ratios(rounds)
        for name, (median, low, high) in results["ratios_median"].items():
            print(f"{name}: median {median:.2f}x over {args.rounds} rounds ({low:.2f}-{high:.2f}x)")
    if args.json:
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
