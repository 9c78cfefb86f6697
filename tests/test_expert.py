"""The rule-based expert (docs/concepts/expert.md, expert.rule_based) on scripted scenarios and in closed loop.

Scenarios sit on the southern straight of the train track (s 0..750, lane 0 rightmost, 80 km/h zone from
s = 0 to 700) with cut-ins off. Every "keep" case has a twin that differs in one quantity and requests the
change, so that the keep is due to the rule under test and not to something else in the scene.
"""

import numpy as np
import pytest

from expert.rule_based import ExpertParams, ExpertPolicy
from hwysim import geometry
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, Sink, run_episodes
from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, CMD_RIGHT, COLLISION_NONE, DONE_COLLISION, EGO_FAULT_KINDS, EV_LC_REQUESTED, EV_LC_SUCCESS,
    TA_INSTANTIATED, TA_NONE,
)

NO_CUT_INS = SimParams(cut_in_share=0.0)
S0 = 200.0  # [m] ego position on the straight
LIMIT = 80 / 3.6  # [m/s] limit there
HALF = 0.5 * (4.7 + 4.5)  # [m] half the sum of the ego's and a car's length: centre distance - bumper gap


def scenes(track, rows):
    """One env per row; row = (s, lane, v) arrays with the ego first. Returns the BatchSim."""
    sim = BatchSim(track, len(rows), params=NO_CUT_INS)
    for e, (s, lane, v) in enumerate(rows):
        sim.set_vehicles(e, s=s, lane=lane, v=v)
    return sim


def decide(track, rows, params=None):
    """Commands and set speeds of a fresh expert on the scenes."""
    sim = scenes(track, rows)
    cmd, speed = ExpertPolicy(sim, params).act()
    return cmd.copy(), speed.copy(), sim


# slow leader 30 m ahead (centres) in lane 0 at 8 m/s; the ego at 10 m/s behind it
SLOW_AHEAD = ([S0, S0 + 30.0], [0, 0], [10.0, 8.0])


def with_car(scene, s, lane, v):
    s0, l0, v0 = scene
    return (list(s0) + [s], list(l0) + [lane], list(v0) + [v])


# ---------------------------------------------------------------- going left

def test_slow_leader_and_free_left_lane_goes_left(train_track):
    cmd, speed, _ = decide(train_track, [SLOW_AHEAD])
    assert cmd[0] == CMD_LEFT
    assert speed[0] == pytest.approx(LIMIT)


def test_no_speed_gain_keeps(train_track):
    """A leader that is not slow (at the limit) or far away (beyond the look-ahead) gives no reason to go left."""
    rows = [([S0, S0 + 30.0], [0, 0], [10.0, LIMIT]),
            ([S0, S0 + 90.0], [0, 0], [10.0, 8.0]),
            ([S0], [0], [10.0])]
    cmd, _, _ = decide(train_track, rows)
    np.testing.assert_array_equal(cmd, [CMD_KEEP] * 3)


@pytest.mark.parametrize("what,car,expected", [
    ("alongside", (S0, 1, 10.0), CMD_KEEP),
    ("alongside, slightly behind", (S0 - 3.0, 1, 10.0), CMD_KEEP),
    ("closing fast from behind, TTC 1.8 s", (S0 - 40.0, 1, 30.0), CMD_KEEP),
    ("same car slower, TTC 7 s", (S0 - 40.0, 1, 15.0), CMD_LEFT),
    ("just ahead, bumper gap 5 m < 8 m", (S0 + HALF + 5.0, 1, 20.0), CMD_KEEP),
    ("just ahead, bumper gap 12 m", (S0 + HALF + 12.0, 1, 20.0), CMD_LEFT),
    ("just behind, bumper gap 4 m < 6 m, slower", (S0 - HALF - 4.0, 1, 9.0), CMD_KEEP),
    ("behind, bumper gap 8 m, slower", (S0 - HALF - 8.0, 1, 9.0), CMD_LEFT),
    ("ahead in the left lane, as slow as the leader", (S0 + 40.0, 1, 8.5), CMD_KEEP),
    ("far ahead in the left lane, out of the look-ahead", (S0 + 90.0, 1, 8.0), CMD_LEFT),
])
def test_left_lane_conditions(train_track, what, car, expected):
    cmd, _, _ = decide(train_track, [with_car(SLOW_AHEAD, *car)])
    assert cmd[0] == expected, what


