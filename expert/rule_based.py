"""The rule-based expert of the paper (docs/concepts/expert.md), batched over environments.

It sees only its neighbours: the vehicles in front of and behind the ego in its lane and in the lanes to its
left and right (and the leaders of all lanes to its left, for the no-passing-on-the-right rule), within the
sensor range.
A lane change is requested only when all four conditions hold:
  Safety        in the current lane AND in the target lane: bumper gaps >= safe_gap_front to the front vehicle
                and >= safe_gap_rear to the rear vehicle, time to collision >= ttc to both (when closing);
  Speed gain    left: the left lane lets the ego drive faster (expected speed higher by speed_gain_margin);
                right: the right lane is as fast as the current one (keep right);
  Availability  the lane exists and nobody is alongside in it;
  Controller    the Travel Assist is in None (it may still refuse: that is its own check).
Left is tried before right; an overtake is therefore a left change, passing, and a right change back.
No change within min_time_between_changes of the previous request, nor below min_speed.
A lane's expected speed is the limit, or its front vehicle's speed within the look-ahead, and never more than
the no-passing-on-the-right cap of that lane (below).

Set speed (the ACC keeps the distance to the own leader), the smaller of:
  zone          the local limit; ahead of a lower limit, the speed from which the ego decelerates at
                zone_decel (<= 2 m/s2) to reach the lower limit zone_margin m before the zone start. The
                profile is read ahead by the ACC's lag (1 / acc_speed_gain s at the ego's speed), so that the ACC,
                which accelerates by acc_speed_gain x (set speed - speed), follows it instead of lagging behind;
                over the last zone_margin m, the set speed that makes the ACC brake at the constant deceleration
                reaching the lower limit zone_final_margin m before the zone start;
  no right pass the European rule: the ego does not go faster than the nearest leader of any lane to its left
                (scaled by the lane lengths on curves) unless the ego stays below the congestion speed
                (params.congestion_speed, 60 km/h). It may close in on such a leader at pass_decel until a bumper
                gap of pass_gap m (the same look-ahead by the ACC's lag), then holds its speed.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from hwysim.jit import hot_kernel
from hwysim.neighbors import find_follower, find_leader
from hwysim.road import limit_ahead
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, CMD_RIGHT, EGO, EI_COUNT, EI_DONE, EI_TA_STATE, F_KAPPA, F_LC_DURATION, F_S, F_V,
    I_LANE, TA_NONE,
)

FAR = 1.0e6  # [m] gap standing for "nobody seen"


class ExpertParams(NamedTuple):
    """Thresholds of the expert; defaults from the paper's public code where it has them."""

    ttc: float = 3.0  # [s] minimum time to collision (paper's code)
    safe_gap_front: float = 8.0  # [m] bumper gap to the front vehicles (paper's code)
    safe_gap_rear: float = 6.0  # [m] bumper gap to the rear vehicles (paper's code)
    min_time_between_changes: float = 10.0  # [s] (paper's code)
    min_speed: float = 3.0  # [m/s] no lane change below this (paper's code)
    sensor_range: float = 100.0  # [m] neighbours farther than this are not seen
    lookahead: float = 60.0  # [m] a front vehicle closer than this limits the lane's expected speed
    speed_gain_margin: float = 1.5  # [m/s] the left lane must be this much faster
    right_tolerance: float = 0.5  # [m/s] the right lane counts as "as fast" within this
    zone_decel: float = 1.5  # [m/s2] deceleration planned to meet a lower limit (comfortable: <= 2)
    zone_margin: float = 30.0  # [m] the profile reaches the lower limit this far before the zone start ...
    zone_final_margin: float = 5.0  # [m] ... and the final approach this far (exactly, by constant deceleration)
    pass_decel: float = 1.0  # [m/s2] deceleration planned to fall in behind a slower left-lane leader
    pass_gap: float = 3.0  # [m] bumper gap (along the left lane) kept behind a slower left-lane leader
    congestion_margin: float = 0.5  # [m/s] below the congestion speed, passing on the right is allowed


@hot_kernel
def expected_lane_speed(limit, gap_front, v_front, lookahead):
    """Speed [m/s] the ego can expect in a lane: the limit, or the front vehicle's speed if it is close."""
    if gap_front < lookahead and v_front < limit:
        return v_front
    return limit


@hot_kernel
def lane_is_safe(v_ego, gap_front, v_front, gap_rear, v_rear, params):
    """Gaps and times to collision to the front and rear vehicles of a lane (absent = huge gap)."""
    if gap_front < params.safe_gap_front or gap_rear < params.safe_gap_rear:
        return False
    if v_ego > v_front and gap_front < params.ttc * (v_ego - v_front):
        return False
    if v_rear > v_ego and gap_rear < params.ttc * (v_rear - v_ego):
        return False
    return True


