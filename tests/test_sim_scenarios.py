"""Scripted scenarios with a physical meaning, on the built-in train track (set_vehicles; slot 0 = the ego).

Where a scenario needs traffic to stay in its lane, the traffic's lane-change cooldown is set very long
(MOBIL never decides during a cooldown); cut-ins are off (cut_in_share = 0.0) unless the test is about them.
"""

import numpy as np
import pytest

from helpers import wrap_angle as wrap
from hwysim import geometry as geo
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, CMD_LEFT, DONE_LAP, EV_LAP

NO_CUT_INS = SimParams(cut_in_share=0.0)
NEVER = 1.0e9  # [s] a lane-change cooldown that never runs out in a test


def bumper_gap(sim, e, follower, leader):
    veh = sim.vehicles
    ds = (veh.s[e, leader] - veh.s[e, follower]) % sim.road.ref_length
    return ds - 0.5 * (veh.length[e, follower] + veh.length[e, leader])


def keep_lanes(sim, e):
    sim.vehicles.lc_cooldown[e, 1:sim.episodes.count[e]] = NEVER


# ---------------------------------------------------------------- car following

@pytest.mark.parametrize("v0", [10.0, 20.0, 30.0])
def test_traffic_car_stops_behind_a_stopped_car_at_the_jam_gap(train_track, v0):
    p = NO_CUT_INS
    sim = BatchSim(train_track, 1, params=p)
    # ego parked far away in lane 2; slot 1 drives at v0 towards slot 2, broken down (speed factor 0)
    sim.set_vehicles(0, s=[2000.0, 100.0, 300.0], lane=[2, 0, 0], v=[0.0, v0, 0.0], speed_factor=[1.0, 1.0, 0.0],
                     ego_set_speed=0.0)
    keep_lanes(sim, 0)
    gaps, speeds = [], []
    for _ in range(2500):  # 50 s
        sim.step()
        gaps.append(bumper_gap(sim, 0, 1, 2))
        speeds.append(sim.vehicles.v[0, 1])
    gaps, speeds = np.array(gaps), np.array(speeds)
    assert sim.vehicles.s[0, 2] == 300.0 and sim.vehicles.v[0, 2] == 0.0  # the broken-down car stands still
    assert gaps.min() > 0.0  # never touches it
    assert np.all(np.diff(gaps) <= 1e-12)  # approaches monotonically, no bouncing back
    assert speeds[-1] < 0.01
    assert gaps[-1] == pytest.approx(p.idm_min_gap, abs=0.3)  # ends at about the IDM jam distance s0
    assert sim.vehicles.accel[0, 1:3].min() >= -p.max_brake
    assert sim.episodes.traffic_collisions[0] == 0 and not sim.episodes.done[0]


def test_traffic_stops_behind_the_standing_ego(train_track):
    """Traffic reacts to the ego like to any car."""
    p = NO_CUT_INS
    sim = BatchSim(train_track, 1, params=p)
    sim.set_vehicles(0, s=[400.0, 200.0], lane=[1, 1], v=[0.0, 25.0], speed_factor=[1.0, 1.2], ego_set_speed=0.0)
    keep_lanes(sim, 0)
    gaps = []
    for _ in range(2000):
        sim.step()
        gaps.append(bumper_gap(sim, 0, 1, 0))
    assert not sim.episodes.done[0] and min(gaps) > 0.0
    assert sim.vehicles.v[0, 1] < 0.01 and sim.vehicles.s[0, 0] == 400.0
    assert gaps[-1] == pytest.approx(p.idm_min_gap, abs=0.3)


@pytest.mark.parametrize("v0", [20.0, 35.0])
def test_ego_acc_stops_behind_a_stopped_car(train_track, v0):
    p = NO_CUT_INS
    sim = BatchSim(train_track, 1, params=p)
    sim.set_vehicles(0, s=[100.0, 300.0], lane=[1, 1], v=[v0, 0.0], speed_factor=[1.0, 0.0])
    keep_lanes(sim, 0)
    gaps, accels = [], []
    for _ in range(2000):
        sim.step(np.array([CMD_KEEP]), np.array([v0]))
        gaps.append(bumper_gap(sim, 0, 0, 1))
        accels.append(sim.vehicles.accel[0, 0])
    gaps = np.array(gaps)
    assert not sim.episodes.done[0]
    assert gaps.min() > 0.0
    assert sim.vehicles.v[0, 0] == 0.0
    assert gaps[-1] == pytest.approx(p.acc_min_gap, abs=0.5)
    assert min(accels) >= -p.acc_max_brake
    assert min(accels) < -p.acc_comfort_brake + 1.0  # it did brake noticeably, not just coast


