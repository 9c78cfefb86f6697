"""Slow, obvious pure-Python references of the simulator kernels (used by tests/test_sim_kernels.py).

Brute-force neighbours over all vehicles, the IDM / ACC / European-rule formulas written out, asymmetric MOBIL,
the risky cut-in and lane-competition decisions, and splitmix64 on Python integers.
"""

import math

import numpy as np

from hwysim.idm import EUROPEAN_BLEND, NO_LEADER_GAP
from hwysim.mobil import UNSAFE
from hwysim.params import SimParams
from hwysim.rng import PURPOSE_CUT_IN
from hwysim.state import (
    BEHAVIOUR_EGO, F_KAPPA, F_LC_DURATION, F_LENGTH, F_S, F_TIME_GAP, F_V, F_V_DESIRED, I_BEHAVIOUR, I_LANE,
    I_LANE_FROM,
)

P = SimParams()
I64 = np.int64


def ref_idm(v, v0, gap, v_lead, a, b, T, s0, b_max):
    """IDM (Treiber) with delta = 4 below v0; above v0 braking grows linearly to -b at 5 % over;
    v0 < 0.01 = stand still; clip [-b_max, a]."""
    if v0 < 0.01:
        free = -b if v > 0.0 else 0.0
    elif v <= v0:
        free = a * (1.0 - (v / v0) ** 4)
    else:
        free = -b * min(1.0, (v / v0 - 1.0) / 0.05)
    interaction = 0.0
    if gap < NO_LEADER_GAP:
        s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b)))
        interaction = -a * (s_star / max(gap, 0.01)) ** 2
    return min(max(free + interaction, -b_max), a)


def ref_acc(v, v_set, gap, v_lead, a_max, b, b_max, k, T, s0):
    """ACC: min(speed tracking k (v_set - v) clipped to [-b, a_max], IDM gap term a_max (1 - (s*/s)^2))."""
    accel = min(max(k * (v_set - v), -b), a_max)
    if gap < NO_LEADER_GAP:
        s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a_max * b)))
        accel = min(accel, a_max * (1.0 - (s_star / max(gap, 0.01)) ** 2))
    accel = max(accel, -b_max)
    if v <= 0.0 and accel < 0.0:
        accel = 0.0
    return accel


def occupying(vf, vi, count, k):
    """(count,) bool: the vehicle is (partly) in lane k (a lane changer occupies both its lanes)."""
    return (vi[I_LANE, :count] == k) | ((vf[F_LC_DURATION, :count] > 0.0) & (vi[I_LANE_FROM, :count] == k))


def ref_neighbour(vf, vi, lane_offset, ref_length, count, i, k, ahead):
    """Nearest vehicle ahead (or behind) of i occupying lane k, by brute force over all vehicles.

    Distance along the reference line with wrap-around of the loop, in [0, L); equal s is "ahead" for the
    larger slot (the tie order of the simulator). Gap = distance * (1 - kappa_i * offset_k) - half lengths.
    """
    occ = occupying(vf, vi, count, k)
    occ[i] = False
    if not occ.any():
        return -1, NO_LEADER_GAP, 0.0
    s = vf[F_S, :count]
    slots = np.arange(count)
    ds = (s - s[i]) if ahead else (s[i] - s)
    ds = np.where(ds < 0.0, ds + ref_length, ds)
    tie_behind = (slots < i) if ahead else (slots > i)
    ds = np.where((ds == 0.0) & tie_behind, ref_length, ds)
    candidates = np.nonzero(occ)[0]
    j = int(candidates[np.argmin(ds[candidates])])
    gap = ds[j] * (1.0 - vf[F_KAPPA, i] * lane_offset[k]) - 0.5 * (vf[F_LENGTH, i] + vf[F_LENGTH, j])
    return j, gap, vf[F_V, j]


def ref_vehicle_idm(vf, vi, p, j, gap, v_lead):
    T = p.acc_time_gap if vi[I_BEHAVIOUR, j] == BEHAVIOUR_EGO else vf[F_TIME_GAP, j]
    return ref_idm(vf[F_V, j], vf[F_V_DESIRED, j], gap, v_lead, p.idm_accel, p.idm_comfort_brake, T,
                   p.idm_min_gap, p.max_brake)


