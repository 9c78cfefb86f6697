"""Where a simulator step's time goes: each stage of hwysim.step.step_env timed on its own, in nanoseconds per
vehicle and step, against the full step; and the Gymnasium vector env's own cost per decision, per part
(hwysim/benchmarks/gym_overhead.py).

    python -m hwysim.benchmarks.kernels [--envs 64 --vehicles 51] [--rounds 120] [--threads 1] [--json]

The stages are the step's own kernels in the step's order, each driven over all environments by one small
loop below (`STAGES`): chained, they give the state `step_batch(n_substeps=1)` gives, bit for bit
(tests/test_kernel_bench.py). Timing: a warmed-up batch (`WARMUP_STEPS` steps after the reset) is advanced one
full step per round; in each round the state before stage k is saved, and stage k runs `repeats` times on a
fresh copy of it (the copy outside the timer); the round's figure is the median, and a stage's figure is the
mean over the rounds (so that the staggered MOBIL decisions of different steps are all in it, and the parts
add up). The full step is timed the same way on copies of the state before the first stage. The stage loops
and the full step run on `threads` numba threads (default 1: ns per vehicle on one core).

`repeats` defaults to 1, and the figures come from many rounds instead: a kernel run again on the same state
finds the branch predictor trained on that state's outcomes, which a policy loop calling one step at a time
over many environments never does (the stages' sum then came out well under the one-step call).

Keys (`hwysim bench`):
  sim_ns_per_vehicle_<stage>        each stage below; ns per vehicle of the running environments, per step
  sim_ns_per_vehicle_sum_of_kernels the stages' sum (observation not included: it is not part of the step)
  sim_ns_per_vehicle_full_step      step_batch(n_substeps=1) on the same states
  sim_ns_per_vehicle_call           a call at a stage's entry that does nothing (the arguments' unboxing
                                    and the timer's own reading), taken off each stage's figure and the full step's: the stages are eight
                                    calls where the step is one, and the call is not any stage's work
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
from numba import njit

from hwysim.benchmarks.gym_overhead import GYM_ROWS, benchmark_gym
from hwysim.collisions import detect_collisions
from hwysim.idm import STOPPED_DESIRED_SPEED
from hwysim.jit import EntryCache, entry_point
from hwysim.kinematics import refresh_vehicle
from hwysim.mobil import decide_lane_change
from hwysim.neighbors import occupied_lane_leaders, resort
from hwysim.observe import Observer
from hwysim.sim import BatchSim
from hwysim.state import (
    DONE_COLLISION, DONE_LAP, DONE_TIMEOUT, EGO, EI_COLLISION_KIND, EI_COLLISION_WITH, EI_COUNT, EI_DONE,
    EI_DONE_REASON, EI_EVENTS, EI_STEP, EI_TRAFFIC_COLLISIONS, EV_COLLISION, EV_LAP, EV_TIMEOUT,
    F_LC_COOLDOWN, F_LC_DURATION, F_LC_ELAPSED, F_TRAVELLED, F_V_DESIRED, I_LANE, I_LANE_FROM,
)
from hwysim.step import accelerate_all, apply_incident, contested_lane, first_decider, move_all, step_batch
from hwysim.track import load_track
from hwysim.travel_assist import travel_assist_step

WARMUP_STEPS = 250  # [steps] 5 s after the reset: the spawn's side-by-side start has sorted itself out


class Scratch:
    """What one stage hands the next inside step_env, for every environment: events (E,) and contested (E,)
    int64, the leader sweep's lane_last (E, L) int64, leader / left_leader (E, N) int64, gap / left_gap (E, N)
    float64."""

    def __init__(self, n_envs: int, n_lanes: int, capacity: int):
        self.events = np.zeros(n_envs, np.int64)
        self.contested = np.zeros(n_envs, np.int64)
        self.lane_last = np.zeros((n_envs, n_lanes), np.int64)
        self.leader = np.zeros((n_envs, capacity), np.int64)
        self.gap = np.zeros((n_envs, capacity))
        self.left_leader = np.zeros((n_envs, capacity), np.int64)
        self.left_gap = np.zeros((n_envs, capacity))

    def arrays(self) -> list[np.ndarray]:
        return [self.events, self.contested, self.lane_last, self.leader, self.gap, self.left_leader, self.left_gap]


# ---------------------------------------------------------------------- the stages, in step_env's order
# Each takes (vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length, params,
# decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap) and skips finished
# environments, as step_env does.

@njit(cache=True)
def stage_incidents(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                    params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        env_i[e, EI_EVENTS] = 0  # step_batch clears every environment's events before its steps
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        apply_incident(vehicle_f[e], env_f[e], ei, ref_length, params, ei[EI_COUNT], ei[EI_STEP] * params.dt)


@njit(cache=True)
def stage_travel_assist(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                        params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        vf, vi, ef = vehicle_f[e], vehicle_i[e], env_f[e]
        refresh_vehicle(vf, vi, ef, segs, zones, cells, ref_length, params.zone_lookahead_brake, EGO)
        events[e] = travel_assist_step(vf, vi, ef, ei, lane_offset, ref_length, params, ei[EI_COUNT])
        contested[e] = contested_lane(vf, ei)


@njit(cache=True)
def stage_mobil(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        vf, vi = vehicle_f[e], vehicle_i[e]
        count, step = ei[EI_COUNT], ei[EI_STEP]
        for i in range(first_decider(step, decision_steps), count, decision_steps):
            if vf[F_LC_DURATION, i] > 0.0 or vf[F_LC_COOLDOWN, i] > 0.0:
                continue
            if vf[F_V_DESIRED, i] < STOPPED_DESIRED_SPEED:
                continue
            target, duration = decide_lane_change(vf, vi, lane_offset, ref_length, params, count, i, keys[e], step,
                                                  contested[e])
            if target >= 0:
                vi[I_LANE_FROM, i] = vi[I_LANE, i]
                vi[I_LANE, i] = target
                vf[F_LC_ELAPSED, i] = 0.0
                vf[F_LC_DURATION, i] = duration
                vf[F_LC_COOLDOWN, i] = params.lane_change_cooldown


@njit(cache=True)
def stage_leaders(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                  params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        occupied_lane_leaders(vehicle_f[e], vehicle_i[e], lane_offset, ref_length, ei[EI_COUNT], lane_last[e],
                              leader[e], gap[e], left_leader[e], left_gap[e])


@njit(cache=True)
def stage_idm(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
              params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        accelerate_all(vehicle_f[e], vehicle_i[e], params, ei[EI_COUNT], leader[e], gap[e], left_leader[e],
                       left_gap[e])


@njit(cache=True)
def stage_kinematics(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                     params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        move_all(vehicle_f[e], vehicle_i[e], env_f[e], segs, zones, cells, lane_offset, ref_length, params.dt,
                 params.zone_lookahead_brake, ei[EI_COUNT])


@njit(cache=True)
def stage_ordering(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                   params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        resort(vehicle_f[e], vehicle_i[e], ei[EI_COUNT])


@njit(cache=True)
def stage_collisions(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                     params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    """detect_collisions and the step's end: step counter, done flags, events."""
    for e in range(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        vf, vi = vehicle_f[e], vehicle_i[e]
        other, kind, new_traffic = detect_collisions(vf, vi, ref_length, ei[EI_COUNT],
                                                     params.lane_change_cooldown - params.cut_in_fault_time,
                                                     params.lane_change_cooldown)
        ev = events[e]
        ei[EI_TRAFFIC_COLLISIONS] += new_traffic
        step = ei[EI_STEP] + 1
        ei[EI_STEP] = step
        if other >= 0:
            ev |= EV_COLLISION
            ei[EI_COLLISION_WITH] = other
            ei[EI_COLLISION_KIND] = kind
            ei[EI_DONE] = 1
            ei[EI_DONE_REASON] = DONE_COLLISION
        elif vf[F_TRAVELLED, EGO] >= ref_length:
            ev |= EV_LAP
            ei[EI_DONE] = 1
            ei[EI_DONE_REASON] = DONE_LAP
        elif step >= params.max_steps:
            ev |= EV_TIMEOUT
            ei[EI_DONE] = 1
            ei[EI_DONE_REASON] = DONE_TIMEOUT
        ei[EI_EVENTS] |= ev


@njit(cache=True)
def stage_call(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
               params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    """Nothing, with a stage's arguments: what calling a stage at its entry costs (unboxing 19 arguments, the
    SimParams NamedTuple among them, about 1.5 us), which is not the stage's work and is taken off each figure."""
    return


STAGES = {  # key suffix -> the stage, in step_env's order
    "incidents": stage_incidents,
    "travel_assist": stage_travel_assist,
    "mobil": stage_mobil,
    "leaders": stage_leaders,
    "idm_european": stage_idm,
    "kinematics": stage_kinematics,
    "ordering": stage_ordering,
    "collisions": stage_collisions,
}


def state_arrays(sim: BatchSim) -> list[np.ndarray]:
    """The packed arrays a step writes: vehicle_f, vehicle_i, env_f, env_i (keys are read only)."""
    p = sim.state
    return [p.vehicle_f, p.vehicle_i, p.env_f, p.env_i]


def stage_args(sim: BatchSim, state: list[np.ndarray], scratch: list[np.ndarray]) -> tuple:
    """The stage call's arguments with `state` (state_arrays' layout) and `scratch` (Scratch.arrays)."""
    r = sim.road
    return (*state, sim.state.key, r.segs, r.zones, r.cells, r.lane_offset, r.ref_length, sim.params,
            sim.decision_steps, *scratch)


def run_stages(sim: BatchSim, scratch: Scratch) -> None:
    """One step of every environment of `sim`, stage by stage (the same result as sim.step())."""
    args = stage_args(sim, state_arrays(sim), scratch.arrays())
    for stage in STAGES.values():
        stage(*args)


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
        observer.observe()  # compiled before the rounds (a single timed call per round would include it)
        seconds = {name: [] for name in (*STAGES, "full_step", "dispatch", "observation", "call")}
        vehicle_steps = []
        for _ in range(rounds):
            running = sim.episodes.done == 0
            vehicle_steps.append(int(sim.episodes.count[running].sum()))
            before = [a.copy() for a in state_arrays(sim)]
            seconds["full_step"].append(_timed(lambda: step_entry(*full_args), work_state, before, repeats))
            through_step = _timed(lambda: through_cache(full_owners, full_args), work_state, before, repeats)
            seconds["dispatch"].append(max(through_step - seconds["full_step"][-1], 0.0))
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
    results["sim_kernel_table_envs"] = n_envs
    results["sim_kernel_table_vehicles_per_env"] = sum(vehicle_steps) / max(rounds * n_envs, 1)
    results["sim_kernel_table_threads"] = threads
    return results


def format_table(results: dict) -> str:
    lines = ["stage                 ns/vehicle/step   share of full step"]
    full = results["sim_ns_per_vehicle_full_step"]
    for name in (*STAGES, "sum_of_kernels", "full_step", "call", "dispatch", "observation"):
        value = results[f"sim_ns_per_vehicle_{name}"]
        lines.append(f"{name:<22}{value:>12.1f}{100.0 * value / full:>16.1f} %")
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
