"""The decision layer's right-pass cap (planner/right_pass_cap.py): scenes worked out by hand, agreement with the
expert's own cap on the simulator's state, and the policy's set speed under it."""

import math

import numpy as np
import pytest

from expert.rule_based import FAR, ExpertParams, right_pass_cap as expert_cap
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, EI_COUNT, F_KAPPA
from planner.right_pass_cap import right_pass_cap

EXPERT = ExpertParams()
PARAMS = SimParams()
LAG_S = 1.0 / PARAMS.acc_speed_gain
FLOOR = PARAMS.congestion_speed - EXPERT.congestion_margin  # [m/s] the cap never goes below this


def cap_of(sim, obs, envs):
    return right_pass_cap(obs, envs, PARAMS.ego_length, sim.track.n_lanes, PARAMS.congestion_speed, LAG_S)


def scene(train_track, others, v_ego=30.0, ego_lane=0):
    """The cap of an ego on a straight of the train track with others = [(ds [m], lane, v [m/s])] (4.5 m cars)."""
    sim = BatchSim(train_track, 1)
    s_ego = 100.0
    sim.set_vehicles(0, s=[s_ego] + [s_ego + ds for ds, *_ in others], lane=[ego_lane] + [k for _, k, _ in others],
                     v=[v_ego] + [v for *_, v in others], length=[PARAMS.ego_length] + [4.5] * len(others))
    assert sim.state.vehicle_f[0, F_KAPPA, 0] == 0.0  # a straight: the ego frame's x is the arc length
    return float(cap_of(sim, Observer(sim).observe(), np.zeros(1, np.int64))[0])


def test_scenes_worked_out_by_hand(train_track):
    half = 0.5 * (PARAMS.ego_length + 4.5)  # [m] centre distance at which the bumpers touch
    assert scene(train_track, []) == math.inf  # nobody to the left: no cap
    assert scene(train_track, [(20.0, 0, 20.0)]) == math.inf  # the own lane's leader is the ACC's business
    assert scene(train_track, [(-20.0, 1, 20.0)]) == math.inf  # a slower car behind in the left lane: passed
    # a slower car 40 m ahead in the left lane, closing at 5 m/s: close in at 1 m/s2 to 3 m, read ahead by the lag
    x = 40.0 - half - EXPERT.pass_gap - 5.0 * LAG_S
    assert scene(train_track, [(40.0, 1, 25.0)]) == pytest.approx(25.0 + math.sqrt(2.0 * EXPERT.pass_decel * x))
    # too close already: fall back below its speed
    x = 12.0 - half - EXPERT.pass_gap - 5.0 * LAG_S
    assert x < 0 and scene(train_track, [(12.0, 1, 25.0)]) == pytest.approx(25.0 + x / LAG_S)
    # the nearest leader of each lane to the left counts, the lower cap wins; the one behind it does not
    two = scene(train_track, [(40.0, 1, 25.0), (60.0, 1, 10.0), (40.0, 2, 22.0)])
    x = 40.0 - half - EXPERT.pass_gap - 8.0 * LAG_S
    assert two == pytest.approx(22.0 + math.sqrt(2.0 * EXPERT.pass_decel * x))
    # in congestion the lanes flow independently: never below the congestion speed (less the margin)
    assert scene(train_track, [(15.0, 1, 5.0)], v_ego=12.0) == pytest.approx(FLOOR)
    assert scene(train_track, [(40.0, 1, 25.0)], ego_lane=2) == math.inf  # the leftmost lane has none to its left


@pytest.mark.parametrize("track_name", ["train", "eval"])
def test_agrees_with_the_experts_cap_on_the_simulator_state(request, track_name):
    track = request.getfixturevalue(f"{track_name}_track")
    sim = BatchSim(track, 16)
    sim.reset(np.arange(16), np.linspace(10.0, 35.0, 16), seed=5)
    observer = Observer(sim)
    r = sim.road
    close = total = capped = exact = straight = 0
    for _ in range(12):
        for _ in range(100):
            sim.step(np.full(16, CMD_KEEP))
        obs = observer.observe()
        envs = np.flatnonzero((sim.ego.ta_state == 0) & (sim.episodes.done == 0))  # not changing lanes
        got = cap_of(sim, obs, envs)
        for e, value in zip(envs, got):
            vf, vi = sim.state.vehicle_f[e], sim.state.vehicle_i[e]
            want = expert_cap(vf, vi, r.lane_offset, r.ref_length, sim.state.env_i[e, EI_COUNT], vi[0, 0], EXPERT,
                              PARAMS.congestion_speed, LAG_S)
            want = math.inf if want >= FAR else want  # the expert's 'nobody seen'
            total += 1
            capped += want < math.inf
            both = (value == want) or abs(value - want) <= 0.5  # [m/s]
            close += both
            if vf[F_KAPPA, 0] == 0.0:
                straight += 1
                exact += (value == want) or abs(value - want) <= 1e-6 * max(1.0, abs(want))
    assert total >= 150 and capped >= 0.2 * total
    assert close >= 0.9 * total  # measured 0.94-0.96: the ego frame's x on curves, lanes under the centres
    assert straight >= 50 and exact >= 0.85 * straight  # measured 0.93-0.98 (the lanes under the centres)


def test_the_policy_sets_the_smaller_of_the_models_speed_and_the_cap(train_track):
    from pathlib import Path

    from planner.decision import DecisionSettings
    from planner.policy import ModelPolicy

    checkpoint = Path(__file__).resolve().parents[1] / "models" / "small" / "best.pt"
    speeds = {}
    for cap_on in (False, True):
        sim = BatchSim(train_track, 1)
        sim.set_vehicles(0, s=[100.0, 140.0, 160.0], lane=[0, 1, 0], v=[30.0, 22.0, 30.0])
        policy = ModelPolicy.from_checkpoint(checkpoint, sim, decision=DecisionSettings(right_pass_cap=cap_on))
        policy.reset(np.zeros(1, np.int64))
        obs = Observer(sim).observe()
        _, speed = policy.act(obs)
        speeds[cap_on] = float(speed[0])
        cap = float(cap_of(sim, obs, np.zeros(1, np.int64))[0])
    assert cap < 30.0  # a slower car ahead in the left lane caps the ego below its speed
    assert speeds[True] == pytest.approx(max(min(speeds[False], cap), 0.0))
