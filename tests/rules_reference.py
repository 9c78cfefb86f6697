"""hwysim.rules' measures in plain Python, one environment and one step at a time (for tests/test_rules.py and
tests/test_gym_rewards.py), and the kernel without its window, measuring every vehicle at every step with the
kernel's own per-vehicle measure (numba, for long rollouts: it checks the window)."""
from __future__ import annotations

import numpy as np
from numba import njit

from hwysim.rules import (
    C_KEEP_RIGHT, C_OVERTAKES, C_RIGHT_PASSES, C_RIGHTMOST, FOLLOW_RANGE_M, KEEP_RIGHT_HORIZON_S,
    KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S, ego_terms, finish_step, measure_vehicle,
)
from hwysim.state import EI_COUNT, EI_STEP


def deltas(sim, e):
    """[m] every slot's signed distance ahead of the ego along the reference line, in [-L/2, L/2)."""
    L = sim.road.ref_length
    return [((sim.vehicles.s[e, j] - sim.vehicles.s[e, 0] + L / 2) % L) - L / 2 for j in range(sim.capacity)]


def reference_step(sim, e, prev, followed, counts):
    """After a step: add environment e's measures into counts (N_COUNTS,). prev: the deltas after the last step;
    followed: per slot the ego's lane when it last followed it, or None. Returns the new deltas; updates
    followed."""
    L, offsets, veh = sim.road.ref_length, sim.road.lane_offset, sim.vehicles
    count, now = int(sim.episodes.count[e]), deltas(sim, e)

    def lane_of(j):
        return int(np.argmin(np.abs(veh.d[e, j] - offsets)))

    ego_lane, v_ego = lane_of(0), veh.v[e, 0]
    for j in range(1, count):
        if prev[j] > 0 >= now[j] and prev[j] - now[j] < L / 4:
            lane_j = lane_of(j)
            if ego_lane > lane_j and followed[j] is not None and ego_lane > followed[j]:
                counts[C_OVERTAKES] += 1
            if ego_lane < lane_j and v_ego > sim.params.congestion_speed:
                counts[C_RIGHT_PASSES] += 1
            followed[j] = None
    ahead = [j for j in range(1, count) if lane_of(j) == ego_lane and now[j] > 0
             and now[j] - 0.5 * (veh.length[e, 0] + veh.length[e, j]) < FOLLOW_RANGE_M]
    if ahead:
        leader = min(ahead, key=lambda j: now[j] - 0.5 * (veh.length[e, 0] + veh.length[e, j]))
        followed[leader] = ego_lane
    if ego_lane > 0:
        k, free = ego_lane - 1, True
        scale = 1.0 - veh.kappa[e, 0] * offsets[k]
        for j in range(1, count):
            if lane_of(j) != k and veh.lane[e, j] != k:
                continue
            centre, half = now[j] * scale, 0.5 * (veh.length[e, 0] + veh.length[e, j])
            if centre >= 0:
                free &= centre - half >= v_ego * KEEP_RIGHT_HORIZON_S
            else:
                gap, closing = -centre - half, veh.v[e, j] - v_ego
                free &= gap >= KEEP_RIGHT_REAR_GAP_M and not (closing > 0 and gap < KEEP_RIGHT_REAR_TTC_S * closing)
        counts[C_KEEP_RIGHT] += free
    counts[C_RIGHTMOST] += ego_lane == 0
    return now


@njit(cache=True)
def every_vehicle_step(vf, vi, ei, lane_offset, ref_length, prev_delta, seen_step, followed_lane, congestion_speed,
                       follow_range, horizon, rear_gap, rear_ttc, counts):
    """hwysim.rules.rules_step_env without its window: every traffic vehicle measured at every step, in slot
    order (the arrays as there)."""
    count, step = ei[EI_COUNT], ei[EI_STEP]
    ego_lane, v_ego, quarter, right, scale = ego_terms(vf, lane_offset, ref_length)
    leader, leader_gap, right_free = -1, follow_range, right >= 0
    for j in range(1, count):
        leader, leader_gap, right_free = measure_vehicle(
            vf, vi, lane_offset, ref_length, step, prev_delta, seen_step, followed_lane, congestion_speed, counts,
            j, ego_lane, v_ego, quarter, right, scale, horizon, rear_gap, rear_ttc, leader, leader_gap, right_free)
    finish_step(followed_lane, counts, ego_lane, leader, right_free)