# ---------------------------------------------------------------- desired speed and zones

def test_free_car_converges_to_factor_times_limit(train_track):
    p = NO_CUT_INS
    sim = BatchSim(train_track, 1, params=p)
    factor = 0.9
    limit = train_track.speed_limit_mps(0.0)  # 80 km/h from s = 0 to 700 m
    sim.set_vehicles(0, s=[2000.0, 0.0], lane=[2, 0], v=[0.0, 12.0], speed_factor=[1.0, factor], ego_set_speed=0.0)
    for _ in range(1500):  # 30 s, about 550 m, still inside the first zone (and before its look-ahead)
        sim.step()
        assert sim.vehicles.v[0, 1] <= factor * limit + 1e-9  # approaches from below, no overshoot
    assert sim.vehicles.s[0, 1] < 640.0
    assert sim.vehicles.v_desired[0, 1] == pytest.approx(factor * limit)
    assert sim.vehicles.v[0, 1] == pytest.approx(factor * limit, rel=0.002)


def limit_drops(track):
    a = track.arrays
    return [(float(a.zone_s0[z]), float(a.zone_limit[z - 1]), float(a.zone_limit[z]))
            for z in range(1, len(a.zone_s0)) if a.zone_limit[z] < a.zone_limit[z - 1]]


def test_normal_car_respects_a_lower_zone_limit_thanks_to_the_lookahead(train_track):
    """A `normal` car (factor 0.88) slows down before each drop of the limit and is at or below the new limit
    shortly (10 m) after the zone start; without the look-ahead it would enter at 0.88 x the old limit."""
    p = NO_CUT_INS
    drops = limit_drops(train_track)
    assert len(drops) >= 3
    sim = BatchSim(train_track, len(drops), params=p)
    factor = p.factor_normal
    for e, (start, old, new) in enumerate(drops):
        s0 = start - 400.0
        sim.set_vehicles(e, s=[s0 + 1700.0, s0], lane=[2, 0], v=[0.0, factor * train_track.speed_limit_mps(s0)],
                         speed_factor=[1.0, factor], ego_set_speed=0.0)
    entry_speed = np.full(len(drops), np.nan)
    checked = np.zeros(len(drops), bool)
    for _ in range(2500):
        sim.step()
        for e, (start, old, new) in enumerate(drops):
            s = sim.vehicles.s[e, 1]
            v = sim.vehicles.v[e, 1]
            if start <= s < start + 1.0 and np.isnan(entry_speed[e]):
                entry_speed[e] = v
            if start + 10.0 <= s < start + 60.0:
                assert v <= new + 1e-6, (start, v, new)
                checked[e] = True
    assert checked.all()
    old_limits = np.array([d[1] for d in drops])
    new_limits = np.array([d[2] for d in drops])
    assert np.all(entry_speed <= new_limits + 0.2)  # already about at the new limit at the zone start
    assert np.sum(entry_speed < factor * old_limits - 1.0) >= 3  # ... having slowed down before it


# ---------------------------------------------------------------- geometry of the motion

def test_lone_ego_laps_each_lane_in_lane_length_over_speed(train_track):
    """Lane k is lane_length[k] long (shorter on the inside of the left-hand loop): at constant speed v the
    ego completes a lap of lane k in lane_length[k] / v."""
    n_lanes = train_track.n_lanes
    sim = BatchSim(train_track, n_lanes)
    v = 30.0
    for k in range(n_lanes):
        sim.set_vehicles(k, s=[123.0 + 900.0 * k], lane=[k], v=[v])  # ego alone, set speed = v
    lap_events = np.zeros(n_lanes, int)
    for _ in range(7000):
        sim.step()
        lap_events += (sim.episodes.events & EV_LAP) != 0
        if sim.episodes.done.all():
            break
    assert np.all(sim.episodes.done_reason == DONE_LAP)
    assert np.all(lap_events == 1)
    times = sim.episodes.step * sim.params.dt
    expected = train_track.lane_lengths_m / v
    assert np.all(np.abs(times / expected - 1.0) < 0.005), (times, expected)
    assert np.all(np.abs(sim.vehicles.v[:, 0] - v) < 1e-9)
    # the lanes really differ (the inner lanes are shorter), by more than the tolerance
    assert times[0] - times[-1] > 0.01 * times[0]


