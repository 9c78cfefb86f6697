"""Simulator kernels vs slow, obvious pure-Python references (tests/sim_reference.py) on random inputs and states.

Covered: IDM / ACC / ballistic update (formulas written out), leader / follower search (brute force over all
vehicles), the nearest leader on the left, the European no-passing-on-the-right rule, the asymmetric MOBIL
incentive and decision (a Python re-implementation on top of the brute-force neighbours) with the risky cut-in
and lane-competition decisions, the step's accelerations, the counter-based random stream (pure-Python
splitmix64), the road lookups of hwysim.road (vs hwysim.geometry), the zone look-ahead of the desired speed,
the s-order, the collision detector (brute force over all pairs) and the cut-in fault window.
Frenet <-> world is covered by tests/test_geometry.py.

(One file: it mirrors tests/sim_reference.py, one test per kernel beside the reference it is compared with.)
"""

import math

import numpy as np
import pytest

from hwysim import geometry as geo
from hwysim.collisions import detect_collisions
from hwysim.idm import NO_LEADER_GAP, acc_acceleration, ballistic_update, european_acceleration, idm_acceleration
from hwysim.mobil import decide_lane_change, lane_change_incentive, mobil_params, mobil_target_lane, nearer_leader
from hwysim.neighbors import (
    find_follower, find_leader, leader_in_occupied_lanes, left_leader, occupied_lane_leaders, resort,
)
from hwysim.rng import PURPOSE_CUT_IN, PURPOSE_SPAWN, uniform01
from hwysim.road import kappa_at, limit_ahead
from hwysim.sim import BatchSim
from hwysim.state import (
    F_ACCEL, F_D, F_KAPPA, F_LC_DURATION, F_LC_ELAPSED, F_LENGTH, F_S, F_V, F_V_DESIRED, F_WIDTH, I_COLLIDED,
    I_LANE, I_LANE_FROM, I_ORDER, I_RANK,
)
from hwysim.step import accelerate_all
from sim_reference import (
    I64, P, UNSAFE, occupying, ref_acc, ref_decide, ref_european, ref_european_idm, ref_idm, ref_incentive,
    ref_left_leader, ref_neighbour, ref_uniform01, ref_vehicle_idm,
)


# ---------------------------------------------------------------- random states

DENSITIES = (1.0, 5.0, 20.0, 35.0, 60.0)  # 1 veh/km: 3 traffic cars, empty lanes


@pytest.fixture(scope="module")
def states(train_track):
    """Random traffic states: reset at several densities, 4 s of driving (natural lane changes under way),
    then extra vehicles put mid lane change. A list of (vf, vi, count) copies, plus the road tables."""
    sim = BatchSim(train_track, len(DENSITIES), max_density_per_km=60.0)
    sim.reset(np.arange(len(DENSITIES)), np.array(DENSITIES), seed=11)
    for _ in range(200):
        sim.step()
    rng = np.random.default_rng(5)
    n_lanes = train_track.n_lanes
    out = []
    for e in range(len(DENSITIES)):
        vf = sim.state.vehicle_f[e].copy()
        vi = sim.state.vehicle_i[e].copy()
        count = int(sim.episodes.count[e])
        for i in range(count):
            if vf[F_LC_DURATION, i] > 0.0 or rng.random() > 0.15:
                continue
            lane = vi[I_LANE, i]
            origin = lane + rng.choice([-1, 1])
            if not 0 <= origin < n_lanes:
                origin = lane - (origin - lane)
            vi[I_LANE_FROM, i] = origin
            vf[F_LC_DURATION, i] = 3.5
            vf[F_LC_ELAPSED, i] = rng.uniform(0.0, 3.5)
        out.append((vf, vi, count))
    # the ego moved to just behind a traffic car in a lane next to it, faster (the risky cut-in's situation)
    for vf0, vi0, count in list(out[1:]):
        for _ in range(3):
            vf, vi = vf0.copy(), vi0.copy()
            j = int(rng.integers(1, count))
            lane = int(vi[I_LANE, j]) + int(rng.choice([-1, 1]))
            lane = lane if 0 <= lane < n_lanes else int(vi[I_LANE, j]) - (lane - int(vi[I_LANE, j]))
            vi[I_LANE, 0] = vi[I_LANE_FROM, 0] = lane
            vf[F_LC_DURATION, 0] = vf[F_LC_ELAPSED, 0] = 0.0
            vf[F_D, 0] = sim.road.lane_offset[lane]
            gap = rng.uniform(-1.0, 9.0)
            vf[F_S, 0] = (vf[F_S, j] - 0.5 * (vf[F_LENGTH, 0] + vf[F_LENGTH, j]) - gap) % sim.road.ref_length
            vf[F_V, 0] = vf[F_V, j] + rng.uniform(-2.0, 8.0)
            resort(vf, vi, I64(count))
            out.append((vf, vi, count))
    return sim.road, out


