"""Traffic health figures for `hwysim bench` and the simulator tests: passes on the right, congestion, risk.

    right passes   count_passes compares one step's s-order before and after: traffic vehicle i passed j when
                   i was behind j (cyclic reference distance) and is ahead of it after the step. The pass is on
                   the right when i is more than half a lane to the right of j (lateral offsets d after the
                   step), on the left when more than half a lane to its left; the rest (mid lane change,
                   overlapping) is not counted. It counts "above the congestion speed" when the passed
                   vehicle drove faster than params.congestion_speed.
    episodes       EpisodeStats (a rollout Sink) records, per finished episode, its density, how it ended, the
                   collision kind, the longest run of steps with the ego below CONGESTED_SPEED, and the Travel
                   Assist interruptions and failures.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from hwysim.rollout import EpisodeSpec, Sink
from hwysim.state import EGO, EV_LC_FAILED, EV_LC_INTERRUPTED, F_D, F_S, F_V, I_ORDER

CONGESTED_SPEED = 20.0 / 3.6  # [m/s] the ego counts as in a queue below this
CONGESTED_TIME = 10.0  # [s] an episode is congested when the ego stays below CONGESTED_SPEED this long
PASS_WINDOW = 8  # vehicles ahead in the old order checked for a pass in one step


@njit(cache=True, parallel=True)
def count_passes(s_before, v_before, order_before, counts, vehicle_f, ref_length, half_lane, congestion_speed,
                 out):
    """Add the traffic-on-traffic passes of one step to out (E, 4) int64: [left, right] passes of vehicles
    faster than congestion_speed, then [left, right] of all.

    s_before, v_before (E, N) and order_before (E, N) are copies taken before the step; counts (E,)."""
    for e in prange(s_before.shape[0]):
        count = counts[e]
        s_after = vehicle_f[e, F_S]
        d_after = vehicle_f[e, F_D]
        for r in range(count):
            i = order_before[e, r]
            for step in range(1, min(PASS_WINDOW, count - 1) + 1):
                j = order_before[e, (r + step) % count]
                if i == EGO or j == EGO:
                    continue
                before = s_before[e, i] - s_before[e, j]
                after = s_after[i] - s_after[j]
                if before > 0.5 * ref_length:
                    before -= ref_length
                elif before <= -0.5 * ref_length:
                    before += ref_length
                if after > 0.5 * ref_length:
                    after -= ref_length
                elif after <= -0.5 * ref_length:
                    after += ref_length
                if not (before < 0.0 and after >= 0.0):
                    continue
                lateral = d_after[i] - d_after[j]
                side = -1
                if lateral > half_lane:
                    side = 0
                elif lateral < -half_lane:
                    side = 1
                if side < 0:
                    continue
                out[e, 2 + side] += 1
                if v_before[e, j] > congestion_speed:
                    out[e, side] += 1


class PassCounter:
    """Counts traffic-on-traffic passes over the steps of a BatchSim: call before_step(), step, after_step()."""

    def __init__(self, sim):
        self.sim = sim
        self.totals = np.zeros((sim.n_envs, 4), np.int64)
        self.half_lane = 0.5 * float(np.min(np.diff(sim.road.lane_offset))) if len(sim.road.lane_offset) > 1 else 1.0

    def before_step(self):
        p = self.sim.state
        self.s = p.vehicle_f[:, F_S].copy()
        self.v = p.vehicle_f[:, F_V].copy()
        self.order = p.vehicle_i[:, I_ORDER].copy()
        self.counts = self.sim.episodes.count.copy()
        self.running = self.sim.episodes.done == 0

    def after_step(self):
        out = np.zeros_like(self.totals)
        count_passes(self.s, self.v, self.order, self.counts, self.sim.state.vehicle_f, self.sim.road.ref_length,
                     self.half_lane, self.sim.params.congestion_speed, out)
        self.totals += out * self.running[:, None]

    def right_share_above(self) -> float:
        """Share of the passes of vehicles above the congestion speed that happened on the right."""
        left, right = self.totals[:, 0].sum(), self.totals[:, 1].sum()
        return float(right / max(left + right, 1))


class EpisodeStats(Sink):
    """Per finished episode: density, done reason, collision kind, longest slow run [s], TA interruptions."""

    def __init__(self, sim):
        self.slow_run = np.zeros(sim.n_envs)
        self.longest = np.zeros(sim.n_envs)
        self.interrupted = np.zeros(sim.n_envs, np.int64)
        self.failed = np.zeros(sim.n_envs, np.int64)
        self.min_speed = np.full(sim.n_envs, np.inf)
        self.rows: list[dict] = []

    def episode_started(self, sim, env: int, spec: EpisodeSpec) -> None:
        self.slow_run[env] = self.longest[env] = 0.0
        self.interrupted[env] = self.failed[env] = 0
        self.min_speed[env] = np.inf

    def after_step(self, sim, running, steps) -> None:
        v = sim.vehicles.v[running, EGO]
        slow = v < CONGESTED_SPEED
        self.slow_run[running] = np.where(slow, self.slow_run[running] + sim.params.dt, 0.0)
        self.longest[running] = np.maximum(self.longest[running], self.slow_run[running])
        self.min_speed[running] = np.minimum(self.min_speed[running], v)
        events = sim.episodes.events[running]
        self.interrupted[running] += (events & EV_LC_INTERRUPTED) != 0
        self.failed[running] += (events & EV_LC_FAILED) != 0

    def episode_ended(self, sim, env: int, spec: EpisodeSpec) -> None:
        self.rows.append({
            "episode": spec.episode, "density": spec.density, "done_reason": int(sim.episodes.done_reason[env]),
            "collision_kind": int(sim.episodes.collision_kind[env]), "longest_slow_s": float(self.longest[env]),
            "min_speed": float(self.min_speed[env]), "interrupted": int(self.interrupted[env]),
            "failed": int(self.failed[env]), "traffic_collisions": int(sim.episodes.traffic_collisions[env]),
            "steps": int(sim.episodes.step[env]),
        })
