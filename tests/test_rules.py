"""hwysim.rules (overtakes, right passes, keep-right, rightmost lane) against a plain Python reference."""
from __future__ import annotations

import numpy as np
import pytest

from hwysim.evaluation import MetricsSink
from hwysim.observe import Observer
from hwysim.rollout import EpisodeSpec
from hwysim.sim import BatchSim

SPEC = EpisodeSpec(episode=0, density=25.0, behaviour_mix=(0.3, 0.5, 0.2))


def reference_rules(track, n_envs=4, steps=1500, density=25.0, seed=3, policy_name="expert"):
    """hwysim.rules' counts recomputed in plain Python from the state after every step of a rollout."""
    from hwysim.evaluate import make_policy
    from hwysim.rules import FOLLOW_RANGE_M, KEEP_RIGHT_HORIZON_S, KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S

    sim = BatchSim(track, n_envs, max_density_per_km=density)
    sim.reset(np.arange(n_envs), density, seed=seed)
    policy, sink = make_policy(policy_name, sim, 0.1, "cpu")[0], MetricsSink(sim, policy_name)
    for e in range(n_envs):
        sink.episode_started(sim, e, SPEC)
    L, offsets = sim.road.ref_length, sim.road.lane_offset
    vcrit = sim.params.congestion_speed
    counts = np.zeros((n_envs, 4), np.int64)

    def deltas(e):
        return [((sim.vehicles.s[e, j] - sim.vehicles.s[e, 0] + L / 2) % L) - L / 2 for j in range(n)]

    def lane_of(e, j):
        return int(np.argmin(np.abs(sim.vehicles.d[e, j] - offsets)))

    n = sim.capacity
    prev = [deltas(e) for e in range(n_envs)]
    followed = [[None] * n for _ in range(n_envs)]
    for _ in range(steps):
        running = np.flatnonzero(sim.episodes.done == 0)
        cmd, speed = policy.act()
        sink.before_step(sim, Observer(sim).observe(), cmd, speed, running, sim.episodes.step[running].copy())
        sim.step(cmd, speed)
        sink.after_step(sim, running, None)
        for e in running:
            count, veh = int(sim.episodes.count[e]), sim.vehicles
            now = deltas(e)
            ego_lane, v_ego = lane_of(e, 0), veh.v[e, 0]
            for j in range(1, count):
                if prev[e][j] > 0 >= now[j] and prev[e][j] - now[j] < L / 4:
                    lane_j = lane_of(e, j)
                    if ego_lane > lane_j and followed[e][j] is not None and ego_lane > followed[e][j]:
                        counts[e, 0] += 1
                    if ego_lane < lane_j and v_ego > vcrit:
                        counts[e, 1] += 1
                    followed[e][j] = None
            ahead = [j for j in range(1, count) if lane_of(e, j) == ego_lane and now[j] > 0
                     and now[j] - 0.5 * (veh.length[e, 0] + veh.length[e, j]) < FOLLOW_RANGE_M]
            if ahead:
                leader = min(ahead, key=lambda j: now[j] - 0.5 * (veh.length[e, 0] + veh.length[e, j]))
                followed[e][leader] = ego_lane
            if ego_lane > 0:
                k, free = ego_lane - 1, True
                scale = 1.0 - veh.kappa[e, 0] * offsets[k]
                for j in range(1, count):
                    if lane_of(e, j) != k and veh.lane[e, j] != k:
                        continue
                    centre, half = now[j] * scale, 0.5 * (veh.length[e, 0] + veh.length[e, j])
                    if centre >= 0:
                        free &= centre - half >= v_ego * KEEP_RIGHT_HORIZON_S
                    else:
                        gap, closing = -centre - half, veh.v[e, j] - v_ego
                        free &= gap >= KEEP_RIGHT_REAR_GAP_M and not (closing > 0 and gap < KEEP_RIGHT_REAR_TTC_S
                                                                       * closing)
                counts[e, 2] += free
            counts[e, 3] += ego_lane == 0
            prev[e] = now
    return counts, sink.rule_counts


@pytest.mark.parametrize("policy_name", ["expert", pytest.param("mobil", marks=pytest.mark.slow)])
def test_rule_measures_match_a_plain_reference(train_track, policy_name):
    expected, got = reference_rules(train_track, steps=1500, policy_name=policy_name)
    np.testing.assert_array_equal(got, expected)
    assert expected[:, 0].sum() > 0  # overtakes happened
    assert expected[:, 2].sum() > 0 and expected[:, 3].sum() > 0  # the scene exercised the keep-right measures
