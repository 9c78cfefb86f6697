"""Per-step measures of the highway rules: the one definition behind the evaluation metrics (hwysim.eval_metrics,
Table 2) and the Gymnasium reward (hwysim.gym.rules_reward).

All in reference arc length s and in the lane under each vehicle's centre (the lane whose centre line is
nearest to its lateral offset d), for one environment's packed rows vf = vehicle_f[e] (NF, N), vi = vehicle_i[e]:

  pass            a traffic vehicle's signed distance to the ego along the road, in (-L/2, L/2], goes from
                  ahead (> 0) to behind (<= 0) in one step, not across the half-lap seam: the ego got ahead of it
  overtake        a pass of a vehicle that the ego was following in its lane (its nearest leader in that lane
                  within `follow_range` m, bumper to bumper), with the ego now in a lane left of the vehicle and
                  left of the lane it was following it in: the ego changed lanes to the left to pass it
  right pass      a pass while the ego is in a lane to the right of the vehicle and faster than the
                  congestion speed (European rule: no passing on the right above it)
  keep-right violation   the ego is not in the rightmost lane and the lane to its right is free for the next
                  `horizon` s at the ego's speed: nobody occupies it from `rear_gap` m behind the ego's rear
                  bumper to v_ego * horizon m ahead of its front bumper, and no follower there closes in with a
                  time to collision under `rear_ttc` s
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from hwysim.jit import hot_kernel, inlined_kernel
from hwysim.state import (
    EGO, EI_COUNT, EI_STEP, F_D, F_KAPPA, F_LC_DURATION, F_LENGTH, F_S, F_V, I_LANE, I_ORDER, I_RANK,
)

NO_LANE = np.int64(-1)
FOLLOW_RANGE_M = 100.0  # [m] a leader farther than this (bumper to bumper) is not "followed" (the sensor range)
KEEP_RIGHT_HORIZON_S = 10.0  # [s] the right lane must be free for this long at the ego's speed
KEEP_RIGHT_REAR_GAP_M = 6.0  # [m] and nobody closer behind (the expert's rear safety gap)
KEEP_RIGHT_REAR_TTC_S = 3.0  # [s] nor closing in faster than this time to collision
# columns of the counts (E, N_COUNTS) int64, per step: += 1 per event, or 0/1 per step
C_OVERTAKES = 0
C_RIGHT_PASSES = 1
C_KEEP_RIGHT = 2  # steps of keep-right violation
C_RIGHTMOST = 3  # steps with the ego in the rightmost lane
N_COUNTS = 4
SERIAL_BELOW_ENVS = 16  # RuleCounter.step with fewer running environments: the serial kernel (no thread hand-off)
WINDOW_MARGIN_M = 10.0  # [m] added to the walk's windows (rounding; a vehicle moves < 2 m per step)
MIN_WINDOW_SCALE = 0.5  # below this lane scale (a curve tighter than twice the lane offset) every vehicle is visited


@inlined_kernel
def centre_lane(lane_offset, d):
    """Index of the lane whose centre is nearest to lateral offset d [m]."""
    best, best_dist = 0, abs(d - lane_offset[0])
    for k in range(1, lane_offset.shape[0]):
        dist = abs(d - lane_offset[k])
        if dist < best_dist:
            best, best_dist = k, dist
    return best


@inlined_kernel
def signed_ahead(vf, ref_length, j):
    """Reference distance [m] of slot j's centre ahead of the ego's, in (-L/2, L/2]."""
    half = 0.5 * ref_length
    delta = vf[F_S, j] - vf[F_S, EGO] + half
    delta = delta - np.floor(delta / ref_length) * ref_length
    return delta - half


@inlined_kernel
def ahead_windows_m(vf, v_ego, lane_scale, follow_range, horizon, longest):
    """(ahead, narrow ahead): reference distances [m] ahead of the ego beyond which no vehicle can enter this
    step's measures, and beyond which none can once the lane to the right is known not to be free.

    The ego's leader is within follow_range + half the two lengths ahead. A vehicle blocks the lane to the right
    (centre distance = delta * lane_scale along that lane) within v_ego * horizon + half the lengths ahead. A
    pass needs |delta| within one step's relative motion (< 2 m). With the longest vehicle of the episode
    (`longest` [m], RuleCounter.longest), plus WINDOW_MARGIN_M; the whole lap where the lane scale is below
    MIN_WINDOW_SCALE (no such curve on the shipped tracks). Without the keep-right test only the leader and the
    passes are left: the narrow window.
    """
    if lane_scale < MIN_WINDOW_SCALE:
        return np.inf, np.inf
    half = 0.5 * (vf[F_LENGTH, EGO] + longest)
    leader = follow_range + half
    ahead = max(leader, (v_ego * horizon + half) / lane_scale)
    return ahead + WINDOW_MARGIN_M, leader + WINDOW_MARGIN_M


@inlined_kernel
def behind_window_m(vf, count, v_ego, lane_scale, rear_gap, rear_ttc, longest):
    """Reference distance [m] behind the ego beyond which no vehicle can enter this step's keep-right test or
    passes: a vehicle blocks the lane to the right from behind within max(rear_gap, rear_ttc * closing) + half
    the lengths, closing <= v_max - v_ego (v_max the fastest of the `count` vehicles now), plus WINDOW_MARGIN_M
    (which also covers the passes). Only needed while the lane to the right may still be free."""
    if lane_scale < MIN_WINDOW_SCALE:
        return np.inf
    v_max = 0.0
    for j in range(count):
        v = vf[F_V, j]
        v_max = v if v > v_max else v_max
    half = 0.5 * (vf[F_LENGTH, EGO] + longest)
    return (max(rear_gap, rear_ttc * (v_max - v_ego)) + half) / lane_scale + WINDOW_MARGIN_M


@inlined_kernel
def ego_terms(vf, lane_offset, ref_length):
    """What every vehicle's measure needs of the ego: (its lane, its speed [m/s], a quarter lap [m], the lane to
    its right (-1 in the rightmost), the reference -> that lane's length scale at the ego)."""
    ego_lane = centre_lane(lane_offset, vf[F_D, EGO])
    right = ego_lane - 1
    scale = 1.0 - vf[F_KAPPA, EGO] * lane_offset[right] if right >= 0 else 1.0
    return ego_lane, vf[F_V, EGO], 0.25 * ref_length, right, scale