def test_closing_on_the_current_leader_too_fast_keeps(train_track):
    """Safety also covers the current lane: TTC to the own leader under 3 s -> no change."""
    rows = [([S0, S0 + 30.0], [0, 0], [20.0, 8.0]),  # gap 25.4 m, closing 12 m/s: TTC 2.1 s
            ([S0, S0 + 30.0], [0, 0], [14.0, 8.0])]  # closing 6 m/s: TTC 4.2 s
    cmd, _, _ = decide(train_track, rows)
    np.testing.assert_array_equal(cmd, [CMD_KEEP, CMD_LEFT])


def test_no_left_lane_keeps(train_track):
    """Ego in the leftmost lane behind a slow car with the right lane blocked alongside: nothing to do."""
    rows = [([S0, S0 + 30.0, S0], [2, 2, 1], [10.0, 8.0, 10.0])]
    cmd, _, _ = decide(train_track, rows)
    assert cmd[0] == CMD_KEEP


# ---------------------------------------------------------------- going right

# ego in lane 1 at 20 m/s, having passed the slow car (now 30 m behind in lane 0)
PASSED = ([S0, S0 - 30.0], [1, 0], [20.0, 8.0])


def test_passed_the_slow_car_goes_back_right(train_track):
    cmd, speed, _ = decide(train_track, [PASSED])
    assert cmd[0] == CMD_RIGHT
    assert speed[0] == pytest.approx(LIMIT)


@pytest.mark.parametrize("what,car,expected", [
    ("right lane occupied alongside", (S0 + 1.0, 0, 20.0), CMD_KEEP),
    ("slow car ahead in the right lane", (S0 + 40.0, 0, 10.0), CMD_KEEP),
    ("car far ahead in the right lane, at the ego's speed", (S0 + 80.0, 0, 20.0), CMD_RIGHT),
    ("fast car closing from behind in the right lane", (S0 - 20.0, 0, 30.0), CMD_KEEP),
])
def test_right_lane_conditions(train_track, what, car, expected):
    cmd, _, _ = decide(train_track, [with_car(PASSED, *car)])
    assert cmd[0] == expected, what


def test_right_lane_as_fast_as_the_current_one_goes_right(train_track):
    """Keep right: a right lane that is as fast (within the tolerance) as the current one is taken."""
    # ego in the middle lane behind a 15 m/s car; the left lane is no faster (a 15 m/s car ahead there too)
    rows = [([S0, S0 + 40.0, S0 + 45.0, S0 + 45.0], [1, 1, 2, 0], [15.0, 15.0, 15.0, 14.8]),  # right 0.2 m/s slower
            ([S0, S0 + 40.0, S0 + 45.0, S0 + 45.0], [1, 1, 2, 0], [15.0, 15.0, 15.0, 13.0])]  # right 2 m/s slower
    cmd, _, _ = decide(train_track, rows)
    np.testing.assert_array_equal(cmd, [CMD_RIGHT, CMD_KEEP])


def test_left_before_right(train_track):
    """Middle lane behind a slow car, both sides free: the left lane is faster and is taken first."""
    rows = [([S0, S0 + 30.0], [1, 1], [10.0, 8.0]),
            # the same with the left lane blocked alongside: then right (as fast as the limit)
            ([S0, S0 + 30.0, S0], [1, 1, 2], [10.0, 8.0, 10.0])]
    cmd, _, _ = decide(train_track, rows)
    np.testing.assert_array_equal(cmd, [CMD_LEFT, CMD_RIGHT])