def test_states_are_varied_and_sorted(states):
    road, cases = states
    changing = sum(int((vf[F_LC_DURATION, :count] > 0).sum()) for vf, vi, count in cases)
    assert changing >= 20
    for vf, vi, count in cases:
        order, rank = vi[I_ORDER, :count], vi[I_RANK, :count]
        assert sorted(order.tolist()) == list(range(count))
        assert np.all(np.diff(vf[F_S, order]) >= 0.0)  # the s-order kept by the step
        assert np.array_equal(rank[order], np.arange(count))


# ---------------------------------------------------------------- longitudinal models

def test_idm_acceleration_matches_formula():
    rng = np.random.default_rng(0)
    for n in range(4000):
        v = rng.uniform(0.0, 40.0) if n % 10 else 0.0
        v0 = rng.choice([0.0, 0.005, rng.uniform(0.0, 40.0), rng.uniform(5.0, 35.0)])
        gap = rng.choice([NO_LEADER_GAP, 2.0 * NO_LEADER_GAP, rng.uniform(-2.0, 0.02), rng.uniform(0.0, 200.0)])
        v_lead = rng.uniform(0.0, 40.0)
        a, b, T, s0 = rng.uniform(0.5, 3.0), rng.uniform(1.0, 4.0), rng.uniform(0.8, 2.0), rng.uniform(1.0, 4.0)
        got = idm_acceleration(v, v0, gap, v_lead, a, b, T, s0, P.max_brake)
        want = ref_idm(v, v0, gap, v_lead, a, b, T, s0, P.max_brake)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12), (v, v0, gap, v_lead, a, b, T, s0)


def test_idm_hand_values():
    a, b, T, s0 = P.idm_accel, P.idm_comfort_brake, 1.5, P.idm_min_gap
    args = (a, b, T, s0, P.max_brake)
    assert idm_acceleration(0.0, 20.0, NO_LEADER_GAP, 0.0, *args) == pytest.approx(a)  # free start
    assert idm_acceleration(20.0, 20.0, NO_LEADER_GAP, 0.0, *args) == pytest.approx(0.0, abs=1e-12)
    assert idm_acceleration(10.0, 20.0, NO_LEADER_GAP, 0.0, *args) == pytest.approx(a * (1 - 0.5 ** 4))
    assert idm_acceleration(30.0, 10.0, NO_LEADER_GAP, 0.0, *args) == pytest.approx(-b)  # floored free term
    assert idm_acceleration(0.0, 0.0, NO_LEADER_GAP, 0.0, *args) == 0.0  # broken down: stays still
    # standing at the jam gap behind a standing leader: equilibrium
    assert idm_acceleration(0.0, 20.0, s0, 0.0, *args) == pytest.approx(0.0, abs=1e-12)
    assert idm_acceleration(20.0, 20.0, 0.5, 0.0, *args) == -P.max_brake  # overlap: maximal braking


def test_acc_acceleration_matches_formula():
    rng = np.random.default_rng(1)
    for n in range(4000):
        v = rng.uniform(0.0, 40.0) if n % 10 else 0.0
        v_set = rng.uniform(0.0, 40.0)
        gap = rng.choice([NO_LEADER_GAP, rng.uniform(-2.0, 0.02), rng.uniform(0.0, 200.0)])
        v_lead = rng.uniform(0.0, 40.0)
        a, b, b_max = rng.uniform(1.0, 3.0), rng.uniform(2.0, 4.0), rng.uniform(6.0, 10.0)
        k, T, s0 = rng.uniform(0.2, 1.0), rng.uniform(0.8, 2.0), rng.uniform(1.0, 4.0)
        got = acc_acceleration(v, v_set, gap, v_lead, a, b, b_max, k, T, s0)
        want = ref_acc(v, v_set, gap, v_lead, a, b, b_max, k, T, s0)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12), (v, v_set, gap, v_lead)


def test_ballistic_update_matches_formula():
    rng = np.random.default_rng(2)
    for _ in range(2000):
        v, a, dt = rng.uniform(0.0, 40.0), rng.uniform(-10.0, 3.0), 0.02
        v_new, dist = ballistic_update(v, a, dt)
        if v + a * dt >= 0.0:
            assert v_new == pytest.approx(v + a * dt)
            assert dist == pytest.approx(v * dt + 0.5 * a * dt * dt)
        else:  # stops within the step, never reverses
            assert v_new == 0.0
            assert dist == pytest.approx(v * v / (2.0 * -a))
    assert ballistic_update(0.0, -3.0, 0.02) == (0.0, 0.0)


# ---------------------------------------------------------------- neighbours

