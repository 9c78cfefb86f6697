"""Per-step highway-rule measures of the ego for the reward, batched over all environments (one numba call).

Definitions (those of issue 9's evaluation measures; lanes are those under the vehicles' centres):
- **Right pass**: a traffic vehicle's signed reference distance to the ego goes from ahead (> 0) to behind
  (<= 0) within one 20 ms step (not across the half-lap seam), while the ego is in a lane to the right of
  that vehicle's and the ego drives faster than `params.congestion_speed` (60 km/h); below it, in
  congestion, lanes flow independently and passing on the right is allowed.
- **Keep-right violation**: a step the ego spends in a lane that has a lane to its right (lane index > 0)
  while that right lane is free: no traffic vehicle in it (under its centre, or as the target of its lane
  change) from KEEP_RIGHT_REAR_M behind the ego's centre to v_ego x KEEP_RIGHT_HORIZON_S ahead of it.
  Counted as time [s].
Also accumulated per step: |v_ego - local limit| x dt [m] and Travel Assist changes started.

`accumulate_step` is called after each 20 ms step for the environments that were running before it;
`start_episodes` (re)initialises the pass detector of environments whose episode just started.
`reference_step` is the slow, obvious version the tests compare against.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from hwysim.jit import hot_kernel
from hwysim.observe import lane_under
from hwysim.road import limit_ahead
from hwysim.state import (
    EGO, EI_COUNT, EI_EVENTS, EV_LC_STARTED, F_D, F_LC_DURATION, F_S, F_V, I_LANE,
)

KEEP_RIGHT_HORIZON_S = 10.0  # [s] the right lane must be free for this long at the ego's speed
KEEP_RIGHT_REAR_M = 10.0  # [m] ... and from this far behind the ego's centre (nobody alongside)
# columns of the accumulator acc (E, N_TERMS)
T_SPEED_ERROR = 0  # [m] integral of |v - limit| dt
T_KEEP_RIGHT = 1  # [s] keep-right violation time
T_RIGHT_PASS = 2  # [-] right passes
T_LC_STARTED = 3  # [-] Travel Assist lane changes started
N_TERMS = 4


@hot_kernel
def _wrap(delta, ref_length):
    half = 0.5 * ref_length
    return (delta + half) % ref_length - half


@hot_kernel
def _env_step(vf, vi, ei, zones, cells, lane_offset, lane_width, ref_length, congestion_speed, dt, prev, acc):
    count = ei[EI_COUNT]
    s0 = vf[F_S, EGO]
    v0 = vf[F_V, EGO]
    ego_lane = lane_under(lane_offset, lane_width, vf[F_D, EGO])
    right = ego_lane - 1
    ahead = v0 * KEEP_RIGHT_HORIZON_S
    right_free = ego_lane > 0
    passes = 0
    for i in range(1, count):
        delta = _wrap(vf[F_S, i] - s0, ref_length)
        lane = lane_under(lane_offset, lane_width, vf[F_D, i])
        if prev[i] > 0.0 and delta <= 0.0 and prev[i] - delta < 0.25 * ref_length:
            if ego_lane < lane and v0 > congestion_speed:
                passes += 1
        prev[i] = delta
        if right_free and -KEEP_RIGHT_REAR_M <= delta <= ahead:
            if lane == right or (vf[F_LC_DURATION, i] > 0.0 and vi[I_LANE, i] == right):
                right_free = False
    limit, _, _ = limit_ahead(zones, cells, ref_length, s0)
    acc[T_SPEED_ERROR] += abs(v0 - limit) * dt
    if right_free:
        acc[T_KEEP_RIGHT] += dt
    acc[T_RIGHT_PASS] += passes
    if ei[EI_EVENTS] & EV_LC_STARTED:
        acc[T_LC_STARTED] += 1.0


@njit(cache=True, parallel=True)
def accumulate_step(vehicle_f, vehicle_i, env_i, zones, cells, lane_offset, lane_width, ref_length,
                    congestion_speed, dt, envs, prev_delta, acc):
    """After one step: add the step's terms of environments `envs` (n,) int64 into acc (E, N_TERMS) float64;
    prev_delta (E, N) float64 [m] holds each slot's signed distance ahead of the ego after the previous step."""
    for k in prange(envs.shape[0]):
        e = envs[k]
        _env_step(vehicle_f[e], vehicle_i[e], env_i[e], zones, cells, lane_offset, lane_width, ref_length,
                  congestion_speed, dt, prev_delta[e], acc[e])