# ---------------------------------------------------------------- gating: speed, timer, controller state

@pytest.mark.parametrize("v_ego,expected", [(2.5, CMD_KEEP), (3.5, CMD_LEFT)])
def test_minimum_speed(train_track, v_ego, expected):
    cmd, _, _ = decide(train_track, [([S0, S0 + 30.0], [0, 0], [v_ego, 1.0])])
    assert cmd[0] == expected


def test_minimum_time_between_requests(train_track):
    sim = scenes(train_track, [SLOW_AHEAD, SLOW_AHEAD])
    policy = ExpertPolicy(sim)
    cmd, _ = policy.act()
    np.testing.assert_array_equal(cmd, [CMD_LEFT, CMD_LEFT])  # a fresh expert may request at once
    # the scene is unchanged (the sim is not stepped) and the Travel Assist still in None: only the timer blocks
    first_left = None
    for call in range(1, 600):
        cmd, _ = policy.act()
        if cmd[0] == CMD_LEFT:
            first_left = call
            break
        assert cmd[1] == CMD_KEEP
    min_calls = ExpertParams().min_time_between_changes / sim.params.dt  # 500 calls of 20 ms
    assert first_left is not None and min_calls <= first_left <= min_calls + 2
    # reset() forgets the timing of an environment
    policy.reset(np.array([1]))
    cmd, _ = policy.act()
    np.testing.assert_array_equal(cmd, [CMD_KEEP, CMD_LEFT])


def test_request_then_step_keeps_while_the_travel_assist_is_busy(train_track):
    sim = scenes(train_track, [SLOW_AHEAD])
    policy = ExpertPolicy(sim)
    cmd, speed = policy.act()
    assert cmd[0] == CMD_LEFT
    sim.step(cmd, speed)
    assert sim.ego.ta_state[0] == TA_INSTANTIATED
    # a fresh expert (timer allows) still keeps: the Travel Assist is not in None
    cmd, _ = ExpertPolicy(sim).act()
    assert cmd[0] == CMD_KEEP
    # ... and through the whole lane change until the Travel Assist is back in None
    fresh_cmds, states = [], []
    for _ in range(400):
        sim.step(np.array([CMD_KEEP]), speed)
        states.append(int(sim.ego.ta_state[0]))
        fresh_cmds.append(int(ExpertPolicy(sim).act()[0][0]))
    states, fresh_cmds = np.array(states), np.array(fresh_cmds)
    busy = states != TA_NONE
    assert np.all(fresh_cmds[busy] == CMD_KEEP)
    assert busy.sum() > 200 and not busy[-1]  # it went through a whole change and came back to None
    assert sim.vehicles.lane[0, 0] == 1  # the change happened


def test_set_speed_is_the_local_limit_away_from_lower_zones(train_track):
    """Where no lower limit is near (and no slower car ahead to the left), the set speed is the local limit."""
    ss = [200.0, 720.0, 1200.0, 2200.0, 2350.0, 2450.0]  # 80, 70, 50, 40, 30, 60 km/h zones
    rows = [([s], [1], [15.0]) for s in ss]
    # one env keeps because of the minimum speed, one because of a car alongside: the set speed is still the limit
    rows.append(([700.0], [0], [1.0]))
    rows.append(([300.0, 300.0], [1, 0], [15.0, 15.0]))
    cmd, speed, sim = decide(train_track, rows)
    limits = [geometry.speed_limit_at(sim.arrays, sim.vehicles.s[e, 0]) for e in range(sim.n_envs)]
    np.testing.assert_array_equal(speed, limits)
    np.testing.assert_allclose(speed[:6], np.array([80, 70, 50, 40, 30, 60]) / 3.6)
    assert cmd[6] == CMD_KEEP and cmd[7] == CMD_KEEP


