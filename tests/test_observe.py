"""Observations (docs/concepts/observations.md): the ego tuple and the object list of hwysim.observe.

The object list is checked against a brute-force pure-Python reference built only from the track geometry
(hwysim.geometry.frenet_to_world) and the Frenet state: Euclidean distance <= 100 m from the ego's centre,
nearest first, at most 20, positions rotated into the ego frame (x forward, y left) by the ego's world
heading (lane tangent + lane-change yaw, taken from sim.world_poses()).
"""

import math

import numpy as np
import pytest

from helpers import wrap_angle
from hwysim import geometry
from hwysim.observe import N_OBJECTS, OBJECT_RANGE_M, Observer
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT, TA_INSTANTIATED, TA_NONE, TA_START_MOVEMENT

NO_CUT_INS = SimParams(cut_in_share=0.0)
LANE_W = 3.75


# ---------------------------------------------------------------- reference

def reference_objects(sim, e, k_max=N_OBJECTS, range_m=OBJECT_RANGE_M):
    """Brute force for env e: list of (distance, slot, x_ego, y_ego, speed, lane_id, length), nearest first."""
    arrays, veh = sim.arrays, sim.vehicles
    _, _, hs = sim.world_poses()
    ex, ey, _ = geometry.frenet_to_world(arrays, float(veh.s[e, 0]), float(veh.d[e, 0]))
    eh = float(hs[e, 0])
    c, s_ = math.cos(eh), math.sin(eh)
    found = []
    for i in range(1, int(sim.episodes.count[e])):
        x, y, _ = geometry.frenet_to_world(arrays, float(veh.s[e, i]), float(veh.d[e, i]))
        dx, dy = x - ex, y - ey
        dist = math.hypot(dx, dy)
        if dist <= range_m:
            lane = geometry.lane_of_offset(arrays, float(veh.d[e, i]))
            assert lane >= 0  # vehicles stay on the road
            found.append((dist, i, c * dx + s_ * dy, -s_ * dx + c * dy, float(veh.v[e, i]), lane + 1,
                          float(veh.length[e, i])))
    found.sort(key=lambda row: (row[0], row[1]))
    return found[:k_max], len(found)


def check_env_against_reference(sim, obs, e):
    """Asserts the object list of env e equals the brute-force reference; returns the number in range."""
    ref, n_in_range = reference_objects(sim, e)
    n = len(ref)
    assert obs.obj_valid[e].sum() == n
    assert np.all(obs.obj_valid[e, :n]) and not np.any(obs.obj_valid[e, n:])
    if n:
        dist, slot, x, y, v, lane_id, length = (np.array(col) for col in zip(*ref))
        np.testing.assert_array_equal(obs.obj_slot[e, :n], slot)
        np.testing.assert_allclose(obs.obj_distance[e, :n], dist, rtol=0, atol=1e-6)
        np.testing.assert_allclose(obs.obj_x[e, :n], x, rtol=0, atol=1e-6)
        np.testing.assert_allclose(obs.obj_y[e, :n], y, rtol=0, atol=1e-6)
        np.testing.assert_allclose(obs.obj_speed[e, :n], v, rtol=0, atol=0)
        np.testing.assert_array_equal(obs.obj_lane_id[e, :n], lane_id)
        np.testing.assert_allclose(obs.obj_length[e, :n], length, rtol=0, atol=0)
        # ordering: nearest first; the ego-frame position has the same norm as the world offset
        assert np.all(np.diff(obs.obj_distance[e, :n]) >= 0.0)
        np.testing.assert_allclose(np.hypot(obs.obj_x[e, :n], obs.obj_y[e, :n]), obs.obj_distance[e, :n],
                                   atol=1e-6)
        assert obs.obj_distance[e, :n].max() <= OBJECT_RANGE_M
    # padding: invalid, zero, slot -1, lane 0
    for name in ("obj_speed", "obj_x", "obj_y", "obj_length", "obj_distance"):
        assert np.all(getattr(obs, name)[e, n:] == 0.0), name
    assert np.all(obs.obj_lane_id[e, n:] == 0)
    assert np.all(obs.obj_slot[e, n:] == -1)
    return n_in_range