@inlined_kernel
def finish_step(followed_lane, counts, ego_lane, leader, right_free):
    """After every vehicle's measure: the leader is followed from the ego's lane; the keep-right and rightmost
    counts."""
    if leader >= 0:
        followed_lane[leader] = ego_lane
    if right_free:
        counts[C_KEEP_RIGHT] += 1
    if ego_lane == 0:
        counts[C_RIGHTMOST] += 1


@inlined_kernel
def measure_vehicle(vf, vi, lane_offset, ref_length, step, prev_delta, seen_step, followed_lane,
                     congestion_speed, counts, j, ego_lane, v_ego, quarter, right, scale, horizon, rear_gap,
                     rear_ttc, leader, leader_gap, right_free):
    """rules_step_env's work for traffic slot j: (leader, leader_gap, right_free) updated, counts and the
    slot's memory written."""
    delta = signed_ahead(vf, ref_length, j)
    # not changing lanes, a vehicle is on its lane's centre line (kinematics.lateral_offset), so that lane
    # is the nearest centre: the search only for vehicles between two lanes (the same lane, bit for bit)
    lane_j = vi[I_LANE, j] if vf[F_LC_DURATION, j] <= 0.0 else centre_lane(lane_offset, vf[F_D, j])
    if seen_step[j] == step - 1:  # measured at the previous step: prev_delta is that step's
        before = prev_delta[j]
        if before > 0.0 and delta <= 0.0 and before - delta < quarter:  # the ego got ahead of j
            if ego_lane > lane_j and followed_lane[j] != NO_LANE and ego_lane > followed_lane[j]:
                counts[C_OVERTAKES] += 1
            if ego_lane < lane_j and v_ego > congestion_speed:
                counts[C_RIGHT_PASSES] += 1
            followed_lane[j] = NO_LANE
    prev_delta[j] = delta
    seen_step[j] = step
    if lane_j == ego_lane and delta > 0.0:
        gap = delta - 0.5 * (vf[F_LENGTH, EGO] + vf[F_LENGTH, j])
        if gap < leader_gap or (gap == leader_gap and leader >= 0 and j < leader):  # ties: the lower slot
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
    return leader, leader_gap, right_free


