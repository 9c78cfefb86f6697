"""Longitudinal models: IDM for traffic, an IDM-based ACC for the ego. Scalar numba functions.

Gaps are bumper to bumper [m]; `NO_LEADER_GAP` stands for "nobody ahead" (finite, so fastmath-safe).
"""
from __future__ import annotations

import numpy as np

from hwysim.jit import hot_kernel

NO_LEADER_GAP = 1.0e6  # [m] gap used when there is no leader
MIN_GAP_FOR_DIVISION = 0.01  # [m] gaps below this are treated as this (overlap -> maximal braking)
STOPPED_DESIRED_SPEED = 0.01  # [m/s] a desired speed below this means "stand still"
OVERSPEED_RAMP = 0.05  # [-] relative excess over the desired speed at which braking reaches comfort_brake
EUROPEAN_BLEND = 1.0  # [m/s] the no-passing-on-the-right limit fades in over this speed band below v_left


@hot_kernel
def gap_term(v, v_leader, gap, accel_max, comfort_brake, time_gap, min_gap):
    """IDM's interaction term (s*/s)^2 with s* = s0 + max(0, v T + v (v - v_leader) / (2 sqrt(a b)))."""
    dynamic = v * time_gap + v * (v - v_leader) / (2.0 * np.sqrt(accel_max * comfort_brake))
    if dynamic < 0.0:
        dynamic = 0.0
    g = gap if gap > MIN_GAP_FOR_DIVISION else MIN_GAP_FOR_DIVISION
    q = (min_gap + dynamic) / g
    return q * q


@hot_kernel
def idm_acceleration(v, v_desired, gap, v_leader, accel_max, comfort_brake, time_gap, min_gap, max_brake):
    """IDM acceleration [m/s2] of a follower at speed v [m/s] behind a leader at v_leader.

    Below the desired speed the free-road term is IDM's a(1 - (v/v0)^4). Above it, IDM's term would brake by
    several g after a drop of the limit, and a floored version lags ~15 % behind a falling desired speed
    (it only reaches 1 m/s2 at v = 1.17 v0); instead the vehicle brakes proportionally to the excess,
    reaching -comfort_brake at OVERSPEED_RAMP (5 %) over v0, so it tracks a falling limit within ~2.5 %.
    A desired speed below STOPPED_DESIRED_SPEED holds the vehicle still (a broken-down car). The result is
    clipped to [-max_brake, accel_max].
    """
    if v_desired < STOPPED_DESIRED_SPEED:
        free = -comfort_brake if v > 0.0 else 0.0
    elif v <= v_desired:
        ratio = v / v_desired
        ratio2 = ratio * ratio
        free = accel_max * (1.0 - ratio2 * ratio2)
    else:  # over the desired speed: brake proportionally, -comfort_brake from OVERSPEED_RAMP over
        over = (v / v_desired - 1.0) / OVERSPEED_RAMP
        free = -comfort_brake * (over if over < 1.0 else 1.0)
    interaction = 0.0
    if gap < NO_LEADER_GAP:
        interaction = -accel_max * gap_term(v, v_leader, gap, accel_max, comfort_brake, time_gap, min_gap)
    a = free + interaction
    if a < -max_brake:
        a = -max_brake
    if a > accel_max:
        a = accel_max
    return a


@hot_kernel
def european_acceleration(a_own, a_left, v, v_left, congestion_speed, comfort_brake):
    """Acceleration [m/s2] under the European rule "no passing on the right" (Treiber & Kesting).

    a_own: IDM behind the own-lane leader; a_left: IDM behind the leader in the lane to the left, at speed
    v_left. Above the congestion speed (v_left > congestion_speed) the vehicle does not go faster than that
    leader: a = min(a_own, max(a_left, -comfort_brake)), the rule never braking harder than comfortably
    (safety stays with the own lane). The limit fades in linearly from v = v_left - EUROPEAN_BLEND to
    v = v_left, so a vehicle settles just below the left leader's speed without chattering, and a faster
    vehicle is not held back by a left leader pulling away. In congestion (v_left <= congestion_speed)
    lanes flow independently: a = a_own.
    """
    if v_left <= congestion_speed:
        return a_own
    w = (v - v_left + EUROPEAN_BLEND) / EUROPEAN_BLEND
    if w <= 0.0:
        return a_own
    limit = a_left if a_left > -comfort_brake else -comfort_brake
    if limit >= a_own:
        return a_own
    if w > 1.0:
        w = 1.0
    return a_own + w * (limit - a_own)


@hot_kernel
def acc_acceleration(v, v_set, gap, v_leader, max_accel, comfort_brake, max_brake, speed_gain, time_gap, min_gap):
    """Ego ACC acceleration [m/s2]: the smaller of speed tracking and IDM-style gap keeping.

    Speed tracking: speed_gain * (v_set - v), clipped to [-comfort_brake, max_accel].
    Gap keeping: IDM without its free-road term, max_accel * (1 - (s*/s)^2), which is strongly negative when
    the gap closes fast (hard braking "when it must", limited to -max_brake).
    """
    track = speed_gain * (v_set - v)
    if track > max_accel:
        track = max_accel
    if track < -comfort_brake:
        track = -comfort_brake
    a = track
    if gap < NO_LEADER_GAP:
        follow = max_accel * (1.0 - gap_term(v, v_leader, gap, max_accel, comfort_brake, time_gap, min_gap))
        if follow < a:
            a = follow
    if a < -max_brake:
        a = -max_brake
    if v <= 0.0 and a < 0.0:
        a = 0.0
    return a


@hot_kernel
def ballistic_update(v, a, dt):
    """Advance speed and distance over dt with constant a, stopping at v = 0 (no reversing).

    Returns (new speed [m/s], distance [m]).
    """
    v_new = v + a * dt
    if v_new >= 0.0:
        return v_new, 0.5 * (v + v_new) * dt
    # stops within the step
    if a < 0.0:
        return 0.0, -0.5 * v * v / a
    return 0.0, 0.0
