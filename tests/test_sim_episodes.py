"""Episodes: reset (ego placement, traffic at a density, no overlaps), termination (collision, lap, step
budget), done environments stay frozen, and bad configuration at the BatchSim level (ConfigError)."""

import math

import numba
import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

import hwysim.sim
import hwysim.spawn
import hwysim.step
from hwysim.errors import ConfigError
from hwysim.jit import EntryCache
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.spawn import SPAWN_GAP_M
from hwysim.step import step_batch
from hwysim.state import (
    BEHAVIOUR_EGO, CMD_KEEP, CMD_LEFT, CMD_RIGHT, COLLISION_EGO_REAR_END, COLLISION_NONE, DONE_COLLISION, DONE_LAP,
    DONE_RUNNING, DONE_TIMEOUT, EF_CMD_SPEED, EI_CMD_LANE, EI_EVENTS, EV_COLLISION, EV_LAP, EV_TIMEOUT, TA_NONE,
)


def lane_min_scale(track, k):
    a = track.arrays
    return float(np.min(1.0 - a.seg_curvature * a.lane_offset[k]))


# ---------------------------------------------------------------- reset

def test_reset_puts_the_ego_in_varied_lanes_and_positions(train_track):
    n = 96
    sim = BatchSim(train_track, n)
    sim.reset(np.arange(n), 20.0, seed=0)
    lanes = sim.vehicles.lane[:, 0]
    s = sim.vehicles.s[:, 0]
    assert np.bincount(lanes, minlength=3).min() >= n // 6  # every lane, roughly evenly
    quarters = np.bincount((s / train_track.ref_length_m * 4).astype(int), minlength=4)
    assert quarters.min() >= n // 10  # all around the loop
    assert len(np.unique(s)) == n
    assert np.all(sim.vehicles.d[:, 0] == train_track.lane_offsets_m[lanes])
    assert np.all(sim.vehicles.behaviour[:, 0] == BEHAVIOUR_EGO)
    # the episode bookkeeping starts clean
    ep, ego = sim.episodes, sim.ego
    assert np.all(ep.done == 0) and np.all(ep.step == 0) and np.all(ep.done_reason == DONE_RUNNING)
    assert np.all(ep.collision_with == -1) and np.all(ep.collision_kind == COLLISION_NONE)
    assert np.all(ep.episode == np.arange(n)) and np.all(ep.density == 20.0)
    assert np.all(ego.ta_state == TA_NONE) and np.all(ego.ta_origin_lane == lanes)
    # the ego's set speed starts at the local limit
    assert np.allclose(ego.cmd_speed, train_track.speed_limit_mps(s))


@pytest.mark.parametrize("density", [5.0, 15.0, 35.0, 60.0])
def test_spawn_has_no_overlaps_and_safe_initial_speeds(train_track, density):
    n = 6
    L = train_track.ref_length_m
    sim = BatchSim(train_track, n, max_density_per_km=60.0)
    sim.reset(np.arange(n), density, seed=int(density))
    veh = sim.vehicles
    offsets = train_track.lane_offsets_m
    p = sim.params
    assert np.all(sim.episodes.count == math.floor(density * L / 1000.0 + 0.5) + 1)
    min_gap = np.inf
    for e in range(n):
        count = sim.episodes.count[e]
        lanes = veh.lane[e, :count]
        assert np.all(veh.lane_from[e, :count] == lanes) and np.all(veh.lc_duration[e, :count] == 0.0)
        assert np.all(veh.d[e, :count] == offsets[lanes])
        for k in range(train_track.n_lanes):
            members = np.nonzero(lanes == k)[0]
            if len(members) < 2:
                continue
            members = members[np.argsort(veh.s[e, members])]
            s = veh.s[e, members]
            lengths = veh.length[e, members]
            ds = np.diff(np.append(s, s[0] + L))  # to the next one in the lane, around the loop
            half_lengths = 0.5 * (lengths + np.roll(lengths, -1))
            # bumper gap along lane k: at least the reference distance x the lane's smallest length scale
            gaps = ds * lane_min_scale(train_track, k) - half_lengths
            min_gap = min(min_gap, gaps.min())
            # nobody starts inside its IDM safety gap: v <= (gap - s0) / T (gap as the simulator measures it,
            # with the length scale at the follower), and v <= desired speed
            local_gaps = ds * (1.0 - veh.kappa[e, members] * offsets[k]) - half_lengths
            v = veh.v[e, members]
            t_gap = veh.time_gap[e, members]
            assert np.all(v <= np.maximum(0.0, (local_gaps - p.idm_min_gap) / t_gap) + 1e-9)
            assert np.all((v >= 0.0) & (v <= veh.v_desired[e, members] + 1e-9))
    assert min_gap >= SPAWN_GAP_M - 1e-6
    # and the collision detector agrees after one step
    sim.step()
    assert np.all(sim.episodes.traffic_collisions == 0) and not sim.episodes.done.any()