# ---------------------------------------------------------------- closed loop

class LaneChangeCounter(Sink):
    """Successful left / right changes and accepted requests, and a (steps, E, 3) trace of ego s, d, command."""

    def __init__(self, n_steps, n_envs):
        self.lefts = self.rights = self.requests = 0
        self.trace = np.full((n_steps, n_envs, 3), np.nan)

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps):
        t = int(steps.max())
        self.trace[t, :, 0] = sim.vehicles.s[:, 0]
        self.trace[t, :, 1] = sim.vehicles.d[:, 0]
        self.trace[t, :, 2] = cmd_lane

    def after_step(self, sim, running, steps):
        ev = sim.episodes.events
        success = (ev & EV_LC_SUCCESS) != 0
        self.lefts += int(np.sum(success & (sim.ego.ta_dir == CMD_LEFT)))
        self.rights += int(np.sum(success & (sim.ego.ta_dir == CMD_RIGHT)))
        self.requests += int(np.sum((ev & EV_LC_REQUESTED) != 0))


def closed_loop(track, n_steps=3000, n_envs=8, seed=7):
    """n_envs episodes of n_steps at 5 ... 35 veh/km through the rollout loop (all start together)."""
    sim = BatchSim(track, n_envs, params=SimParams(max_steps=n_steps))
    specs = [EpisodeSpec(episode=e, density=float(d), behaviour_mix=DEFAULT_BEHAVIOUR_MIX)
             for e, d in enumerate(np.linspace(5.0, 35.0, n_envs))]
    counter = LaneChangeCounter(n_steps, n_envs)
    run_episodes(sim, Observer(sim), ExpertPolicy(sim), specs, seed, [counter])
    return sim, counter.lefts, counter.rights, counter.requests, counter.trace


def test_closed_loop_expert_drives_safely_and_deterministically(train_track):
    sim, lefts, rights, requests, trace = closed_loop(train_track)
    kinds = sim.episodes.collision_kind
    collided = sim.episodes.done_reason == DONE_COLLISION
    assert not np.any(np.isin(kinds[collided], EGO_FAULT_KINDS)), kinds
    assert np.all(kinds[~collided] == COLLISION_NONE)
    assert lefts >= 1 and rights >= 1, (lefts, rights)
    assert requests >= lefts + rights
    # the egos actually drove (speed set-point followed) and traffic did not collide
    assert np.all(sim.vehicles.travelled[:, 0] > 0.5 * 3000 * sim.params.dt * 8.0)
    assert np.all(sim.episodes.traffic_collisions == 0)
    sim2, lefts2, rights2, requests2, trace2 = closed_loop(train_track)
    assert (lefts2, rights2, requests2) == (lefts, rights, requests)
    np.testing.assert_array_equal(trace2, trace)
    for name, array in sim.snapshot().items():
        np.testing.assert_array_equal(sim2.snapshot()[name], array, err_msg=name)


# ---------------------------------------------------------------- issue 9: safety in both lanes, zones, right passes

@pytest.mark.parametrize("what,car,expected", [
    ("current-lane leader at bumper gap 7 m < 8 m", (S0 + HALF + 7.0, 0, 10.0), CMD_KEEP),
    ("current-lane leader at bumper gap 9 m", (S0 + HALF + 9.0, 0, 10.0), CMD_LEFT),
    ("current-lane follower at bumper gap 5 m < 6 m", (S0 - HALF - 5.0, 0, 10.0), CMD_KEEP),
    ("current-lane follower at bumper gap 7 m", (S0 - HALF - 7.0, 0, 10.0), CMD_LEFT),
    ("target-lane follower at bumper gap 5 m < 6 m", (S0 - HALF - 5.0, 1, 10.0), CMD_KEEP),
    ("target-lane follower at bumper gap 7 m", (S0 - HALF - 7.0, 1, 10.0), CMD_LEFT),
])
def test_safety_gaps_in_both_lanes(train_track, what, car, expected):
    """docs/concepts/expert.md: 8 m front / 6 m rear in the current lane as in the target lane (a slow leader 30 m ahead
    gives the speed gain; the extra car drives at the ego's speed, so only its gap matters)."""
    s, lane, v = car
    if lane == 0 and s > S0:  # the close leader replaces the slow one
        scene = ([S0, s], [0, 0], [10.0, v])
        scene = with_car(scene, S0 + 45.0, 0, 8.0)
    else:
        scene = with_car(SLOW_AHEAD, s, lane, v)
    cmd, _, _ = decide(train_track, [scene])
    assert cmd[0] == expected, what


