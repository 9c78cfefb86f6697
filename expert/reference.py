"""Rule-based reference policies, rows of Table 2 beside the expert (like IDM / IDM+MOBIL rows of planner
benchmarks). Each drives the ego through the same Travel Assist and ACC as the expert:

  keep-lane    ACC only: never requests a lane change; set speed as the expert's (expert_set_speed)
  mobil        the traffic model driving the ego: every params.decision_period it asks
               hwysim.mobil.mobil_target_lane (normal, not abrupt, safety limits) and requests that lane, at most
               one change per params.lane_change_cooldown; set speed: the local limit lowered ahead of a lower
               zone as traffic does (kinematics.limit_with_lookahead), i.e. a driver with speed factor 1
  left-camper  requests one change to the left (repeated every 10 s until a left change succeeded) and then
               stays there; set speed as the expert's
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from expert.rule_based import ExpertParams, expert_set_speed
from hwysim.kinematics import limit_with_lookahead
from hwysim.mobil import mobil_target_lane
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, CMD_RIGHT, EGO, EI_COUNT, EI_DONE, EI_STEP, EI_TA_STATE, EV_LC_SUCCESS, F_LC_DURATION, F_S,
    I_LANE, TA_NONE,
)

KIND_KEEP_LANE, KIND_MOBIL, KIND_LEFT_CAMPER = np.int64(0), np.int64(1), np.int64(2)
KINDS = {"keep-lane": KIND_KEEP_LANE, "mobil": KIND_MOBIL, "left-camper": KIND_LEFT_CAMPER}
CAMPER_RETRY_S = 10.0  # [s] the left-camper repeats its request this often until a left change succeeded


@njit(cache=True, parallel=True)
def reference_batch(kind, vehicle_f, vehicle_i, env_i, zones, cells, lane_offset, ref_length, sim_params,
                    expert_params, since_change, done_left, dt, decision_steps, cmd_lane, cmd_speed):
    """Commands of one reference policy for every running environment.

    since_change (E,) [s] since the last request; done_left (E,) int64: the left-camper's left change succeeded.
    """
    lag = 1.0 / sim_params.acc_speed_gain
    for e in prange(env_i.shape[0]):
        ei = env_i[e]
        if ei[EI_DONE] != 0:
            continue
        vf, vi = vehicle_f[e], vehicle_i[e]
        count = ei[EI_COUNT]
        command = CMD_KEEP
        idle = ei[EI_TA_STATE] == TA_NONE and vf[F_LC_DURATION, EGO] <= 0.0
        if kind == KIND_MOBIL:
            cmd_speed[e] = limit_with_lookahead(zones, cells, ref_length, sim_params.zone_lookahead_brake,
                                                vf[F_S, EGO])
            step = ei[EI_STEP]
            if idle and since_change[e] >= sim_params.lane_change_cooldown and step % decision_steps == 0:
                target = mobil_target_lane(vf, vi, lane_offset, ref_length, sim_params, count, EGO,
                                           sim_params.mobil_min_gap, sim_params.mobil_safe_brake)
                if target >= 0:
                    command = CMD_LEFT if target > vi[I_LANE, EGO] else CMD_RIGHT
        else:
            cmd_speed[e] = expert_set_speed(vf, vi, zones, cells, lane_offset, ref_length, count, expert_params,
                                            sim_params.congestion_speed, lag)
            if kind == KIND_LEFT_CAMPER and done_left[e] == 0 and idle and since_change[e] >= CAMPER_RETRY_S \
                    and vi[I_LANE, EGO] + 1 < lane_offset.shape[0]:
                command = CMD_LEFT
        cmd_lane[e] = command
        since_change[e] = 0.0 if command != CMD_KEEP else since_change[e] + dt


class ReferencePolicy:
    """keep-lane, mobil or left-camper behind the policy interface: act(obs) -> (cmd_lane (E,), cmd_speed (E,))."""

    def __init__(self, sim, name: str, expert_params: ExpertParams | None = None):
        if name not in KINDS:
            raise ValueError(f"unknown reference policy {name!r}; known: {', '.join(KINDS)}")
        self.sim = sim
        self.name = name
        self.kind = KINDS[name]
        self.expert_params = expert_params if expert_params is not None else ExpertParams()
        self.since_change = np.full(sim.n_envs, 1.0e9)
        self.done_left = np.zeros(sim.n_envs, np.int64)
        self.cmd_lane = np.zeros(sim.n_envs, np.int64)
        self.cmd_speed = np.zeros(sim.n_envs)

    def reset(self, env_ids) -> None:
        self.since_change[env_ids] = 1.0e9
        self.done_left[env_ids] = 0

    def act(self, obs=None):
        sim, r = self.sim, self.sim.road
        # the left change of the last step (events are those of the step just taken)
        success = (sim.episodes.events & EV_LC_SUCCESS) != 0
        self.done_left |= (success & (sim.ego.ta_dir == CMD_LEFT)).astype(np.int64)
        reference_batch(self.kind, sim.state.vehicle_f, sim.state.vehicle_i, sim.state.env_i, r.zones, r.cells,
                        r.lane_offset, r.ref_length, sim.params, self.expert_params, self.since_change,
                        self.done_left, sim.params.dt, sim.decision_steps, self.cmd_lane, self.cmd_speed)
        return self.cmd_lane, self.cmd_speed