def test_find_leader_and_follower_match_brute_force(states):
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    wrapped = found = missing = 0
    for vf, vi, count in cases:
        for i in range(count):
            for k in range(len(lane_offset)):
                for kernel, ahead in ((find_leader, True), (find_follower, False)):
                    j, gap, v = kernel(vf, vi, lane_offset, ref_length, I64(count), I64(i), I64(k))
                    rj, rgap, rv = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, k, ahead)
                    assert (j, v) == (rj, rv), (i, k, ahead)
                    assert gap == pytest.approx(rgap, rel=1e-12, abs=1e-9)
                    if j >= 0:
                        found += 1
                        wrapped += (vf[F_S, j] < vf[F_S, i]) if ahead else (vf[F_S, j] > vf[F_S, i])
                    else:
                        missing += 1
    assert found > 1000 and wrapped > 0 and missing > 0  # wrap-around and empty lanes were exercised


def test_leader_in_occupied_lanes_matches_brute_force(states):
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    from_origin = 0
    for vf, vi, count in cases:
        for i in range(count):
            lanes = {int(vi[I_LANE, i])}
            if vf[F_LC_DURATION, i] > 0.0:
                lanes.add(int(vi[I_LANE_FROM, i]))
            best = min((ref_neighbour(vf, vi, lane_offset, ref_length, count, i, k, True) for k in sorted(lanes)),
                       key=lambda r: r[1])
            j, gap, v = leader_in_occupied_lanes(vf, vi, lane_offset, ref_length, I64(count), I64(i))
            assert j == best[0]
            assert gap == pytest.approx(best[1], rel=1e-12, abs=1e-9)
            assert v == best[2]
            if len(lanes) == 2 and j >= 0 and not occupying(vf, vi, count, vi[I_LANE, i])[j]:
                from_origin += 1
    assert from_origin > 0  # some changers' closest leader is only in their origin lane


def test_occupied_lane_leaders_sweep_matches_per_vehicle_search(states):
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    changers = lefts = 0
    for vf, vi, count in cases:
        capacity = vf.shape[1]
        last = np.full(len(lane_offset), 99, np.int64)
        leader, gap = np.full(capacity, 99, np.int64), np.full(capacity, np.nan)
        left, left_gap = np.full(capacity, 99, np.int64), np.full(capacity, np.nan)
        occupied_lane_leaders(vf, vi, lane_offset, ref_length, I64(count), last, leader, gap, left, left_gap)
        for i in range(count):
            j, g, _ = leader_in_occupied_lanes(vf, vi, lane_offset, ref_length, I64(count), I64(i))
            assert (leader[i], gap[i]) == (j, g), i  # bit-identical: the step's results do not change
            j, g, _ = left_leader(vf, vi, lane_offset, ref_length, I64(count), I64(i), vi[I_LANE, i])
            assert (left[i], left_gap[i]) == (j, g), i
            changers += vf[F_LC_DURATION, i] > 0.0
            lefts += j >= 0
    assert changers > 0 and lefts > 100


def test_left_leader_matches_brute_force(states):
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    two_lanes_over = 0
    for vf, vi, count in cases:
        for i in range(count):
            for lane in range(len(lane_offset)):
                got = left_leader(vf, vi, lane_offset, ref_length, I64(count), I64(i), I64(lane))
                want = ref_left_leader(vf, vi, lane_offset, ref_length, count, i, lane)
                assert got[0] == want[0] and got[2] == want[2], (i, lane)
                assert got[1] == pytest.approx(want[1], rel=1e-12, abs=1e-9)
                two_lanes_over += got[0] >= 0 and lane == 0 and not occupying(vf, vi, count, 1)[got[0]]
    assert two_lanes_over > 0  # the nearest leader on the left may be two lanes over


def test_left_leader_of_a_lane_is_the_nearer_of_the_next_lanes_leader_and_its_left_leader(states):
    """lane_change_incentive finds one lane's left leader from the lane left of it (mobil.nearer_leader):
    the same slot, gap and speed as left_leader, bit for bit, on the random states and on a tie (two leaders
    level, one and two lanes over: left_leader keeps the nearer lane's)."""
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    straight = np.zeros_like(lane_offset)  # a tie needs equal lane scales: no curvature term
    tied = []
    for vf, vi, count in cases[:2]:
        vf, vi = vf.copy(), vi.copy()
        vf[F_KAPPA, :count] = 0.0
        vf[F_LC_DURATION, 1:3] = 0.0
        vi[I_LANE, 1], vi[I_LANE, 2] = 1, 2
        vf[F_S, 1] = vf[F_S, 2] = (vf[F_S, 0] + 2.0) % ref_length  # level, just ahead of the ego
        vf[F_LENGTH, 1] = vf[F_LENGTH, 2]
        vi[I_LANE, 0] = 0
        resort(vf, vi, I64(count))
        tied.append((vf, vi, count))
    for vf, vi, count in cases + tied:
        for i in range(count):
            for lane in range(len(lane_offset) - 1):
                want = left_leader(vf, vi, lane_offset, ref_length, I64(count), I64(i), I64(lane))
                got = nearer_leader(*find_leader(vf, vi, lane_offset, ref_length, I64(count), I64(i), I64(lane + 1)),
                                    *left_leader(vf, vi, lane_offset, ref_length, I64(count), I64(i), I64(lane + 1)))
                assert got == want, (i, lane)
    vf, vi, count = tied[0]
    both = [find_leader(vf, vi, straight, ref_length, I64(count), I64(0), I64(k))[1] for k in (1, 2)]
    assert both[0] == both[1] and left_leader(vf, vi, straight, ref_length, I64(count), I64(0), I64(0))[0] == 1