def drive(track, steps, policy_cls=ExpertPolicy, **vehicles):
    """One scripted environment driven by the expert; per-step (s, lane, v, accel) of every slot.

    Traffic never changes lanes here (cooldown set to forever), so only the ego's decisions are tested."""
    sim = BatchSim(track, 1, params=NO_CUT_INS)
    sim.set_vehicles(0, **vehicles)
    sim.vehicles.lc_cooldown[0, 1:] = 1.0e9
    policy = policy_cls(sim)
    trace = {"s": [], "lane": [], "v": [], "accel": [], "set": [], "ta": []}
    for _ in range(steps):
        if sim.episodes.done[0]:
            break
        cmd, speed = policy.act()
        sim.step(cmd, speed)
        trace["s"].append(sim.vehicles.s[0].copy())
        trace["lane"].append(sim.vehicles.lane[0].copy())
        trace["v"].append(sim.vehicles.v[0].copy())
        trace["accel"].append(sim.vehicles.accel[0].copy())
        trace["set"].append(float(speed[0]))
        trace["ta"].append(int(sim.ego.ta_state[0]))
    return {k: np.array(x) for k, x in trace.items()}, sim


def test_expert_overtakes_a_slow_car_on_the_left_and_returns_right(train_track):
    """A car at 12 m/s ahead in the right lane on the southern straight (80 km/h): the expert goes left,
    passes it from the left lane, and returns to the right lane ahead of it."""
    trace, sim = drive(train_track, 2500, s=[100.0, 160.0], lane=[0, 0], v=[20.0, 12.0],
                       speed_factor=[1.0, 12.0 / LIMIT])
    lanes, s = trace["lane"], trace["s"]
    assert sim.episodes.done[0] == 0
    went_left = np.flatnonzero(lanes[:, 0] == 1)
    assert went_left.size, "no left change"
    ahead = s[:, 0] - s[:, 1] > 0.0
    passed = np.flatnonzero(ahead)[0]
    assert lanes[passed, 0] == 1 and lanes[passed, 1] == 0  # passed while in the lane left of the car
    back = np.flatnonzero((lanes[:, 0] == 0) & ahead)
    assert back.size and back[0] > passed  # then back in the right lane, ahead of it
    assert lanes[-1, 0] == 0 and s[-1, 0] - s[-1, 1] > 20.0


def test_expert_reaches_a_lower_limit_by_the_zone_start(train_track):
    """Train track: 80 km/h from s = 1750, 40 km/h from s = 2150 (northern straight). The lone ego at 80 km/h
    crosses into the 40 km/h zone at 40 km/h, having braked no harder than 2 m/s2."""
    trace, _ = drive(train_track, 2500, s=[1760.0], lane=[0], v=[LIMIT])
    s, v, accel = trace["s"][:, 0], trace["v"][:, 0], trace["accel"][:, 0]
    at_zone = np.flatnonzero(s >= 2150.0)[0]
    assert v[at_zone] <= 40 / 3.6 + 0.05, v[at_zone] * 3.6
    assert v[at_zone] >= 40 / 3.6 - 1.0  # not crawling either
    assert accel.min() >= -2.0, accel.min()
    assert v[np.flatnonzero(s >= 2000.0)[0]] > 40 / 3.6 + 2.0  # it did not brake all the way from the start