def check_ego_tuple(sim, obs):
    arrays, veh, n_lanes = sim.arrays, sim.vehicles, sim.track.n_lanes
    xs, ys, hs = sim.world_poses()
    for e in range(sim.n_envs):
        s, d = float(veh.s[e, 0]), float(veh.d[e, 0])
        x, y, tangent = geometry.frenet_to_world(arrays, s, d)
        assert obs.ego_x[e] == pytest.approx(x, abs=1e-6)
        assert obs.ego_y[e] == pytest.approx(y, abs=1e-6)
        assert obs.ego_heading[e] == pytest.approx(hs[e, 0], abs=1e-9)
        # the heading is the lane tangent plus the lane-change yaw (zero when not changing lanes)
        yaw = wrap_angle(obs.ego_heading[e] - tangent)
        if veh.lc_duration[e, 0] <= 0.0:
            assert abs(yaw) < 1e-9
        assert obs.ego_speed[e] == veh.v[e, 0]
        assert obs.speed_limit[e] == geometry.speed_limit_at(arrays, s)
        lane_id = geometry.lane_of_offset(arrays, d) + 1
        assert obs.lane_id[e] == lane_id
        assert obs.left_available[e] == (lane_id < n_lanes)
        assert obs.right_available[e] == (lane_id > 1)
        assert obs.ta_state[e] == sim.ego.ta_state[e]
        assert obs.ta_dir[e] == sim.ego.ta_dir[e]
        assert obs.ta_time[e] == sim.ego.ta_time[e]


def random_states(track, densities, seed, n_steps=120):
    """Reset, ask every ego for a lane change (left, or right from the leftmost lane) and drive n_steps, so that
    egos and traffic are caught mid lane change (120 steps: the ego's lateral motion is about a third done)."""
    n = len(densities)
    sim = BatchSim(track, n)
    sim.reset(np.arange(n), np.asarray(densities, float), seed=seed)
    cmd = np.where(sim.vehicles.lane[:, 0] < track.n_lanes - 1, CMD_LEFT, CMD_RIGHT)
    sim.step(cmd, sim.vehicles.v[:, 0].copy())
    keep = np.full(n, CMD_KEEP)
    for _ in range(n_steps):
        sim.step(keep)
    return sim


# ---------------------------------------------------------------- random states vs the reference

@pytest.mark.parametrize("track_name,seed", [("train", 3), ("eval", 11)])
def test_object_list_matches_brute_force_reference(request, track_name, seed):
    track = request.getfixturevalue(f"{track_name}_track")
    densities = [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 35.0]
    sim = random_states(track, densities, seed)
    obs = Observer(sim).observe()
    on_curve = lane_changing_ego = traffic_mid_change_seen = 0
    for e in range(sim.n_envs):
        check_env_against_reference(sim, obs, e)
        on_curve += sim.vehicles.kappa[e, 0] != 0.0 and obs.obj_valid[e].any()
        lane_changing_ego += sim.vehicles.lc_duration[e, 0] > 0.0
        slots = obs.obj_slot[e, obs.obj_valid[e]]
        traffic_mid_change_seen += int(np.sum(sim.vehicles.lc_duration[e, slots] > 0.0))
    # the cases the test is about actually occur in these states
    assert on_curve >= 1  # an ego on an arc with vehicles in range (rotation by a non-trivial tangent)
    assert lane_changing_ego >= 1  # an ego mid lane change (heading = tangent + yaw)
    # an ego early in its change: the lane under its centre is still the origin lane, not the target lane
    assert np.any((sim.vehicles.lc_duration[:, 0] > 0.0) & (sim.vehicles.lane[:, 0] != sim.vehicles.lane_from[:, 0])
                  & (obs.lane_id != sim.vehicles.lane[:, 0] + 1))
    assert traffic_mid_change_seen >= 1  # observed vehicles between lanes
    _, _, hs = sim.world_poses()
    tangents = [geometry.frenet_to_world(sim.arrays, sim.vehicles.s[e, 0], sim.vehicles.d[e, 0])[2]
                for e in range(sim.n_envs)]
    yaws = np.abs(wrap_angle(hs[:, 0] - np.array(tangents)))
    assert yaws.max() > 1e-3  # some ego visibly yawed, so using the tangent alone would fail the check
    check_ego_tuple(sim, obs)
    # the observed Travel Assist states are the commanded changes in progress
    assert np.any(obs.ta_state == TA_START_MOVEMENT)


