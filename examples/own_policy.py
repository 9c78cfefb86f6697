"""Your own driving policy, evaluated on the same episodes as the expert and printed as rows of Table 2.

    python examples/own_policy.py [--episodes 3] [--densities 15] [--max-steps 1500] [--envs 6]

A policy is any object with two methods (hwysim.rollout.Policy):

    reset(env_ids)      episodes start in these environments: forget what you kept about them
    act(obs)            -> (cmd_lane (E,) int64 CMD_KEEP / CMD_LEFT / CMD_RIGHT, cmd_speed (E,) [m/s] set speed)

`obs` is an hwysim.observe.Observation: the ego tuple and the object list of every environment. The
commands go to the ego's Travel Assist (lane changes) and ACC (speed), as the expert's and the planner's do.
The evaluation protocol (hwysim.eval_protocol) fixes the episodes: every policy drives the same ids at every
density, and hwysim.eval_metrics turns the episodes into the table `hwysim eval` prints.
"""
from __future__ import annotations

import argparse

import numpy as np

from expert.rule_based import ExpertPolicy
from hwysim.eval_metrics import MetricsSink, format_table, summarise
from hwysim.eval_protocol import evaluation_specs
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import run_episodes
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT, TA_NONE
from hwysim.track import load_track


class OvertakeSlowCars:
    """Drive at the limit; overtake on the left a slower car ahead; return right when the right lane is free.

    A lane change is requested at most once per `cooldown_s`, and only while Travel Assist is idle.
    """

    def __init__(self, sim, look_ahead_m: float = 40.0, clear_m: float = 30.0, cooldown_s: float = 8.0):
        self.dt = sim.params.dt  # [s] act() is called every simulation step
        self.look_ahead_m = look_ahead_m
        self.clear_m = clear_m
        self.cooldown_s = cooldown_s
        self.since_change = np.full(sim.n_envs, cooldown_s)  # (E,) [s] since this policy's last request

    def reset(self, env_ids) -> None:
        self.since_change[env_ids] = self.cooldown_s

    def act(self, obs):
        lane = obs.lane_id[:, None]  # (E, 1), 1 = rightmost
        ahead_in_lane = obs.obj_valid & (obs.obj_lane_id == lane) & (obs.obj_x > 0.0) & (obs.obj_x < self.look_ahead_m)
        slower_ahead = (ahead_in_lane & (obs.obj_speed < obs.ego_speed[:, None] - 2.0)).any(axis=1)  # (E,)
        near = np.abs(obs.obj_x) < self.clear_m
        right_busy = (obs.obj_valid & (obs.obj_lane_id == lane - 1) & near).any(axis=1)
        left_busy = (obs.obj_valid & (obs.obj_lane_id == lane + 1) & near).any(axis=1)
        may_request = (obs.ta_state == TA_NONE) & (self.since_change >= self.cooldown_s)

        cmd_lane = np.full(obs.lane_id.shape, CMD_KEEP, np.int64)
        go_left = may_request & slower_ahead & obs.left_available & ~left_busy
        go_right = may_request & ~slower_ahead & obs.right_available & ~right_busy
        cmd_lane[go_right] = CMD_RIGHT
        cmd_lane[go_left] = CMD_LEFT
        self.since_change = np.where(cmd_lane != CMD_KEEP, 0.0, self.since_change + self.dt)
        return cmd_lane, obs.speed_limit.copy()


def evaluate(make_policy, label: str, track, densities, episodes: int, max_steps: int, n_envs: int,
             seed: int) -> list[dict]:
    """One row per episode (hwysim.eval_metrics.MetricsSink) of the policy `make_policy(sim)` on the protocol."""
    specs = evaluation_specs(densities, episodes)  # the same episode ids for every policy
    sim = BatchSim(track, min(n_envs, len(specs)), max_density_per_km=max(densities),
                   params=SimParams(max_steps=max_steps))
    metrics = MetricsSink(sim, label)
    run_episodes(sim, Observer(sim), make_policy(sim), specs, seed, [metrics])
    return metrics.episodes


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", default="eval", help="built-in track name or TOML file (default: eval)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per density (hwysim eval: 50)")
    parser.add_argument("--densities", default="15,25", help="comma-separated [veh/km] (hwysim eval: 5,15,25)")
    parser.add_argument("--max-steps", type=int, default=1500, help="steps per episode at 50 Hz (a lap: 20000)")
    parser.add_argument("--envs", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    track = load_track(args.track)
    densities = [float(d) for d in args.densities.split(",")]
    rows = []
    for label, make_policy in (("expert", ExpertPolicy), ("overtake-slow-cars", OvertakeSlowCars)):
        rows += evaluate(make_policy, label, track, densities, args.episodes, args.max_steps, args.envs, args.seed)
    table = format_table(summarise(rows))
    print(table)
    return table


if __name__ == "__main__":
    main()
