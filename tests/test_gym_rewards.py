"""Reward terms on hand-built scenes (train track, straight from s = 0 to 750 m, limit 80 km/h to 700 m), and
the per-step terms against plain references (the rule terms: hwysim.rules', as in the evaluation's Table 2)."""

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from rules_reference import deltas, reference_step  # noqa: E402

import hwysim.rules  # noqa: E402
from hwysim.gym import EnvConfig, HighwayEnv, RewardWeights  # noqa: E402
from hwysim.gym.rules_reward import RuleMeasures  # noqa: E402
from hwysim.rules import C_KEEP_RIGHT, C_RIGHT_PASSES, N_COUNTS  # noqa: E402
from hwysim.sim import BatchSim  # noqa: E402
from hwysim.state import EV_LC_STARTED  # noqa: E402
from hwysim.state import CMD_NAMES, COLLISION_EGO_REAR_END  # noqa: E402

LIMIT = 80 / 3.6  # [m/s]
NEVER = 1.0e9  # [s] traffic lane-change cooldown: nobody changes lanes
IDLE = 1
KEEP_AT = lambda offset: np.array([0.0, offset / 10.0])  # noqa: E731  box action: keep, limit + offset


def scene(config=None, **vehicles):
    env = HighwayEnv(config or EnvConfig())
    env.reset(seed=0)
    env.set_scene(**vehicles)
    env.sim.vehicles.lc_cooldown[0, 1:] = NEVER
    return env


def run(env, action, steps):
    infos = []
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(action)
        infos.append(dict(info, reward=reward, terminated=terminated))
        if terminated or truncated:
            break
    return infos


def total(infos, key):
    return sum(i[key] for i in infos)


def test_progress_and_speed_error_alone_at_the_limit():
    env = scene(s=[100.0], lane=[0], v=[LIMIT])
    infos = run(env, IDLE, 20)  # 2 s
    assert total(infos, "progress_m") == pytest.approx(2.0 * LIMIT, rel=1e-3)
    assert total(infos, "speed_error_m") == pytest.approx(0.0, abs=1e-6)
    assert total(infos, "keep_right_s") == 0.0 and total(infos, "lane_changes") == 0
    w = RewardWeights()
    assert total(infos, "reward") == pytest.approx(w.progress * 2.0 * LIMIT, rel=1e-3)


def test_speed_error_integrates_the_difference_to_the_limit():
    env = scene(EnvConfig(action="box"), s=[100.0], lane=[0], v=[LIMIT - 5.0])
    infos = run(env, KEEP_AT(-5.0), 10)  # set speed 5 m/s below the limit, held: 1 s of |v - limit| = 5
    assert total(infos, "speed_error_m") == pytest.approx(5.0, rel=1e-3)