def test_spawn_traffic_attributes(train_track):
    n = 8
    sim = BatchSim(train_track, n)
    sim.reset(np.arange(n), 35.0, seed=1, behaviour_mix=(0.2, 0.3, 0.5))
    veh, p = sim.vehicles, sim.params
    traffic = sim.valid.copy()
    traffic[:, 0] = False
    length, behaviour, factor = veh.length[traffic], veh.behaviour[traffic], veh.speed_factor[traffic]
    trucks = length >= 8.0
    assert 0.05 < trucks.mean() < 0.15  # truck_share 0.10
    assert np.all(behaviour[trucks] == 0)  # trucks are slow
    cars = ~trucks
    shares = np.bincount(behaviour[cars], minlength=3) / cars.sum()
    assert np.allclose(shares, (0.2, 0.3, 0.5), atol=0.06)
    bases = np.array([p.factor_slow, p.factor_normal, p.factor_fast])[behaviour]
    assert np.all(np.abs(factor - bases) <= 2 * p.factor_spread + 1e-12)
    assert np.std(factor[behaviour == 1]) > 0.5 * p.factor_spread  # per-vehicle spread
    assert np.all((length[cars] >= 3.8) & (length[cars] <= 5.2)) and np.std(length[cars]) > 0.2


def test_density_zero_gives_the_ego_alone(train_track):
    sim = BatchSim(train_track, 3)
    sim.reset(np.arange(3), 0.0, seed=4)
    assert np.all(sim.episodes.count == 1)
    for _ in range(100):
        sim.step()
    assert not sim.episodes.done.any()
    assert np.all(sim.vehicles.v[:, 1:] == 0.0) and np.all(sim.vehicles.s[:, 1:] == 0.0)  # unused slots
    x, y, _ = sim.world_poses()
    assert np.all(x[:, 1:] == 0.0) and np.all(x[:, 0] != 0.0)


def test_reset_of_some_environments_leaves_the_others_alone(train_track):
    sim = BatchSim(train_track, 4)
    sim.reset(np.arange(4), 10.0, seed=0)
    for _ in range(20):
        sim.step()
    before = sim.snapshot()
    sim.reset([7], [25.0], seed=3, env_ids=[2])
    after = sim.snapshot()
    for name in before:
        for e in (0, 1, 3):
            assert np.array_equal(before[name][e], after[name][e]), name
    assert sim.episodes.episode[2] == 7 and sim.episodes.step[2] == 0 and sim.episodes.density[2] == 25.0


# ---------------------------------------------------------------- termination

def frozen_parts(snap, e):
    """Everything of environment e except the inputs (commands) and the per-step event bits."""
    env_i = np.delete(snap["env_i"][e], [EI_CMD_LANE, EI_EVENTS])
    env_f = np.delete(snap["env_f"][e], [EF_CMD_SPEED])
    return snap["vehicle_f"][e], snap["vehicle_i"][e], env_i, env_f, snap["key"][e]


