"""The Gymnasium vector env's own cost per decision, per part, against the bare simulator's steps (the vector
env rows of `python -m hwysim.benchmarks.kernels` and of `hwysim bench`; key list in hwysim/benchmarks/kernels.py).
"""
from __future__ import annotations

import statistics
import time

import numba
import numpy as np

GYM_PARTS = {  # key suffix -> (object path on the env, attribute): what HighwayVectorEnv.step calls
    "decode": ("core", "decode"),
    "advance": ("core", "advance"),  # the simulator's steps and the reward's per-step rule terms, one call
    "reward": ("core", "outcome"),
    "autoreset": ("", "_autoreset"),
    "observe": ("core", "observe"),
    "observation_dict": ("core", "build"),
    "infos": ("core", "infos"),
}
ADVANCE_KERNEL = ("core", "_advance_decision")  # inside `advance`: the decision kernel's call (its entry point)


def _owner(env, path: str):
    for name in filter(None, path.split(".")):
        env = getattr(env, name)
    return env


def benchmark_gym(n_envs: int = 256, decisions: int = 60, repeats: int = 5, track_name: str = "train",
                  threads: int | None = None) -> dict:
    """gym_overhead_ns_per_env_* of HighwayVectorEnv (the `hwysim bench` configuration: 0.1 s decisions,
    ~50 vehicles, ego + objects observation, random discrete actions) against the bare simulator, both on
    `threads` numba threads (default: hwysim.cpu.numba_thread_cap(), all the CPUs this process may use).

    The env's thread tuner is replaced by that fixed count for the measurement: the tuner probes a neighbouring
    count now and then and keeps whichever was faster, so a round of one side could run at another count than
    the bare round beside it.

    Each part is timed around its call in step() (a wrapper on the instance, the code unchanged). The bare
    simulator is a BatchSim of the env's configuration given a copy of the env's state at the start of each
    round and advanced the same number of decisions, each one `step(n_substeps=decision_steps)` call (the
    simulator's fastest form: no observation, no reward); rounds of the env and of the bare simulator alternate.
    `rule_kernels` is the decision kernel's call less the bare simulator's steps (the reward's rule terms inside
    it), `advance_bookkeeping` the env's advance less that call (its Python: clearing the terms, the ego's
    distance, the kernel's arguments, the thread tuner, reading the terms back), `other` step()'s time less the
    parts, `total` step()'s time less the bare simulator's. Each difference is taken within a round (an env
    round and the bare round next to it: the two sides of a pair run back to back, in alternating order) and
    the figure is its median over the rounds, which a host whose speed drifts between rounds moves less than a
    difference of two medians; the parts are medians over rounds. gym_overhead_fraction_of_sim is the median
    over the rounds of (env round / the bare round next to it) - 1."""
    from hwysim.benchmarks.gym import _config
    from hwysim.gym import HighwayVectorEnv
    from hwysim.sim import BatchSim
    from hwysim.state import CMD_KEEP

    from hwysim.cpu import FixedThreads, numba_thread_cap

    threads = numba_thread_cap() if threads is None else int(threads)
    config = _config(track_name)
    envs = HighwayVectorEnv(n_envs, config)
    envs.core.tuner.close()
    envs.core.tuner = FixedThreads(threads, numba.set_num_threads, restore=numba.get_num_threads())
    envs.reset(seed=0)
    envs.action_space.seed(0)
    actions = [envs.action_space.sample() for _ in range(8)]
    spent = {name: 0.0 for name in (*GYM_PARTS, "advance_kernel")}
    bare = BatchSim(envs.sim.track, n_envs, max_density_per_km=max(config.density_max, 1.0),
                    params=config.sim_params())  # the env's own construction (hwysim/gym/core.py)
    keep = np.full(n_envs, CMD_KEEP, np.int64)

    def wrap(owner, attribute: str, name: str):
        inner = getattr(owner, attribute)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            spent[name] += time.perf_counter() - t0
            return out
        setattr(owner, attribute, timed)

    def bare_round() -> float:
        for name, array in envs.sim.state._asdict().items():
            getattr(bare.state, name)[...] = array
        speed = envs.core.cmd_speed.copy()
        bare.step(keep, speed, n_substeps=config.decision_steps)  # warm (and compiled) before the timer
        t0 = time.perf_counter()
        for _ in range(decisions):
            bare.step(keep, speed, n_substeps=config.decision_steps)
        return time.perf_counter() - t0

    for name, (path, attribute) in GYM_PARTS.items():
        wrap(_owner(envs, path), attribute, name)
    wrap(_owner(envs, ADVANCE_KERNEL[0]), ADVANCE_KERNEL[1], "advance_kernel")
    for k in range(5):  # warm-up (compiles on a cold cache)
        envs.step(actions[k % 8])
    per_round, bare_rounds = [], []
    k = 0

    def env_round() -> None:
        nonlocal k
        for name in spent:
            spent[name] = 0.0
        t0 = time.perf_counter()
        for _ in range(decisions):
            envs.step(actions[k % 8])
            k += 1
        per_round.append((time.perf_counter() - t0, dict(spent)))

    for r in range(repeats):
        if r % 2 == 0:
            env_round()
            bare_rounds.append(bare_round())
        else:  # the bare round first: from the state the previous env round left, as in even rounds
            bare_rounds.append(bare_round())
            env_round()
    envs.close()
    per_env = 1e9 / (decisions * n_envs)  # seconds of a round -> ns per environment and decision

    def median(values) -> float:
        return statistics.median(values) * per_env

    def paired(difference) -> float:  # median over rounds of a difference within the round, >= 0
        return max(median(difference(t, parts, b) for (t, parts), b in zip(per_round, bare_rounds)), 0.0)

    out = {f"gym_overhead_ns_per_env_{name}": median(parts[name] for _, parts in per_round)
           for name in GYM_PARTS if name != "advance"}
    out["gym_overhead_ns_per_env_rule_kernels"] = paired(lambda t, parts, b: parts["advance_kernel"] - b)
    out["gym_overhead_ns_per_env_advance_bookkeeping"] = paired(
        lambda t, parts, b: parts["advance"] - parts["advance_kernel"])
    out["gym_overhead_ns_per_env_other"] = paired(lambda t, parts, b: t - sum(parts[name] for name in GYM_PARTS))
    out["gym_overhead_ns_per_env_total"] = paired(lambda t, parts, b: t - b)
    out["gym_env_ns_per_env_decision"] = median(t for t, _ in per_round)
    out["gym_sim_ns_per_env_substeps"] = median(bare_rounds)
    out["gym_overhead_fraction_of_sim"] = statistics.median(
        t / max(b, 1e-12) for (t, _), b in zip(per_round, bare_rounds)) - 1.0
    out["gym_threads"] = threads
    return out


GYM_ROWS = ("decode", "rule_kernels", "advance_bookkeeping", "reward", "autoreset", "observe", "observation_dict",
            "infos", "other", "total")  # gym_overhead_ns_per_env_<row>