def test_object_list_after_more_steps_and_reused_buffers(train_track):
    """The same Observer, called again later, gives the reference again (buffers are reused)."""
    sim = random_states(train_track, [12.0, 35.0, 5.0], seed=5, n_steps=50)
    observer = Observer(sim)
    for _ in range(3):
        obs = observer.observe()
        for e in range(sim.n_envs):
            check_env_against_reference(sim, obs, e)
        check_ego_tuple(sim, obs)
        for _ in range(200):
            sim.step(np.full(sim.n_envs, CMD_KEEP))


def dense_scene(track, s_ego, lane_ego, rng, spacing=10.0, half_span=130.0):
    """One env with traffic every `spacing` m in all lanes over s_ego +/- half_span, jittered, some between lanes."""
    sim = BatchSim(track, 2, params=NO_CUT_INS)
    s, lanes = [s_ego], [lane_ego]
    for lane in range(track.n_lanes):
        for ds in np.arange(-half_span, half_span + 1e-9, spacing):
            if lane == lane_ego and abs(ds) < spacing:
                continue
            s.append(s_ego + ds + rng.uniform(-2.0, 2.0))
            lanes.append(lane)
    n = len(s)
    sim.set_vehicles(0, s=np.array(s), lane=np.array(lanes), v=rng.uniform(5.0, 25.0, n),
                     length=np.r_[4.7, rng.uniform(3.8, 12.0, n - 1)])
    # move some vehicles part-way between lanes (what a lane change looks like in the Frenet state)
    d = sim.vehicles.d[0, :n]
    between = rng.random(n) < 0.3
    between[0] = False
    d[between] += rng.uniform(-1.7, 1.7, between.sum())
    d[:] = np.clip(d, 0.0, (track.n_lanes - 1) * LANE_W)
    sim.set_vehicles(1, s=[s_ego + 500.0], lane=[0], v=[10.0])  # a quiet env next to it
    return sim


@pytest.mark.parametrize("track_name,s_ego", [("eval", 1200.0), ("train", 900.0), ("train", 3465.0)])
def test_truncation_to_20_nearest_in_dense_traffic(request, track_name, s_ego):
    """More than 20 vehicles in range (here on curves, and across the lap line): only the 20 nearest, in order."""
    track = request.getfixturevalue(f"{track_name}_track")
    rng = np.random.default_rng(int(s_ego))
    sim = dense_scene(track, s_ego, 1, rng)
    obs = Observer(sim).observe()
    n_in_range = check_env_against_reference(sim, obs, 0)
    assert n_in_range > N_OBJECTS + 10
    assert obs.obj_valid[0].all()
    # vehicles beyond the 20th distance exist in range and are left out
    ref_all, _ = reference_objects(sim, 0, k_max=1000)
    assert ref_all[N_OBJECTS][0] >= obs.obj_distance[0, -1]
    assert check_env_against_reference(sim, obs, 1) == 0 and not obs.obj_valid[1].any()
    if track_name == "eval":
        assert sim.vehicles.kappa[0, 0] != 0.0


def test_padding_is_cleared_when_fewer_vehicles_follow_a_full_list(train_track):
    rng = np.random.default_rng(0)
    sim = dense_scene(train_track, 300.0, 0, rng)
    observer = Observer(sim)
    obs = observer.observe()
    assert obs.obj_valid[0].all()
    sim.set_vehicles(0, s=[300.0, 320.0, 600.0], lane=[0, 1, 0], v=[10.0, 12.0, 5.0])
    obs = observer.observe()
    assert obs.obj_valid[0].sum() == 1 and obs.obj_slot[0, 0] == 1
    check_env_against_reference(sim, obs, 0)


# ---------------------------------------------------------------- ego tuple

def test_ego_tuple_lane_availability_and_travel_assist(train_track):
    sim = BatchSim(train_track, 3, params=NO_CUT_INS)
    for e, lane in enumerate([0, 1, 2]):
        sim.set_vehicles(e, s=[200.0 + 500.0 * e, 260.0 + 500.0 * e], lane=[lane, lane], v=[15.0, 14.0])
    obs = Observer(sim).observe()
    np.testing.assert_array_equal(obs.lane_id, [1, 2, 3])
    np.testing.assert_array_equal(obs.right_available, [False, True, True])
    np.testing.assert_array_equal(obs.left_available, [True, True, False])
    np.testing.assert_array_equal(obs.ta_state, [TA_NONE] * 3)
    check_ego_tuple(sim, obs)
    # limits of the zones the egos are in (s = 200, 700, 1200): 80, 70 and 50 km/h
    np.testing.assert_allclose(obs.speed_limit, [80 / 3.6, 70 / 3.6, 50 / 3.6])
    # a request is visible in the ego tuple: state and direction copied from the Travel Assist
    sim.step(np.array([CMD_LEFT, CMD_RIGHT, CMD_RIGHT]), np.array([15.0, 15.0, 15.0]))
    obs = Observer(sim).observe()
    np.testing.assert_array_equal(obs.ta_state, [TA_INSTANTIATED] * 3)
    np.testing.assert_array_equal(obs.ta_dir, [CMD_LEFT, CMD_RIGHT, CMD_RIGHT])
    check_ego_tuple(sim, obs)


