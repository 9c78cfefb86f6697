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


def replay_decisions(sim, commands: list, decision_steps: int, keep: np.ndarray) -> None:
    """The simulator's steps of the vector env's decisions, with nothing else: for each decision's (cmd_lane (E,),
    cmd_speed (E,) [m/s]) one step with the lane command, then decision_steps - 1 with `keep` (CMD_KEEP for every
    environment), as the env's decision kernel sends them; two step_batch calls a decision (one call holding the
    lane command over the decision's steps would start a second lane change where the first ends within it)."""
    for cmd_lane, cmd_speed in commands:
        sim.step(cmd_lane, cmd_speed)
        if decision_steps > 1:
            sim.step(keep, n_substeps=decision_steps - 1)


def benchmark_gym(n_envs: int = 256, decisions: int = 60, repeats: int = 5, track_name: str = "train",
                  threads: int | None = None) -> dict:
    """gym_overhead_ns_per_env_* of HighwayVectorEnv (the `hwysim bench` configuration: 0.1 s decisions,
    ~50 vehicles, ego + objects observation, random discrete actions) against the bare simulator, both on
    `threads` numba threads (default: hwysim.cpu.numba_thread_cap(), all the CPUs this process may use).

    The env's thread tuner is replaced by that fixed count for the measurement: the tuner probes a neighbouring
    count now and then and keeps whichever was faster, so a round of one side could run at another count than
    the bare round beside it.

    Each part is timed around its call in step() (a wrapper on the instance, the code unchanged). The bare
    simulator is a BatchSim of the env's configuration that replays each env round right after it
    (`replay_decisions`): from a copy of the state the round started from, the commands the env's decisions
    sent, with no observation and no reward. Both sides do the same simulator work, the ego's requested lane
    changes included (the replay ends in the env's state, bit for bit: tests/test_kernel_bench.py), and what
    differs is the env's own. `rule_kernels` is the decision kernel's call less the bare simulator's steps (the
    rule measures and the reward's per-step terms inside it), `advance_bookkeeping` the env's advance less that
    call (its Python: clearing the terms and event bits, the ego's distance so far, the kernel's arguments, the
    thread tuner, reading the terms back), `other` step()'s time less the parts, `total` step()'s time less the
    bare simulator's. Each difference is taken within a round (an env round and its replay) and the figure is
    its median over the rounds, which a host whose speed drifts between rounds moves less than a difference of
    two medians; the parts are medians over rounds. gym_overhead_fraction_of_sim is the median over the rounds
    of (env round / its replay) - 1."""
    from hwysim.benchmarks.gym import _config
    from hwysim.cpu import FixedThreads, numba_thread_cap
    from hwysim.gym import HighwayVectorEnv
    from hwysim.sim import BatchSim
    from hwysim.state import CMD_KEEP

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

    def bare_round(start: dict, commands: list) -> float:
        for name, array in start.items():
            getattr(bare.state, name)[...] = array
        t0 = time.perf_counter()
        replay_decisions(bare, commands, config.decision_steps, keep)
        return time.perf_counter() - t0

    for name, (path, attribute) in GYM_PARTS.items():
        wrap(_owner(envs, path), attribute, name)
    wrap(_owner(envs, ADVANCE_KERNEL[0]), ADVANCE_KERNEL[1], "advance_kernel")
    per_round, bare_rounds = [], []
    k = 0

    def env_round() -> tuple[dict, list]:
        """One round of the env; returns (the state it started from, each decision's (cmd_lane, cmd_speed))."""
        nonlocal k
        start = {name: array.copy() for name, array in envs.sim.state._asdict().items()}
        for name in spent:
            spent[name] = 0.0
        elapsed, commands = 0.0, []
        for _ in range(decisions):
            t0 = time.perf_counter()
            envs.step(actions[k % 8])
            elapsed += time.perf_counter() - t0
            commands.append((envs.core.cmd_lane.copy(), envs.core.cmd_speed.copy()))  # outside the timer
            k += 1
        per_round.append((elapsed, dict(spent)))
        return start, commands

    bare_round(*env_round())  # warm-up of both sides (compiles on a cold cache), not counted
    per_round.clear()
    for _ in range(repeats):
        bare_rounds.append(bare_round(*env_round()))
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