def test_heading_follows_the_tangent_on_a_curve(train_track):
    """world_poses heading vs the direction of the displacement between consecutive steps, on an arc."""
    sim = BatchSim(train_track, 1, params=NO_CUT_INS)
    # ego in lane 1 and a traffic car in lane 0 entering the first arc (s = 750 .. 1142.7, R = 250 m)
    sim.set_vehicles(0, s=[780.0, 760.0], lane=[1, 0], v=[20.0, 18.0], speed_factor=[1.0, 0.85])
    keep_lanes(sim, 0)
    xs, ys, hs = [], [], []
    for _ in range(600):  # 12 s, about 240 m of the arc
        sim.step()
        x, y, h = sim.world_poses()
        xs.append(x[0, :2].copy())
        ys.append(y[0, :2].copy())
        hs.append(h[0, :2].copy())
    xs, ys, hs = np.array(xs), np.array(ys), np.array(hs)
    chord = np.arctan2(np.diff(ys, axis=0), np.diff(xs, axis=0))
    mean_heading = wrap(hs[1:] + 0.5 * wrap(hs[:-1] - hs[1:]))  # the exact chord direction on an arc
    assert np.abs(wrap(chord - mean_heading)).max() < 1e-6
    turned = wrap(hs[-1] - hs[0])
    assert np.all(turned > 0.5)  # it is a (left) curve: the heading turned by more than 0.5 rad
    # the turn rate is v * curvature of the lane (lane k at radius 250 - 3.75 k)
    rate = wrap(np.diff(hs, axis=0)) / sim.params.dt
    v = sim.vehicles.v[0, :2]
    radius = 250.0 - np.array([3.75, 0.0])
    assert rate[-1] == pytest.approx(v / radius, rel=1e-3)


def test_heading_includes_the_yaw_of_a_lane_change_on_a_curve(train_track):
    """During a Travel Assist lane change on the arc the heading is the direction of motion (tangent + yaw)."""
    sim = BatchSim(train_track, 1, params=NO_CUT_INS)
    sim.set_vehicles(0, s=[760.0], lane=[0], v=[20.0])
    xs, ys, hs, tangents = [], [], [], []
    for t in range(400):
        sim.step(np.array([CMD_LEFT if t == 0 else CMD_KEEP]))
        x, y, h = sim.world_poses()
        xs.append(x[0, 0])
        ys.append(y[0, 0])
        hs.append(h[0, 0])
        tangents.append(geo.frenet_to_world(train_track.arrays, sim.vehicles.s[0, 0], sim.vehicles.d[0, 0])[2])
    assert sim.vehicles.lane[0, 0] == 1 and sim.vehicles.s[0, 0] < 1142.0  # changed lanes, still on the arc
    xs, ys, hs = np.array(xs), np.array(ys), np.array(hs)
    chord = np.arctan2(np.diff(ys), np.diff(xs))
    mean_heading = wrap(hs[1:] + 0.5 * wrap(hs[:-1] - hs[1:]))
    assert np.abs(wrap(chord - mean_heading)).max() < 1e-4
    yaw = wrap(hs - np.array(tangents))
    assert yaw.max() > 0.05 and yaw.min() >= -1e-12  # a left change turns the car to the left of the tangent
    assert abs(yaw[-1]) < 1e-9  # and straight again in the new lane