@pytest.mark.parametrize("lane, traffic_ahead_m, traffic_dv, expected_s", [
    (1, None, 0.0, 2.0),  # middle lane, the right lane empty: every second counts
    (2, None, 0.0, 2.0),  # left lane
    (0, None, 0.0, 0.0),  # the rightmost lane never violates
    (1, 120.0, 0.0, 0.0),  # someone in the right lane within 10 s at 22 m/s (222 m): not free
    (1, -5.0, 0.0, 0.0),  # someone alongside, just behind: not free
    (1, 400.0, 0.0, 2.0),  # far beyond the 10 s horizon: free
    (1, -40.0, 0.0, 2.0),  # a follower 35.5 m behind (bumpers), as fast as the ego: free
    (1, -40.0, 15.0, 0.0),  # the same follower closing in at 15 m/s: time to collision 2.4 s < 3 s, not free
])
def test_keep_right_violation_time(lane, traffic_ahead_m, traffic_dv, expected_s):
    if traffic_ahead_m is None:
        env = scene(s=[100.0], lane=[lane], v=[LIMIT])
    else:
        v = LIMIT + traffic_dv
        env = scene(s=[100.0, 100.0 + traffic_ahead_m], lane=[lane, lane - 1], v=[LIMIT, v],
                    speed_factor=[1.0, v / LIMIT])
    infos = run(env, IDLE, 20)
    assert total(infos, "keep_right_s") == pytest.approx(expected_s, abs=1e-9)
    w = RewardWeights()
    expected = (w.progress * total(infos, "progress_m") - w.speed_error * total(infos, "speed_error_m")
                - w.keep_right * total(infos, "keep_right_s"))
    assert total(infos, "reward") == pytest.approx(expected, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("ego_lane, other_lane, ego_v, other_factor, expected", [
    (0, 1, LIMIT, 0.6, 1),  # the ego in the right lane overtakes a slow car on its left at 80 km/h: a right pass
    (1, 0, LIMIT, 0.6, 0),  # the same on the left: an overtake, not a right pass
    (0, 1, 12.0, 0.25, 0),  # at 43 km/h, below the congestion speed: lanes flow independently
])
def test_right_pass(ego_lane, other_lane, ego_v, other_factor, expected):
    offset = ego_v - LIMIT
    env = scene(EnvConfig(action="box"), s=[100.0, 105.0], lane=[ego_lane, other_lane],
                v=[ego_v, other_factor * LIMIT], speed_factor=[1.0, other_factor])
    infos = run(env, KEEP_AT(offset), 30)
    assert env.sim.vehicles.s[0, 0] > env.sim.vehicles.s[0, 1] + 10.0  # the ego did get ahead
    assert total(infos, "right_passes") == expected
    w = RewardWeights()
    expected_reward = (w.progress * total(infos, "progress_m") - w.speed_error * total(infos, "speed_error_m")
                       - w.keep_right * total(infos, "keep_right_s") - w.right_pass * expected)
    assert total(infos, "reward") == pytest.approx(expected_reward, rel=1e-9)


def test_lane_change_cost_counts_started_changes():
    env = scene(s=[100.0], lane=[0], v=[LIMIT])
    infos = run(env, 0, 1) + run(env, IDLE, 60)  # LANE_LEFT once, then 6 s
    assert total(infos, "lane_changes") == 1
    assert env.sim.vehicles.lane[0, 0] == 1 and CMD_NAMES[1] == "left"


@pytest.mark.parametrize("weights", [RewardWeights(), RewardWeights(collision_ego_fault=3.0)])
def test_collision_ego_fault_terminates_with_its_penalty(weights):
    # a broken-down car 12 m ahead of the ego at 80 km/h: no braking avoids it
    env = scene(EnvConfig(rewards=weights), s=[100.0, 112.0], lane=[0, 0], v=[LIMIT, 0.0], speed_factor=[1.0, 0.0])
    infos = run(env, IDLE, 50)
    last = infos[-1]
    assert last["terminated"] and last["ego_fault"] and last["collision_kind"] == COLLISION_EGO_REAR_END
    rest = (weights.progress * last["progress_m"] - weights.speed_error * last["speed_error_m"]
            - weights.keep_right * last["keep_right_s"])
    assert last["reward"] == pytest.approx(rest - weights.collision_ego_fault, rel=1e-9)


@pytest.mark.parametrize("serial_below", [hwysim.rules.SERIAL_BELOW_ENVS, 0])  # serial / parallel kernel
def test_step_terms_match_the_references(train_track, monkeypatch, serial_below):
    """Dense random traffic plus a scripted right pass, every 20 ms step, every environment: the rule terms are
    hwysim.rules' plain reference (tests/rules_reference.py), speed error and lane changes recomputed here."""
    monkeypatch.setattr(hwysim.rules, "SERIAL_BELOW_ENVS", serial_below)
    sim = BatchSim(train_track, 4, max_density_per_km=35.0)
    sim.reset(np.arange(4), [35.0, 25.0, 15.0, 5.0], seed=3)
    sim.set_vehicles(3, s=[100.0, 103.0, 300.0], lane=[0, 1, 0], v=[LIMIT, 12.0, 10.0],
                     speed_factor=[1.0, 0.55, 0.45])
    measures = RuleMeasures(sim)
    measures.start(np.arange(4))
    prev = [deltas(sim, e) for e in range(4)]
    followed = [[None] * sim.capacity for _ in range(4)]
    zones, dt = sim.road.zones, sim.params.dt
    rng = np.random.default_rng(0)
    seen = dict.fromkeys(("keep_right_s", "right_passes", "lane_changes"), 0.0)
    for step in range(600):
        running = np.flatnonzero(sim.episodes.done == 0)
        cmd = rng.choice(3, 4, p=[0.98, 0.01, 0.01]) if step % 10 == 0 else np.zeros(4, np.int64)
        sim.step(cmd, np.full(4, LIMIT))
        measures.clear()
        measures.after_step(running)
        terms = measures.terms()
        for e in running:
            counts = np.zeros(N_COUNTS, np.int64)
            prev[e] = reference_step(sim, e, prev[e], followed[e], counts)
            ego_s, ego_v = sim.vehicles.s[e, 0], sim.vehicles.v[e, 0]
            limit = zones[np.searchsorted(zones[:, 0], ego_s, side="right") - 1, 1]
            assert terms["speed_error_m"][e] == pytest.approx(abs(ego_v - limit) * dt, abs=1e-12)
            assert terms["keep_right_s"][e] == counts[C_KEEP_RIGHT] * dt
            assert terms["right_passes"][e] == counts[C_RIGHT_PASSES]
            assert terms["lane_changes"][e] == int(bool(sim.episodes.events[e] & EV_LC_STARTED))
        for key in seen:
            seen[key] += terms[key].sum()
    assert min(seen.values()) > 0  # every rule term and lane changes happened at least once
