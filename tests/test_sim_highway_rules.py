"""European highway rules, congestion and risk on scripted scenes (train track; set_vehicles, slot 0 = the ego).

- no passing on the right above the congestion speed (60 km/h); lanes independent in a queue below it;
- asymmetric MOBIL: a slow car does not move left to let a faster one pass on its right;
- an unavoidable risky cut-in ends in a `cut_in` collision (not the ego's fault); a wider one is avoided;
- a vehicle entering the ego's target lane interrupts its lane change (Interrupted, then Failed);
- at 35 veh/km a breakdown makes a queue (speeds near 0).
"""

import numpy as np
import pytest

from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, COLLISION_CUT_IN, DONE_COLLISION, EGO_FAULT_KINDS, TA_FAILED, TA_INTERRUPTED,
    TA_START_MOVEMENT, TA_SUCCESS,
)

QUIET = SimParams(cut_in_share=0.0, risky_cut_in_share=0.0, competition_share=0.0, incident_share=0.0)
NEVER = 1.0e9  # [s] a lane-change cooldown that never runs out in a test
LIMIT_80 = 80.0 / 3.6  # [m/s] the train track's limit on its first straight (s = 0 .. 700 m)


def relative_s(sim, e, i, j):
    """Reference distance [m] from j up to i (positive: i ahead), wrapped into (-L/2, L/2]."""
    L = sim.road.ref_length
    return (sim.vehicles.s[e, i] - sim.vehicles.s[e, j] + 0.5 * L) % L - 0.5 * L


def parked_ego_scene(sim, s, lane, v, speed_factor):
    """Traffic slots 1.. as given; the ego parked far away in lane 2 (set speed 0)."""
    sim.set_vehicles(0, s=[2000.0] + list(s), lane=[2] + list(lane), v=[0.0] + list(v),
                     speed_factor=[1.0] + list(speed_factor), ego_set_speed=0.0)


# ---------------------------------------------------------------- no passing on the right

def test_no_passing_on_the_right_at_100_kmh(train_track):
    """A car at 100 km/h in the right lane behind a slower one (90 km/h) in the left lane stays behind it."""
    sim = BatchSim(train_track, 1, params=QUIET)
    parked_ego_scene(sim, s=[50.0, 90.0], lane=[0, 1], v=[100 / 3.6, 90 / 3.6],
                     speed_factor=[100 / 3.6 / LIMIT_80, 90 / 3.6 / LIMIT_80])
    sim.vehicles.lc_cooldown[0, 1:3] = NEVER
    ahead = []
    for _ in range(750):  # 15 s; without the rule it would gain 42 m and be past
        sim.step()
        ahead.append(relative_s(sim, 0, 1, 2))
    ahead = np.array(ahead)
    assert ahead.max() < 0.0  # never got level with the slower car on its left
    v_fast, v_slow = sim.vehicles.v[0, 1], sim.vehicles.v[0, 2]
    assert v_slow > 60 / 3.6 and v_fast <= v_slow + 0.05  # holds the left car's speed, above 60 km/h
    assert sim.vehicles.accel[0, 1:3].min() >= -QUIET.idm_comfort_brake - 1e-9  # by comfortable braking


def test_lanes_move_independently_in_a_queue_at_20_kmh(train_track):
    """Below the congestion speed the right lane flows on past a left-lane queue at 20 km/h."""
    sim = BatchSim(train_track, 1, params=QUIET)
    queue_s = [100.0 + 12.0 * k for k in range(5)]
    v_queue, v_right = 20 / 3.6, 40 / 3.6
    parked_ego_scene(sim, s=[60.0] + queue_s, lane=[0] + [1] * 5, v=[v_right] + [v_queue] * 5,
                     speed_factor=[v_right / LIMIT_80] + [v_queue / LIMIT_80] * 5)
    sim.vehicles.lc_cooldown[0, 1:] = NEVER
    for _ in range(1000):  # 20 s
        sim.step()
    assert sim.vehicles.v[0, 1] == pytest.approx(v_right, abs=0.05)  # not held back by the queue
    assert relative_s(sim, 0, 1, 6) > 20.0  # passed the whole queue on its right
    assert np.all(sim.vehicles.v[0, 2:7] < v_queue + 0.05)