def test_ego_rear_end_collision_ends_the_episode_and_freezes_it(train_track):
    p = SimParams(cut_in_share=0.0)
    sim = BatchSim(train_track, 2, params=p)
    # env 0: ego at 30 m/s (set speed 35 m/s) 25 m behind a broken-down car in its lane (slot 2): it cannot stop
    sim.set_vehicles(0, s=[100.0, 500.0, 130.0], lane=[1, 0, 1], v=[30.0, 20.0, 0.0], speed_factor=[1.0, 1.0, 0.0],
                     ego_set_speed=35.0)
    sim.vehicles.lc_cooldown[0, 1:3] = 1e9
    sim.set_vehicles(1, s=[100.0], lane=[1], v=[25.0])  # env 1 keeps running
    events = []
    for _ in range(200):
        sim.step()
        events.append(int(sim.episodes.events[0]))
        if sim.episodes.done[0]:
            break
    ep = sim.episodes
    assert ep.done[0] == 1 and ep.done_reason[0] == DONE_COLLISION
    assert events[-1] & int(EV_COLLISION) and not any(ev & int(EV_COLLISION) for ev in events[:-1])
    assert ep.collision_with[0] == 2
    assert ep.collision_kind[0] == COLLISION_EGO_REAR_END
    assert ep.traffic_collisions[0] == 0
    assert sim.vehicles.v[0, 0] > 5.0  # it hit the car at speed, after braking hard
    assert sim.vehicles.accel[0, 0] == -p.acc_max_brake
    assert ep.step[0] == len(events)
    # a done environment no longer changes, whatever it is told
    frozen = frozen_parts(sim.snapshot(), 0)
    step_1 = int(ep.step[1])
    for t in range(30):
        sim.step(np.array([CMD_LEFT, CMD_KEEP]), np.array([10.0 + t, 25.0]))
        assert ep.events[0] == 0  # nothing happens any more
    for a, b in zip(frozen, frozen_parts(sim.snapshot(), 0)):
        assert np.array_equal(a, b)
    assert ep.step[1] == step_1 + 30  # while the other environment went on


def test_lap_ends_the_episode(train_track):
    sim = BatchSim(train_track, 1)
    v = 40.0
    sim.set_vehicles(0, s=[3000.0], lane=[0], v=[v])  # starting near the lap line: a lap is still a full lap
    steps = 0
    while not sim.episodes.done[0]:
        sim.step()
        steps += 1
        assert steps < 5000
    assert sim.episodes.done_reason[0] == DONE_LAP and sim.episodes.events[0] & int(EV_LAP)
    L = train_track.ref_length_m
    travelled = sim.vehicles.travelled[0, 0]
    assert L <= travelled < L + v * sim.params.dt + 1e-9
    assert sim.vehicles.s[0, 0] == pytest.approx((3000.0 + travelled) % L, abs=1e-6)
    frozen = frozen_parts(sim.snapshot(), 0)
    sim.step()
    assert all(np.array_equal(a, b) for a, b in zip(frozen, frozen_parts(sim.snapshot(), 0)))


def test_step_budget_ends_the_episode_at_max_steps(train_track):
    p = SimParams(max_steps=50)
    sim = BatchSim(train_track, 3, params=p)
    sim.reset(np.arange(3), 15.0, seed=2)
    for t in range(1, 50):
        sim.step()
        assert not sim.episodes.done.any() and np.all(sim.episodes.step == t)
        assert not np.any(sim.episodes.events & int(EV_TIMEOUT))
    sim.step()
    ep = sim.episodes
    assert np.all(ep.done == 1) and np.all(ep.done_reason == DONE_TIMEOUT) and np.all(ep.step == 50)
    assert np.all(ep.events & int(EV_TIMEOUT))
    frozen = [frozen_parts(sim.snapshot(), e) for e in range(3)]
    for _ in range(5):
        sim.step(np.array([CMD_RIGHT] * 3))
    for e in range(3):
        assert all(np.array_equal(a, b) for a, b in zip(frozen[e], frozen_parts(sim.snapshot(), e)))
    assert np.all(ep.step == 50)


