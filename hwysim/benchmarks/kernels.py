"""Where a simulator step's time goes: each stage of hwysim.step.step_env timed on its own and where it runs in
the step, in nanoseconds per vehicle and step, against the full step; and the Gymnasium vector env's own cost per
decision, per part (hwysim/benchmarks/gym_overhead.py).

    python -m hwysim.benchmarks.kernels [--envs 64 --vehicles 51] [--rounds 120] [--threads 1] [--json]

The stages are the step's own kernels in the step's order (hwysim/benchmarks/stages.py): chained, they give the
state `step_batch(n_substeps=1)` gives, bit for bit (tests/test_kernel_bench.py). A warmed-up batch
(`WARMUP_STEPS` steps after the reset) is advanced one full step per round, and in each round, on fresh copies
of the state (the copy outside the timer):
  - on its own: stage k's loop over every environment, on the state before stage k, timed from Python;
  - in the step: `step_timed_in_stages` on the state before the step, each environment's stages in turn as
    step_env runs them (its arrays in cache from the stage before), the cycle counter read between stages
    (x86-64 only: hwysim/benchmarks/cycle_counter.py), one read's cost taken off each stage;
  - the full step (step_batch(n_substeps=1) at its compiled entry).
A figure is the mean over the rounds (so that the staggered MOBIL decisions of different steps are all in it,
and the parts add up). Everything runs on `threads` numba threads (default 1: ns per vehicle on one core).

`repeats` (the timed calls per stage and round, their median) defaults to 1, and the figures come from many
rounds instead: a kernel run again on the same state finds the branch predictor trained on that state's
outcomes, which a policy loop calling one step at a time over many environments never does (the stages' sum then
came out well under the one-step call).

Keys (`hwysim bench`):
  sim_ns_per_vehicle_<stage>        each stage below; ns per vehicle of the running environments, per step
  sim_ns_per_vehicle_sum_of_kernels the stages' sum (observation not included: it is not part of the step)
  sim_ns_per_vehicle_full_step      step_batch(n_substeps=1) on the same states
  sim_ns_per_vehicle_in_step_<stage>  each stage timed inside the step (x86-64; `_sum` their sum, `_timer` the
                                    cycle reads' cost taken off them, `_wall` the timed step's whole time)
  sim_ns_per_vehicle_call           a call at a stage's entry that does nothing (the arguments' unboxing and
                                    the timer's own reading), taken off each stage's figure and the full
                                    step's: the stages are eight calls where the step is one, and the call is
                                    not any stage's work
  sim_ns_per_vehicle_dispatch       what BatchSim.step's way of calling step_batch adds to that (its
                                    hwysim.jit.EntryCache: the argument tuple and the owners' check; the
                                    stages and the full step above are called at their machine-code entry,
                                    hwysim.jit.entry_point, which numba's per-call typing of the arguments,
                                    about 15 us, would otherwise add to every call)
  sim_ns_per_vehicle_observation    hwysim.observe.Observer.observe() after the step (the policy's input)
  gym_overhead_ns_per_env_<part>    HighwayVectorEnv.step's own work per environment and decision (0.1 s,
                                    5 steps of 20 ms), per part (`GYM_ROWS`); `_total` is the env's step less
                                    `gym_sim_ns_per_env_substeps`, the bare simulator's 5 steps (the env
                                    round replayed: its start state, its decisions' commands; see
                                    gym_overhead.py), both on gym_threads numba threads;
                                    gym_overhead_fraction_of_sim: the median over rounds of the env's time /
                                    the bare simulator's, less 1
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numba
import numpy as np

from hwysim.benchmarks import cycle_counter
from hwysim.benchmarks.gym_overhead import GYM_ROWS, benchmark_gym
from hwysim.benchmarks.stages import (
    N_STAGES, STAGES, Scratch, stage_args, stage_call, state_arrays, step_timed_in_stages,
)
from hwysim.jit import EntryCache, entry_point
from hwysim.observe import Observer
from hwysim.sim import BatchSim
from hwysim.step import step_batch
from hwysim.track import load_track

WARMUP_STEPS = 250  # [steps] 5 s after the reset: the spawn's side-by-side start has sorted itself out


def _copy_into(targets: list[np.ndarray], sources: list[np.ndarray]) -> None:
    for target, source in zip(targets, sources):
        np.copyto(target, source)


def _timed(call, targets: list[np.ndarray], sources: list[np.ndarray], repeats: int) -> float:
    """Median seconds of call() over `repeats`, each on a fresh copy of sources in targets."""
    times = []
    for _ in range(repeats):
        _copy_into(targets, sources)
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def benchmark_sim(n_envs: int = 64, vehicles: int = 51, rounds: int = 120, repeats: int = 1, threads: int = 1,
                  track_name: str = "train", seed: int = 0, warmup_steps: int = WARMUP_STEPS) -> dict:
    """sim_ns_per_vehicle_* (see the module docstring) on `n_envs` x `vehicles` (ego included)."""
    track = load_track(track_name)
    density = (vehicles - 1) / (track.ref_length_m / 1000.0)
    sim = BatchSim(track, n_envs, max_density_per_km=max(density, 35.0))
    sim.reset(np.arange(n_envs), density, seed=seed)
    observer = Observer(sim)
    previous_threads = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        sim.step(n_substeps=warmup_steps)
        scratch = Scratch(n_envs, sim.road.lane_offset.shape[0], sim.capacity)
        work_state = [a.copy() for a in state_arrays(sim)]
        work_scratch = [a.copy() for a in scratch.arrays()]
        work_args = stage_args(sim, work_state, work_scratch)
        r = sim.road
        full_args = (*work_state, sim.state.key, r.segs, r.zones, r.cells, r.lane_offset, r.ref_length, sim.params,
                     sim.decision_steps, np.int64(1), *sim.scratch)
        full_owners = (*work_state, sim.road, sim.params, sim.scratch)
        step_entry = entry_point(step_batch, full_args)
        through_cache = EntryCache(step_batch)  # as BatchSim.step calls it; looked up here, not in a round
        through_cache(full_owners, full_args)  # on the work copies, overwritten before every timed call
        entries = {name: entry_point(stage, work_args) for name, stage in STAGES.items()}
        call_entry = entry_point(stage_call, work_args)
        ticks = np.zeros(N_STAGES + 1, np.int64)  # step_timed_in_stages' counts, summed over the rounds
        timed_args = (*work_args, ticks)
        timed_entry = entry_point(step_timed_in_stages, timed_args) if cycle_counter.AVAILABLE else None
        observer.observe()  # compiled before the rounds (a single timed call per round would include it)
        seconds = {name: [] for name in (*STAGES, "full_step", "dispatch", "observation", "call", "in_step_wall")}
        vehicle_steps = []
        for _ in range(rounds):
            running = sim.episodes.done == 0
            vehicle_steps.append(int(sim.episodes.count[running].sum()))
            before = [a.copy() for a in state_arrays(sim)]
            seconds["full_step"].append(_timed(lambda: step_entry(*full_args), work_state, before, repeats))
            through_step = _timed(lambda: through_cache(full_owners, full_args), work_state, before, repeats)
            seconds["dispatch"].append(max(through_step - seconds["full_step"][-1], 0.0))
            if timed_entry is not None:  # the step once more, each environment's stages timed where they run
                # (once per round whatever `repeats`: its ticks add up over every call)
                seconds["in_step_wall"].append(_timed(lambda: timed_entry(*timed_args), work_state, before, 1))
            args = stage_args(sim, state_arrays(sim), scratch.arrays())
            for name, stage in STAGES.items():
                snapshot = [a.copy() for a in state_arrays(sim)] + [a.copy() for a in scratch.arrays()]
                seconds[name].append(_timed(lambda: entries[name](*work_args), work_state + work_scratch,
                                            snapshot, repeats))
                stage(*args)  # the batch itself moves on by this stage
            seconds["observation"].append(_timed(observer.observe, [], [], repeats))
            seconds["call"].append(_timed(lambda: call_entry(*work_args), [], [], repeats))
            finished = np.flatnonzero(sim.episodes.done)
            if finished.size:  # keep every environment running
                sim.reset(sim.episodes.episode[finished] + n_envs, density, seed=seed, env_ids=finished)
    finally:
        numba.set_num_threads(previous_threads)
    per_vehicle = lambda name: 1e9 * sum(seconds[name]) / max(sum(vehicle_steps), 1)  # noqa: E731
    call = per_vehicle("call")  # every stage and the full step is one call at its entry: its cost taken off
    results = {f"sim_ns_per_vehicle_{name}": max(per_vehicle(name) - call, 0.0) for name in STAGES}
    results["sim_ns_per_vehicle_sum_of_kernels"] = sum(results.values())
    results["sim_ns_per_vehicle_full_step"] = max(per_vehicle("full_step") - call, 0.0)
    results["sim_ns_per_vehicle_call"] = call
    results["sim_ns_per_vehicle_dispatch"] = per_vehicle("dispatch")
    results["sim_ns_per_vehicle_observation"] = per_vehicle("observation")
    if timed_entry is not None:
        results.update(_in_step_results(ticks, sum(vehicle_steps), per_vehicle("in_step_wall") - call))
    results["sim_kernel_table_envs"] = n_envs
    results["sim_kernel_table_vehicles_per_env"] = sum(vehicle_steps) / max(rounds * n_envs, 1)
    results["sim_kernel_table_threads"] = threads
    return results


def _in_step_results(ticks: np.ndarray, vehicle_steps: int, wall_ns_per_vehicle: float) -> dict:
    """sim_ns_per_vehicle_in_step_* from step_timed_in_stages' ticks summed over the rounds (N_STAGES + 1,)."""
    ns_per_tick_vehicle = 1e9 / cycle_counter.ticks_per_second() / max(vehicle_steps, 1)
    read = ticks[N_STAGES]  # one read's cost, in every stage's interval once
    results = {f"sim_ns_per_vehicle_in_step_{name}": max(int(ticks[k] - read), 0) * ns_per_tick_vehicle
               for k, name in enumerate(STAGES)}
    results["sim_ns_per_vehicle_in_step_sum"] = sum(results.values())
    results["sim_ns_per_vehicle_in_step_timer"] = N_STAGES * int(read) * ns_per_tick_vehicle
    results["sim_ns_per_vehicle_in_step_wall"] = max(wall_ns_per_vehicle, 0.0)
    return results


