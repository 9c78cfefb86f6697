"""Episode reset: the ego in a random lane and position, traffic at the requested density, no overlaps.

Per lane, vehicles are laid out on the loop with random free space between them: each needs its length plus
SPAWN_GAP_M (converted to reference metres with the lane's smallest length scale, so the gap holds on curves),
and the remaining free space is split by sorted uniform draws. Initial speeds are the desired speeds, lowered
where the gap to the leader is short so nobody starts inside its IDM safety gap. The episode's incident
(hwysim.step.apply_incident) is drawn here too.

Every draw is named by (episode key, vehicle or lane index, purpose, draw) only, never by the batch's
capacity or the environment slot, so an episode does not depend on the simulator it runs in.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hwysim.kinematics import refresh_vehicle
from hwysim.neighbors import find_leader, resort
from hwysim.road import SEG_KAPPA, limit_ahead
from hwysim.rng import PURPOSE_INCIDENT, PURPOSE_LANE_ANCHOR, PURPOSE_SPAWN, episode_key, normal01, uniform01
from hwysim.state import (
    BEHAVIOUR_EGO, BEHAVIOUR_FAST, BEHAVIOUR_NORMAL, BEHAVIOUR_SLOW, CMD_KEEP, COLLISION_NONE, DONE_RUNNING,
    EF_CMD_SPEED, EF_DENSITY, EF_INCIDENT_END, EF_INCIDENT_START, EF_TA_TIME, EGO, EI_CMD_LANE, EI_COLLISION_KIND,
    EI_COLLISION_WITH, EI_COUNT, EI_DONE, EI_DONE_REASON, EI_EPISODE, EI_EVENTS, EI_INCIDENT_SLOT, EI_STEP,
    EI_TA_DIR, EI_TA_ORIGIN, EI_TA_STATE, EI_TA_TARGET, EI_TRAFFIC_COLLISIONS, F_D, F_LENGTH, F_S, F_SPEED_FACTOR,
    F_TIME_GAP, F_V, F_V_DESIRED, F_WIDTH, I_BEHAVIOUR, I_LANE, I_LANE_FROM, I_ORDER, TA_NONE,
)
from hwysim.threads import run_ranges

# Named draws of the spawn stream (step 0, PURPOSE_SPAWN); np.int64 to avoid literal specialisations
STEP0 = np.int64(0)
DRAW_LANE = np.int64(0)
DRAW_EGO_S = np.int64(1)
DRAW_TRUCK = np.int64(1)
DRAW_LENGTH = np.int64(2)
DRAW_BEHAVIOUR = np.int64(3)
DRAW_FACTOR = np.int64(4)  # and 5 (Box-Muller)
DRAW_FREE_SPACE = np.int64(6)
DRAW_ANCHOR = np.int64(0)  # of PURPOSE_LANE_ANCHOR, vehicle field = lane index
DRAW_INCIDENT = np.int64(0)  # of PURPOSE_INCIDENT: 0 whether, 1 which vehicle, 2 when, 3 how long
SPAWN_GAP_M = 10.0  # [m] minimum bumper gap at spawn
CAR_LENGTH_M = (3.8, 5.2)  # [m] uniform range
TRUCK_LENGTH_M = (8.0, 12.0)  # [m]
CAR_WIDTH_M = 1.8
TRUCK_WIDTH_M = 2.5
SERIAL_BELOW_ENVS = 16  # spawn_batch: fewer environments are reset on the calling thread


@njit(cache=True)
def traffic_count(ref_length, density_per_km, capacity):
    """Traffic vehicles (ego excluded) for a density [veh/km of road], limited to capacity - 1."""
    n = int(np.floor(density_per_km * ref_length / 1000.0 + 0.5))
    return min(n, capacity - 1)


@njit(cache=True)
def insertion_sort(values, n):
    """Sort values[:n] in place (n is small: the vehicles of one lane)."""
    for r in range(1, n):
        key = values[r]
        q = r - 1
        while q >= 0 and values[q] > key:
            values[q + 1] = values[q]
            q -= 1
        values[q + 1] = key


@njit(cache=True)
def lane_min_scale(segs, lane_offset, k):
    """Smallest length scale 1 - kappa * offset_k of lane k over the loop."""
    smallest = 1.0
    for g in range(segs.shape[0]):
        scale = 1.0 - segs[g, SEG_KAPPA] * lane_offset[k]
        if scale < smallest:
            smallest = scale
    return smallest


@njit(cache=True)
def draw_traffic_attributes(vf, vi, params, i, key, share_slow, share_normal):
    """Length, width, behaviour, desired-speed factor and headway of traffic slot i."""
    u_truck = uniform01(key, STEP0, i, PURPOSE_SPAWN, DRAW_TRUCK)
    u_len = uniform01(key, STEP0, i, PURPOSE_SPAWN, DRAW_LENGTH)
    u_beh = uniform01(key, STEP0, i, PURPOSE_SPAWN, DRAW_BEHAVIOUR)
    if u_truck < params.truck_share:
        vf[F_LENGTH, i] = TRUCK_LENGTH_M[0] + (TRUCK_LENGTH_M[1] - TRUCK_LENGTH_M[0]) * u_len
        vf[F_WIDTH, i] = TRUCK_WIDTH_M
        behaviour = BEHAVIOUR_SLOW
    else:
        vf[F_LENGTH, i] = CAR_LENGTH_M[0] + (CAR_LENGTH_M[1] - CAR_LENGTH_M[0]) * u_len
        vf[F_WIDTH, i] = CAR_WIDTH_M
        if u_beh < share_slow:
            behaviour = BEHAVIOUR_SLOW
        elif u_beh < share_slow + share_normal:
            behaviour = BEHAVIOUR_NORMAL
        else:
            behaviour = BEHAVIOUR_FAST
    vi[I_BEHAVIOUR, i] = behaviour
    z = normal01(key, STEP0, i, PURPOSE_SPAWN, DRAW_FACTOR)
    z = -2.0 if z < -2.0 else (2.0 if z > 2.0 else z)
    if behaviour == BEHAVIOUR_SLOW:
        base, headway = params.factor_slow, params.time_gap_slow
    elif behaviour == BEHAVIOUR_NORMAL:
        base, headway = params.factor_normal, params.time_gap_normal
    else:
        base, headway = params.factor_fast, params.time_gap_fast
    vf[F_SPEED_FACTOR, i] = base + params.factor_spread * z
    vf[F_TIME_GAP, i] = headway


@njit(cache=True)
def draw_incident(ef, ei, params, key, count):
    """Whether, which traffic vehicle, when and for how long this episode's breakdown happens (ei / ef fields)."""
    ei[EI_INCIDENT_SLOT] = 0
    ef[EF_INCIDENT_START] = 0.0
    ef[EF_INCIDENT_END] = 0.0
    if count < 2 or uniform01(key, STEP0, EGO, PURPOSE_INCIDENT, DRAW_INCIDENT) >= params.incident_share:
        return
    u_slot = uniform01(key, STEP0, EGO, PURPOSE_INCIDENT, DRAW_INCIDENT + np.int64(1))
    ei[EI_INCIDENT_SLOT] = min(1 + int(u_slot * (count - 1)), count - 1)
    start = uniform01(key, STEP0, EGO, PURPOSE_INCIDENT, DRAW_INCIDENT + np.int64(2)) * params.incident_start_max
    u_duration = uniform01(key, STEP0, EGO, PURPOSE_INCIDENT, DRAW_INCIDENT + np.int64(3))
    ef[EF_INCIDENT_START] = start
    ef[EF_INCIDENT_END] = start + params.incident_duration_min + u_duration * (
        params.incident_duration_max - params.incident_duration_min)


