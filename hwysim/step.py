"""One 20 ms step of every environment: Travel Assist, MOBIL decisions, IDM/ACC, motion, collisions.

Order inside an environment (all sequential, so the result never depends on threads):
  0. the incident (a broken-down vehicle, if the episode has one and it is active): its desired speed 0, and
     a desired-speed cap for traffic in the zone behind it
  1. ego set speed -> desired speed; Travel Assist state machine (may start or reverse the ego's motion)
  2. traffic lane-change decisions (staggered: slot i decides when (step + i) % decision_steps == 0),
     applied at once so a later decider sees an earlier one in its target lane
  3. accelerations of all vehicles from the state at the start of the step (leaders in occupied lanes and
     leaders in the lane to the left, found for all vehicles by one sweep through the s-order); traffic
     obeys the European no-passing-on-the-right rule, the ego's ACC does not (its policy decides)
  4. ballistic motion along the lane (ds_ref = ds_lane / (1 - kappa d)), lateral motion, refresh
  5. restore the s-order; collisions; lap and step budget
Environments are independent and run in parallel (`prange`; NUMBA_NUM_THREADS threads).
Per-environment kernels take the packed rows vf = vehicle_f[e] (NF, N), vi = vehicle_i[e] (NI, N),
ef = env_f[e] (NEF,), ei = env_i[e] (NEI,), and the road tables of hwysim.road as plain arrays.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from hwysim.jit import hot_kernel, inlined_kernel
from hwysim.collisions import detect_collisions
from hwysim.idm import (
    EUROPEAN_BLEND, STOPPED_DESIRED_SPEED, acc_acceleration, ballistic_update, european_acceleration,
    idm_acceleration,
)
from hwysim.kinematics import lateral_offset, refresh_vehicle
from hwysim.mobil import decide_lane_change
from hwysim.neighbors import occupied_lane_leaders, resort
from hwysim.road import CELL_PLAIN, CELL_SEGMENT, CELL_ZONE, SEG_KAPPA, ZONE_LIMIT, cell_index
from hwysim.state import (
    BEHAVIOUR_EGO, DONE_COLLISION, DONE_LAP, DONE_TIMEOUT, EF_INCIDENT_END, EF_INCIDENT_START, EGO,
    EI_COLLISION_KIND, EI_COLLISION_WITH, EI_COUNT, EI_DONE, EI_DONE_REASON, EI_EVENTS, EI_INCIDENT_SLOT,
    EI_STEP, EI_TA_STATE, EI_TA_TARGET, EI_TRAFFIC_COLLISIONS, EV_COLLISION, EV_LAP, EV_TIMEOUT, F_ACCEL, F_D,
    F_KAPPA, F_LC_COOLDOWN, F_LC_DURATION, F_LC_ELAPSED, F_S, F_SPEED_FACTOR, F_TIME_GAP, F_TRAVELLED, F_V,
    F_V_DESIRED, I_BEHAVIOUR,
    I_LANE, I_LANE_FROM, TA_INSTANTIATED, TA_READY_TO_CHANGE, TA_START_MOVEMENT,
)
from hwysim.travel_assist import lateral_progress, travel_assist_step


@inlined_kernel
def accelerate_all(vf, vi, params, count, leader, gap, left_leader, left_gap):
    """vf[F_ACCEL, i] for every slot i < count from the leaders of occupied_lane_leaders.

    ACC for the ego; IDM for traffic behind `leader` at `gap`, limited by the nearest leader on the left
    (left_leader, left_gap) under the European rule (hwysim.idm.european_acceleration; the same as
    hwysim.mobil.european_idm). One call per step: the params NamedTuple is read once here, the per-vehicle
    work only takes scalars (passing the NamedTuple to a function per vehicle copies it every time).
    """
    a_max, b, s0, b_max = params.idm_accel, params.idm_comfort_brake, params.idm_min_gap, params.max_brake
    v_crit = params.congestion_speed
    for i in range(count):
        j = leader[i]
        v_leader = vf[F_V, j] if j >= 0 else 0.0
        v = vf[F_V, i]
        v0 = vf[F_V_DESIRED, i]
        if vi[I_BEHAVIOUR, i] == BEHAVIOUR_EGO:
            a = acc_acceleration(v, v0, gap[i], v_leader, params.acc_max_accel, params.acc_comfort_brake,
                                 params.acc_max_brake, params.acc_speed_gain, params.acc_time_gap, params.acc_min_gap)
        else:
            time_gap = vf[F_TIME_GAP, i]
            a = idm_acceleration(v, v0, gap[i], v_leader, a_max, b, time_gap, s0, b_max)
            k = left_leader[i]
            if k >= 0:
                v_left = vf[F_V, k]
                if v_left > v_crit and v > v_left - EUROPEAN_BLEND:
                    a_left = idm_acceleration(v, v0, left_gap[i], v_left, a_max, b, time_gap, s0, b_max)
                    a = european_acceleration(a, a_left, v, v_left, v_crit, b)
        vf[F_ACCEL, i] = a


@hot_kernel
def apply_incident(vf, ef, ei, ref_length, params, count, time):
    """While the episode's incident is on (time [s] in [start, end)), the broken-down vehicle's desired speed
    is 0 (it brakes comfortably to a stop and stays in its lane) and traffic from incident_zone behind it to
    its front, in every lane, has its desired speed capped at incident_pass_speed (rubbernecking)."""
    slot = ei[EI_INCIDENT_SLOT]
    if slot <= 0 or time < ef[EF_INCIDENT_START] or time >= ef[EF_INCIDENT_END]:
        return
    s_incident = vf[F_S, slot]
    for i in range(1, count):
        ds = s_incident - vf[F_S, i]  # reference distance from i up to the incident
        if ds < -0.5 * ref_length:
            ds += ref_length
        elif ds > 0.5 * ref_length:
            ds -= ref_length
        if -5.0 <= ds <= params.incident_zone and vf[F_V_DESIRED, i] > params.incident_pass_speed:
            vf[F_V_DESIRED, i] = params.incident_pass_speed
    vf[F_V_DESIRED, slot] = 0.0


@hot_kernel
def contested_lane(vf, ei):
    """The lane the ego signals or starts a change into while traffic may still take it from it, else -1."""
    state = ei[EI_TA_STATE]
    if state == TA_INSTANTIATED or state == TA_READY_TO_CHANGE:
        return ei[EI_TA_TARGET]
    if state == TA_START_MOVEMENT and lateral_progress(vf, EGO) < 0.5:
        return ei[EI_TA_TARGET]
    return -1


@hot_kernel
def first_decider(step, decision_steps):
    """The lowest traffic slot i >= 1 with (step + i) % decision_steps == 0: the staggered deciders of this step
    are it and every decision_steps-th slot after it (one modulo per step, not one per vehicle)."""
    first = (decision_steps - step % decision_steps) % decision_steps
    return first if first > 0 else decision_steps


@hot_kernel
def move_all(vf, vi, ef, segs, zones, cells, lane_offset, ref_length, dt, lookahead_brake, count):
    """Apply vf[F_ACCEL, i] for one step of dt [s] to every slot i < count: speed, arc length (wrapped),
    distance, lateral motion, refresh (lookahead_brake [m/s2]: params.zone_lookahead_brake).

    The loop is inside the kernel and the per-vehicle work written out in it: a call per vehicle to a kernel
    that takes these seven arrays costs about as much as the work itself (hwysim.benchmarks.kernels, stage
    kinematics). In a plain cell of the road (hwysim.kinematics.plain_cells: 84-87 % of the shipped tracks)
    a traffic vehicle's curvature and desired speed are read from the cell's segment and zone, the values
    refresh_vehicle's searches and lookahead root give there; refresh_vehicle does the rest. (The plain path
    written into refresh_vehicle made it too big for LLVM to inline here, and the call cost more than the
    searches saved.)
    """
    for i in range(count):
        v_new, distance = ballistic_update(vf[F_V, i], vf[F_ACCEL, i], dt)
        ds_ref = distance / (1.0 - vf[F_KAPPA, i] * vf[F_D, i])
        s = vf[F_S, i] + ds_ref
        if s >= ref_length:
            s -= ref_length
        vf[F_S, i] = s
        vf[F_V, i] = v_new
        vf[F_TRAVELLED, i] += ds_ref
        cooldown = vf[F_LC_COOLDOWN, i]
        vf[F_LC_COOLDOWN, i] = cooldown - dt if cooldown > 0.0 else cooldown
        if vf[F_LC_DURATION, i] > 0.0:
            vf[F_LC_ELAPSED, i] += dt
            if vf[F_LC_ELAPSED, i] >= vf[F_LC_DURATION, i] - 1e-9:
                vi[I_LANE_FROM, i] = vi[I_LANE, i]
                vf[F_LC_ELAPSED, i] = 0.0
                vf[F_LC_DURATION, i] = 0.0
        vf[F_D, i] = lateral_offset(vf, vi, lane_offset, i)
        c = cell_index(cells, ref_length, s)
        if cells[c, CELL_PLAIN] != 0 and vi[I_BEHAVIOUR, i] != BEHAVIOUR_EGO:  # refresh_vehicle's values
            vf[F_KAPPA, i] = segs[cells[c, CELL_SEGMENT], SEG_KAPPA]
            vf[F_V_DESIRED, i] = vf[F_SPEED_FACTOR, i] * zones[cells[c, CELL_ZONE], ZONE_LIMIT]
        else:
            refresh_vehicle(vf, vi, ef, segs, zones, cells, ref_length, lookahead_brake, i)


@inlined_kernel
def step_env(vf, vi, ef, ei, key, segs, zones, cells, lane_offset, ref_length, params, decision_steps,
             lane_last, leader, gap, left_leader, left_gap):
    """Advance one environment by one step (no-op when its episode is done); ORs its EV_* bits into ei.

    lane_last (L,) int64, leader / left_leader (N,) int64 and gap / left_gap (N,) float64 are scratch for
    occupied_lane_leaders.
    """
    if ei[EI_DONE] != 0:
        return
    count = ei[EI_COUNT]
    step = ei[EI_STEP]
    apply_incident(vf, ef, ei, ref_length, params, count, step * params.dt)
    refresh_vehicle(vf, vi, ef, segs, zones, cells, ref_length, params.zone_lookahead_brake, EGO)
    events = travel_assist_step(vf, vi, ef, ei, lane_offset, ref_length, params, count)
    contested = contested_lane(vf, ei)

    decide_lane_changes(vf, vi, lane_offset, ref_length, params, decision_steps, count, step, key, contested)
    occupied_lane_leaders(vf, vi, lane_offset, ref_length, count, lane_last, leader, gap, left_leader, left_gap)
    accelerate_all(vf, vi, params, count, leader, gap, left_leader, left_gap)
    move_all(vf, vi, ef, segs, zones, cells, lane_offset, ref_length, params.dt, params.zone_lookahead_brake, count)
    resort(vf, vi, count)

    end_step(vf, vi, ei, ref_length, params, count, step, events)


@inlined_kernel
def decide_lane_changes(vf, vi, lane_offset, ref_length, params, decision_steps, count, step, key, contested):
    """Step 2: this step's traffic deciders (staggered) choose by MOBIL, and a chosen lane change starts at once,
    so that a later decider sees it in its target lane."""
    for i in range(first_decider(step, decision_steps), count, decision_steps):  # (step + i) % decision_steps == 0
        if vf[F_LC_DURATION, i] > 0.0 or vf[F_LC_COOLDOWN, i] > 0.0:
            continue
        if vf[F_V_DESIRED, i] < STOPPED_DESIRED_SPEED:  # a broken-down car stays in its lane
            continue
        target, duration = decide_lane_change(vf, vi, lane_offset, ref_length, params, count, i, key, step,
                                              contested)
        if target >= 0:
            vi[I_LANE_FROM, i] = vi[I_LANE, i]
            vi[I_LANE, i] = target
            vf[F_LC_ELAPSED, i] = 0.0
            vf[F_LC_DURATION, i] = duration
            vf[F_LC_COOLDOWN, i] = params.lane_change_cooldown


@inlined_kernel
def end_step(vf, vi, ei, ref_length, params, count, step, events):
    """The step's end (step 5 after the sort): collisions, the step counter (`step` the one just taken), the
    episode's end (a collision, a lap or the step budget), and the step's EV_* bits `events` ORed into ei."""
    other, kind, new_traffic = detect_collisions(vf, vi, ref_length, count,
                                                 params.lane_change_cooldown - params.cut_in_fault_time,
                                                 params.lane_change_cooldown)
    ei[EI_TRAFFIC_COLLISIONS] += new_traffic
    step += 1
    ei[EI_STEP] = step
    if other >= 0:
        events |= EV_COLLISION
        ei[EI_COLLISION_WITH] = other
        ei[EI_COLLISION_KIND] = kind
        ei[EI_DONE] = 1
        ei[EI_DONE_REASON] = DONE_COLLISION
    elif vf[F_TRAVELLED, EGO] >= ref_length:
        events |= EV_LAP
        ei[EI_DONE] = 1
        ei[EI_DONE_REASON] = DONE_LAP
    elif step >= params.max_steps:
        events |= EV_TIMEOUT
        ei[EI_DONE] = 1
        ei[EI_DONE_REASON] = DONE_TIMEOUT
    ei[EI_EVENTS] |= events


def leader_scratch(n_envs: int, n_lanes: int, capacity: int) -> tuple:
    """step_batch's scratch: lane_last (E, L) int64, leader (E, N) int64, gap (E, N), left_leader (E, N)
    int64, left_gap (E, N) float64 (contents undefined between calls)."""
    return (np.zeros((n_envs, n_lanes), np.int64), np.zeros((n_envs, capacity), np.int64),
            np.zeros((n_envs, capacity)), np.zeros((n_envs, capacity), np.int64), np.zeros((n_envs, capacity)))


@njit(cache=True, parallel=True)
def step_batch(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length, params,
               decision_steps, n_substeps, lane_last, leader, gap, left_leader, left_gap):
    """Advance every environment by n_substeps steps, environments in parallel (prange).

    The ego command is held over the substeps and `events` holds the OR of their bits; use n_substeps = 1
    whenever each step is observed (collection, evaluation, recording). lane_last (E, L) int64, leader /
    left_leader (E, N) int64, gap / left_gap (E, N) float64: the leader sweep's scratch, a row per environment
    (BatchSim.scratch, allocated once: allocating it per call and environment cost a few percent of a step).
    """
    for e in prange(env_i.shape[0]):
        env_i[e, EI_EVENTS] = 0
        for _ in range(n_substeps):
            step_env(vehicle_f[e], vehicle_i[e], env_f[e], env_i[e], keys[e], segs, zones, cells, lane_offset,
                     ref_length, params, decision_steps, lane_last[e], leader[e], gap[e], left_leader[e],
                     left_gap[e])
