"""hwysim.rules' measures in plain Python, one environment and one step at a time (for tests/test_rules.py and
tests/test_gym_rewards.py), and the kernel's form that measures every vehicle at every step (numba, for
long rollouts)."""
from __future__ import annotations

import numpy as np
from numba import njit

from hwysim.rules import (
    C_KEEP_RIGHT, C_OVERTAKES, C_RIGHT_PASSES, C_RIGHTMOST, FOLLOW_RANGE_M, KEEP_RIGHT_HORIZON_S,
    KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S, NO_LANE, centre_lane, signed_ahead,
)
from hwysim.state import EGO, F_D, F_KAPPA, F_LC_DURATION, F_LENGTH, F_V, I_LANE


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
def every_vehicle_step(vf, vi, lane_offset, ref_length, count, prev_delta, followed_lane, congestion_speed,
                       follow_range, horizon, rear_gap, rear_ttc, counts):
    """hwysim.rules.rules_step_env measuring every vehicle at every step, in slot order (its form before the
    window): prev_delta (N,) [m] the signed distances ahead at the previous step, followed_lane (N,), counts
    (N_COUNTS,) updated as there."""
    ego_lane = centre_lane(lane_offset, vf[F_D, EGO])
    v_ego = vf[F_V, EGO]
    quarter = 0.25 * ref_length
    leader, leader_gap = -1, follow_range
    right = ego_lane - 1  # the lane to the ego's right, -1 in the rightmost lane
    right_free = right >= 0
    scale = 1.0 - vf[F_KAPPA, EGO] * lane_offset[right] if right_free else 1.0  # reference -> lane `right`
    for j in range(1, count):
        delta = signed_ahead(vf, ref_length, j)
        # not changing lanes, a vehicle is on its lane's centre line (kinematics.lateral_offset), so that lane
        # is the nearest centre: the search only for vehicles between two lanes (the same lane, bit for bit)
        lane_j = vi[I_LANE, j] if vf[F_LC_DURATION, j] <= 0.0 else centre_lane(lane_offset, vf[F_D, j])
        before = prev_delta[j]
        if before > 0.0 and delta <= 0.0 and before - delta < quarter:  # the ego got ahead of j
            if ego_lane > lane_j and followed_lane[j] != NO_LANE and ego_lane > followed_lane[j]:
                counts[C_OVERTAKES] += 1
            if ego_lane < lane_j and v_ego > congestion_speed:
                counts[C_RIGHT_PASSES] += 1
            followed_lane[j] = NO_LANE
        prev_delta[j] = delta
        if lane_j == ego_lane and delta > 0.0:
            gap = delta - 0.5 * (vf[F_LENGTH, EGO] + vf[F_LENGTH, j])
            if gap < leader_gap:
                leader, leader_gap = j, gap
        if right_free and (lane_j == right or vi[I_LANE, j] == right):
            centre = delta * scale
            half_lengths = 0.5 * (vf[F_LENGTH, EGO] + vf[F_LENGTH, j])
            if centre >= 0.0:
                if centre - half_lengths < v_ego * horizon:
                    right_free = False
            else:
                rear = -centre - half_lengths
                closing = vf[F_V, j] - v_ego
                if rear < rear_gap or (closing > 0.0 and rear < rear_ttc * closing):
                    right_free = False
    if leader >= 0:
        followed_lane[leader] = ego_lane
    if right_free:
        counts[C_KEEP_RIGHT] += 1
    if ego_lane == 0:
        counts[C_RIGHTMOST] += 1