def test_mobil_params_give_the_incentive_of_sim_params(states):
    """The step passes MobilParams (mobil.mobil_params) to the MOBIL kernels instead of SimParams: the same
    incentive bit for bit."""
    road, cases = states
    mp = mobil_params(P)
    for vf, vi, count in cases:
        for i in range(1, count):
            lane = int(vi[I_LANE, i])
            for target in (lane - 1, lane + 1):
                if 0 <= target < len(road.lane_offset):
                    args = (vf, vi, road.lane_offset, road.ref_length)
                    rest = (I64(count), I64(i), I64(target), P.mobil_min_gap, P.mobil_safe_brake)
                    assert lane_change_incentive(*args, mp, *rest) == lane_change_incentive(*args, P, *rest)


def test_european_acceleration_matches_formula():
    rng = np.random.default_rng(8)
    limited = 0
    for _ in range(4000):
        a_own, a_left = rng.uniform(-9.0, 1.5), rng.uniform(-9.0, 1.5)
        v_left = rng.choice([rng.uniform(0.0, 35.0), P.congestion_speed])
        v = v_left + rng.uniform(-3.0, 3.0)
        got = european_acceleration(a_own, a_left, v, v_left, P.congestion_speed, P.idm_comfort_brake)
        want = ref_european(a_own, a_left, v, v_left, P)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
        assert got <= a_own and got >= min(a_own, -P.idm_comfort_brake)  # never more, never harsher than b
        limited += got < a_own
    assert limited > 100


def test_step_acceleration_of_traffic_matches_reference(states):
    """The step's acceleration: ACC for the ego, IDM behind the occupied-lane leader limited by the nearest
    leader on the left (European rule) for traffic."""
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    limited = 0
    for vf, vi, count in cases:
        capacity = vf.shape[1]
        last = np.zeros(len(lane_offset), np.int64)
        leader, gap = np.zeros(capacity, np.int64), np.zeros(capacity)
        left, left_gap = np.zeros(capacity, np.int64), np.zeros(capacity)
        occupied_lane_leaders(vf, vi, lane_offset, ref_length, I64(count), last, leader, gap, left, left_gap)
        out = vf.copy()
        accelerate_all(out, vi, P, I64(count), leader, gap, left, left_gap)
        v_lead = vf[F_V, leader[0]] if leader[0] >= 0 else 0.0
        assert out[F_ACCEL, 0] == pytest.approx(ref_acc(
            vf[F_V, 0], vf[F_V_DESIRED, 0], gap[0], v_lead, P.acc_max_accel, P.acc_comfort_brake, P.acc_max_brake,
            P.acc_speed_gain, P.acc_time_gap, P.acc_min_gap), rel=1e-12, abs=1e-12)
        for i in range(1, count):
            got = out[F_ACCEL, i]
            v_lead = vf[F_V, leader[i]] if leader[i] >= 0 else 0.0
            want = ref_european_idm(vf, vi, P, i, gap[i], v_lead,
                                    ref_left_leader(vf, vi, lane_offset, ref_length, count, i, int(vi[I_LANE, i])))
            assert got == pytest.approx(want, rel=1e-12, abs=1e-12), i
            limited += got < ref_vehicle_idm(vf, vi, P, i, gap[i], v_lead) - 1e-9
    assert limited > 0