@pytest.mark.parametrize("follower", ["traffic", "ego"])
def test_a_slow_car_does_not_move_left_to_let_a_faster_one_pass(train_track, follower):
    """Slow car in the right lane, a faster car (or the lane-keeping ego) close behind it. Even with politeness
    1 (symmetric MOBIL would move the slow car left for its follower's gain) it keeps right; a faster
    traffic car overtakes it on the left."""
    params = QUIET._replace(mobil_politeness=1.0)
    sim = BatchSim(train_track, 1, params=params)
    v_slow = 0.8 * LIMIT_80
    if follower == "traffic":
        parked_ego_scene(sim, s=[100.0, 60.0], lane=[0, 0], v=[v_slow, 1.1 * LIMIT_80], speed_factor=[0.8, 1.1])
        slow, fast = 1, 2
    else:
        sim.set_vehicles(0, s=[60.0, 100.0], lane=[0, 0], v=[22.0, v_slow], speed_factor=[1.0, 0.8],
                         ego_set_speed=22.0)
        slow, fast = 1, 0
    lanes, sides = [], []
    for _ in range(1250):  # 25 s
        before = relative_s(sim, 0, fast, slow)
        sim.step(np.array([CMD_KEEP]))
        lanes.append(sim.vehicles.lane[0, slow])
        if before < 0.0 <= relative_s(sim, 0, fast, slow):
            sides.append(sim.vehicles.d[0, fast] - sim.vehicles.d[0, slow])
    assert np.all(np.array(lanes) == 0)  # the slow car never left the right lane
    if follower == "traffic":
        assert len(sides) == 1 and sides[0] > 0.5 * 3.75  # one pass, on the left
    else:
        assert sides == [] and relative_s(sim, 0, fast, slow) < 0.0  # the ego stays behind it
    assert not sim.episodes.done[0]


# ---------------------------------------------------------------- risk for the ego

def cut_in_scene(train_track, gap_at_decision, v_ego=28.0):
    """Ego in lane 1 at v_ego (28 m/s); a car in lane 0 ahead of it at 18 m/s behind a slower car (12 m/s, 60 m ahead);
    it decides at step 24 (slot 1) and, with risky_cut_in_share = 1, cuts in front of the ego at about
    `gap_at_decision` [m] bumper gap, closing at about v_ego - 18 m/s."""
    params = QUIET._replace(risky_cut_in_share=1.0)
    sim = BatchSim(train_track, 1, params=params)
    v_car = 18.0
    half = 0.5 * (params.ego_length + 4.5)
    lead_time = 24 * params.dt
    s_car = 200.0
    s_ego = s_car - half - gap_at_decision - (v_ego - v_car) * lead_time
    sim.set_vehicles(0, s=[s_ego, s_car, s_car + 64.5], lane=[1, 0, 0], v=[v_ego, v_car, 12.0],
                     speed_factor=[1.0, v_car / LIMIT_80, 12.0 / LIMIT_80], ego_set_speed=v_ego)
    sim.vehicles.lc_cooldown[0, 2] = NEVER
    return sim


def test_an_unavoidable_cut_in_is_a_cut_in_collision_not_the_egos_fault(train_track):
    sim = cut_in_scene(train_track, gap_at_decision=2.0)  # closing at 10 m/s needs 6.25 m at 8 m/s2
    braked = []
    for _ in range(300):
        sim.step(np.array([CMD_KEEP]))
        braked.append(sim.vehicles.accel[0, 0])
        if sim.episodes.done[0]:
            break
    assert sim.episodes.done_reason[0] == DONE_COLLISION
    assert sim.episodes.collision_with[0] == 1 and sim.episodes.collision_kind[0] == COLLISION_CUT_IN
    assert int(COLLISION_CUT_IN) not in EGO_FAULT_KINDS
    assert min(braked) == -sim.params.acc_max_brake  # the ego braked as hard as it can
    assert sim.vehicles.lc_duration[0, 1] == sim.params.risky_cut_in_duration  # a late, fast lateral move
    assert sim.episodes.traffic_collisions[0] == 0