def test_expert_does_not_pass_a_slower_left_lane_car_above_the_congestion_speed(train_track):
    """A car at 18 m/s (65 km/h) in the middle lane 40 m ahead of the ego in the right lane at 20 m/s, the right
    lane free: the expert lowers its set speed and stays behind (no passing on the right)."""
    trace, _ = drive(train_track, 1500, s=[100.0, 140.0], lane=[0, 1], v=[20.0, 18.0],
                     speed_factor=[1.0, 18.0 / LIMIT], ego_set_speed=LIMIT)
    s = trace["s"]
    assert np.all(s[:, 0] < s[:, 1])  # never got ahead of it
    assert np.all(trace["lane"][:, 1] == 1)


def test_expert_may_pass_on_the_right_in_congestion(train_track):
    """Below the congestion speed lanes flow independently: behind nobody in the right lane, the ego passes a
    left-lane car crawling at 5 m/s, at no more than 60 km/h."""
    trace, _ = drive(train_track, 1500, s=[100.0, 140.0], lane=[0, 1], v=[10.0, 5.0],
                     speed_factor=[1.0, 5.0 / LIMIT], ego_set_speed=10.0)
    s, v = trace["s"], trace["v"][:, 0]
    assert s[-1, 0] > s[-1, 1]
    behind = s[:, 0] < s[:, 1]
    assert v[behind].max() > 10.5 and v[behind].max() <= SimParams().congestion_speed


# ---------------------------------------------------------------- reference policies (expert/reference.py)

def reference_driver(name):
    from expert.reference import ReferencePolicy

    return lambda sim: ReferencePolicy(sim, name)


def test_keep_lane_never_changes_lanes_and_uses_the_expert_set_speed(train_track):
    trace, _ = drive(train_track, 1500, policy_cls=reference_driver("keep-lane"), s=[100.0, 160.0],
                     lane=[0, 0], v=[20.0, 12.0], speed_factor=[1.0, 12.0 / LIMIT])
    assert np.all(trace["lane"][:, 0] == 0) and np.all(trace["ta"] == TA_NONE)
    expert_trace, _ = drive(train_track, 1, s=[1760.0], lane=[0], v=[LIMIT])
    keep_trace, _ = drive(train_track, 1, policy_cls=reference_driver("keep-lane"), s=[1760.0], lane=[0], v=[LIMIT])
    assert keep_trace["set"][0] == expert_trace["set"][0]


def test_left_camper_goes_left_once_and_stays(train_track):
    trace, _ = drive(train_track, 2500, policy_cls=reference_driver("left-camper"), s=[100.0, 160.0],
                     lane=[0, 0], v=[20.0, 12.0], speed_factor=[1.0, 12.0 / LIMIT])
    lanes = trace["lane"][:, 0]
    assert lanes[-1] == 1 and np.all(np.diff(lanes) >= 0)  # one change to the left, never back
    assert np.count_nonzero(np.diff(lanes)) == 1


def test_mobil_policy_passes_a_slow_car_like_traffic_would(train_track):
    trace, _ = drive(train_track, 2500, policy_cls=reference_driver("mobil"), s=[100.0, 160.0],
                     lane=[0, 0], v=[20.0, 12.0], speed_factor=[1.0, 12.0 / LIMIT])
    lanes, s = trace["lane"], trace["s"]
    assert np.any(lanes[:, 0] == 1)  # it went left, MOBIL's incentive behind a slow leader
    assert s[-1, 0] > s[-1, 1]  # and got past it


def test_unknown_reference_policy_is_refused(train_track):
    from expert.reference import ReferencePolicy

    with pytest.raises(ValueError, match="unknown reference policy"):
        ReferencePolicy(BatchSim(train_track, 1), "tailgater")
