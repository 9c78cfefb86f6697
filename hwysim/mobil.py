"""MOBIL lane-change decisions for traffic (Kesting, Treiber & Helbing 2007), with keep-right bias.

A vehicle changes lane when its own gain plus `politeness` x the gains of the old and new followers beats
a threshold (higher for left changes, lower for right ones: keep right, overtake on the left), and the
change is safe: bumper gaps front and rear at least `min_gap`, and neither the new follower nor the changer
must brake harder than `safe_brake`. A share of decisions are abrupt cut-ins with smaller gaps and a
harder braking limit, and a faster lateral motion.
"""
from __future__ import annotations

import numpy as np

from hwysim.jit import hot_kernel
from hwysim.idm import NO_LEADER_GAP, idm_acceleration
from hwysim.neighbors import find_follower, find_leader
from hwysim.rng import PURPOSE_CUT_IN, uniform01
from hwysim.state import BEHAVIOUR_EGO, F_KAPPA, F_LENGTH, F_S, F_TIME_GAP, F_V, F_V_DESIRED, I_BEHAVIOUR, I_LANE

DRAW_CUT_IN = np.int64(0)
UNSAFE = -1.0e9  # incentive of a change that is not safe


@hot_kernel
def vehicle_idm(vf, vi, params, j, gap, v_leader):
    """IDM acceleration of slot j at its own speed behind a (hypothetical) leader; the ego uses its ACC headway."""
    time_gap = params.acc_time_gap if vi[I_BEHAVIOUR, j] == BEHAVIOUR_EGO else vf[F_TIME_GAP, j]
    return idm_acceleration(
        vf[F_V, j], vf[F_V_DESIRED, j], gap, v_leader, params.idm_accel, params.idm_comfort_brake,
        time_gap, params.idm_min_gap, params.max_brake,
    )


@hot_kernel
def gap_between(vf, lane_offset, ref_length, follower, leader, k):
    """Bumper gap [m] in lane k from `follower` to `leader` (leader ahead by s, wrapping the loop)."""
    ds = vf[F_S, leader] - vf[F_S, follower]
    if ds < 0.0:
        ds += ref_length
    scale = 1.0 - vf[F_KAPPA, follower] * lane_offset[k]
    return ds * scale - 0.5 * (vf[F_LENGTH, follower] + vf[F_LENGTH, leader])


@hot_kernel
def lane_change_incentive(vf, vi, lane_offset, ref_length, params, count, i, target, min_gap, safe_brake):
    """MOBIL incentive [m/s2] of moving slot i to lane `target`, or UNSAFE."""
    current = vi[I_LANE, i]
    new_leader, gap_front, v_front = find_leader(vf, vi, lane_offset, ref_length, count, i, target)
    new_follower, gap_rear, v_rear = find_follower(vf, vi, lane_offset, ref_length, count, i, target)
    if gap_front < min_gap or gap_rear < min_gap:
        return UNSAFE
    a_self_new = vehicle_idm(vf, vi, params, i, gap_front, v_front)
    if a_self_new < -safe_brake:
        return UNSAFE
    old_leader, gap_old, v_old = find_leader(vf, vi, lane_offset, ref_length, count, i, current)
    a_self_old = vehicle_idm(vf, vi, params, i, gap_old, v_old)

    gain_new_follower = 0.0
    if new_follower >= 0:
        a_nf_new = vehicle_idm(vf, vi, params, new_follower, gap_rear, vf[F_V, i])
        if a_nf_new < -safe_brake:
            return UNSAFE
        if new_leader >= 0 and new_leader != new_follower:
            gap = gap_between(vf, lane_offset, ref_length, new_follower, new_leader, target)
            a_nf_old = vehicle_idm(vf, vi, params, new_follower, gap, v_front)
        else:
            a_nf_old = vehicle_idm(vf, vi, params, new_follower, NO_LEADER_GAP, 0.0)
        gain_new_follower = a_nf_new - a_nf_old

    gain_old_follower = 0.0
    old_follower, gap_behind, v_behind = find_follower(vf, vi, lane_offset, ref_length, count, i, current)
    if old_follower >= 0:
        a_of_old = vehicle_idm(vf, vi, params, old_follower, gap_behind, vf[F_V, i])
        if old_leader >= 0 and old_leader != old_follower:
            gap = gap_between(vf, lane_offset, ref_length, old_follower, old_leader, current)
            a_of_new = vehicle_idm(vf, vi, params, old_follower, gap, v_old)
        else:
            a_of_new = vehicle_idm(vf, vi, params, old_follower, NO_LEADER_GAP, 0.0)
        gain_old_follower = a_of_new - a_of_old

    return a_self_new - a_self_old + params.mobil_politeness * (gain_new_follower + gain_old_follower)


@hot_kernel
def mobil_target_lane(vf, vi, lane_offset, ref_length, params, count, i, min_gap, safe_brake):
    """The lane MOBIL moves slot i to under the given safety limits, or -1 to stay (no randomness).

    Any slot may ask, the ego included (the `mobil` reference policy drives the ego with it)."""
    current = vi[I_LANE, i]
    best_lane = -1
    best_margin = 0.0
    if current + 1 < lane_offset.shape[0]:  # left
        margin = lane_change_incentive(vf, vi, lane_offset, ref_length, params, count, i, current + 1,
                                       min_gap, safe_brake) - (params.mobil_threshold + params.mobil_keep_right_bias)
        if margin > best_margin:
            best_margin = margin
            best_lane = current + 1
    if current >= 1:  # right
        margin = lane_change_incentive(vf, vi, lane_offset, ref_length, params, count, i, current - 1,
                                       min_gap, safe_brake) - (params.mobil_threshold - params.mobil_keep_right_bias)
        if margin > best_margin:
            best_margin = margin
            best_lane = current - 1
    return best_lane


@hot_kernel
def decide_lane_change(vf, vi, lane_offset, ref_length, params, count, i, key, step):
    """(target lane or -1, lateral duration [s]) for traffic slot i this step.

    The caller checks that i is traffic, not changing lanes and out of cooldown.
    """
    abrupt = uniform01(key, step, i, PURPOSE_CUT_IN, DRAW_CUT_IN) < params.cut_in_share
    min_gap = params.cut_in_min_gap if abrupt else params.mobil_min_gap
    safe_brake = params.cut_in_safe_brake if abrupt else params.mobil_safe_brake
    best_lane = mobil_target_lane(vf, vi, lane_offset, ref_length, params, count, i, min_gap, safe_brake)
    duration = params.cut_in_duration if abrupt else params.lane_change_duration
    return best_lane, duration