@njit(cache=True)
def accumulate_step_serial(vehicle_f, vehicle_i, env_i, zones, cells, lane_offset, lane_width, ref_length,
                           congestion_speed, dt, envs, prev_delta, acc):
    """accumulate_step on the calling thread (the same results; no thread hand-off for a few environments)."""
    for k in range(envs.shape[0]):
        e = envs[k]
        _env_step(vehicle_f[e], vehicle_i[e], env_i[e], zones, cells, lane_offset, lane_width, ref_length,
                  congestion_speed, dt, prev_delta[e], acc[e])


SERIAL_BELOW_ENVS = 16


@njit(cache=True)
def start_episodes(vehicle_f, env_i, ref_length, envs, prev_delta):
    """prev_delta[e] = the signed distances of a fresh episode (nothing was passed yet)."""
    for k in range(envs.shape[0]):
        e = envs[k]
        s0 = vehicle_f[e, F_S, EGO]
        for i in range(prev_delta.shape[1]):
            prev_delta[e, i] = _wrap(vehicle_f[e, F_S, i] - s0, ref_length) if i < env_i[e, EI_COUNT] else 0.0


class RuleMeasures:
    """The accumulators of one BatchSim: `acc` (E, N_TERMS), zeroed by the caller at each decision."""

    def __init__(self, sim):
        self.sim = sim
        self.prev_delta = np.zeros((sim.n_envs, sim.capacity))
        self.acc = np.zeros((sim.n_envs, N_TERMS))
        self.lane_width = float(sim.arrays.lane_width)
        self.congestion_speed = float(sim.params.congestion_speed)

    def start(self, envs) -> None:
        envs = np.ascontiguousarray(envs, dtype=np.int64)
        start_episodes(self.sim.state.vehicle_f, self.sim.state.env_i, self.sim.road.ref_length, envs,
                       self.prev_delta)

    def after_step(self, envs) -> None:
        sim, r = self.sim, self.sim.road
        kernel = accumulate_step if len(envs) >= SERIAL_BELOW_ENVS else accumulate_step_serial
        kernel(sim.state.vehicle_f, sim.state.vehicle_i, sim.state.env_i, r.zones, r.cells, r.lane_offset,
                        self.lane_width, r.ref_length, self.congestion_speed, float(sim.params.dt),
                        np.ascontiguousarray(envs, dtype=np.int64), self.prev_delta, self.acc)


def reference_step(sim, env: int, prev: dict) -> dict:
    """Slow reference of one environment's step terms; prev maps slot -> distance ahead after the last step
    (updated in place). Returns {"speed_error_m", "keep_right_s", "right_passes", "lc_started"}."""
    v, L, w = sim.vehicles, sim.track.ref_length_m, float(sim.arrays.lane_width)
    offset0 = float(sim.arrays.lane_offset[0])
    n_lanes = sim.track.n_lanes

    def lane_of(d):
        return min(max(int(np.floor((d - offset0) / w + 0.5)), 0), n_lanes - 1)

    ego_s, ego_v, ego_lane = v.s[env, 0], v.v[env, 0], lane_of(v.d[env, 0])
    passes, occupied = 0, False
    for i in range(1, int(sim.episodes.count[env])):
        delta = (v.s[env, i] - ego_s + L / 2) % L - L / 2
        lane = lane_of(v.d[env, i])
        if prev[i] > 0 and delta <= 0 and prev[i] - delta < L / 4 and ego_lane < lane and \
                ego_v > sim.params.congestion_speed:
            passes += 1
        prev[i] = delta
        in_right = lane == ego_lane - 1 or (v.lc_duration[env, i] > 0 and v.lane[env, i] == ego_lane - 1)
        if in_right and -KEEP_RIGHT_REAR_M <= delta <= ego_v * KEEP_RIGHT_HORIZON_S:
            occupied = True
    zones = sim.road.zones
    limit = zones[np.searchsorted(zones[:, 0], ego_s, side="right") - 1, 1]
    dt = sim.params.dt
    return {"speed_error_m": abs(ego_v - limit) * dt,
            "keep_right_s": dt if ego_lane > 0 and not occupied else 0.0,
            "right_passes": passes, "lc_started": int(bool(sim.episodes.events[env] & EV_LC_STARTED))}
