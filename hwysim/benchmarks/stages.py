"""The stages of one simulator step (hwysim.step.step_env), each a loop over every environment, and the same step
timed stage by stage inside each environment: the per-kernel table's two ways of timing a stage
(hwysim/benchmarks/kernels.py).

Each stage's body for one environment (`<stage>_env`) is inlined both into its own loop (`stage_<stage>`: the
stage on its own, walking every environment's arrays) and into `step_timed_in_stages` (all the stages of one
environment, then the next, as step_env runs them, with the cycle counter read between them). Chained, the
stage loops give the state `step_batch(n_substeps=1)` gives, bit for bit, and so does the timed step
(tests/test_kernel_bench.py).

The loops and the timed step are compiled without numba's reference counting (`hot_kernel`), so that a stage's
figure is its own work: with it, every loop counted references on its environment's views (vehicle_f[e] and the
rest) once per environment, eight times per step where the step does it once. (The step's own counting, once
per environment, costs nothing measurable: docs/results/performance-log.md.)
"""
from __future__ import annotations

import numpy as np

from hwysim.benchmarks.cycle_counter import read_cycles
from hwysim.jit import hot_kernel, inlined_kernel
from hwysim.kinematics import refresh_vehicle
from hwysim.neighbors import occupied_lane_leaders, resort
from hwysim.sim import BatchSim
from hwysim.state import EGO, EI_COUNT, EI_DONE, EI_EVENTS, EI_STEP
from hwysim.step import (
    accelerate_all, apply_incident, contested_lane, decide_lane_changes, end_step, move_all,
)
from hwysim.travel_assist import travel_assist_step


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
# Each body takes an environment's index e and (vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells,
# lane_offset, ref_length, params, decision_steps, events, contested, lane_last, leader, gap, left_leader,
# left_gap), and skips a finished environment as step_env does; each loop takes the same less e.

@inlined_kernel
def incidents_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                  params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    env_i[e, EI_EVENTS] = 0  # step_batch clears every environment's events before its steps
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    apply_incident(vehicle_f[e], env_f[e], ei, ref_length, params, ei[EI_COUNT], ei[EI_STEP] * params.dt)


@hot_kernel
def stage_incidents(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                    params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        incidents_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                      ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                      left_leader, left_gap)


@inlined_kernel
def travel_assist_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                      params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    vf, vi, ef = vehicle_f[e], vehicle_i[e], env_f[e]
    refresh_vehicle(vf, vi, ef, segs, zones, cells, ref_length, params.zone_lookahead_brake, EGO)
    events[e] = travel_assist_step(vf, vi, ef, ei, lane_offset, ref_length, params, ei[EI_COUNT])
    contested[e] = contested_lane(vf, ei)


@hot_kernel
def stage_travel_assist(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                        params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        travel_assist_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                          ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                          left_leader, left_gap)


@inlined_kernel
def mobil_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
              params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    decide_lane_changes(vehicle_f[e], vehicle_i[e], lane_offset, ref_length, params, decision_steps, ei[EI_COUNT],
                        ei[EI_STEP], keys[e], contested[e])


@hot_kernel
def stage_mobil(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        mobil_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                  ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                  left_leader, left_gap)


@inlined_kernel
def leaders_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    occupied_lane_leaders(vehicle_f[e], vehicle_i[e], lane_offset, ref_length, ei[EI_COUNT], lane_last[e],
                          leader[e], gap[e], left_leader[e], left_gap[e])


@hot_kernel
def stage_leaders(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                  params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        leaders_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                    ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                    left_leader, left_gap)


@inlined_kernel
def idm_european_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                     ref_length, params, decision_steps, events, contested, lane_last, leader, gap, left_leader,
                     left_gap):
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    accelerate_all(vehicle_f[e], vehicle_i[e], params, ei[EI_COUNT], leader[e], gap[e], left_leader[e],
                   left_gap[e])


@hot_kernel
def stage_idm(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
              params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        idm_european_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                         ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                         left_leader, left_gap)


@inlined_kernel
def kinematics_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                   params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    move_all(vehicle_f[e], vehicle_i[e], env_f[e], segs, zones, cells, lane_offset, ref_length, params.dt,
             params.zone_lookahead_brake, ei[EI_COUNT])


@hot_kernel
def stage_kinematics(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                     params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        kinematics_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                       ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                       left_leader, left_gap)


@inlined_kernel
def ordering_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                 params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    resort(vehicle_f[e], vehicle_i[e], ei[EI_COUNT])


@hot_kernel
def stage_ordering(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                   params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        ordering_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                     ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                     left_leader, left_gap)


@inlined_kernel
def collisions_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                   params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    """hwysim.step.end_step: detect_collisions and the step's end (step counter, done flags, events)."""
    ei = env_i[e]
    if ei[EI_DONE] != 0:
        return
    end_step(vehicle_f[e], vehicle_i[e], ei, ref_length, params, ei[EI_COUNT], ei[EI_STEP], events[e])


@hot_kernel
def stage_collisions(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                     params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap):
    for e in range(env_i.shape[0]):
        collisions_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                       ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                       left_leader, left_gap)


N_STAGES = 8  # the stage bodies above, in step_env's order (the STAGES below)


@hot_kernel
def step_timed_in_stages(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                         params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap,
                         ticks):
    """One step of every environment, each environment's stages in turn as step_env runs them (its arrays in
    cache from the stage before), the cycle counter read before the first stage and after each.

    ticks (N_STAGES + 1,) int64, added to: [k] stage k's counter ticks summed over the environments (each
    interval ends with one read, so it holds one read's cost); [N_STAGES] the ticks between two reads in a row,
    summed over the environments: that cost, to be taken off every stage.
    """
    for e in range(env_i.shape[0]):
        t0 = read_cycles()
        incidents_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                      params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap)
        t1 = read_cycles()
        travel_assist_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                          ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                          left_leader, left_gap)
        t2 = read_cycles()
        mobil_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                  params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap)
        t3 = read_cycles()
        leaders_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                    params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap)
        t4 = read_cycles()
        idm_european_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset,
                         ref_length, params, decision_steps, events, contested, lane_last, leader, gap,
                         left_leader, left_gap)
        t5 = read_cycles()
        kinematics_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                       params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap)
        t6 = read_cycles()
        ordering_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                     params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap)
        t7 = read_cycles()
        collisions_env(e, vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length,
                       params, decision_steps, events, contested, lane_last, leader, gap, left_leader, left_gap)
        t8 = read_cycles()
        ticks[0] += t1 - t0
        ticks[1] += t2 - t1
        ticks[2] += t3 - t2
        ticks[3] += t4 - t3
        ticks[4] += t5 - t4
        ticks[5] += t6 - t5
        ticks[6] += t7 - t6
        ticks[7] += t8 - t7
        r0 = read_cycles()
        ticks[N_STAGES] += read_cycles() - r0


@hot_kernel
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

