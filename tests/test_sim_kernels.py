"""Simulator kernels vs slow, obvious pure-Python references on random inputs and random states.

Covered: IDM / ACC / ballistic update (formulas written out), leader / follower search (brute force over
all vehicles), MOBIL incentive and decision (a Python re-implementation on top of the brute-force
neighbours), the counter-based random stream (pure-Python splitmix64), the road lookups of hwysim.road
(vs hwysim.geometry), the zone look-ahead of the desired speed, the s-order and the collision detector
(brute force over all pairs). Frenet <-> world is covered by tests/test_geometry.py.
"""

import math

import numpy as np
import pytest

from hwysim import geometry as geo
from hwysim.collisions import detect_collisions
from hwysim.idm import NO_LEADER_GAP, acc_acceleration, ballistic_update, idm_acceleration
from hwysim.mobil import UNSAFE, decide_lane_change, lane_change_incentive
from hwysim.neighbors import find_follower, find_leader, leader_in_occupied_lanes, occupied_lane_leaders
from hwysim.params import SimParams
from hwysim.rng import PURPOSE_CUT_IN, PURPOSE_SPAWN, uniform01
from hwysim.road import kappa_at, limit_ahead
from hwysim.sim import BatchSim
from hwysim.state import (
    BEHAVIOUR_EGO, F_D, F_KAPPA, F_LC_DURATION, F_LC_ELAPSED, F_LENGTH, F_S, F_TIME_GAP, F_V,
    F_V_DESIRED, F_WIDTH, I_BEHAVIOUR, I_COLLIDED, I_LANE, I_LANE_FROM, I_ORDER, I_RANK,
)

P = SimParams()
I64 = np.int64


# ---------------------------------------------------------------- pure-Python references

def ref_idm(v, v0, gap, v_lead, a, b, T, s0, b_max):
    """IDM (Treiber) with delta = 4 below v0; above v0 braking grows linearly to -b at 5 % over;
    v0 < 0.01 = stand still; clip [-b_max, a]."""
    if v0 < 0.01:
        free = -b if v > 0.0 else 0.0
    elif v <= v0:
        free = a * (1.0 - (v / v0) ** 4)
    else:
        free = -b * min(1.0, (v / v0 - 1.0) / 0.05)
    interaction = 0.0
    if gap < NO_LEADER_GAP:
        s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b)))
        interaction = -a * (s_star / max(gap, 0.01)) ** 2
    return min(max(free + interaction, -b_max), a)


def ref_acc(v, v_set, gap, v_lead, a_max, b, b_max, k, T, s0):
    """ACC: min(speed tracking k (v_set - v) clipped to [-b, a_max], IDM gap term a_max (1 - (s*/s)^2))."""
    accel = min(max(k * (v_set - v), -b), a_max)
    if gap < NO_LEADER_GAP:
        s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a_max * b)))
        accel = min(accel, a_max * (1.0 - (s_star / max(gap, 0.01)) ** 2))
    accel = max(accel, -b_max)
    if v <= 0.0 and accel < 0.0:
        accel = 0.0
    return accel


def occupying(vf, vi, count, k):
    """(count,) bool: the vehicle is (partly) in lane k (a lane changer occupies both its lanes)."""
    return (vi[I_LANE, :count] == k) | ((vf[F_LC_DURATION, :count] > 0.0) & (vi[I_LANE_FROM, :count] == k))