def test_a_risky_cut_in_with_room_to_brake_is_avoided(train_track):
    sim = cut_in_scene(train_track, gap_at_decision=6.0, v_ego=24.0)  # closing at 6 m/s
    for _ in range(500):
        sim.step(np.array([CMD_KEEP]))
    assert not sim.episodes.done[0]
    assert sim.vehicles.lane[0, 1] == 1  # it did cut in, in front of the ego
    assert relative_s(sim, 0, 1, 0) > 0.0


@pytest.mark.parametrize("competition_share", [0.0, 1.0])
def test_a_vehicle_entering_the_target_lane_interrupts_the_egos_change(train_track, competition_share):
    """Ego in lane 0 asks for lane 1; a car alongside in lane 2 (no keep-right bias, so MOBIL alone keeps it
    there) takes lane 1 while the ego signals: Interrupted, then Failed; without competition: Success."""
    params = QUIET._replace(competition_share=competition_share, mobil_keep_right_bias=0.0)
    sim = BatchSim(train_track, 1, params=params)
    sim.set_vehicles(0, s=[100.0, 104.0], lane=[0, 2], v=[20.0, 20.0], speed_factor=[1.0, 20.0 / LIMIT_80])
    states, car_lanes = [], []
    for t in range(400):
        sim.step(np.array([CMD_LEFT if t == 0 else CMD_KEEP]))
        states.append(int(sim.ego.ta_state[0]))
        car_lanes.append(int(sim.vehicles.lane[0, 1]))
    states = np.array(states)
    if competition_share == 0.0:
        assert TA_SUCCESS in states and TA_INTERRUPTED not in states
        assert sim.vehicles.lane[0, 0] == 1 and set(car_lanes) == {2}
        return
    assert TA_START_MOVEMENT not in states and TA_SUCCESS not in states
    first_interrupted = int(np.argmax(states == TA_INTERRUPTED))
    assert states[first_interrupted] == TA_INTERRUPTED
    assert TA_FAILED in states[first_interrupted:]
    assert car_lanes[first_interrupted] == 1  # the car was moving into the ego's target lane
    assert sim.vehicles.lane[0, 0] == 0 and not sim.episodes.done[0]


# ---------------------------------------------------------------- congestion

def test_a_breakdown_at_35_veh_per_km_makes_a_queue(train_track):
    """Every episode with an early incident: within 60 s traffic stands behind the broken-down car (speeds
    near 0), traffic in the zone behind it drives below 20 km/h, and traffic never collides with traffic."""
    params = SimParams(incident_share=1.0, incident_start_max=10.0)
    n = 6
    sim = BatchSim(train_track, n, params=params)
    sim.reset(np.arange(n), 35.0, seed=4)
    slots = sim.episodes.incident_slot.copy()
    assert np.all(slots > 0) and np.all(sim.episodes.incident_end - sim.episodes.incident_start >= 60.0)
    standing = np.zeros(n, int)
    slow = np.zeros(n, int)
    for _ in range(60):  # 60 s, the ego keeps its lane
        sim.step(np.full(n, CMD_KEEP), n_substeps=50)
        for e in range(n):
            v = sim.vehicles.v[e, 1:sim.episodes.count[e]].copy()
            v[slots[e] - 1] = np.inf  # the broken-down car itself
            standing[e] = max(standing[e], int(np.sum(v < 1.0)))
            slow[e] = max(slow[e], int(np.sum(v < 20 / 3.6)))
    assert np.all(sim.vehicles.v[np.arange(n), slots] == 0.0)
    assert np.all(standing >= 1) and standing.sum() >= 2 * n, standing  # queues behind it
    assert np.all(slow >= 4), slow
    assert np.all(sim.episodes.traffic_collisions == 0)