@hot_kernel
def seen(gap, sensor_range):
    return gap <= sensor_range


@hot_kernel
def zone_speed(zones, cells, ref_length, s, v_ego, params, lag):
    """Set speed [m/s] from the speed zones: the limit, lowered ahead of a lower one (module docstring)."""
    limit, distance, limit_next = limit_ahead(zones, cells, ref_length, s)
    if limit_next >= limit:
        return limit
    x = distance - params.zone_margin - v_ego * lag
    if x > 0.0:
        allowed = math.sqrt(limit_next * limit_next + 2.0 * params.zone_decel * x)
        return allowed if allowed < limit else limit
    if v_ego <= limit_next:
        return limit_next
    # final approach: the set speed that makes the ACC brake at the constant deceleration which reaches the
    # lower limit zone_final_margin m before the zone start (no exponential tail of the ACC's speed tracking)
    room = distance - params.zone_final_margin
    if room < 1.0:
        room = 1.0
    required = (v_ego * v_ego - limit_next * limit_next) / (2.0 * room)
    speed = v_ego - required * lag
    return speed if speed > 0.0 else 0.0


@hot_kernel
def lane_length_scale(vf, lane_offset, k_from, k_to):
    """Lane k_to's length per metre of lane k_from near the ego (1 on straights)."""
    kappa = vf[F_KAPPA, EGO]
    return (1.0 - kappa * lane_offset[k_to]) / (1.0 - kappa * lane_offset[k_from])


@hot_kernel
def right_pass_cap(vf, vi, lane_offset, ref_length, count, lane, params, congestion_speed, lag):
    """Highest speed [m/s] in `lane` that passes none of the nearest leaders of the lanes to its left.

    FAR when there is no such leader within the sensor range. Never below the congestion speed (less the
    margin): in congestion, lanes flow independently.
    """
    cap = FAR
    for k in range(lane + 1, lane_offset.shape[0]):
        j, gap, v_left = find_leader(vf, vi, lane_offset, ref_length, count, EGO, k)
        if j < 0 or not seen(gap, params.sensor_range):
            continue
        v_same = v_left * lane_length_scale(vf, lane_offset, k, lane)  # the same progress along the road
        closing = vf[F_V, EGO] - v_same
        x = gap - params.pass_gap - (closing * lag if closing > 0.0 else 0.0)
        if x >= 0.0:
            allowed = v_same + math.sqrt(2.0 * params.pass_decel * x)
        else:
            allowed = v_same + x / lag  # too close: fall back
        if allowed < cap:
            cap = allowed
    floor = congestion_speed - params.congestion_margin
    return cap if cap > floor else floor


@hot_kernel
def expert_set_speed(vf, vi, zones, cells, lane_offset, ref_length, count, params, congestion_speed, lag):
    """The expert's ACC set speed [m/s] (module docstring); `lag` = 1 / acc_speed_gain [s]."""
    v_ego = vf[F_V, EGO]
    speed = zone_speed(zones, cells, ref_length, vf[F_S, EGO], v_ego, params, lag)
    cap = right_pass_cap(vf, vi, lane_offset, ref_length, count, vi[I_LANE, EGO], params, congestion_speed, lag)
    if cap < speed:
        speed = cap
    return speed if speed > 0.0 else 0.0


@hot_kernel
def neighbour(vf, vi, lane_offset, ref_length, count, lane, front, params, v_absent):
    """(gap [m], speed [m/s]) of the ego's front (or rear) vehicle in `lane`; (FAR, v_absent) if none seen."""
    if front:
        j, gap, v = find_leader(vf, vi, lane_offset, ref_length, count, EGO, lane)
    else:
        j, gap, v = find_follower(vf, vi, lane_offset, ref_length, count, EGO, lane)
    if j < 0 or not seen(gap, params.sensor_range):
        return FAR, v_absent
    return gap, v


@hot_kernel
def lane_speed(vf, vi, lane_offset, ref_length, count, lane, limit, params, congestion_speed):
    """Expected speed [m/s] of `lane`: its front vehicle within the look-ahead, capped by the leaders of the lanes
    to its left within the look-ahead (no passing on the right above the congestion speed)."""
    gap, v = neighbour(vf, vi, lane_offset, ref_length, count, lane, True, params, limit)
    speed = expected_lane_speed(limit, gap, v, params.lookahead)
    for k in range(lane + 1, lane_offset.shape[0]):
        gap_l, v_l = neighbour(vf, vi, lane_offset, ref_length, count, k, True, params, limit)
        if gap_l < params.lookahead:
            cap = v_l * lane_length_scale(vf, lane_offset, k, lane)
            if cap < congestion_speed:
                cap = congestion_speed
            if cap < speed:
                speed = cap
    return speed


