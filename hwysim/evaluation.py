"""Closed-loop evaluation metrics (SPEC section 7, the paper's Table 2), as a rollout sink.

Per episode:
  speed_diff_mps       mean over steps of |v - local limit| [m/s]
  completed            the ego finished one lap (within the step budget, without a collision)
  time_to_finish_s     lap time [s] of completed episodes (None otherwise)
  left_overtakes       traffic vehicles passed while the ego was in a lane to their left
  right_passes         traffic vehicles passed while the ego was in a lane to their right
  left_overtake_ratio  left_overtakes / traffic vehicles on the track (our definition; the paper gives none)
  left_lane_changes, right_lane_changes   successful Travel Assist changes
  collision, ego_fault, collision_kind     the ego's collision, if any, and whose fault
  ta_failures          Travel Assist changes that ended in Failed
A pass is the moment a vehicle's signed arc distance to the ego goes from ahead (> 0) to behind (<= 0)
without jumping across the half-lap seam; lanes are those under the vehicles' centres at that moment.
"""
from __future__ import annotations

import numpy as np

from hwysim.rollout import Sink
from hwysim.state import (
    CMD_LEFT, CMD_RIGHT, COLLISION_NAMES, DONE_LAP, EGO, EGO_FAULT_KINDS, EV_COLLISION, EV_LC_FAILED, EV_LC_SUCCESS,
)

METRICS = ("speed_diff_mps", "time_to_finish_s", "completed", "left_overtake_ratio", "left_lane_changes",
           "right_lane_changes", "collision", "ego_fault", "ta_failures")


class MetricsSink(Sink):
    def __init__(self, sim, policy_name: str):
        self.policy_name = policy_name
        e, n = sim.n_envs, sim.capacity
        self.ref_length = sim.track.ref_length_m
        self.lane_width = float(sim.arrays.lane_width)
        self.prev_delta = np.zeros((e, n))
        self.speed_diff_sum = np.zeros(e)
        self.left_overtakes = np.zeros(e, np.int64)
        self.right_passes = np.zeros(e, np.int64)
        self.left_changes = np.zeros(e, np.int64)
        self.right_changes = np.zeros(e, np.int64)
        self.failures = np.zeros(e, np.int64)
        self.episodes: list[dict] = []

    def _delta(self, sim) -> np.ndarray:
        """(E, N) signed reference distance of every slot ahead of the ego, in (-L/2, L/2]."""
        s = sim.vehicles.s
        half = 0.5 * self.ref_length
        return (s - s[:, :1] + half) % self.ref_length - half

    def _lanes(self, sim) -> np.ndarray:
        return np.floor(sim.vehicles.d / self.lane_width + 0.5).astype(np.int64)

    def episode_started(self, sim, env, spec) -> None:
        self.prev_delta[env] = self._delta(sim)[env]
        for counter in (self.speed_diff_sum, self.left_overtakes, self.right_passes, self.left_changes,
                        self.right_changes, self.failures):
            counter[env] = 0

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps) -> None:
        self.speed_diff_sum[running] += np.abs(obs.ego_speed[running] - obs.speed_limit[running])

    def after_step(self, sim, running, steps) -> None:
        delta = self._delta(sim)
        valid = sim.valid
        valid[:, EGO] = False
        passed = (self.prev_delta > 0.0) & (delta <= 0.0) & (self.prev_delta - delta < 0.25 * self.ref_length)
        passed &= valid
        passed[np.setdiff1d(np.arange(sim.n_envs), running)] = False
        if passed.any():
            lanes = self._lanes(sim)
            ego_lane = lanes[:, :1]
            self.left_overtakes += (passed & (ego_lane > lanes)).sum(axis=1)
            self.right_passes += (passed & (ego_lane < lanes)).sum(axis=1)
        self.prev_delta[running] = delta[running]
        events = sim.episodes.events
        success = (events & EV_LC_SUCCESS) != 0
        self.left_changes += success & (sim.ego.ta_dir == CMD_LEFT)
        self.right_changes += success & (sim.ego.ta_dir == CMD_RIGHT)
        self.failures += (events & EV_LC_FAILED) != 0

    def episode_ended(self, sim, env, spec) -> None:
        ep = sim.episodes
        steps = int(ep.step[env])
        traffic = int(ep.count[env]) - 1
        collided = bool(ep.events[env] & EV_COLLISION)
        completed = bool(int(ep.done_reason[env]) == int(DONE_LAP))
        kind = int(ep.collision_kind[env])
        self.episodes.append({
            "policy": self.policy_name, "density": spec.density, "episode": spec.episode, "steps": steps,
            "traffic_vehicles": traffic,
            "speed_diff_mps": float(self.speed_diff_sum[env] / max(steps, 1)),
            "completed": completed,
            "time_to_finish_s": steps * sim.params.dt if completed else None,
            "left_overtakes": int(self.left_overtakes[env]), "right_passes": int(self.right_passes[env]),
            "left_overtake_ratio": float(self.left_overtakes[env] / traffic) if traffic else 0.0,
            "left_lane_changes": int(self.left_changes[env]), "right_lane_changes": int(self.right_changes[env]),
            "collision": collided, "ego_fault": collided and kind in EGO_FAULT_KINDS,
            "collision_kind": COLLISION_NAMES[kind], "ta_failures": int(self.failures[env]),
        })


def summarise(episodes: list[dict]) -> list[dict]:
    """Mean and std of every metric per (policy, density); time to finish over completed laps only."""
    groups: dict[tuple, list[dict]] = {}
    for row in episodes:
        groups.setdefault((row["policy"], row["density"]), []).append(row)
    out = []
    for (policy, density), rows in groups.items():
        entry = {"policy": policy, "density": density, "episodes": len(rows)}
        for metric in METRICS:
            values = np.array([r[metric] for r in rows if r[metric] is not None], dtype=np.float64)
            entry[metric] = {"mean": float(values.mean()) if values.size else None,
                             "std": float(values.std()) if values.size else None, "n": int(values.size)}
        out.append(entry)
    return out


def _pm(stat: dict, digits: int = 2) -> str:
    if stat["mean"] is None:
        return "n/a"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def format_table(summary: list[dict]) -> str:
    """The paper's Table 2 as Markdown: one row per policy and density, mean ± std over episodes."""
    header = ("| Policy | Density (veh/km) | Speed diff (m/s) | Time to finish (s) | Completed | "
              "Left overtake ratio | Left LC | Right LC | Collisions (ego fault) | TA failures |")
    lines = [header, "|" + " --- |" * 10]
    for entry in sorted(summary, key=lambda e: (e["density"], e["policy"])):
        collisions = entry["collision"]["mean"] * entry["episodes"]
        fault = entry["ego_fault"]["mean"] * entry["episodes"]
        lines.append(
            f"| {entry['policy']} | {entry['density']:g} | {_pm(entry['speed_diff_mps'])} | "
            f"{_pm(entry['time_to_finish_s'], 1)} | {entry['completed']['mean']:.0%} | "
            f"{_pm(entry['left_overtake_ratio'], 3)} | {_pm(entry['left_lane_changes'], 1)} | "
            f"{_pm(entry['right_lane_changes'], 1)} | {collisions:.0f} ({fault:.0f}) | {_pm(entry['ta_failures'], 1)} |")
    return "\n".join(lines)
