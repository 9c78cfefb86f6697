"""MOBIL lane-change decisions for traffic (Kesting, Treiber & Helbing 2007) with the European rules.

Asymmetric ("European") MOBIL, Treiber & Kesting, Traffic Flow Dynamics, section 14.4:
  left  (to the faster lane):  a_self_new - a_self_old + p * min(0, gain of the new follower)
                               > threshold + keep_right_bias
  right (back to the slower lane): a_self_new - a_self_old + p * (gains of the new and the old follower)
                               > threshold - keep_right_bias
The own accelerations are those under the no-passing-on-the-right rule (hwysim.idm.european_acceleration:
above the congestion speed a vehicle does not go faster than the nearest leader in the lanes to its left), so a move
to the right never pays off for passing a slower car on the right, and a left change needs an own speed
gain: the old followers' gains are left out and the new follower's can only count against the change, so
nobody moves left to let someone pass (a slow car stays right and is overtaken on the left).

A change is safe when the bumper gaps front and rear are at least `min_gap` and neither the new follower
nor the changer must brake harder than `safe_brake` (plain IDM). A share of decisions are abrupt cut-ins
with smaller gaps, a harder braking limit and a faster lateral motion. Two more kinds of decision bring
risk that a careful ego cannot always avoid (they only ever concern the ego, so traffic never crashes into
traffic through them):
  risky cut-in   a vehicle just ahead of the ego in the next lane moves in front of it (the ego within
                 risky_cut_in_max_gap behind, its braking not checked) when that gains it speed, with a late,
                 fast lateral motion (risky_cut_in_duration);
  competition    while the ego signals or starts a change into a lane, a vehicle next to that lane (on its
                 other side, or in the ego's lane) near the ego takes the same lane when that is safe by the
                 cut-in rules (to the left only for a speed gain, to the right whenever safe: keep right):
                 the Travel Assist then interrupts the ego's change (Interrupted, Failed).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hwysim.collisions import MIN_LANE_SCALE
from hwysim.jit import hot_kernel, inlined_kernel
from hwysim.idm import EUROPEAN_BLEND, NO_LEADER_GAP, european_acceleration, idm_acceleration
from hwysim.neighbors import find_follower, find_leader, left_leader
from hwysim.rng import PURPOSE_CUT_IN, uniform01
from hwysim.state import (
    BEHAVIOUR_EGO, EGO, F_KAPPA, F_LC_DURATION, F_LENGTH, F_S, F_TIME_GAP, F_V, F_V_DESIRED, I_BEHAVIOUR, I_LANE,
)

DRAW_CUT_IN = np.int64(0)
DRAW_RISKY = np.int64(1)
DRAW_COMPETE = np.int64(2)
UNSAFE = -1.0e9  # incentive of a change that is not safe


class MobilParams(NamedTuple):
    """The SimParams fields mobil_target_lane and lane_change_incentive read, under the same names (so
    vehicle_idm and european_idm take either). Those two are not inlined into their callers, and numba passes a
    NamedTuple by value: SimParams' 55 fields were copied at every call, several times per decision."""
    idm_accel: float
    idm_comfort_brake: float
    idm_min_gap: float
    max_brake: float
    acc_time_gap: float
    congestion_speed: float
    mobil_politeness: float
    mobil_threshold: float
    mobil_keep_right_bias: float


@hot_kernel
def mobil_params(params):
    """The MobilParams of SimParams params."""
    return MobilParams(params.idm_accel, params.idm_comfort_brake, params.idm_min_gap, params.max_brake,
                       params.acc_time_gap, params.congestion_speed, params.mobil_politeness, params.mobil_threshold,
                       params.mobil_keep_right_bias)


@inlined_kernel
def vehicle_idm(vf, vi, params, j, gap, v_leader):
    """IDM acceleration of slot j at its own speed behind a (hypothetical) leader; the ego uses its ACC headway."""
    time_gap = params.acc_time_gap if vi[I_BEHAVIOUR, j] == BEHAVIOUR_EGO else vf[F_TIME_GAP, j]
    return idm_acceleration(
        vf[F_V, j], vf[F_V_DESIRED, j], gap, v_leader, params.idm_accel, params.idm_comfort_brake,
        time_gap, params.idm_min_gap, params.max_brake,
    )