def ref_neighbour(vf, vi, lane_offset, ref_length, count, i, k, ahead):
    """Nearest vehicle ahead (or behind) of i occupying lane k, by brute force over all vehicles.

    Distance along the reference line with wrap-around of the loop, in [0, L); equal s is "ahead" for the
    larger slot (the tie order of the simulator). Gap = distance * (1 - kappa_i * offset_k) - half lengths.
    """
    occ = occupying(vf, vi, count, k)
    occ[i] = False
    if not occ.any():
        return -1, NO_LEADER_GAP, 0.0
    s = vf[F_S, :count]
    slots = np.arange(count)
    ds = (s - s[i]) if ahead else (s[i] - s)
    ds = np.where(ds < 0.0, ds + ref_length, ds)
    tie_behind = (slots < i) if ahead else (slots > i)
    ds = np.where((ds == 0.0) & tie_behind, ref_length, ds)
    candidates = np.nonzero(occ)[0]
    j = int(candidates[np.argmin(ds[candidates])])
    gap = ds[j] * (1.0 - vf[F_KAPPA, i] * lane_offset[k]) - 0.5 * (vf[F_LENGTH, i] + vf[F_LENGTH, j])
    return j, gap, vf[F_V, j]


def ref_vehicle_idm(vf, vi, p, j, gap, v_lead):
    T = p.acc_time_gap if vi[I_BEHAVIOUR, j] == BEHAVIOUR_EGO else vf[F_TIME_GAP, j]
    return ref_idm(vf[F_V, j], vf[F_V_DESIRED, j], gap, v_lead, p.idm_accel, p.idm_comfort_brake, T,
                   p.idm_min_gap, p.max_brake)


def ref_gap(vf, lane_offset, ref_length, follower, leader, k):
    ds = vf[F_S, leader] - vf[F_S, follower]
    if ds < 0.0:
        ds += ref_length
    return ds * (1.0 - vf[F_KAPPA, follower] * lane_offset[k]) - 0.5 * (vf[F_LENGTH, follower] + vf[F_LENGTH, leader])


def ref_incentive(vf, vi, lane_offset, ref_length, p, count, i, target, min_gap, safe_brake):
    """MOBIL: own gain + politeness x (gains of the new and the old follower); UNSAFE if a gap or a brake fails."""
    current = vi[I_LANE, i]
    nl, gap_front, v_front = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, target, True)
    nf, gap_rear, _ = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, target, False)
    if gap_front < min_gap or gap_rear < min_gap:
        return UNSAFE
    own_new = ref_vehicle_idm(vf, vi, p, i, gap_front, v_front)
    if own_new < -safe_brake:
        return UNSAFE
    ol, gap_old, v_old = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, current, True)
    own_old = ref_vehicle_idm(vf, vi, p, i, gap_old, v_old)
    new_follower_gain = 0.0
    if nf >= 0:
        after = ref_vehicle_idm(vf, vi, p, nf, gap_rear, vf[F_V, i])
        if after < -safe_brake:
            return UNSAFE
        if nl >= 0 and nl != nf:
            before = ref_vehicle_idm(vf, vi, p, nf, ref_gap(vf, lane_offset, ref_length, nf, nl, target), v_front)
        else:
            before = ref_vehicle_idm(vf, vi, p, nf, NO_LEADER_GAP, 0.0)
        new_follower_gain = after - before
    old_follower_gain = 0.0
    of, gap_behind, _ = ref_neighbour(vf, vi, lane_offset, ref_length, count, i, current, False)
    if of >= 0:
        before = ref_vehicle_idm(vf, vi, p, of, gap_behind, vf[F_V, i])
        if ol >= 0 and ol != of:
            after = ref_vehicle_idm(vf, vi, p, of, ref_gap(vf, lane_offset, ref_length, of, ol, current), v_old)
        else:
            after = ref_vehicle_idm(vf, vi, p, of, NO_LEADER_GAP, 0.0)
        old_follower_gain = after - before
    return own_new - own_old + p.mobil_politeness * (new_follower_gain + old_follower_gain)


MASK64 = (1 << 64) - 1


def ref_splitmix64(x):
    z = (x + 0x9E3779B97F4A7C15) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def ref_uniform01(key, step, vehicle, purpose, draw):
    counter = (step << 28) | (vehicle << 12) | (purpose << 8) | draw
    return (ref_splitmix64(int(key) ^ ref_splitmix64(counter)) >> 11) / 2.0 ** 53