# ---------------------------------------------------------------- scripted scenario

def test_scripted_car_ahead_and_car_alongside_on_the_left(train_track):
    sim = BatchSim(train_track, 1, params=NO_CUT_INS)
    # ego lane 1 at s = 100 (southern straight, heading east); same-lane car 10 m ahead (centres);
    # a car in the left lane alongside; a car in the right lane 30 m behind; a car 150 m ahead (out of range)
    sim.set_vehicles(0, s=[100.0, 110.0, 100.5, 70.0, 250.0], lane=[1, 1, 2, 0, 1], v=[20.0, 18.0, 21.0, 22.0, 19.0],
                     length=[4.7, 4.5, 12.0, 4.0, 4.5])
    obs = Observer(sim).observe()
    assert obs.obj_valid[0].tolist() == [True, True, True] + [False] * (N_OBJECTS - 3)
    assert obs.lane_id[0] == 2
    assert obs.ego_heading[0] == pytest.approx(0.0, abs=1e-12)
    # nearest first: the car alongside (0.5 m ahead, 3.75 m left), then the car ahead, then the one behind
    np.testing.assert_array_equal(obs.obj_slot[0, :3], [2, 1, 3])
    assert obs.obj_x[0, 0] == pytest.approx(0.5, abs=1e-9)
    assert obs.obj_y[0, 0] == pytest.approx(+3.75, abs=1e-9)
    assert obs.obj_lane_id[0, 0] == 3
    assert obs.obj_length[0, 0] == 12.0 and obs.obj_speed[0, 0] == 21.0
    assert obs.obj_x[0, 1] == pytest.approx(10.0, abs=1e-9)
    assert obs.obj_y[0, 1] == pytest.approx(0.0, abs=1e-9)
    assert obs.obj_lane_id[0, 1] == obs.lane_id[0]
    assert obs.obj_speed[0, 1] == 18.0 and obs.obj_length[0, 1] == 4.5
    assert obs.obj_distance[0, 1] == pytest.approx(10.0, abs=1e-9)
    assert obs.obj_x[0, 2] == pytest.approx(-30.0, abs=1e-9)
    assert obs.obj_y[0, 2] == pytest.approx(-3.75, abs=1e-9)
    assert obs.obj_lane_id[0, 2] == 1
    assert obs.obj_distance[0, 2] == pytest.approx(math.hypot(30.0, 3.75), abs=1e-9)


def test_scripted_ego_frame_on_a_heading_north_straight(train_track):
    """Eastern straight (s 1142.7 .. 1342.7) heads north: 'forward' is world +y, 'left' is world -x."""
    sim = BatchSim(train_track, 1, params=NO_CUT_INS)
    sim.set_vehicles(0, s=[1200.0, 1225.0, 1180.0], lane=[0, 0, 2], v=[10.0, 10.0, 10.0])
    obs = Observer(sim).observe()
    assert obs.ego_heading[0] == pytest.approx(math.pi / 2, abs=1e-9)
    np.testing.assert_array_equal(obs.obj_slot[0, :2], [2, 1])  # hypot(20, 7.5) = 21.4 < 25
    assert obs.obj_x[0, 0] == pytest.approx(-20.0, abs=1e-9)
    assert obs.obj_y[0, 0] == pytest.approx(7.5, abs=1e-9)
    assert obs.obj_x[0, 1] == pytest.approx(25.0, abs=1e-9)
    assert obs.obj_y[0, 1] == pytest.approx(0.0, abs=1e-9)


