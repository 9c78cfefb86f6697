"""The decision layer's gap check (planner/gap_check.py): a brute-force reference, scenes with physical meaning,
and agreement with the expert's own safety check on the simulator's state."""

import numpy as np
import pytest

from expert.rule_based import ExpertParams, lane_is_safe as expert_lane_is_safe, neighbour
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT, EI_COUNT
from planner.gap_check import change_is_clear, lane_is_safe, nearest_gaps

EXPERT = ExpertParams()
EGO_LENGTH = SimParams().ego_length


def reference_lane_safe(v_ego, lane, xs, speeds, lanes, lengths, valid, ego_length=EGO_LENGTH, p=EXPERT):
    """One environment, one lane, written out: the nearest bumper gap in front and behind, then the expert's test."""
    front, rear = (np.inf, 0.0), (np.inf, 0.0)
    for x, v, k, length, ok in zip(xs, speeds, lanes, lengths, valid):
        if not ok or k != lane:
            continue
        gap = abs(x) - (ego_length + length) / 2
        if x >= 0 and gap < front[0]:
            front = (gap, v)
        if x < 0 and gap < rear[0]:
            rear = (gap, v)
    (gap_f, v_f), (gap_r, v_r) = front, rear
    if gap_f < p.safe_gap_front or gap_r < p.safe_gap_rear:
        return False
    if v_ego > v_f and gap_f < p.ttc * (v_ego - v_f):
        return False
    return not (v_r > v_ego and gap_r < p.ttc * (v_r - v_ego))


def test_vectorised_check_matches_the_written_out_reference():
    rng = np.random.default_rng(3)
    b, k = 400, 20
    xs = rng.uniform(-60.0, 60.0, (b, k))
    speeds = rng.uniform(0.0, 40.0, (b, k))
    lanes = rng.integers(1, 4, (b, k))
    lengths = rng.uniform(3.5, 16.0, (b, k))
    valid = rng.random((b, k)) < 0.4
    v_ego = rng.uniform(0.0, 40.0, b)
    for lane_id in (1, 2, 3):
        lane = np.full(b, lane_id)
        got = lane_is_safe(v_ego, *nearest_gaps(lane, xs, speeds, lanes, lengths, valid, EGO_LENGTH), EXPERT)
        want = [reference_lane_safe(v_ego[i], lane_id, xs[i], speeds[i], lanes[i], lengths[i], valid[i])
                for i in range(b)]
        assert np.array_equal(got, want)
        assert 0.05 < got.mean() < 0.95  # both outcomes occur


def scene(train_track, others, v_ego=25.0, s_ego=100.0, ego_lane=1):
    """The ego on the train track's middle lane with `others` = [(ds [m], lane, v [m/s], length [m])]; returns
    whether a left and a right change are clear by the observation."""
    sim = BatchSim(train_track, 1)
    s = [s_ego] + [s_ego + ds for ds, *_ in others]
    sim.set_vehicles(0, s=s, lane=[ego_lane] + [lane for _, lane, *_ in others],
                     v=[v_ego] + [v for _, _, v, _ in others], length=[EGO_LENGTH] + [ln for *_, ln in others])
    obs = Observer(sim).observe()
    envs = np.zeros(1, np.int64)
    return tuple(bool(change_is_clear(np.array([cmd]), obs, envs, EGO_LENGTH)[0]) for cmd in (CMD_LEFT, CMD_RIGHT))


def test_scenes_a_close_or_closing_car_blocks_the_change_toward_its_lane(train_track):
    assert scene(train_track, []) == (True, True)
    assert scene(train_track, [(-9.0, 2, 25.0, 4.5)]) == (False, True)  # 4.4 m bumper gap behind, left lane
    assert scene(train_track, [(-13.0, 2, 25.0, 4.5)]) == (True, True)  # 8.4 m, same speed
    assert scene(train_track, [(-40.0, 2, 40.0, 4.5)]) == (False, True)  # 35.4 m closing at 15 m/s: ttc 2.4 s
    assert scene(train_track, [(-40.0, 2, 30.0, 4.5)]) == (True, True)  # closing at 5 m/s: ttc 7.1 s
    assert scene(train_track, [(30.0, 0, 10.0, 4.5)]) == (True, False)  # 25.4 m ahead at -15 m/s: ttc 1.7 s
    assert scene(train_track, [(1.0, 2, 25.0, 12.0)]) == (False, True)  # a truck alongside
    assert scene(train_track, [(10.0, 1, 25.0, 4.5)]) == (False, False)  # 5.4 m to the own leader: the expert waits


def test_a_change_toward_a_missing_lane_is_left_to_the_travel_assist(train_track):
    assert scene(train_track, [], ego_lane=0)[1] is True  # right of the rightmost lane: nobody seen there


def expert_clear(sim, e, command, params=EXPERT):
    """The expert's own test on the simulator's state: its lane and the target lane safe (expert/rule_based.py)."""
    vf, vi = sim.state.vehicle_f[e], sim.state.vehicle_i[e]
    r, count = sim.road, sim.state.env_i[e, EI_COUNT]
    lane = sim.vehicles.lane[e, 0]
    target = lane + 1 if command == CMD_LEFT else lane - 1
    v_ego = sim.vehicles.v[e, 0]
    for checked in (lane, target):
        gap_f, v_f = neighbour(vf, vi, r.lane_offset, r.ref_length, count, checked, True, params, 1.0e6)
        gap_r, v_r = neighbour(vf, vi, r.lane_offset, r.ref_length, count, checked, False, params, 0.0)
        if not expert_lane_is_safe(v_ego, gap_f, v_f, gap_r, v_r, params):
            return False
    return True


@pytest.mark.parametrize("track_name", ["train", "eval"])
def test_agrees_with_the_experts_check_on_the_simulator_state(request, track_name):
    track = request.getfixturevalue(f"{track_name}_track")
    sim = BatchSim(track, 16)
    sim.reset(np.arange(16), np.linspace(10.0, 35.0, 16), seed=11)
    observer = Observer(sim)
    agree = total = clear = 0
    for _ in range(12):
        for _ in range(100):
            sim.step(np.full(16, CMD_KEEP))
        obs = observer.observe()
        in_lane = sim.ego.ta_state == 0  # the expert decides only with the Travel Assist idle
        for cmd in (CMD_LEFT, CMD_RIGHT):
            target = sim.vehicles.lane[:, 0] + (1 if cmd == CMD_LEFT else -1)
            envs = np.flatnonzero(in_lane & (target >= 0) & (target < track.n_lanes))
            got = change_is_clear(np.full(envs.size, cmd), obs, envs, sim.params.ego_length)
            want = np.array([expert_clear(sim, e, cmd) for e in envs], bool)
            agree += int((got == want).sum())
            total += envs.size
            clear += int(want.sum())
    assert total >= 200 and 0.1 * total < clear < 0.9 * total
    assert agree >= 0.97 * total  # differences: Euclidean range and the ego-frame x on curves, at the margins