def test_neighbours_of_a_lone_vehicle(train_track):
    sim = BatchSim(train_track, 1)
    sim.set_vehicles(0, s=[10.0], lane=[1], v=[20.0])
    vf, vi = sim.state.vehicle_f[0], sim.state.vehicle_i[0]
    r = sim.road
    for kernel in (find_leader, find_follower):
        assert kernel(vf, vi, r.lane_offset, r.ref_length, I64(1), I64(0), I64(1)) == (-1, NO_LEADER_GAP, 0.0)
    leader, gap = np.zeros(vf.shape[1], np.int64), np.zeros(vf.shape[1])
    left, left_gap = np.zeros(vf.shape[1], np.int64), np.zeros(vf.shape[1])
    occupied_lane_leaders(vf, vi, r.lane_offset, r.ref_length, I64(1), np.zeros(3, np.int64), leader, gap, left,
                          left_gap)
    assert (leader[0], gap[0]) == (-1, NO_LEADER_GAP) and (left[0], left_gap[0]) == (-1, NO_LEADER_GAP)
    # two vehicles: each is the other's leader AND follower around the loop
    sim.set_vehicles(0, s=[10.0, 3000.0], lane=[0, 0], v=[20.0, 20.0])
    L = r.ref_length
    j, gap, _ = find_leader(vf, vi, r.lane_offset, L, I64(2), I64(1), I64(0))  # 3000 -> 10 wraps
    assert j == 0 and gap == pytest.approx(L - 2990.0 - 0.5 * (4.5 + P.ego_length))
    j, gap, _ = find_follower(vf, vi, r.lane_offset, L, I64(2), I64(0), I64(0))
    assert j == 1 and gap == pytest.approx(L - 2990.0 - 0.5 * (4.5 + P.ego_length))


# ---------------------------------------------------------------- MOBIL

def test_lane_change_incentive_matches_reimplementation(states):
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    unsafe = finite = 0
    for vf, vi, count in cases:
        for i in range(1, count):
            lane = int(vi[I_LANE, i])
            for target in (lane - 1, lane + 1):
                if not 0 <= target < len(lane_offset):
                    continue
                for min_gap, safe_brake in ((P.mobil_min_gap, P.mobil_safe_brake),
                                            (P.cut_in_min_gap, P.cut_in_safe_brake)):
                    got = lane_change_incentive(vf, vi, lane_offset, ref_length, P, I64(count), I64(i),
                                                I64(target), min_gap, safe_brake)
                    want = ref_incentive(vf, vi, lane_offset, ref_length, P, count, i, target, min_gap, safe_brake)
                    assert got == pytest.approx(want, rel=1e-9, abs=1e-9), (i, target, min_gap)
                    if want == UNSAFE:
                        unsafe += 1
                    else:
                        finite += 1
    assert unsafe > 50 and finite > 50


@pytest.mark.parametrize("cut_in_share,risky,compete", [(0.0, 0.0, 0.0), (0.05, 0.0, 0.0), (1.0, 0.0, 0.0),
                                                         (0.05, 1.0, 0.0), (0.05, 0.3, 1.0)])
def test_decide_lane_change_matches_reimplementation(states, cut_in_share, risky, compete):
    road, cases = states
    p = P._replace(cut_in_share=cut_in_share, risky_cut_in_share=risky, competition_share=compete)
    lane_offset, ref_length = road.lane_offset, road.ref_length
    key = np.uint64(0x1234_5678_9ABC_DEF1)
    decisions = {-1: 0, "left": 0, "right": 0}
    durations = set()
    for step, (vf, vi, count) in enumerate(cases):
        contested = (step % 4) - 1 if compete > 0.0 else -1  # -1, 0, 1, 2 in turn
        for i in range(1, count):
            if vf[F_LC_DURATION, i] > 0.0:  # the caller only asks vehicles that are not changing lanes
                continue
            got = decide_lane_change(vf, vi, lane_offset, ref_length, p, I64(count), I64(i), key, I64(step + 40),
                                     I64(contested))
            want = ref_decide(vf, vi, lane_offset, ref_length, p, count, i, key, step + 40, contested)
            assert got[0] == want[0] and got[1] == pytest.approx(want[1]), (step, i)
            durations.add(got[1])
            if got[0] < 0:
                decisions[-1] += 1
            else:
                decisions["left" if got[0] > vi[I_LANE, i] else "right"] += 1
    assert min(decisions.values()) > 0, decisions  # both directions and "stay" occur
    if cut_in_share == 0.05 and risky == 0.0:
        assert durations == {p.cut_in_duration, p.lane_change_duration}
    if risky == 1.0:
        assert p.risky_cut_in_duration in durations  # risky cut-ins happened in front of the moved egos


def test_mobil_target_lane_matches_reimplementation_for_every_slot(states):
    """The deterministic MOBIL decision (the `mobil` reference policy asks it for the ego, slot 0)."""
    road, cases = states
    lane_offset, ref_length = road.lane_offset, road.ref_length
    p = P._replace(cut_in_share=0.0, risky_cut_in_share=0.0, competition_share=0.0)
    moves = 0
    for vf, vi, count in cases:
        for i in range(count):
            if vf[F_LC_DURATION, i] > 0.0:
                continue
            got = mobil_target_lane(vf, vi, lane_offset, ref_length, p, I64(count), I64(i), p.mobil_min_gap,
                                    p.mobil_safe_brake)
            want, _ = ref_decide(vf, vi, lane_offset, ref_length, p, count, i, np.uint64(1), 0)
            assert got == want, i
            moves += got >= 0
    assert moves > 10