@inlined_kernel
def _walk(vf, vi, lane_offset, ref_length, step, prev_delta, seen_step, followed_lane, congestion_speed, counts,
          ego_lane, v_ego, quarter, right, scale, horizon, rear_gap, rear_ttc, leader, leader_gap, right_free,
          count, direction, window, narrow, limit):
    """measure_vehicle for up to `limit` vehicles from the ego through the s-order of `count` vehicles,
    forward (direction 1) or backward (-1), stopping at the first farther than window [m] along the road that
    way, or than narrow [m] once the lane to the right is known not to be free (beyond it only the keep-right
    test could use a vehicle). Returns (leader, leader_gap, right_free, vehicles visited)."""
    order = vi[I_ORDER]
    r_ego = vi[I_RANK, EGO]
    s_ego = vf[F_S, EGO]
    visited = 0
    for k in range(1, limit + 1):
        r = r_ego + direction * k
        if r >= count:
            r -= count
        elif r < 0:
            r += count
        j = order[r]
        distance = direction * (vf[F_S, j] - s_ego)
        if distance < 0.0:
            distance += ref_length
        if distance > window or (distance > narrow and not right_free):
            break
        leader, leader_gap, right_free = measure_vehicle(
            vf, vi, lane_offset, ref_length, step, prev_delta, seen_step, followed_lane, congestion_speed, counts,
            j, ego_lane, v_ego, quarter, right, scale, horizon, rear_gap, rear_ttc, leader, leader_gap, right_free)
        visited += 1
    return leader, leader_gap, right_free, visited


@hot_kernel
def rules_step_env(vf, vi, ei, lane_offset, ref_length, prev_delta, seen_step, followed_lane, longest,
                   congestion_speed, follow_range, horizon, rear_gap, rear_ttc, counts):
    """One step of the rule measures for one environment (ei = env_i[e]), after the simulator step.

    prev_delta (N,) [m] each slot's signed distance ahead when last measured, seen_step (N,) int64 the step it
    was measured at (both updated here); followed_lane (N,) the ego's lane when it last followed each slot,
    NO_LANE if it has not since the last pass (updated here); longest [m] the episode's longest vehicle
    (RuleCounter.longest). counts (N_COUNTS,) int64 += this step's [overtakes, right passes, keep-right
    violation (0/1), ego in the rightmost lane (0/1)] (columns C_*).

    Only the vehicles within the windows of the ego (ahead_windows_m, behind_window_m) can change the measures,
    and they are the ones next to the ego in the s-order: the walk goes forward and backward through the order
    from the ego and stops at the first vehicle beyond the window on that side (the narrow one once the lane to
    the right is known not to be free). A vehicle outside it keeps its old prev_delta; one that
    comes back in was not measured at the previous step, so no pass is read from its old distance (it could
    not have passed: a step ago it was farther than WINDOW_MARGIN_M from the ego). The counts and followed_lane
    are those of measuring every vehicle, bit for bit (tests/test_rules.py: the plain reference, the kernel
    measuring every vehicle, a car lapping a crawling ego). Per vehicle one pass: the passes, the ego's leader
    and the keep-right test share its distance and lane (tests/rules_reference.py holds the obvious form of
    each measure).
    """
    count = ei[EI_COUNT]
    step = ei[EI_STEP]
    ego_lane, v_ego, quarter, right, scale = ego_terms(vf, lane_offset, ref_length)
    leader, leader_gap, right_free = -1, follow_range, right >= 0
    window_ahead, narrow_ahead = ahead_windows_m(vf, v_ego, scale, follow_range, horizon, longest)
    leader, leader_gap, right_free, ahead = _walk(
        vf, vi, lane_offset, ref_length, step, prev_delta, seen_step, followed_lane, congestion_speed, counts,
        ego_lane, v_ego, quarter, right, scale, horizon, rear_gap, rear_ttc, leader, leader_gap, right_free, count,
        1, window_ahead, narrow_ahead, count - 1)
    # behind: the passes' WINDOW_MARGIN_M, and the keep-right test's rear window only while the lane may be free
    window_behind = behind_window_m(vf, count, v_ego, scale, rear_gap, rear_ttc, longest) if right_free \
        else WINDOW_MARGIN_M
    leader, leader_gap, right_free, _ = _walk(
        vf, vi, lane_offset, ref_length, step, prev_delta, seen_step, followed_lane, congestion_speed, counts,
        ego_lane, v_ego, quarter, right, scale, horizon, rear_gap, rear_ttc, leader, leader_gap, right_free, count,
        -1, window_behind, WINDOW_MARGIN_M, count - 1 - ahead)  # not reaching the ones visited forward
    finish_step(followed_lane, counts, ego_lane, leader, right_free)


