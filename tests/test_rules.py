"""hwysim.rules (overtakes, right passes, keep-right, rightmost lane) against a plain Python reference."""
from __future__ import annotations

import numpy as np
import pytest

from rules_reference import deltas, reference_step

from hwysim.eval_metrics import MetricsSink
from hwysim.observe import Observer
from hwysim.rollout import EpisodeSpec
from hwysim.rules import N_COUNTS
from hwysim.sim import BatchSim

SPEC = EpisodeSpec(episode=0, density=25.0, behaviour_mix=(0.3, 0.5, 0.2))


def reference_rules(track, n_envs=4, steps=1500, density=25.0, seed=3, policy_name="expert"):
    """hwysim.rules' counts recomputed in plain Python from the state after every step of a rollout."""
    from hwysim.eval_protocol import make_policy

    sim = BatchSim(track, n_envs, max_density_per_km=density)
    sim.reset(np.arange(n_envs), density, seed=seed)
    policy, sink = make_policy(policy_name, sim, 0.1, "cpu")[0], MetricsSink(sim, policy_name)
    for e in range(n_envs):
        sink.episode_started(sim, e, SPEC)
    counts = np.zeros((n_envs, N_COUNTS), np.int64)
    prev = [deltas(sim, e) for e in range(n_envs)]
    followed = [[None] * sim.capacity for _ in range(n_envs)]
    for _ in range(steps):
        running = np.flatnonzero(sim.episodes.done == 0)
        cmd, speed = policy.act()
        sink.before_step(sim, Observer(sim).observe(), cmd, speed, running, sim.episodes.step[running].copy())
        sim.step(cmd, speed)
        sink.after_step(sim, running, None)
        for e in running:
            prev[e] = reference_step(sim, e, prev[e], followed[e], counts[e])
    return counts, sink.rules.counts


@pytest.mark.parametrize("policy_name", ["expert", pytest.param("mobil", marks=pytest.mark.slow)])
def test_rule_measures_match_a_plain_reference(train_track, policy_name):
    expected, got = reference_rules(train_track, steps=1500, policy_name=policy_name)
    np.testing.assert_array_equal(got, expected)
    assert expected[:, 0].sum() > 0  # overtakes happened
    assert expected[:, 2].sum() > 0 and expected[:, 3].sum() > 0  # the scene exercised the keep-right measures