def test_scripted_car_behind_across_the_lap_line(train_track):
    """Ego at s = 10 (just after the lap line); a car 20 m before the line, on the last left arc (R 250)."""
    sim = BatchSim(train_track, 1, params=NO_CUT_INS)
    ref = train_track.ref_length_m
    sim.set_vehicles(0, s=[10.0, ref - 20.0], lane=[0, 0], v=[10.0, 10.0])
    obs = Observer(sim).observe()
    r, phi = 250.0, 20.0 / 250.0
    assert obs.obj_valid[0, 0] and obs.obj_slot[0, 0] == 1
    assert obs.obj_x[0, 0] == pytest.approx(-10.0 - r * math.sin(phi), abs=1e-6)
    # the arc turns left about a centre R to the left of the lap line: the car is slightly to the ego's left
    assert obs.obj_y[0, 0] == pytest.approx(+r * (1.0 - math.cos(phi)), abs=1e-6)


# ---------------------------------------------------------------- the arc cutoff (vehicles skipped unposed)

def test_max_close_separation_on_a_circle_and_a_hairpin():
    """The sample-pair search behind arc_cutoff_m, on shapes worked out by hand: on a circle of radius r the
    pairs within chord w are those within arc 2 r asin(w / 2r); on a thin loop (two 1 km straights 50 m apart)
    the far ends of the lap face each other, so nearly half a lap is 'close'."""
    from hwysim.observe import _max_close_separation

    r, h = 500.0, 1.0
    length = 2.0 * math.pi * r
    angles = np.arange(0.0, length, h) / r
    xs, ys = r * np.cos(angles), r * np.sin(angles)
    got = _max_close_separation(xs, ys, h, length, 120.0)
    assert got == pytest.approx(2.0 * r * math.asin(120.0 / (2.0 * r)), abs=h)

    straight, gap = 1000.0, 50.0
    u = np.arange(0.0, straight, h)
    xs = np.concatenate([u, [straight], u[::-1][:-1]])
    ys = np.concatenate([np.zeros(u.size), [gap / 2.0], np.full(u.size - 1, gap)])
    lap = float(xs.size) * h
    assert _max_close_separation(xs, ys, h, lap, 60.0) >= 0.45 * lap


@pytest.mark.parametrize("track_name", ["train", "eval"])
def test_no_two_road_points_beyond_the_arc_cutoff_are_in_range(request, track_name):
    """Random pairs of road points (any offset on the road) farther apart along the reference line than the
    cutoff are farther than the object range apart in the plane; the cutoff is short enough to skip most of
    a lap's vehicles."""
    from hwysim.observe import arc_cutoff_m

    track = request.getfixturevalue(f"{track_name}_track")
    sim = BatchSim(track, 1)
    a = sim.arrays
    cutoff = arc_cutoff_m(sim.road, OBJECT_RANGE_M, float(a.lane_width))
    assert OBJECT_RANGE_M <= cutoff < 0.05 * a.ref_length
    rng = np.random.default_rng(5)
    d_low, d_high = a.lane_offset.min() - a.lane_width / 2, a.lane_offset.max() + a.lane_width / 2
    nearest = np.inf
    for _ in range(20000):
        s1 = rng.uniform(0.0, a.ref_length)
        s2 = (s1 + rng.uniform(cutoff, a.ref_length - cutoff)) % a.ref_length
        x1, y1, _ = geometry.frenet_to_world(a, s1, rng.uniform(d_low, d_high))
        x2, y2, _ = geometry.frenet_to_world(a, s2, rng.uniform(d_low, d_high))
        nearest = min(nearest, math.hypot(x2 - x1, y2 - y1))
    assert nearest > OBJECT_RANGE_M


@pytest.mark.parametrize("track_name,seed", [("train", 4), ("eval", 12)])
def test_observation_with_the_cutoff_equals_the_one_posing_every_vehicle(request, track_name, seed):
    """The pruned object list is the full search's, bit for bit, over many steps of dense traffic."""
    track = request.getfixturevalue(f"{track_name}_track")
    sim = random_states(track, [15.0, 25.0, 35.0, 35.0], seed, n_steps=10)
    pruned, full = Observer(sim), Observer(sim)
    full.cutoff_m = sim.arrays.ref_length  # every vehicle posed
    skipped = 0
    for _ in range(60):
        sim.step(n_substeps=5)
        a, b = pruned.observe(), full.observe()
        for name, value in a._asdict().items():
            np.testing.assert_array_equal(value, getattr(b, name), err_msg=name)
        s = sim.vehicles.s
        separation = np.abs(s - s[:, :1])
        separation = np.minimum(separation, sim.arrays.ref_length - separation)
        skipped += int(np.sum((separation > pruned.cutoff_m) & sim.valid))
    assert skipped > 0.5 * 60 * int(sim.valid.sum())  # most vehicles are not posed