@njit(cache=True)
def spawn_env(vf, vi, ef, ei, keys, e, segs, zones, cells, lane_offset, ref_length, params, seed, episode,
              density_per_km, share_slow, share_normal):
    """Reset one environment (rows vf, vi, ef, ei; keys[e]) to episode `episode` of `seed`."""
    capacity = vf.shape[1]
    key = episode_key(seed, episode)
    count = traffic_count(ref_length, density_per_km, capacity) + 1
    n_lanes = lane_offset.shape[0]
    vf[:, :] = 0.0
    vi[:, :] = 0

    # attributes and lanes
    lanes = np.empty(count, np.int64)
    lanes[EGO] = min(int(uniform01(key, STEP0, EGO, PURPOSE_SPAWN, DRAW_LANE) * n_lanes), n_lanes - 1)
    ego_s = uniform01(key, STEP0, EGO, PURPOSE_SPAWN, DRAW_EGO_S) * ref_length
    vf[F_LENGTH, EGO] = params.ego_length
    vf[F_WIDTH, EGO] = params.ego_width
    vi[I_BEHAVIOUR, EGO] = BEHAVIOUR_EGO
    vf[F_SPEED_FACTOR, EGO] = 1.0
    vf[F_TIME_GAP, EGO] = params.acc_time_gap
    for i in range(1, count):
        lanes[i] = min(int(uniform01(key, STEP0, i, PURPOSE_SPAWN, DRAW_LANE) * n_lanes), n_lanes - 1)
        draw_traffic_attributes(vf, vi, params, i, key, share_slow, share_normal)

    # placement, lane by lane (the ego, if in the lane, is its first member, at ego_s)
    members = np.empty(count, np.int64)
    free_draws = np.empty(count, np.float64)
    for k in range(n_lanes):
        n_k = 0
        for i in range(count):
            if lanes[i] == k:
                members[n_k] = i
                n_k += 1
        if n_k == 0:
            continue
        min_scale = lane_min_scale(segs, lane_offset, k)
        needed = 0.0
        for m in range(n_k):
            needed += (vf[F_LENGTH, members[m]] + SPAWN_GAP_M) / min_scale
        free = max(ref_length - needed, 0.0)
        has_ego = members[0] == EGO
        if has_ego:
            anchor = ego_s
        else:
            anchor = uniform01(key, STEP0, np.int64(k), PURPOSE_LANE_ANCHOR, DRAW_ANCHOR) * ref_length
        for m in range(n_k):
            free_draws[m] = uniform01(key, STEP0, members[m], PURPOSE_SPAWN, DRAW_FREE_SPACE) * free
        if has_ego:
            free_draws[0] = 0.0
        insertion_sort(free_draws, n_k)
        position = anchor
        for m in range(n_k):
            i = members[m]
            if m > 0:
                previous = (vf[F_LENGTH, members[m - 1]] + SPAWN_GAP_M) / min_scale
                spacing = (vf[F_LENGTH, i] + SPAWN_GAP_M) / min_scale
                position += 0.5 * (previous + spacing) + (free_draws[m] - free_draws[m - 1])
            vf[F_S, i] = position % ref_length
            vi[I_LANE, i] = k
            vi[I_LANE_FROM, i] = k
            vf[F_D, i] = lane_offset[k]
    for r in range(capacity):
        vi[I_ORDER, r] = r
    resort(vf, vi, count)

    # Travel Assist and episode bookkeeping
    ei[:] = 0
    ei[EI_CMD_LANE] = CMD_KEEP
    ei[EI_TA_STATE] = TA_NONE
    ei[EI_TA_DIR] = CMD_KEEP
    ei[EI_TA_ORIGIN] = lanes[EGO]
    ei[EI_TA_TARGET] = lanes[EGO]
    ei[EI_EPISODE] = episode
    ei[EI_COUNT] = count
    ei[EI_STEP] = 0
    ei[EI_DONE] = 0
    ei[EI_DONE_REASON] = DONE_RUNNING
    ei[EI_EVENTS] = 0
    ei[EI_COLLISION_WITH] = -1
    ei[EI_COLLISION_KIND] = COLLISION_NONE
    ei[EI_TRAFFIC_COLLISIONS] = 0
    ef[EF_TA_TIME] = 0.0
    ef[EF_DENSITY] = density_per_km
    keys[e] = key
    draw_incident(ef, ei, params, key, count)

    # desired speeds (the ego's set speed starts at the local limit), then initial speeds that
    # respect the gap to the leader
    limit_here, _, _ = limit_ahead(zones, cells, ref_length, vf[F_S, EGO])
    ef[EF_CMD_SPEED] = limit_here
    for i in range(count):
        refresh_vehicle(vf, vi, ef, segs, zones, cells, ref_length, params.zone_lookahead_brake, i)
    for i in range(count):
        leader, gap, _ = find_leader(vf, vi, lane_offset, ref_length, count, i, vi[I_LANE, i])
        v_gap = (gap - params.idm_min_gap) / vf[F_TIME_GAP, i] if leader >= 0 else 1.0e9
        vf[F_V, i] = max(0.0, min(vf[F_V_DESIRED, i], v_gap))