def test_uniform01_matches_pure_python_splitmix64():
    rng = np.random.default_rng(3)
    for _ in range(500):
        key = int(rng.integers(0, 2 ** 63)) * 2 + int(rng.integers(0, 2))
        step, vehicle = int(rng.integers(0, 20_000)), int(rng.integers(0, 300))
        purpose, draw = int(rng.choice([PURPOSE_SPAWN, PURPOSE_CUT_IN])), int(rng.integers(0, 8))
        got = uniform01(np.uint64(key), I64(step), I64(vehicle), I64(purpose), I64(draw))
        assert got == ref_uniform01(key, step, vehicle, purpose, draw)
        assert 0.0 <= got < 1.0


# ---------------------------------------------------------------- road lookups and desired speed

@pytest.mark.parametrize("name", ["train", "eval"])
def test_road_lookups_match_geometry(name, train_track, eval_track):
    track = train_track if name == "train" else eval_track
    a = track.arrays
    sim = BatchSim(track, 1)
    r = sim.road
    rng = np.random.default_rng(4)
    edges = np.concatenate([a.seg_s0, a.zone_s0])
    s_values = np.concatenate([
        rng.uniform(0.0, a.ref_length, 3000), edges, np.nextafter(edges[edges > 0], 0.0),
        [np.nextafter(a.ref_length, 0.0)],
    ])
    for s in s_values:
        assert kappa_at(r.segs, r.cells, r.ref_length, s) == geo.curvature_at(a, s), s
        limit, distance, next_limit = limit_ahead(r.zones, r.cells, r.ref_length, s)
        want_distance, want_next = geo.next_zone_start_distance(a, s)
        assert limit == geo.speed_limit_at(a, s), s
        assert next_limit == want_next, s
        assert distance == pytest.approx(want_distance, rel=0, abs=1e-9), s
        assert distance > 0.0


@pytest.mark.parametrize("track_name", ["train", "eval"])
def test_lookahead_limit_without_a_branch_equals_the_branching_form(track_name):
    """kinematics.limit_with_lookahead takes the root everywhere and keeps the smaller value; the obvious form
    looks ahead only where the next zone is slower. Equal bit for bit on a 5 cm grid and at every zone start
    and its neighbouring doubles (where a branch would flip)."""
    from hwysim.kinematics import ZONE_MARGIN_M, limit_with_lookahead
    from hwysim.road import road_tables
    from hwysim.track import load_track

    r = road_tables(load_track(track_name).arrays)
    brake = P.zone_lookahead_brake

    def branching(s):
        limit, distance, limit_next = limit_ahead(r.zones, r.cells, r.ref_length, s)
        if limit_next < limit:
            planned = distance - ZONE_MARGIN_M if distance > ZONE_MARGIN_M else 0.0
            allowed = math.sqrt(limit_next * limit_next + 2.0 * brake * planned)
            if allowed < limit:
                return allowed
        return limit

    edges = [z - ZONE_MARGIN_M for z in r.zones[:, 0]] + list(r.zones[:, 0])
    s_values = list(np.arange(0.0, r.ref_length, 0.05))
    s_values += [np.nextafter(e, side) for e in edges for side in (-np.inf, np.inf)] + edges
    s_values = [s for s in s_values if 0.0 <= s < r.ref_length]
    lowered = 0
    for s in s_values:
        got = limit_with_lookahead(r.zones, r.cells, r.ref_length, brake, s)
        assert got == branching(s), s
        lowered += got < limit_ahead(r.zones, r.cells, r.ref_length, s)[0]
    assert lowered > 100  # the look-ahead is exercised