def ref_gap(vf, lane_offset, ref_length, follower, leader, k):
    ds = vf[F_S, leader] - vf[F_S, follower]
    if ds < 0.0:
        ds += ref_length
    return ds * (1.0 - vf[F_KAPPA, follower] * lane_offset[k]) - 0.5 * (vf[F_LENGTH, follower] + vf[F_LENGTH, leader])


def ref_left_leader(vf, vi, lane_offset, ref_length, count, i, lane):
    """Nearest leader of i over all lanes left of `lane` (brute force per lane, then the smallest gap)."""
    found = [ref_neighbour(vf, vi, lane_offset, ref_length, count, i, k, True)
             for k in range(lane + 1, len(lane_offset))]
    found = [f for f in found if f[0] >= 0]
    return min(found, key=lambda f: f[1]) if found else (-1, NO_LEADER_GAP, 0.0)


def ref_european(a_own, a_left, v, v_left, p):
    """No passing on the right above the congestion speed: a_own + w (min(a_own, max(a_left, -b)) - a_own),
    w = clip((v - v_left + band) / band, 0, 1); lanes independent when v_left <= congestion speed."""
    if v_left <= p.congestion_speed:
        return a_own
    w = min(max((v - v_left + EUROPEAN_BLEND) / EUROPEAN_BLEND, 0.0), 1.0)
    return a_own + w * (min(a_own, max(a_left, -p.idm_comfort_brake)) - a_own)


def ref_european_idm(vf, vi, p, i, gap, v_lead, left):
    a = ref_vehicle_idm(vf, vi, p, i, gap, v_lead)
    j, left_gap, v_left = left
    if j < 0:
        return a
    return ref_european(a, ref_vehicle_idm(vf, vi, p, i, left_gap, v_left), vf[F_V, i], v_left, p)


def ref_incentive(vf, vi, lane_offset, ref_length, p, count, i, target, min_gap, safe_brake):
    """Asymmetric MOBIL: own gain under the European rule + politeness x (left: only the new follower's loss;
    right: the gains of the new and the old follower); UNSAFE if a gap or a brake fails."""
    current = vi[I_LANE, i]
    nl, gap_front, v_front = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, target, True)
    nf, gap_rear, _ = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, target, False)
    if gap_front < min_gap or gap_rear < min_gap:
        return UNSAFE
    if ref_vehicle_idm(vf, vi, p, i, gap_front, v_front) < -safe_brake:
        return UNSAFE
    ol, gap_old, v_old = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, current, True)
    own_new = ref_european_idm(vf, vi, p, i, gap_front, v_front,
                               ref_left_leader(vf, vi, lane_offset, ref_length, count, i, target))
    own_old = ref_european_idm(vf, vi, p, i, gap_old, v_old,
                               ref_left_leader(vf, vi, lane_offset, ref_length, count, i, current))
    new_follower_gain = 0.0
    if nf >= 0:
        after = ref_vehicle_idm(vf, vi, p, nf, gap_rear, vf[F_V, i])
        if after < -safe_brake:
            return UNSAFE
        if nl >= 0 and nl != nf:
            before = ref_vehicle_idm(vf, vi, p, nf, ref_gap(vf, lane_offset, ref_length, nf, nl, target), v_front)
        else:
            before = ref_vehicle_idm(vf, vi, p, nf, NO_LEADER_GAP, 0.0)
        new_follower_gain = after - before
    if target > current:
        return own_new - own_old + p.mobil_politeness * min(0.0, new_follower_gain)
    old_follower_gain = 0.0
    of, gap_behind, _ = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, current, False)
    if of >= 0:
        before = ref_vehicle_idm(vf, vi, p, of, gap_behind, vf[F_V, i])
        if ol >= 0 and ol != of:
            after = ref_vehicle_idm(vf, vi, p, of, ref_gap(vf, lane_offset, ref_length, of, ol, current), v_old)
        else:
            after = ref_vehicle_idm(vf, vi, p, of, NO_LEADER_GAP, 0.0)
        old_follower_gain = after - before
    return own_new - own_old + p.mobil_politeness * (new_follower_gain + old_follower_gain)