def test_traffic_lane_change_is_a_smooth_lateral_motion(train_track):
    p = NO_CUT_INS
    sim = BatchSim(train_track, 1, params=p)
    # a fast car (slot 1) behind a slow car (slot 2, kept in its lane) on the straight; lane 1 is free
    sim.set_vehicles(0, s=[2000.0, 100.0, 140.0], lane=[2, 0, 0], v=[0.0, 20.0, 10.0],
                     speed_factor=[1.0, 1.0, 0.45], ego_set_speed=0.0)
    sim.vehicles.lc_cooldown[0, 2] = NEVER
    d = []
    for _ in range(300):  # 6 s: the change to the left lane, not yet the one back to the right
        sim.step()
        d.append(sim.vehicles.d[0, 1])
    d = np.array(d)
    offsets = train_track.lane_offsets_m
    assert d[0] == offsets[0] and d[-1] == offsets[1]  # it changed to the left lane
    moving = np.nonzero(np.abs(np.diff(d)) > 0.0)[0]
    duration = (moving[-1] - moving[0] + 2) * p.dt
    assert duration == pytest.approx(p.lane_change_duration, abs=2 * p.dt)
    assert np.all(np.diff(d) >= 0.0)  # monotone, never back and forth
    step_max = np.abs(np.diff(d)).max()
    peak_rate = 1.875 * (offsets[1] - offsets[0]) / p.lane_change_duration  # quintic smoothstep: 30/16
    assert step_max <= peak_rate * p.dt * 1.001  # no jump: at most the peak lateral speed x dt per step
    assert step_max < 0.05
    middle = moving[0] + (moving[-1] - moving[0]) // 2
    assert d[middle] == pytest.approx(0.5 * (offsets[0] + offsets[1]), abs=0.1)


def test_traffic_lane_changes_in_dense_traffic_are_lateral_motions(train_track):
    """Every lane change that starts in a dense rollout (MOBIL and cut-ins) moves d continuously from one lane
    centre to the next over its duration."""
    p = SimParams()
    sim = BatchSim(train_track, 2, params=p)
    sim.reset(np.arange(2), 30.0, seed=2)
    offsets = train_track.lane_offsets_m
    previous_d = sim.vehicles.d.copy()
    started = 0
    durations = set()
    for _ in range(1000):
        changing_before = sim.vehicles.lc_duration > 0.0
        sim.step()
        veh = sim.vehicles
        step_d = np.abs(veh.d - previous_d)
        # the largest lateral step any vehicle can take: a cut-in's peak lateral speed x dt
        assert step_d.max() <= 1.875 * 3.75 / p.cut_in_duration * p.dt * 1.001
        new = (~changing_before) & (veh.lc_duration > 0.0)
        started += int(new.sum())
        durations.update(np.round(veh.lc_duration[new], 9).tolist())
        still = veh.lc_duration <= 0.0
        valid = sim.valid
        assert np.allclose(veh.d[still & valid], offsets[veh.lane[still & valid]])
        previous_d = veh.d.copy()
    assert started > 30
    assert durations == {p.lane_change_duration, p.cut_in_duration}


# ---------------------------------------------------------------- safety in dense traffic

def test_no_traffic_collisions_at_35_veh_per_km_with_cut_ins(train_track):
    """Every environment counts for all 3000 steps: one whose episode ends (an ego collision freezes it) is
    reset with a fresh episode, its traffic-collision count kept, so no environment stops counting."""
    p = SimParams()
    assert p.cut_in_share > 0.0
    n, steps = 8, 3000  # 60 s
    sim = BatchSim(train_track, n, params=p)
    sim.reset(np.arange(n), 35.0, seed=7)
    started = 0
    traffic_collisions = 0  # of episodes already ended
    vehicle_steps = np.zeros(n, np.int64)  # traffic vehicles x steps really simulated, per environment
    stepped = np.zeros(n, np.int64)
    next_episode = n
    for _ in range(steps):
        before = sim.vehicles.lc_duration > 0.0
        running = sim.episodes.done == 0
        assert running.all()
        vehicle_steps += sim.episodes.count - 1
        step_before = sim.episodes.step.copy()
        sim.step(np.full(n, CMD_KEEP))  # the ego keeps its lane, ACC at the limit where it spawned
        stepped += sim.episodes.step - step_before
        started += int(((~before) & (sim.vehicles.lc_duration > 0.0)).sum())
        for e in np.flatnonzero(sim.episodes.done):
            traffic_collisions += int(sim.episodes.traffic_collisions[e])
            sim.reset([next_episode], [35.0], seed=7, env_ids=[e])
            next_episode += 1
    traffic_collisions += int(sim.episodes.traffic_collisions.sum())
    assert np.all(stepped == steps)  # every environment was simulated on every step
    assert vehicle_steps.min() >= 100 * steps  # with about 120 traffic vehicles each
    assert started > 100  # plenty of traffic lane changes happened
    assert traffic_collisions == 0
