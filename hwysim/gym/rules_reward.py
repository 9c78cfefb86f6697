"""Per-step terms of the reward, accumulated over a decision for all environments.

The rule terms are hwysim.rules' measures, the ones the evaluation's Table 2 counts (hwysim.rules.RuleCounter's
arrays and rules_step_env; definitions and constants in that module's docstring):
- **right passes**: passes of a vehicle while the ego is in a lane to its right, faster than
  `params.congestion_speed` (60 km/h);
- **keep-right violation** [s]: the steps the ego spends left of the rightmost lane while the lane to its right
  is free for the next KEEP_RIGHT_HORIZON_S at its speed (KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S behind),
  times the 20 ms step.
The gym's own terms (speed_and_lane_change_env): |v_ego - local limit| x dt [m] and Travel Assist lane
changes started.

Both run after every 20 ms step inside the decision kernel (hwysim/gym/decision_kernel.py, one call per
decision); with a recorder, `after_step` runs them after each step for the environments that were running
before it (two numba calls over all environments). `start`
(re)initialises the measures of environments whose episode just started; `clear` zeroes the accumulators at
the start of a decision and `terms` reads them.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hwysim.jit import hot_kernel
from hwysim.road import limit_ahead
from hwysim.rules import C_KEEP_RIGHT, C_RIGHT_PASSES, RuleCounter
from hwysim.state import EGO, EI_EVENTS, EV_LC_STARTED, F_S, F_V

# columns of the gym's own accumulator acc (E, N_TERMS)
T_SPEED_ERROR = 0  # [m] integral of |v - limit| dt
T_LC_STARTED = 1  # [-] Travel Assist lane changes started
N_TERMS = 2


@hot_kernel
def speed_and_lane_change_env(vf, ei, zones, cells, ref_length, dt, acc):
    """After one step of one environment (vf = vehicle_f[e], ei = env_i[e]): add |v_ego - local limit| dt and
    the lane change started (0/1) into acc (N_TERMS,) float64."""
    limit, _, _ = limit_ahead(zones, cells, ref_length, vf[F_S, EGO])
    acc[T_SPEED_ERROR] += abs(vf[F_V, EGO] - limit) * dt
    if ei[EI_EVENTS] & EV_LC_STARTED:
        acc[T_LC_STARTED] += 1.0


@njit(cache=True)
def speed_and_lane_change_step(vehicle_f, env_i, zones, cells, ref_length, dt, envs, acc):
    """speed_and_lane_change_env for environments envs (n,) int64, acc (E, N_TERMS) float64. Serial: a limit
    look-up per environment is no work for threads."""
    for k in range(envs.shape[0]):
        e = envs[k]
        speed_and_lane_change_env(vehicle_f[e], env_i[e], zones, cells, ref_length, dt, acc[e])


class RuleMeasures:
    """The reward's per-step terms of one BatchSim: hwysim.rules' counts and the gym's acc (E, N_TERMS)."""

    def __init__(self, sim):
        self.sim = sim
        self.rules = RuleCounter(sim)
        self.acc = np.zeros((sim.n_envs, N_TERMS))
        self.dt = float(sim.params.dt)  # [s] one simulator step

    def start(self, envs) -> None:
        self.rules.start(envs)

    def clear(self) -> None:
        self.rules.counts[:] = 0
        self.acc[:] = 0.0

    def after_step(self, envs) -> None:
        envs = np.ascontiguousarray(envs, dtype=np.int64)
        self.rules.step(envs)
        sim, r = self.sim, self.sim.road
        speed_and_lane_change_step(sim.state.vehicle_f, sim.state.env_i, r.zones, r.cells, r.ref_length, self.dt,
                                   envs, self.acc)

    def terms(self) -> dict:
        """The terms accumulated since clear(), (E,) each: speed_error_m, keep_right_s, right_passes,
        lane_changes."""
        counts = self.rules.counts
        return {"speed_error_m": self.acc[:, T_SPEED_ERROR].copy(),
                "keep_right_s": counts[:, C_KEEP_RIGHT] * self.dt,
                "right_passes": counts[:, C_RIGHT_PASSES].copy(),
                "lane_changes": self.acc[:, T_LC_STARTED].astype(np.int64)}