@pytest.mark.parametrize("track_name", ["train", "eval"])
@pytest.mark.parametrize("brake", [P.zone_lookahead_brake, 0.3, 3.0])
def test_plain_cells_hold_what_the_searches_give(track_name, brake):
    """Where kinematics.plain_cells marks a cell, the step reads the curvature and the limit from the cell's
    segment and zone: they must be kappa_at's and limit_with_lookahead's (that brake) at the cell's start,
    middle and last double, bit for bit; the cells around a zone start or a segment joint are not plain."""
    from hwysim.kinematics import limit_with_lookahead, plain_cells
    from hwysim.road import CELL_PLAIN, road_tables
    from hwysim.track import load_track

    arrays = load_track(track_name).arrays
    r = road_tables(arrays, plain_cells(arrays, brake))
    plain = np.flatnonzero(r.cells[:, CELL_PLAIN])
    assert 0.5 * r.cells.shape[0] < plain.size < r.cells.shape[0]
    for c in plain:
        segment, zone = r.cells[c, 0], r.cells[c, 1]
        for s in (float(c), c + 0.5, np.nextafter(c + 1.0, 0.0)):
            if s >= r.ref_length:
                continue
            assert kappa_at(r.segs, r.cells, r.ref_length, s) == r.segs[segment, 1], (c, s)
            assert limit_with_lookahead(r.zones, r.cells, r.ref_length, brake, s) == r.zones[zone, 1], (c, s)
    straddled = [int(start) for start in list(r.zones[1:, 0]) + list(r.segs[1:, 0]) if start != int(start)]
    assert straddled and not r.cells[straddled, CELL_PLAIN].any()  # a cell holding a zone start or a joint
    assert (plain_cells(arrays, 0.3) <= plain_cells(arrays, 3.0)).all()  # a softer brake looks farther ahead


@pytest.mark.parametrize("track_name", ["train", "eval"])
@pytest.mark.parametrize("brake", [P.zone_lookahead_brake, 0.3])
def test_plain_cells_leave_the_simulation_bit_for_bit(track_name, brake):
    """The simulator with its plain cells and the same simulator searching every cell (no plain column):
    the same state after 600 steps of dense traffic with lane changes, bit for bit."""
    from hwysim.road import CELL_PLAIN, road_tables
    from hwysim.track import load_track

    track = load_track(track_name)
    sims = [BatchSim(track, 4, max_density_per_km=35.0, params=P._replace(zone_lookahead_brake=brake))
            for _ in range(2)]
    sims[1].road = road_tables(track.arrays)  # no cell plain
    assert sims[0].road.cells[:, CELL_PLAIN].any() and not sims[1].road.cells[:, CELL_PLAIN].any()
    for sim in sims:
        sim.reset(np.arange(4), np.array([10.0, 20.0, 30.0, 35.0]), seed=5)
        for _ in range(6):
            sim.step(n_substeps=100)
    for a, b in zip(sims[0].state, sims[1].state):
        np.testing.assert_array_equal(a, b)
    assert sims[0].vehicles.v[:, 1:].std() > 1.0  # the traffic moved at varied speeds


def test_desired_speed_is_factor_times_limit_with_lookahead(train_track):
    """Traffic v_desired = factor x min(limit, sqrt(next_limit^2 + 2 b max(d - 20 m, 0))) where the next zone
    is slower (the lower limit is planned for 20 m before the zone start)."""
    a = train_track.arrays
    sim = BatchSim(train_track, 2)
    sim.reset(np.arange(2), 35.0, seed=3)
    sim.step()
    veh = sim.vehicles
    looked_ahead = 0
    for e in range(2):
        for i in range(1, sim.episodes.count[e]):
            s = veh.s[e, i]
            limit = train_track.speed_limit_mps(s)
            starts = list(a.zone_s0) + [a.ref_length]
            z = int(np.searchsorted(a.zone_s0, s, side="right") - 1)
            distance = starts[z + 1] - s
            next_limit = a.zone_limit[(z + 1) % len(a.zone_limit)]
            allowed = limit
            if next_limit < limit:
                planned = max(distance - 20.0, 0.0)
                allowed = min(limit, math.sqrt(next_limit ** 2 + 2.0 * P.zone_lookahead_brake * planned))
            looked_ahead += allowed < limit
            assert veh.v_desired[e, i] == pytest.approx(veh.speed_factor[e, i] * allowed, rel=1e-12)
        assert veh.v_desired[e, 0] == sim.ego.cmd_speed[e]  # the ego's is its ACC set speed
    assert looked_ahead > 0


# ---------------------------------------------------------------- collisions

def test_detect_collisions_matches_brute_force(train_track):
    """Dense random footprints around the lap line (wrap-around, a curve and a straight): the collided flags
    are the vehicles of every overlapping traffic pair, and the ego's partner is one it overlaps."""
    rng = np.random.default_rng(6)
    sim = BatchSim(train_track, 1)
    vf, vi = sim.state.vehicle_f[0], sim.state.vehicle_i[0]
    L = sim.road.ref_length
    hits = 0
    for trial in range(30):
        n = 40
        sim.set_vehicles(0, s=rng.uniform(-120.0, 120.0, n), lane=rng.integers(0, 3, n), v=np.full(n, 20.0),
                         length=rng.uniform(3.8, 12.0, n), width=rng.uniform(1.7, 2.5, n))
        vf[F_D, :n] += rng.uniform(-1.6, 1.6, n)
        other, kind, new_traffic = detect_collisions(vf, vi, L, I64(n), P.lane_change_cooldown - P.cut_in_fault_time,
                                                     P.lane_change_cooldown)
        overlapping = set()
        ego_partners = set()
        for i in range(n):
            for j in range(i + 1, n):
                if abs(vf[F_D, i] - vf[F_D, j]) >= 0.5 * (vf[F_WIDTH, i] + vf[F_WIDTH, j]):
                    continue
                ds = (vf[F_S, j] - vf[F_S, i]) % L
                behind = i
                if ds > 0.5 * L:
                    ds, behind = L - ds, j
                scale = 1.0 - vf[F_KAPPA, behind] * 0.5 * (vf[F_D, i] + vf[F_D, j])
                if ds * scale < 0.5 * (vf[F_LENGTH, i] + vf[F_LENGTH, j]):
                    if i == 0:
                        ego_partners.add(j)
                    else:
                        overlapping.update((i, j))
        assert set(np.nonzero(vi[I_COLLIDED, :n])[0].tolist()) == overlapping
        assert (other >= 0) == bool(ego_partners) and (other < 0 or other in ego_partners)
        assert (new_traffic > 0) == bool(overlapping)
        hits += len(overlapping) > 0
    assert hits > 5


