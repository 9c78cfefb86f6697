"""The rule-based expert of the paper (SPEC section 3), batched over environments.

It sees only six neighbours: the vehicles in front of and behind the ego in its lane and in the lanes to its
left and right, within the sensor range. A lane change is requested only when all four conditions hold:
  Safety        time to collision >= ttc with the front vehicles of both lanes and the rear vehicles of both
                lanes (when closing), gaps >= safe_gap_front / safe_gap_rear in both lanes;
  Speed gain    left: the left lane lets the ego drive faster (expected speed higher by speed_gain_margin);
                right: the right lane is as fast as the current one (keep right);
  Availability  the lane exists and nobody is alongside in it;
  Controller    the Travel Assist is in None (it may still refuse: that is its own check).
Left is tried before right; an overtake is therefore a left change, passing, and a right change back.
No change within min_time_between_changes of the previous request, nor below min_speed.
Speed set-point: the local speed limit (the ACC keeps the distance to the leader).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from hwysim.jit import hot_kernel
from hwysim.neighbors import find_follower, find_leader
from hwysim.road import limit_ahead
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, CMD_RIGHT, EGO, EI_COUNT, EI_DONE, EI_TA_STATE, F_LC_DURATION, F_S, F_V, I_LANE, TA_NONE,
)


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
def expert_decide(vf, vi, ei, zones, cells, lane_offset, ref_length, params, since_change):
    """(command CMD_*, set speed [m/s]) of the expert for one environment."""
    limit, _, _ = limit_ahead(zones, cells, ref_length, vf[F_S, EGO])
    if ei[EI_TA_STATE] != TA_NONE or vf[F_LC_DURATION, EGO] > 0.0:
        return CMD_KEEP, limit
    v_ego = vf[F_V, EGO]
    if v_ego < params.min_speed or since_change < params.min_time_between_changes:
        return CMD_KEEP, limit
    count = ei[EI_COUNT]
    lane = vi[I_LANE, EGO]
    n_lanes = lane_offset.shape[0]
    far = 1.0e6
    # current lane: front and rear
    j, gap_cf, v_cf = find_leader(vf, vi, lane_offset, ref_length, count, EGO, lane)
    if j < 0 or not seen(gap_cf, params.sensor_range):
        gap_cf, v_cf = far, limit
    j, gap_cr, v_cr = find_follower(vf, vi, lane_offset, ref_length, count, EGO, lane)
    if j < 0 or not seen(gap_cr, params.sensor_range):
        gap_cr, v_cr = far, 0.0
    v_current = expected_lane_speed(limit, gap_cf, v_cf, params.lookahead)
    # the current-lane TTCs are part of Safety for both directions
    current_safe = not (v_ego > v_cf and gap_cf < params.ttc * (v_ego - v_cf)) and not (
        v_cr > v_ego and gap_cr < params.ttc * (v_cr - v_ego))
    if not current_safe:
        return CMD_KEEP, limit
    for direction in range(2):  # left before right
        target = lane + 1 if direction == 0 else lane - 1
        if target < 0 or target >= n_lanes:
            continue
        j, gap_f, v_f = find_leader(vf, vi, lane_offset, ref_length, count, EGO, target)
        if j < 0 or not seen(gap_f, params.sensor_range):
            gap_f, v_f = far, limit
        j, gap_r, v_r = find_follower(vf, vi, lane_offset, ref_length, count, EGO, target)
        if j < 0 or not seen(gap_r, params.sensor_range):
            gap_r, v_r = far, 0.0
        alongside = gap_f < 0.0 or gap_r < 0.0
        if alongside or not lane_is_safe(v_ego, gap_f, v_f, gap_r, v_r, params):
            continue
        v_target = expected_lane_speed(limit, gap_f, v_f, params.lookahead)
        if direction == 0 and v_target > v_current + params.speed_gain_margin:
            return CMD_LEFT, limit
        if direction == 1 and v_target >= v_current - params.right_tolerance:
            return CMD_RIGHT, limit
    return CMD_KEEP, limit


@njit(cache=True, parallel=True)
def expert_batch(vehicle_f, vehicle_i, env_i, zones, cells, lane_offset, ref_length, params, since_change,
                 dt, cmd_lane, cmd_speed):
    """Decide every running environment; since_change (E,) [s] is advanced by dt and reset on a request."""
    for e in prange(env_i.shape[0]):
        if env_i[e, EI_DONE] != 0:
            continue
        command, speed = expert_decide(vehicle_f[e], vehicle_i[e], env_i[e], zones, cells, lane_offset,
                                       ref_length, params, since_change[e])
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
                     r.ref_length, self.params, self.since_change, sim.params.dt, self.cmd_lane, self.cmd_speed)
        return self.cmd_lane, self.cmd_speed