@njit(cache=True, nogil=True)
def spawn_range(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length, params,
                env_ids, seed, episodes, densities, share_slow, share_normal, start, stop):
    """spawn_env for the environments env_ids[start:stop] (episodes, densities and shares indexed alike)."""
    for q in range(start, stop):
        e = env_ids[q]
        spawn_env(vehicle_f[e], vehicle_i[e], env_f[e], env_i[e], keys, e, segs, zones, cells, lane_offset,
                  ref_length, params, seed, episodes[q], densities[q], share_slow[q], share_normal[q])


def spawn_batch(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length, params,
                env_ids, seed, episodes, densities, share_slow, share_normal) -> None:
    """Reset the environments env_ids (n,) to episodes (n,) at densities (n,) [veh/km]: on hwysim.threads' threads
    from SERIAL_BELOW_ENVS environments on, on the calling thread below (no hand-off for the few environments an
    autoreset restarts). Not a numba parallel=True kernel: a reset is not hot, and that form compiles seconds
    slower cold (the bench key compile_cold_s). The environments are independent, so the result does not depend
    on the thread count."""
    args = (vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length, params, env_ids,
            seed, episodes, densities, share_slow, share_normal)
    n = env_ids.shape[0]
    if n < SERIAL_BELOW_ENVS:
        spawn_range(*args, 0, n)
    else:
        run_ranges(spawn_range, n, *args)
