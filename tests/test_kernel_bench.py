"""The per-kernel cost table (hwysim/benchmarks/kernels.py, stages.py): its stages and its timed step are the
step's own, in the step's order, and the tool gives every key on a tiny batch. No timed assertions."""
import json

import numpy as np
import pytest

from hwysim.benchmarks import cycle_counter
from hwysim.benchmarks.kernels import GYM_ROWS, benchmark_sim, main
from hwysim.benchmarks.stages import (
    N_STAGES, STAGES, Scratch, stage_args, state_arrays, step_timed_in_stages,
)
from hwysim.jit import entry_point
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.track import load_track

SIM_KEYS = [f"sim_ns_per_vehicle_{name}" for name in
            (*STAGES, "sum_of_kernels", "full_step", "call", "dispatch", "observation")]
IN_STEP_KEYS = [f"sim_ns_per_vehicle_in_step_{name}" for name in (*STAGES, "sum", "timer", "wall")]


def _twins(n_envs=4, density=30.0, max_steps=400):
    """Two identical batches; a short step budget so that episodes end (and are skipped) within the test."""
    params = SimParams(max_steps=max_steps)
    sims = [BatchSim(load_track("train"), n_envs, max_density_per_km=density, params=params) for _ in range(2)]
    for sim in sims:
        sim.reset(np.arange(n_envs), np.linspace(10.0, density, n_envs), seed=5)
    return sims


def _assert_same_state(a: BatchSim, b: BatchSim, where):
    for name, array in a.snapshot().items():
        assert np.array_equal(array, b.snapshot()[name]), (where, name)


def test_timed_stage_calls_reproduce_the_production_step():
    """Each stage's timed call (its compiled entry, on a copy of the state before it) leaves exactly the state
    the dispatcher call on the batch leaves, and the stages chained give step_batch's state, bit for bit, for
    every step, including the steps after episodes ended (budget of 400 steps, runs to 420)."""
    production, staged = _twins()
    scratch = Scratch(staged.n_envs, staged.road.lane_offset.shape[0], staged.capacity)
    copy_state = [a.copy() for a in state_arrays(staged)]
    copy_scratch = [a.copy() for a in scratch.arrays()]
    copy_args = stage_args(staged, copy_state, copy_scratch)
    entries = {name: entry_point(stage, copy_args) for name, stage in STAGES.items()}
    args = stage_args(staged, state_arrays(staged), scratch.arrays())
    for step in range(420):
        production.step()
        check = step % 50 == 0 or step >= 395
        for name, stage in STAGES.items():
            if check:
                for target, source in zip(copy_state + copy_scratch, state_arrays(staged) + scratch.arrays()):
                    np.copyto(target, source)
                entries[name](*copy_args)
            stage(*args)
            if check:
                for copied, original in zip(copy_state + copy_scratch, state_arrays(staged) + scratch.arrays()):
                    assert np.array_equal(copied, original), (step, name)
        _assert_same_state(production, staged, step)
    assert staged.episodes.done.all() and staged.episodes.step.max() == 400  # the last 20 steps skipped them all


@pytest.mark.skipif(not cycle_counter.AVAILABLE, reason="the cycle counter is read on x86-64 only")
def test_the_step_timed_in_stages_is_the_production_step_and_counts_every_stage():
    """Each environment's stages in turn, the cycle counter read between them: step_batch's state bit for bit
    for every step (episodes ending on the way), and every stage's interval counted."""
    production, timed = _twins()
    scratch = Scratch(timed.n_envs, timed.road.lane_offset.shape[0], timed.capacity)
    ticks = np.zeros(N_STAGES + 1, np.int64)
    for step in range(420):
        production.step()
        step_timed_in_stages(*stage_args(timed, state_arrays(timed), scratch.arrays()), ticks)
        _assert_same_state(production, timed, step)
    assert timed.episodes.done.all()
    assert (ticks > 0).all()  # each stage's intervals, and the reads' own cost
    assert (ticks[:N_STAGES] >= ticks[N_STAGES]).all()  # an interval holds a read at least


@pytest.mark.skipif(not cycle_counter.AVAILABLE, reason="the cycle counter is read on x86-64 only")
def test_the_cycle_counter_ticks_forward_at_a_positive_rate():
    rate = cycle_counter.ticks_per_second(0.01)
    assert rate > 1e6  # ticks per second: any x86-64 time-stamp counter runs at hundreds of MHz or more


def test_table_gives_every_key_non_negative():
    results = benchmark_sim(n_envs=2, vehicles=8, rounds=2, repeats=1, warmup_steps=5)
    for key in SIM_KEYS + (IN_STEP_KEYS if cycle_counter.AVAILABLE else []):
        assert key in results and np.isfinite(results[key]) and results[key] >= 0.0, key
    parts = sum(results[f"sim_ns_per_vehicle_{name}"] for name in STAGES)
    assert results["sim_ns_per_vehicle_sum_of_kernels"] == pytest.approx(parts)
    if cycle_counter.AVAILABLE:
        in_step = sum(results[f"sim_ns_per_vehicle_in_step_{name}"] for name in STAGES)
        assert results["sim_ns_per_vehicle_in_step_sum"] == pytest.approx(in_step)
    else:
        assert not any(key.startswith("sim_ns_per_vehicle_in_step_") for key in results)