def ref_decide(vf, vi, lane_offset, ref_length, p, count, i, key, step):
    abrupt = ref_uniform01(key, step, i, int(PURPOSE_CUT_IN), 0) < p.cut_in_share
    min_gap = p.cut_in_min_gap if abrupt else p.mobil_min_gap
    safe_brake = p.cut_in_safe_brake if abrupt else p.mobil_safe_brake
    current = int(vi[I_LANE, i])
    best, best_margin = -1, 0.0
    candidates = [(current + 1, p.mobil_threshold + p.mobil_keep_right_bias),  # left first
                  (current - 1, p.mobil_threshold - p.mobil_keep_right_bias)]
    for target, threshold in candidates:
        if 0 <= target < len(lane_offset):
            incentive = ref_incentive(vf, vi, lane_offset, ref_length, p, count, i, target, min_gap, safe_brake)
            margin = incentive - threshold
            if margin > best_margin:
                best, best_margin = target, margin
    return best, (p.cut_in_duration if abrupt else p.lane_change_duration)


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
    changers = 0
    for vf, vi, count in cases:
        capacity = vf.shape[1]
        last = np.full(len(lane_offset), 99, np.int64)
        leader, gap = np.full(capacity, 99, np.int64), np.full(capacity, np.nan)
        occupied_lane_leaders(vf, vi, lane_offset, ref_length, I64(count), last, leader, gap)
        for i in range(count):
            j, g, _ = leader_in_occupied_lanes(vf, vi, lane_offset, ref_length, I64(count), I64(i))
            assert (leader[i], gap[i]) == (j, g), i  # bit-identical: the step's results do not change
            changers += vf[F_LC_DURATION, i] > 0.0
    assert changers > 0


def test_neighbours_of_a_lone_vehicle(train_track):
    sim = BatchSim(train_track, 1)
    sim.set_vehicles(0, s=[10.0], lane=[1], v=[20.0])
    vf, vi = sim.state.vehicle_f[0], sim.state.vehicle_i[0]
    r = sim.road
    for kernel in (find_leader, find_follower):
        assert kernel(vf, vi, r.lane_offset, r.ref_length, I64(1), I64(0), I64(1)) == (-1, NO_LEADER_GAP, 0.0)
    leader, gap = np.zeros(vf.shape[1], np.int64), np.zeros(vf.shape[1])
    occupied_lane_leaders(vf, vi, r.lane_offset, r.ref_length, I64(1), np.zeros(3, np.int64), leader, gap)
    assert (leader[0], gap[0]) == (-1, NO_LEADER_GAP)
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


@pytest.mark.parametrize("cut_in_share", [0.0, 0.05, 1.0])
def test_decide_lane_change_matches_reimplementation(states, cut_in_share):
    road, cases = states
    p = P._replace(cut_in_share=cut_in_share)
    lane_offset, ref_length = road.lane_offset, road.ref_length
    key = np.uint64(0x1234_5678_9ABC_DEF1)
    decisions = {-1: 0, "left": 0, "right": 0}
    durations = set()
    for step, (vf, vi, count) in enumerate(cases):
        for i in range(1, count):
            if vf[F_LC_DURATION, i] > 0.0:  # the caller only asks vehicles that are not changing lanes
                continue
            got = decide_lane_change(vf, vi, lane_offset, ref_length, p, I64(count), I64(i), key, I64(step + 40))
            want = ref_decide(vf, vi, lane_offset, ref_length, p, count, i, key, step + 40)
            assert got[0] == want[0] and got[1] == pytest.approx(want[1]), (step, i)
            durations.add(got[1])
            if got[0] < 0:
                decisions[-1] += 1
            else:
                decisions["left" if got[0] > vi[I_LANE, i] else "right"] += 1
    assert min(decisions.values()) > 0, decisions  # both directions and "stay" occur
    if cut_in_share == 0.05:
        assert durations == {p.cut_in_duration, p.lane_change_duration}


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
        other, kind, new_traffic = detect_collisions(vf, vi, L, I64(n))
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