def test_default_budget_is_20000_steps():
    assert SimParams().max_steps == 20_000 and SimParams().dt == 0.02


# ---------------------------------------------------------------- bad input

def one_line_config_error(excinfo):
    message = str(excinfo.value)
    assert message and "\n" not in message
    return message


@pytest.mark.parametrize("n_envs", [0, -3, 2.5, True])
def test_bad_number_of_environments(train_track, n_envs):
    with pytest.raises(ConfigError) as excinfo:
        BatchSim(train_track, n_envs)
    assert "environments" in one_line_config_error(excinfo)


@pytest.mark.parametrize("density", [-1.0, 61.0, float("nan")])
def test_bad_density(train_track, density):
    sim = BatchSim(train_track, 2, max_density_per_km=60.0)
    before = sim.snapshot()
    with pytest.raises(ConfigError) as excinfo:
        sim.reset(np.arange(2), [10.0, density], seed=0)
    assert "density" in one_line_config_error(excinfo)
    after = sim.snapshot()
    assert all(np.array_equal(before[k], after[k]) for k in before)  # nothing was reset
    with pytest.raises(ConfigError) as excinfo:
        BatchSim(train_track, 2, max_density_per_km=density)
    one_line_config_error(excinfo)


def test_density_above_the_simulators_capacity(train_track):
    sim = BatchSim(train_track, 1, max_density_per_km=20.0)
    with pytest.raises(ConfigError) as excinfo:
        sim.reset([0], [25.0])
    assert "max density" in one_line_config_error(excinfo)


@pytest.mark.parametrize("mix", [
    (0.5, 0.5, 0.5), (1.0, 0.0), (0.2, 0.3, 0.5, 0.0), (-0.2, 0.7, 0.5), (float("nan"), 0.5, 0.5),
    (0.5, float("nan"), 0.5), ("slow", 0.5, 0.5), [[0.3, 0.5, 0.2], [0.3, 0.3, 0.3]],
    [[0.3, 0.5, 0.2]],  # one row for two environments
    [[0.3, 0.5, 0.2]] * 3,  # three rows for two environments
])
def test_bad_behaviour_mix(train_track, mix):
    sim = BatchSim(train_track, 2)
    before = sim.snapshot()
    with pytest.raises(ConfigError) as excinfo:
        sim.reset(np.arange(2), 10.0, behaviour_mix=mix)
    assert "behaviour mix" in one_line_config_error(excinfo)
    after = sim.snapshot()
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_good_behaviour_mixes(train_track):
    sim = BatchSim(train_track, 2)

    def traffic():  # (E, N) bool: traffic slots in use, taken after the reset that filled them
        mask = sim.valid.copy()
        mask[:, 0] = False
        assert mask.sum(axis=1).min() >= 20  # 10 veh/km on 3.47 km: both environments have traffic
        return mask

    sim.reset(np.arange(2), 10.0, behaviour_mix=[1, 0, 0])
    assert np.all(sim.vehicles.behaviour[traffic()] == 0)
    sim.reset(np.arange(2), 10.0, behaviour_mix=np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]))
    cars = traffic() & (sim.vehicles.length < 8.0)
    assert cars.sum(axis=1).min() >= 10
    assert np.all(sim.vehicles.behaviour[0][cars[0]] == 2) and np.all(sim.vehicles.behaviour[1][cars[1]] == 1)


@pytest.mark.parametrize("seed", [-1, 1.5])
def test_bad_seed(train_track, seed):
    sim = BatchSim(train_track, 1)
    with pytest.raises(ConfigError) as excinfo:
        sim.reset([0], [10.0], seed=seed)
    assert "seed" in one_line_config_error(excinfo)


