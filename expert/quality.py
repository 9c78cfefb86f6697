"""Closed-loop quality of the expert: collisions, overtakes, keep-right and speed keeping per episode."""
from __future__ import annotations

import numpy as np

from expert.rule_based import ExpertPolicy
from hwysim.dataset.collect import episode_scenario
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import CMD_LEFT, CMD_RIGHT, EGO_FAULT_KINDS, EV_COLLISION, EV_LC_SUCCESS


def expert_quality(track, n_episodes: int = 100, n_envs: int = 50, seed: int = 0, density_min: float = 5.0,
                   density_max: float = 35.0, max_steps: int = 10_000) -> dict:
    """Run n_episodes expert episodes (scenarios as `hwysim collect` draws them) and average per episode.

    overtakes: a successful left change later followed by a successful right change.
    rightmost_lane_share: share of steps the ego spends in lane 1 (the rightmost).
    mean_abs_speed_diff: mean |v - local limit| [m/s] over all steps.
    """
    params = SimParams(max_steps=max_steps)
    n_envs = min(n_envs, n_episodes)
    per_episode = {"collisions": [], "ego_fault": [], "overtakes": [], "rightmost": [], "speed_diff": []}
    for first in range(0, n_episodes, n_envs):
        episodes = np.arange(first, min(first + n_envs, n_episodes))
        n = episodes.shape[0]
        scen = [episode_scenario(seed, int(ep), density_min, density_max) for ep in episodes]
        sim = BatchSim(track, n, max_density_per_km=max(density_max, 1.0), params=params)
        sim.reset(episodes, [s[0] for s in scen], seed=seed, behaviour_mix=np.array([s[1] for s in scen]))
        observer, expert = Observer(sim), ExpertPolicy(sim)
        overtakes = np.zeros(n)
        left_done = np.zeros(n, bool)
        rightmost = np.zeros(n)
        speed_diff = np.zeros(n)
        steps = np.zeros(n)
        while not sim.episodes.done.all():
            running = sim.episodes.done == 0
            obs = observer.observe()
            cmd_lane, cmd_speed = expert.act(obs)
            rightmost += running & (obs.lane_id == 1)
            speed_diff += np.where(running, np.abs(obs.ego_speed - obs.speed_limit), 0.0)
            steps += running
            sim.step(cmd_lane, cmd_speed)
            success = running & ((sim.episodes.events & EV_LC_SUCCESS) != 0)
            left_done |= success & (sim.ego.ta_dir == CMD_LEFT)
            completed = success & (sim.ego.ta_dir == CMD_RIGHT) & left_done
            overtakes += completed
            left_done &= ~completed
        collided = (sim.episodes.events & EV_COLLISION) != 0
        per_episode["collisions"] += list(collided.astype(float))
        per_episode["ego_fault"] += list((collided & np.isin(sim.episodes.collision_kind, EGO_FAULT_KINDS)).astype(float))
        per_episode["overtakes"] += list(overtakes)
        per_episode["rightmost"] += list(rightmost / np.maximum(steps, 1))
        per_episode["speed_diff"] += list(speed_diff / np.maximum(steps, 1))
    return {
        "expert_episodes": n_episodes,
        "expert_ego_fault_collisions_per_episode": float(np.mean(per_episode["ego_fault"])),
        "expert_collisions_per_episode": float(np.mean(per_episode["collisions"])),
        "expert_overtakes_per_episode": float(np.mean(per_episode["overtakes"])),
        "expert_rightmost_lane_share": float(np.mean(per_episode["rightmost"])),
        "expert_mean_abs_speed_diff_mps": float(np.mean(per_episode["speed_diff"])),
    }
