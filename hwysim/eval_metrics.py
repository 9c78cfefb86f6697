"""Closed-loop evaluation metrics (the paper's Table 2; docs/concepts/evaluation.md), as a rollout sink.

Per episode:
  speed_diff_mps       mean over steps of |v - local limit| [m/s]
  mean_speed_mps       distance driven along the reference line / time driven [m/s]
  completed            the ego finished one lap (within the step budget, without a collision)
  time_to_finish_s     lap time [s] of completed episodes (None otherwise)
  left_overtakes       overtakes (hwysim.rules): vehicles the ego followed in its lane, then passed after a left
                       change while in a lane to their left
  left_overtake_ratio  left_overtakes / traffic vehicles on the track (our definition; the paper gives none)
  right_passes         vehicles the ego got ahead of while in a lane to their right, faster than the congestion
                       speed (params.congestion_speed, 60 km/h)
  keep_right_violation_share   share of steps in a left lane while the lane to the right was free for the next
                       10 s at the ego's speed (hwysim.rules)
  rightmost_lane_share share of steps with the ego's centre in the rightmost lane
  left_lane_changes, right_lane_changes   successful Travel Assist changes
  collision, ego_fault, collision_kind     the ego's collision, if any, and whose fault
  ta_failures          Travel Assist changes that ended in Failed
  final_state_sha256   sha256 of the environment's vehicle state and step count at the end of the episode: equal
                       fingerprints mean the same episode was driven (`hwysim record --episode` prints it too)
"""
from __future__ import annotations

import hashlib

import numpy as np

from hwysim.rollout import Sink
from hwysim.rules import C_KEEP_RIGHT, C_OVERTAKES, C_RIGHT_PASSES, C_RIGHTMOST, RuleCounter
from hwysim.state import (
    CMD_LEFT, CMD_RIGHT, COLLISION_NAMES, DONE_LAP, EGO_FAULT_KINDS, EV_COLLISION, EV_LC_FAILED, EV_LC_SUCCESS,
)

METRICS = ("speed_diff_mps", "mean_speed_mps", "time_to_finish_s", "completed", "left_overtake_ratio",
           "left_overtakes", "right_passes", "keep_right_violation_share", "left_lane_changes",
           "right_lane_changes", "collision", "ego_fault", "ta_failures")


def final_state_sha256(sim, env: int) -> str:
    """Fingerprint of environment env's vehicles (every float and integer field of the used slots) and step."""
    count = int(sim.episodes.count[env])
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(sim.state.vehicle_f[env][:, :count]).tobytes())
    digest.update(np.ascontiguousarray(sim.state.vehicle_i[env][:, :count]).tobytes())
    digest.update(np.int64(sim.episodes.step[env]).tobytes())
    return digest.hexdigest()


class MetricsSink(Sink):
    def __init__(self, sim, policy_name: str):
        self.policy_name = policy_name
        e = sim.n_envs
        self.rules = RuleCounter(sim)  # overtakes, right passes, keep-right violation and rightmost-lane steps
        self.speed_diff_sum = np.zeros(e)
        self.travelled0 = np.zeros(e)
        self.left_changes = np.zeros(e, np.int64)
        self.right_changes = np.zeros(e, np.int64)
        self.failures = np.zeros(e, np.int64)
        self.episodes: list[dict] = []

    def episode_started(self, sim, env, spec) -> None:
        self.rules.start(np.array([env], np.int64))
        self.travelled0[env] = sim.vehicles.travelled[env, 0]
        for counter in (self.speed_diff_sum, self.left_changes, self.right_changes, self.failures):
            counter[env] = 0

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps) -> None:
        self.speed_diff_sum[running] += np.abs(obs.ego_speed[running] - obs.speed_limit[running])

    def after_step(self, sim, running, steps) -> None:
        self.rules.step(running)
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
        overtakes, right_passes, keep_right_steps, rightmost_steps = (
            int(self.rules.counts[env, c]) for c in (C_OVERTAKES, C_RIGHT_PASSES, C_KEEP_RIGHT, C_RIGHTMOST))
        seconds = steps * sim.params.dt
        self.episodes.append({
            "policy": self.policy_name, "density": spec.density, "episode": spec.episode, "steps": steps,
            "traffic_vehicles": traffic,
            "speed_diff_mps": float(self.speed_diff_sum[env] / max(steps, 1)),
            "mean_speed_mps": float((sim.vehicles.travelled[env, 0] - self.travelled0[env]) / max(seconds, 1e-9)),
            "completed": completed,
            "time_to_finish_s": seconds if completed else None,
            "left_overtakes": overtakes, "right_passes": right_passes,
            "left_overtake_ratio": float(overtakes / traffic) if traffic else 0.0,
            "keep_right_violation_share": float(keep_right_steps / max(steps, 1)),
            "rightmost_lane_share": float(rightmost_steps / max(steps, 1)),
            "left_lane_changes": int(self.left_changes[env]), "right_lane_changes": int(self.right_changes[env]),
            "collision": collided, "ego_fault": collided and kind in EGO_FAULT_KINDS,
            "collision_kind": COLLISION_NAMES[kind], "ta_failures": int(self.failures[env]),
            "final_state_sha256": final_state_sha256(sim, env),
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
    """The paper's Table 2 as Markdown, with our extra columns: one row per policy and density, mean ± std."""
    header = ("| Policy | Density (veh/km) | Speed diff (m/s) | Mean speed (m/s) | Time to finish (s) | Completed | "
              "Left overtake ratio | Right passes | Keep-right violations | Left LC | Right LC | "
              "Collisions (ego fault) | TA failures |")
    lines = [header, "|" + " --- |" * 13]
    for entry in sorted(summary, key=lambda e: (e["density"], e["policy"])):
        collisions = entry["collision"]["mean"] * entry["episodes"]
        fault = entry["ego_fault"]["mean"] * entry["episodes"]
        lines.append(
            f"| {entry['policy']} | {entry['density']:g} | {_pm(entry['speed_diff_mps'])} | "
            f"{_pm(entry['mean_speed_mps'])} | {_pm(entry['time_to_finish_s'], 1)} | "
            f"{entry['completed']['mean']:.0%} | {_pm(entry['left_overtake_ratio'], 3)} | "
            f"{_pm(entry['right_passes'], 2)} | {_pm(entry['keep_right_violation_share'], 3)} | "
            f"{_pm(entry['left_lane_changes'], 1)} | {_pm(entry['right_lane_changes'], 1)} | "
            f"{collisions:.0f} ({fault:.0f}) | {_pm(entry['ta_failures'], 1)} |")
    return "\n".join(lines)