def test_bad_episode_ids_and_env_ids(train_track):
    sim = BatchSim(train_track, 2)
    with pytest.raises(ConfigError) as excinfo:
        sim.reset([-1, 0], 10.0)
    one_line_config_error(excinfo)
    with pytest.raises(ConfigError) as excinfo:
        sim.reset([0], 10.0, env_ids=[2])
    one_line_config_error(excinfo)


def test_bad_scripted_vehicles(train_track):
    sim = BatchSim(train_track, 1, max_density_per_km=5.0)
    with pytest.raises(ConfigError):
        sim.set_vehicles(0, s=[0.0, 10.0], lane=[0, 3], v=[1.0, 1.0])
    with pytest.raises(ConfigError):
        sim.set_vehicles(0, s=np.arange(sim.capacity + 1) * 20.0, lane=0, v=1.0)


def test_one_kernel_specialisation_whatever_the_arguments(train_track, monkeypatch):
    """Int-valued params (SimParams(cut_in_share=0)), one or many environments reset, a shared or a per-environment
    behaviour mix: BatchSim calls its numba kernels with the same argument types every time (each extra
    specialisation costs seconds of compile)."""
    calls = {}
    for name, kernel in list(vars(hwysim.sim).items()):
        if isinstance(kernel, CPUDispatcher):
            def recorder(*args, _kernel=kernel, _name=name):
                calls.setdefault(_name, set()).add(tuple(numba.typeof(a) for a in args))
                return _kernel(*args)
            monkeypatch.setattr(hwysim.sim, name, recorder)
    reset_kernel = hwysim.spawn.spawn_range  # what hwysim.spawn.spawn_batch (plain Python) runs on each range

    def record_reset(*args):
        calls.setdefault("spawn_range", set()).add(tuple(numba.typeof(a) for a in args))
        return reset_kernel(*args)
    monkeypatch.setattr(hwysim.spawn, "spawn_range", record_reset)
    entry_call = EntryCache.__call__

    def record_entry(cache, owners, args):  # the step, called through its machine-code entry
        calls.setdefault(cache.dispatcher.py_func.__name__, set()).add(tuple(numba.typeof(a) for a in args))
        return entry_call(cache, owners, args)
    monkeypatch.setattr(EntryCache, "__call__", record_entry)
    monkeypatch.setattr(hwysim.sim, "step_batch", step_batch)  # EntryCache needs the dispatcher itself
    sim = BatchSim(train_track, 3, params=SimParams(cut_in_share=0, ta_signal_time=2))
    assert sim.params.cut_in_share == 0.0 and sim.params.ta_signal_time == 2.0 and sim.params.max_steps == 20_000
    sim.reset([0], [10.0], env_ids=[1])
    sim.reset(np.arange(3), 10.0)
    sim.reset(np.arange(2), 10.0, env_ids=[0, 2], behaviour_mix=[[0.2, 0.3, 0.5], [0.5, 0.3, 0.2]])
    sim.reset([4], [10.0], env_ids=[0], behaviour_mix=np.array([[0.2, 0.3, 0.5]]))
    sim.step()
    default = BatchSim(train_track, 1)
    default.reset([0], [5.0])
    default.step(np.array([CMD_LEFT]), np.array([20.0]))
    default.world_poses()
    sim.world_poses()
    many = BatchSim(train_track, hwysim.spawn.SERIAL_BELOW_ENVS)  # reset on hwysim.threads' threads
    many.reset(np.arange(hwysim.spawn.SERIAL_BELOW_ENVS), 5.0)
    assert {"spawn_range", "step_batch"} <= set(calls) and len(calls) >= 3  # reset, step, world_poses recorded
    for name, signatures in calls.items():
        assert len(signatures) == 1, (name, signatures)