@njit(cache=True, parallel=True)
def rules_step_batch(vehicle_f, vehicle_i, env_i, lane_offset, ref_length, running, prev_delta, seen_step,
                     followed_lane, longest, congestion_speed, follow_range, horizon, rear_gap, rear_ttc, counts):
    """rules_step_env for each environment e in running (R,) int64, in parallel; prev_delta (E, N) float64,
    seen_step, followed_lane (E, N) int64, longest (E,) [m], counts (E, N_COUNTS) int64 accumulated."""
    for r in prange(running.shape[0]):
        e = running[r]
        rules_step_env(vehicle_f[e], vehicle_i[e], env_i[e], lane_offset, ref_length, prev_delta[e], seen_step[e],
                       followed_lane[e], longest[e], congestion_speed, follow_range, horizon, rear_gap, rear_ttc,
                       counts[e])


@njit(cache=True)
def rules_step_serial(vehicle_f, vehicle_i, env_i, lane_offset, ref_length, running, prev_delta, seen_step,
                      followed_lane, longest, congestion_speed, follow_range, horizon, rear_gap, rear_ttc, counts):
    """rules_step_batch on the calling thread: the same counts, without a parallel region for a few environments."""
    for r in range(running.shape[0]):
        e = running[r]
        rules_step_env(vehicle_f[e], vehicle_i[e], env_i[e], lane_offset, ref_length, prev_delta[e], seen_step[e],
                       followed_lane[e], longest[e], congestion_speed, follow_range, horizon, rear_gap, rear_ttc,
                       counts[e])


@njit(cache=True)
def rules_start_envs(vehicle_f, env_i, ref_length, envs, prev_delta, seen_step, followed_lane, longest, counts):
    """Reset the per-vehicle memory and the counts of environments envs (n,) int64 at the start of an episode:
    every vehicle measured at the episode's current step, longest (E,) [m] its longest vehicle."""
    for k in range(envs.shape[0]):
        e = envs[k]
        vf = vehicle_f[e]
        longest[e] = 0.0
        for j in range(env_i[e, EI_COUNT]):
            longest[e] = max(longest[e], vf[F_LENGTH, j])
        for j in range(prev_delta.shape[1]):
            prev_delta[e, j] = signed_ahead(vf, ref_length, j) if j < env_i[e, EI_COUNT] else 0.0
            seen_step[e, j] = env_i[e, EI_STEP]
            followed_lane[e, j] = NO_LANE
        counts[e, :] = 0


class RuleCounter:
    """The rule measures of one BatchSim's environments, with the module's constants: counts (E, N_COUNTS) int64
    accumulate over steps (columns C_*); start() zeroes an environment's, callers may zero them at any time."""

    def __init__(self, sim):
        e, n = sim.n_envs, sim.capacity
        self.sim = sim
        self.ref_length = float(sim.road.ref_length)
        self.congestion_speed = float(sim.params.congestion_speed)  # [m/s] no right pass counted at or below it
        self.prev_delta = np.zeros((e, n))  # [m] each slot's signed distance ahead of the ego when last measured
        self.seen_step = np.zeros((e, n), np.int64)  # the step of that measurement (rules_step_env)
        self.followed_lane = np.full((e, n), NO_LANE)  # the ego's lane when it last followed the slot
        # [m] each episode's longest vehicle, which bounds the window walked (vehicle lengths are set when an
        # episode starts, hwysim.spawn); inf until start(): every vehicle walked
        self.longest = np.full(e, np.inf)
        self.counts = np.zeros((e, N_COUNTS), np.int64)

    def start(self, envs) -> None:
        """Episodes just started in environments envs (n,): nothing passed or followed yet, counts zeroed."""
        st = self.sim.state
        rules_start_envs(st.vehicle_f, st.env_i, self.ref_length, np.ascontiguousarray(envs, dtype=np.int64),
                         self.prev_delta, self.seen_step, self.followed_lane, self.longest, self.counts)

    def step(self, running) -> None:
        """After one simulator step: add its measures for `running` (R,), the environments running before it."""
        st = self.sim.state
        running = np.ascontiguousarray(running, dtype=np.int64)
        kernel = rules_step_batch if running.shape[0] >= SERIAL_BELOW_ENVS else rules_step_serial
        kernel(st.vehicle_f, st.vehicle_i, st.env_i, self.sim.road.lane_offset, self.ref_length, running,
               self.prev_delta, self.seen_step, self.followed_lane, self.longest, self.congestion_speed,
               FOLLOW_RANGE_M, KEEP_RIGHT_HORIZON_S, KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S, self.counts)
