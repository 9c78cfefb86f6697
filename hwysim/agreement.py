"""Closed-loop agreement with the expert: a policy's lane-change requests against the expert's decisions on
the same states (the closed-loop counterpart of the offline event metrics).

A shadow expert (expert.rule_based.ExpertPolicy, its own instance and timers) is asked for its command on
every state the evaluated policy drives through, right before the step; it never drives. Per episode, the
steps where the policy requested left / right while the Travel Assist was idle (state None: a request it
takes or refuses, which the user sees; requests during a change are ignored by it and not counted, as in the
paper's code) and the steps where the expert would have commanded left / right (it only commands in None)
are matched as in hwysim/lane_change_events.py (same direction, +-1 s = 50 steps, each expert command matched
at most once). Each episode row gets agree_<left|right>_<hits|predicted|expert>; `agreement_summary` pools
them per policy and density into precision, recall and F1 (predicted = the policy's requests).

The expert's timer (min time between its own changes) runs on its own commands, so after it would have
changed lanes it waits as if it had; the ego's Travel Assist state it reads is the driven one.
"""
from __future__ import annotations

import numpy as np

from hwysim.lane_change_events import DIRECTIONS, TOLERANCE_S, add_episode, empty_counts, event_scores
from hwysim.rollout import Sink
from hwysim.state import CMD_LEFT, CMD_RIGHT, TA_NONE

COMMANDS = {"left": int(CMD_LEFT), "right": int(CMD_RIGHT)}
COUNT_KEYS = ("hits", "predicted", "expert")


class ExpertAgreementSink(Sink):
    def __init__(self, sim):
        from expert.rule_based import ExpertPolicy  # hwysim core never imports expert at module level

        self.expert = ExpertPolicy(sim)
        self.tolerance_steps = TOLERANCE_S / sim.params.dt
        self.requests = [{d: [] for d in DIRECTIONS} for _ in range(sim.n_envs)]  # steps of the policy's
        self.decisions = [{d: [] for d in DIRECTIONS} for _ in range(sim.n_envs)]  # steps of the expert's
        self.rows: dict[int, dict] = {}  # episode id -> agree_* counts

    def episode_started(self, sim, env, spec) -> None:
        self.expert.reset(np.array([env]))
        self.requests[env] = {d: [] for d in DIRECTIONS}
        self.decisions[env] = {d: [] for d in DIRECTIONS}

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps) -> None:
        expert_lane, _ = self.expert.act(obs)
        idle = obs.ta_state[running] == TA_NONE
        for d, command in COMMANDS.items():
            for k in np.flatnonzero((cmd_lane[running] == command) & idle):
                self.requests[running[k]][d].append(int(steps[k]))
            for k in np.flatnonzero(expert_lane[running] == command):
                self.decisions[running[k]][d].append(int(steps[k]))

    def episode_ended(self, sim, env, spec) -> None:
        counts = empty_counts()
        add_episode(counts, self.requests[env], self.decisions[env], self.tolerance_steps)
        self.rows[spec.episode] = {f"agree_{d}_{key}": counts[d][key] for d in DIRECTIONS for key in COUNT_KEYS}


def agreement_summary(rows: list[dict]) -> list[dict]:
    """Per (policy, density) of the episode rows that carry agree_* counts: the pooled event scores
    (lane_change_events.event_scores keys) and the episode count."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        if "agree_left_hits" in row:
            groups.setdefault((row["policy"], row["density"]), []).append(row)
    out = []
    for (policy, density), members in groups.items():
        counts = {d: {key: sum(r[f"agree_{d}_{key}"] for r in members) for key in COUNT_KEYS} for d in DIRECTIONS}
        out.append({"policy": policy, "density": density, "episodes": len(members), **event_scores(counts)})
    return out