def ref_ego_ahead(vf, ref_length, i):
    return (vf[F_S, 0] - vf[F_S, i] + 0.5 * ref_length) % ref_length - 0.5 * ref_length


def ref_risky(vf, vi, lane_offset, ref_length, p, count, i):
    """The ego's lane if i may cut in right in front of it: adjacent lane, the ego (not changing) its new
    follower at a bumper gap in [0, max gap], gap ahead >= cut-in gap, own braking <= cut-in limit, own gain."""
    if vf[F_LC_DURATION, 0] > 0.0:
        return -1
    target, lane = int(vi[I_LANE, 0]), int(vi[I_LANE, i])
    if abs(target - lane) != 1:
        return -1
    nf, gap_rear, _ = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, target, False)
    if nf != 0 or not 0.0 <= gap_rear <= p.risky_cut_in_max_gap:
        return -1
    _, gap_front, v_front = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, target, True)
    if gap_front < p.cut_in_min_gap:
        return -1
    a_new = ref_vehicle_idm(vf, vi, p, i, gap_front, v_front)
    if a_new < -p.cut_in_safe_brake:
        return -1
    _, gap_old, v_old = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, lane, True)
    return target if a_new > ref_vehicle_idm(vf, vi, p, i, gap_old, v_old) else -1


MASK64 = (1 << 64) - 1


def ref_splitmix64(x):
    z = (x + 0x9E3779B97F4A7C15) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def ref_uniform01(key, step, vehicle, purpose, draw):
    counter = (step << 28) | (vehicle << 12) | (purpose << 8) | draw
    return (ref_splitmix64(int(key) ^ ref_splitmix64(counter)) >> 11) / 2.0 ** 53


def ref_decide(vf, vi, lane_offset, ref_length, p, count, i, key, step, contested=-1):
    """Competition for the ego's contested lane, then a risky cut-in in front of the ego, then MOBIL
    (abrupt or normal), each with its own draw of the cut-in stream."""
    lane = int(vi[I_LANE, i])
    if contested >= 0 and p.competition_share > 0.0 and abs(lane - contested) == 1 and \
            abs(ref_ego_ahead(vf, ref_length, i)) < p.competition_range and \
            ref_uniform01(key, step, i, int(PURPOSE_CUT_IN), 2) < p.competition_share:
        incentive = ref_incentive(vf, vi, lane_offset, ref_length, p, count, i, contested, p.cut_in_min_gap,
                                  p.cut_in_safe_brake)
        if incentive != UNSAFE and (contested < lane or incentive > 0.0):
            return contested, p.cut_in_duration
    if p.risky_cut_in_share > 0.0 and ref_uniform01(key, step, i, int(PURPOSE_CUT_IN), 1) < p.risky_cut_in_share:
        target = ref_risky(vf, vi, lane_offset, ref_length, p, count, i)
        if target >= 0:
            return target, p.risky_cut_in_duration
    abrupt = ref_uniform01(key, step, i, int(PURPOSE_CUT_IN), 0) < p.cut_in_share
    min_gap = p.cut_in_min_gap if abrupt else p.mobil_min_gap
    safe_brake = p.cut_in_safe_brake if abrupt else p.mobil_safe_brake
    best, best_margin = -1, 0.0
    candidates = [(lane + 1, p.mobil_threshold + p.mobil_keep_right_bias),  # left first
                  (lane - 1, p.mobil_threshold - p.mobil_keep_right_bias)]
    for target, threshold in candidates:
        if 0 <= target < len(lane_offset):
            incentive = ref_incentive(vf, vi, lane_offset, ref_length, p, count, i, target, min_gap, safe_brake)
            margin = incentive - threshold
            if margin > best_margin:
                best, best_margin = target, margin
    return best, (p.cut_in_duration if abrupt else p.lane_change_duration)