def test_road_pose_matches_geometry(train_track, eval_track):
    """road.road_pose (plain arrays, centre form on arcs) equals geometry.frenet_to_world on random points."""
    from hwysim.geometry import frenet_to_world
    from hwysim.road import road_pose, road_tables

    rng = np.random.default_rng(7)
    for track in (train_track, eval_track):
        a = track.arrays
        r = road_tables(a)
        for s, d in zip(rng.uniform(0.0, a.ref_length, 400), rng.uniform(-2.0, 9.5, 400)):
            x, y, h = road_pose(r.segs, r.cells, r.ref_length, s, d)
            gx, gy, gh = frenet_to_world(a, s, d)
            assert (x, y) == pytest.approx((gx, gy), abs=1e-7)
            assert math.remainder(h - gh, 2.0 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_collision_kind_of_a_recent_cut_in(train_track):
    """The ego runs into a car ahead in its lane: a cut-in if that car began moving into the lane less than
    cut_in_fault_time ago (its lane-change cooldown says when), else the ego's rear-end."""
    from hwysim.collisions import ego_collision_kind
    from hwysim.state import COLLISION_CUT_IN, COLLISION_EGO_REAR_END, F_LC_COOLDOWN

    sim = BatchSim(train_track, 1)
    sim.set_vehicles(0, s=[100.0, 104.0], lane=[1, 1], v=[20.0, 10.0])
    vf, vi = sim.state.vehicle_f[0], sim.state.vehicle_i[0]
    full = P.lane_change_cooldown
    recent = full - P.cut_in_fault_time
    for cooldown, kind in ((full - 0.5, COLLISION_CUT_IN), (recent + 0.01, COLLISION_CUT_IN),
                           (recent - 0.01, COLLISION_EGO_REAR_END), (0.0, COLLISION_EGO_REAR_END),
                           (1.0e9, COLLISION_EGO_REAR_END)):  # a test's "never change" cooldown is no cut-in
        vf[F_LC_COOLDOWN, 1] = cooldown
        assert ego_collision_kind(vf, vi, sim.road.ref_length, I64(1), recent, full) == kind, cooldown


def test_the_staggered_deciders_are_every_slot_whose_turn_it_is():
    """step_env visits range(first_decider(step, d), count, d): exactly the traffic slots i >= 1 with
    (step + i) % d == 0, in ascending order, for every step and period."""
    from hwysim.step import first_decider

    for d in (1, 2, 3, 7, 25, 50):
        for step in range(0, 3 * d + 5):
            for count in (1, 2, d, d + 1, 3 * d + 2):
                want = [i for i in range(1, count) if (step + i) % d == 0]
                assert list(range(first_decider(step, d), count, d)) == want, (d, step, count)


def test_new_params_rebuild_what_derives_from_them(train_track):
    """BatchSim.params replaced: the road's plain cells follow the new zone_lookahead_brake and decision_steps
    the new decision_period, so the simulator steps as one built with those params, bit for bit."""
    from hwysim.kinematics import plain_cells
    from hwysim.road import CELL_PLAIN

    new = P._replace(zone_lookahead_brake=0.3, decision_period=0.3)
    built, changed = BatchSim(train_track, 3, params=new), BatchSim(train_track, 3)
    changed.params = new
    np.testing.assert_array_equal(changed.road.cells[:, CELL_PLAIN], plain_cells(train_track.arrays, 0.3))
    assert changed.decision_steps == built.decision_steps == 15
    for sim in (built, changed):
        sim.reset(np.arange(3), np.array([15.0, 25.0, 35.0]), seed=2)
        sim.step(n_substeps=400)
    for a, b in zip(built.state, changed.state):
        np.testing.assert_array_equal(a, b)