def format_table(results: dict) -> str:
    full = results["sim_ns_per_vehicle_full_step"]
    in_step = "sim_ns_per_vehicle_in_step_sum" in results  # (the cycle counter's table: x86-64 only)
    lines = ["ns / vehicle / step (share of the full step)  on its own" + ("       in the step" if in_step else "")]

    def row(label: str, own: str | None, timed: str | None = None) -> str:
        cells = [f"{results[key]:>9.1f} {100.0 * results[key] / full:>5.1f} %" if key in results else " " * 17
                 for key in (own, timed if in_step else None)]
        return f"{label:<44}{cells[0]}  {cells[1]}".rstrip()

    for name in STAGES:
        lines.append(row(name, f"sim_ns_per_vehicle_{name}", f"sim_ns_per_vehicle_in_step_{name}"))
    lines.append(row("sum of the stages", "sim_ns_per_vehicle_sum_of_kernels", "sim_ns_per_vehicle_in_step_sum"))
    lines.append(row("full step", "sim_ns_per_vehicle_full_step"))
    if in_step:
        lines.append(row("the timed step, whole (cycle reads included)", None, "sim_ns_per_vehicle_in_step_wall"))
        lines.append(row("its cycle reads (taken off the stages)", None, "sim_ns_per_vehicle_in_step_timer"))
    for name in ("call", "dispatch", "observation"):
        lines.append(row(name, f"sim_ns_per_vehicle_{name}"))
    if "gym_sim_ns_per_env_substeps" in results:
        sim = results["gym_sim_ns_per_env_substeps"]
        lines.append("")
        lines.append("vector env part       ns/env/decision   share of the 5 substeps")
        for name in GYM_ROWS:
            value = results[f"gym_overhead_ns_per_env_{name}"]
            lines.append(f"{name:<22}{value:>12.0f}{100.0 * value / sim:>16.1f} %")
        lines.append(f"{'simulator (5 steps)':<22}{sim:>12.0f}{100.0:>16.1f} %")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.kernels", description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--vehicles", type=int, default=51, help="per environment, ego included")
    parser.add_argument("--rounds", type=int, default=120, help="steps whose stages are timed")
    parser.add_argument("--repeats", type=int, default=1,
                        help="timed calls per stage and step (median; more train the branch predictor)")
    parser.add_argument("--threads", type=int, default=1, help="numba threads of the stages and the full step")
    parser.add_argument("--gym-envs", type=int, default=256, help="vector env size (0: no vector env figures)")
    parser.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    args = parser.parse_args(argv)
    if args.envs < 1 or args.vehicles < 2 or args.rounds < 1 or args.repeats < 1 or args.threads < 1 \
            or args.gym_envs < 0:
        print("kernels: --envs, --rounds, --repeats, --threads must be >= 1, --vehicles >= 2, --gym-envs >= 0",
              file=sys.stderr)
        return 2
    if args.threads > numba.config.NUMBA_NUM_THREADS:
        print(f"kernels: --threads must be at most {numba.config.NUMBA_NUM_THREADS}", file=sys.stderr)
        return 2
    results = benchmark_sim(args.envs, args.vehicles, args.rounds, args.repeats, args.threads)
    if args.gym_envs:
        results.update(benchmark_gym(args.gym_envs))
    print(json.dumps(results, sort_keys=True) if args.json else format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
