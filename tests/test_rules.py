"""hwysim.rules (overtakes, right passes, keep-right, rightmost lane) against a plain Python reference."""
from __future__ import annotations

import numba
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


def every_vehicle_counts(sim, windowed, steps, commands_of, speeds_of):
    """Drive `steps` steps; after each, windowed.step (the kernel) and every_vehicle_step (the reference)
    must agree on the counts and followed lanes. Returns the reference's counts."""
    from rules_reference import every_vehicle_step

    from hwysim.rules import FOLLOW_RANGE_M, KEEP_RIGHT_HORIZON_S, KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S

    prev, seen, followed = windowed.prev_delta.copy(), windowed.seen_step.copy(), windowed.followed_lane.copy()
    counts = np.zeros_like(windowed.counts)
    st, r = sim.state, sim.road
    threads = numba.get_num_threads()
    numba.set_num_threads(1)  # thousands of one-step calls: no parallel region waiting on a busy core
    try:
        for step in range(steps):
            running = np.flatnonzero(sim.episodes.done == 0)
            sim.step(commands_of(step), speeds_of(step))
            windowed.step(running)
            for e in running:
                every_vehicle_step(st.vehicle_f[e], st.vehicle_i[e], st.env_i[e], r.lane_offset, r.ref_length,
                                   prev[e], seen[e], followed[e], windowed.congestion_speed, FOLLOW_RANGE_M,
                                   KEEP_RIGHT_HORIZON_S, KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S, counts[e])
            if not (np.array_equal(windowed.counts, counts) and np.array_equal(windowed.followed_lane, followed)):
                np.testing.assert_array_equal(windowed.counts, counts, err_msg=f"step {step}")
                np.testing.assert_array_equal(windowed.followed_lane, followed, err_msg=f"step {step}")
    finally:
        numba.set_num_threads(threads)
    return counts


@pytest.mark.parametrize("track_name,seed", [("train", 7), ("eval", 8)])
def test_the_window_counts_what_measuring_every_vehicle_counts(request, track_name, seed):
    """rules_step_env measures only the vehicles near the ego: at every step of 60 s of traffic at six densities,
    with the ego asked to change lanes every 8 s, its counts and followed lanes are those of measuring every
    vehicle (tests/rules_reference.every_vehicle_step)."""
    from hwysim.rules import RuleCounter
    from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT

    track = request.getfixturevalue(f"{track_name}_track")
    n = 6
    sim = BatchSim(track, n, max_density_per_km=30.0)
    sim.reset(np.arange(n), np.array([5.0, 10.0, 15.0, 20.0, 25.0, 30.0]), seed=seed)
    windowed = RuleCounter(sim)
    windowed.start(np.arange(n))
    rng = np.random.default_rng(seed)
    counts = every_vehicle_counts(
        sim, windowed, 3000, lambda step: rng.choice([CMD_LEFT, CMD_RIGHT], n) if step % 400 == 0
        else np.full(n, CMD_KEEP), lambda step: None)
    assert counts[:, 0].sum() > 0 or counts[:, 1].sum() > 0  # passes happened
    assert counts[:, 2].sum() > 0 and counts[:, 3].sum() > 0  # the keep-right measures were exercised


def test_the_window_is_bounded_by_each_episodes_longest_vehicle(train_track):
    """RuleCounter.longest, the bound on the window walked: unknown (inf: every vehicle walked) until an episode
    starts, then its longest vehicle, ego included, per environment."""
    from hwysim.rules import RuleCounter
    from hwysim.state import EI_COUNT, F_LENGTH

    sim = BatchSim(train_track, 3, max_density_per_km=25.0)
    sim.reset(np.arange(3), 25.0, seed=4)
    rules = RuleCounter(sim)
    assert np.all(np.isinf(rules.longest))
    rules.start(np.array([0, 2]))
    st = sim.state
    for e in (0, 2):
        assert rules.longest[e] == st.vehicle_f[e, F_LENGTH, :st.env_i[e, EI_COUNT]].max()
    assert rules.longest[0] > sim.params.ego_length  # trucks in the traffic
    assert np.isinf(rules.longest[1])


def test_a_car_that_laps_a_slow_ego_is_no_overtake(train_track):
    """The ego follows a car in the right lane, moves to the middle lane and crawls at 5 m/s; the car drives
    away, leaves the window ahead, goes round the lap and comes back into it from behind, still in the right
    lane. Its distance from a lap ago (ahead) and now (behind) would read as the ego getting ahead of a car it
    followed, from a lane to its left: an overtake. Nothing is counted, as when every vehicle is measured at
    every step, and the car does lap the ego."""
    from hwysim.rules import RuleCounter
    from hwysim.state import CMD_KEEP, CMD_LEFT

    sim = BatchSim(train_track, 1)
    sim.set_vehicles(0, s=[100.0, 130.0], lane=[0, 0], v=[5.0, 30.0], speed_factor=[1.0, 1.3], ego_set_speed=5.0)
    windowed = RuleCounter(sim)
    windowed.start(np.array([0]))
    counts = every_vehicle_counts(sim, windowed, 11000,
                                  lambda step: np.array([CMD_LEFT if step == 0 else CMD_KEEP]),
                                  lambda step: np.array([5.0]))
    assert sim.vehicles.lane[0, 0] == 1 and sim.vehicles.lane[0, 1] == 0
    assert sim.vehicles.travelled[0, 1] - sim.vehicles.travelled[0, 0] > sim.arrays.ref_length + 100.0
    assert counts[0, 0] == 0 and counts[0, 1] == 0