def test_gym_overhead_gives_every_part():
    pytest.importorskip("gymnasium")
    from hwysim.benchmarks.gym_overhead import benchmark_gym

    results = benchmark_gym(n_envs=2, decisions=2, repeats=1)
    for name in GYM_ROWS:
        key = f"gym_overhead_ns_per_env_{name}"
        assert key in results and results[key] >= 0.0, key
    assert results["gym_sim_ns_per_env_substeps"] > 0.0
    env, sim = results["gym_env_ns_per_env_decision"], results["gym_sim_ns_per_env_substeps"]
    assert results["gym_overhead_ns_per_env_total"] == pytest.approx(max(env - sim, 0.0))
    assert results["gym_overhead_fraction_of_sim"] > -1.0
    # one round: the rows are differences within it, so they add up to the total (a row clipped at 0 only adds)
    rows = sum(results[f"gym_overhead_ns_per_env_{name}"] for name in GYM_ROWS if name != "total")
    clipped = ("rule_kernels", "advance_bookkeeping", "other")
    if all(results[f"gym_overhead_ns_per_env_{name}"] > 0.0 for name in clipped) and env > sim:
        assert rows == pytest.approx(results["gym_overhead_ns_per_env_total"])
    else:
        assert rows >= results["gym_overhead_ns_per_env_total"] - 1e-6


def test_gym_overhead_runs_both_sides_on_one_fixed_thread_count(monkeypatch):
    """The env's tuner would probe other counts between rounds; the measurement holds the given count on both
    sides (the env's decision kernel and the bare simulator's steps) and restores numba's after."""
    pytest.importorskip("gymnasium")
    import numba

    from hwysim.benchmarks.gym_overhead import benchmark_gym
    from hwysim.sim import BatchSim

    from hwysim.gym.core import HighwayCore

    before = numba.get_num_threads()
    seen = {"env": [], "bare": []}

    def spy(owner, name, side):
        inner = getattr(owner, name)

        def spying(self, *args, **kwargs):
            seen[side].append(numba.get_num_threads())
            return inner(self, *args, **kwargs)
        monkeypatch.setattr(owner, name, spying)

    spy(HighwayCore, "_advance_fused", "env")  # the env's decision kernel
    spy(BatchSim, "step", "bare")  # only the bare simulator steps through BatchSim.step
    results = benchmark_gym(n_envs=2, decisions=3, repeats=2, threads=1)
    assert results["gym_threads"] == 1
    assert seen["env"] and set(seen["env"]) == {1}
    assert seen["bare"] and set(seen["bare"]) == {1}
    assert numba.get_num_threads() == before


def test_command_line(capsys):
    assert main(["--envs", "2", "--vehicles", "6", "--rounds", "1", "--repeats", "1", "--gym-envs", "0",
                 "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert all(results[key] >= 0.0 for key in SIM_KEYS)
    assert main(["--envs", "0"]) == 2
    assert "must be" in capsys.readouterr().err


def test_the_bare_side_replays_the_envs_simulator_work_bit_for_bit():
    """The gym overhead's bare simulator, given a round's start state and its decisions' commands, ends where
    the env's simulator did (every environment whose episode did not end; the last call's event bits aside)."""
    pytest.importorskip("gymnasium")
    from hwysim.benchmarks.gym import _config
    from hwysim.benchmarks.gym_overhead import replay_decisions
    from hwysim.gym import HighwayVectorEnv
    from hwysim.state import CMD_KEEP, EI_EVENTS

    config = _config("train")
    envs = HighwayVectorEnv(6, config)
    envs.reset(seed=3)
    envs.action_space.seed(3)
    bare = BatchSim(envs.sim.track, 6, max_density_per_km=max(config.density_max, 1.0), params=config.sim_params())
    start = {name: array.copy() for name, array in envs.sim.state._asdict().items()}
    commands, ended, lane_commands = [], np.zeros(6, bool), 0
    for _ in range(40):
        _, _, terminated, truncated, _ = envs.step(envs.action_space.sample())
        ended |= terminated | truncated
        commands.append((envs.core.cmd_lane.copy(), envs.core.cmd_speed.copy()))
        lane_commands += int(np.sum(commands[-1][0] != CMD_KEEP))
    assert lane_commands > 10  # the ego's requests are part of the work replayed
    for name, array in start.items():
        getattr(bare.state, name)[...] = array
    replay_decisions(bare, commands, config.decision_steps, np.full(6, CMD_KEEP, np.int64))
    kept = ~ended
    assert kept.sum() >= 5
    for name, array in envs.sim.state._asdict().items():
        ours, replayed = array[kept], getattr(bare.state, name)[kept]
        if name == "env_i":
            ours, replayed = np.delete(ours, EI_EVENTS, axis=1), np.delete(replayed, EI_EVENTS, axis=1)
        np.testing.assert_array_equal(ours, replayed, err_msg=name)