@inlined_kernel
def european_idm(vf, vi, params, i, gap, v_leader, left_leader, left_gap, v_left):
    """vehicle_idm of slot i behind its leader, limited by the leader in the lane to its left (slot or -1)
    under the no-passing-on-the-right rule (hwysim.idm.european_acceleration)."""
    a = vehicle_idm(vf, vi, params, i, gap, v_leader)
    if left_leader >= 0 and v_left > params.congestion_speed and vf[F_V, i] > v_left - EUROPEAN_BLEND:
        a_left = vehicle_idm(vf, vi, params, i, left_gap, v_left)
        a = european_acceleration(a, a_left, vf[F_V, i], v_left, params.congestion_speed, params.idm_comfort_brake)
    return a


@inlined_kernel
def gap_between(vf, lane_offset, ref_length, follower, leader, k):
    """Bumper gap [m] in lane k from `follower` to `leader` (leader ahead by s, wrapping the loop)."""
    ds = vf[F_S, leader] - vf[F_S, follower]
    if ds < 0.0:
        ds += ref_length
    scale = 1.0 - vf[F_KAPPA, follower] * lane_offset[k]
    return ds * scale - 0.5 * (vf[F_LENGTH, follower] + vf[F_LENGTH, leader])


@inlined_kernel
def nearer_leader(first, first_gap, first_v, second, second_gap, second_v):
    """left_leader's choice between the leader `first` (slot or -1, gap [m], speed [m/s]) in the lane next to
    the vehicle's and `second`, the left leader of that lane: the nearer, `first` on a tie."""
    best, best_gap, best_v = -1, NO_LEADER_GAP, 0.0
    if first >= 0 and first_gap < best_gap:
        best, best_gap, best_v = first, first_gap, first_v
    if second >= 0 and second_gap < best_gap:
        best, best_gap, best_v = second, second_gap, second_v
    return best, best_gap, best_v


@hot_kernel
def lane_change_incentive(vf, vi, lane_offset, ref_length, params, count, i, target, min_gap, safe_brake):
    """Asymmetric MOBIL incentive [m/s2] of moving slot i to the adjacent lane `target`, or UNSAFE."""
    current = vi[I_LANE, i]
    new_leader, gap_front, v_front = find_leader(vf, vi, lane_offset, ref_length, count, i, target)
    new_follower, gap_rear, v_rear = find_follower(vf, vi, lane_offset, ref_length, count, i, target)
    if gap_front < min_gap or gap_rear < min_gap:
        return UNSAFE
    if vehicle_idm(vf, vi, params, i, gap_front, v_front) < -safe_brake:
        return UNSAFE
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
    old_leader, gap_old, v_old = find_leader(vf, vi, lane_offset, ref_length, count, i, current)

    # own accelerations under the European rule: each lane's leader and the nearest leader left of that lane.
    # The lanes left of the lower of the two lanes are the upper one and those left of it, so that lane's
    # left leader is the nearer of the upper lane's leader and the upper lane's left leader (left_leader's
    # order: the lane nearer to it first, so it keeps a tie): one search fewer, the same result
    if target > current:
        left_of_new, gap_ln, v_ln = left_leader(vf, vi, lane_offset, ref_length, count, i, target)
        left_of_old, gap_lo, v_lo = nearer_leader(new_leader, gap_front, v_front, left_of_new, gap_ln, v_ln)
    else:
        left_of_old, gap_lo, v_lo = left_leader(vf, vi, lane_offset, ref_length, count, i, current)
        left_of_new, gap_ln, v_ln = nearer_leader(old_leader, gap_old, v_old, left_of_old, gap_lo, v_lo)
    a_self_new = european_idm(vf, vi, params, i, gap_front, v_front, left_of_new, gap_ln, v_ln)
    a_self_old = european_idm(vf, vi, params, i, gap_old, v_old, left_of_old, gap_lo, v_lo)
    own_gain = a_self_new - a_self_old
    if target > current:  # nobody moves left for the others' sake
        return own_gain + params.mobil_politeness * (gain_new_follower if gain_new_follower < 0.0 else 0.0)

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
    return own_gain + params.mobil_politeness * (gain_new_follower + gain_old_follower)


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
def ego_distance_ahead(vf, ref_length, i):
    """Reference distance [m] from slot i to the ego, in (-L/2, L/2] (positive: the ego is ahead)."""
    ds = vf[F_S, EGO] - vf[F_S, i]
    if ds > 0.5 * ref_length:
        ds -= ref_length
    elif ds <= -0.5 * ref_length:
        ds += ref_length
    return ds