@hot_kernel
def expert_decide(vf, vi, ei, zones, cells, lane_offset, ref_length, params, since_change, congestion_speed, lag):
    """(command CMD_*, set speed [m/s]) of the expert for one environment."""
    count = ei[EI_COUNT]
    set_speed = expert_set_speed(vf, vi, zones, cells, lane_offset, ref_length, count, params, congestion_speed,
                                 lag)
    if ei[EI_TA_STATE] != TA_NONE or vf[F_LC_DURATION, EGO] > 0.0:
        return CMD_KEEP, set_speed
    v_ego = vf[F_V, EGO]
    if v_ego < params.min_speed or since_change < params.min_time_between_changes:
        return CMD_KEEP, set_speed
    limit, _, _ = limit_ahead(zones, cells, ref_length, vf[F_S, EGO])
    lane = vi[I_LANE, EGO]
    n_lanes = lane_offset.shape[0]
    # Safety in the current lane: gaps and times to collision front and rear
    gap_cf, v_cf = neighbour(vf, vi, lane_offset, ref_length, count, lane, True, params, limit)
    gap_cr, v_cr = neighbour(vf, vi, lane_offset, ref_length, count, lane, False, params, 0.0)
    if not lane_is_safe(v_ego, gap_cf, v_cf, gap_cr, v_cr, params):
        return CMD_KEEP, set_speed
    v_current = lane_speed(vf, vi, lane_offset, ref_length, count, lane, limit, params, congestion_speed)
    for direction in range(2):  # left before right
        target = lane + 1 if direction == 0 else lane - 1
        if target < 0 or target >= n_lanes:
            continue
        gap_f, v_f = neighbour(vf, vi, lane_offset, ref_length, count, target, True, params, limit)
        gap_r, v_r = neighbour(vf, vi, lane_offset, ref_length, count, target, False, params, 0.0)
        alongside = gap_f < 0.0 or gap_r < 0.0
        if alongside or not lane_is_safe(v_ego, gap_f, v_f, gap_r, v_r, params):
            continue
        v_target = lane_speed(vf, vi, lane_offset, ref_length, count, target, limit, params, congestion_speed)
        if direction == 0 and v_target > v_current + params.speed_gain_margin:
            return CMD_LEFT, set_speed
        if direction == 1 and v_target >= v_current - params.right_tolerance:
            return CMD_RIGHT, set_speed
    return CMD_KEEP, set_speed


@njit(cache=True, parallel=True)
def expert_batch(vehicle_f, vehicle_i, env_i, zones, cells, lane_offset, ref_length, params, since_change,
                 dt, congestion_speed, lag, cmd_lane, cmd_speed):
    """Decide every running environment; since_change (E,) [s] is advanced by dt and reset on a request."""
    for e in prange(env_i.shape[0]):
        if env_i[e, EI_DONE] != 0:
            continue
        command, speed = expert_decide(vehicle_f[e], vehicle_i[e], env_i[e], zones, cells, lane_offset,
                                       ref_length, params, since_change[e], congestion_speed, lag)
        cmd_lane[e] = command
        cmd_speed[e] = speed
        since_change[e] = 0.0 if command != CMD_KEEP else since_change[e] + dt


class ExpertPolicy:
    """The expert behind the policy interface: act(sim) -> (cmd_lane (E,), cmd_speed (E,))."""

    def __init__(self, sim, params: ExpertParams | None = None):
        self.sim = sim
        self.params = params if params is not None else ExpertParams()
        self.since_change = np.full(sim.n_envs, self.params.min_time_between_changes)
        self.cmd_lane = np.zeros(sim.n_envs, np.int64)
        self.cmd_speed = np.zeros(sim.n_envs)

    def reset(self, env_ids) -> None:
        """Forget the timing of finished episodes (call after sim.reset on env_ids)."""
        self.since_change[env_ids] = self.params.min_time_between_changes

    def act(self, obs=None):
        sim, r = self.sim, self.sim.road
        expert_batch(sim.state.vehicle_f, sim.state.vehicle_i, sim.state.env_i, r.zones, r.cells, r.lane_offset,
                     r.ref_length, self.params, self.since_change, sim.params.dt, sim.params.congestion_speed,
                     1.0 / sim.params.acc_speed_gain, self.cmd_lane, self.cmd_speed)
        return self.cmd_lane, self.cmd_speed