@hot_kernel
def risky_cut_in_lane(vf, vi, lane_offset, ref_length, params, count, i):
    """The ego's lane if slot i may cut in just in front of the ego there, else -1.

    i is in a lane next to the ego's, the ego (not changing lanes itself) is its would-be follower within
    risky_cut_in_max_gap (bumper gap >= 0: not alongside), the gap ahead is at least cut_in_min_gap, i need not
    brake harder than cut_in_safe_brake itself, and the move gains it acceleration. The ego's braking is not
    checked."""
    if vf[F_LC_DURATION, EGO] > 0.0:
        return -1
    target = vi[I_LANE, EGO]
    lane = vi[I_LANE, i]
    if lane - target != 1 and target - lane != 1:
        return -1
    ds = ego_distance_ahead(vf, ref_length, i)
    reach = (params.risky_cut_in_max_gap + 0.5 * (vf[F_LENGTH, i] + vf[F_LENGTH, EGO])) / MIN_LANE_SCALE
    if ds > 0.0 or ds < -reach:
        return -1  # quick reject before the searches: the ego is not just behind
    follower, gap_rear, _ = find_follower(vf, vi, lane_offset, ref_length, count, i, target)
    if follower != EGO or gap_rear < 0.0 or gap_rear > params.risky_cut_in_max_gap:
        return -1
    leader, gap_front, v_front = find_leader(vf, vi, lane_offset, ref_length, count, i, target)
    if gap_front < params.cut_in_min_gap:
        return -1
    a_new = vehicle_idm(vf, vi, params, i, gap_front, v_front)
    if a_new < -params.cut_in_safe_brake:
        return -1
    _, gap_old, v_old = find_leader(vf, vi, lane_offset, ref_length, count, i, lane)
    if a_new <= vehicle_idm(vf, vi, params, i, gap_old, v_old):
        return -1
    return target


@inlined_kernel
def decide_lane_change(vf, vi, lane_offset, ref_length, params, count, i, key, step, contested_lane):
    """(target lane or -1, lateral duration [s]) for traffic slot i this step.

    contested_lane: the lane the ego signals or starts a change into (competition open), else -1.
    The caller checks that i is traffic, not changing lanes and out of cooldown.
    """
    if contested_lane >= 0 and params.competition_share > 0.0:
        lane = vi[I_LANE, i]
        if (lane - contested_lane == 1 or contested_lane - lane == 1) and abs(
                ego_distance_ahead(vf, ref_length, i)) < params.competition_range:
            if uniform01(key, step, i, PURPOSE_CUT_IN, DRAW_COMPETE) < params.competition_share:
                incentive = lane_change_incentive(vf, vi, lane_offset, ref_length, mobil_params(params), count, i,
                                                  contested_lane,
                                                  params.cut_in_min_gap, params.cut_in_safe_brake)
                if incentive > UNSAFE and (contested_lane < lane or incentive > 0.0):  # left only for a gain
                    return contested_lane, params.cut_in_duration
    if params.risky_cut_in_share > 0.0 and uniform01(key, step, i, PURPOSE_CUT_IN, DRAW_RISKY) < \
            params.risky_cut_in_share:
        target = risky_cut_in_lane(vf, vi, lane_offset, ref_length, params, count, i)
        if target >= 0:
            return target, params.risky_cut_in_duration
    abrupt = uniform01(key, step, i, PURPOSE_CUT_IN, DRAW_CUT_IN) < params.cut_in_share
    min_gap = params.cut_in_min_gap if abrupt else params.mobil_min_gap
    safe_brake = params.cut_in_safe_brake if abrupt else params.mobil_safe_brake
    best_lane = mobil_target_lane(vf, vi, lane_offset, ref_length, mobil_params(params), count, i, min_gap,
                                  safe_brake)
    duration = params.cut_in_duration if abrupt else params.lane_change_duration
    return best_lane, duration
