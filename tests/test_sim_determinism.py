"""Determinism (docs/concepts/road-and-tracks.md): the same (seed, episode) gives bit-identical trajectories whatever the thread
count and whatever other environments share the batch; different seeds give different episodes."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT, EI_EVENTS, EI_STEP

REPO = Path(__file__).resolve().parents[1]
STEPS = 300


def commands(t, n_envs, offset=0):
    """A fixed, varied command schedule: lane requests now and then, set speeds that change over time."""
    envs = np.arange(n_envs) + offset
    lane = np.full(n_envs, CMD_KEEP)
    lane[(t + 7 * envs) % 97 == 0] = CMD_LEFT
    lane[(t + 11 * envs) % 131 == 0] = CMD_RIGHT
    speed = 12.0 + 2.0 * (envs % 7) + 4.0 * np.sin(0.01 * t + envs)
    return lane, speed


def rollout(sim, steps, offset=0):
    for t in range(steps):
        sim.step(*commands(t, sim.n_envs, offset))


def assert_same(a, b, what=""):
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype and np.array_equal(a[name], b[name]), f"{what}: {name} differs"


ROLLOUT_SCRIPT = """
import sys
import numba
import numpy as np
sys.path.insert(0, {tests!r})
from test_sim_determinism import rollout
from hwysim.sim import BatchSim
from hwysim.track import load_track

sim = BatchSim(load_track("train"), 16)
sim.reset(np.arange(16), np.linspace(5.0, 35.0, 16), seed=9)
rollout(sim, {steps})
np.savez({out!r}, threads=numba.config.NUMBA_NUM_THREADS, **sim.snapshot())
"""


def test_identical_for_1_and_2_threads(tmp_path):
    results = {}
    for threads in (1, 2):
        out = tmp_path / f"threads{threads}.npz"
        script = ROLLOUT_SCRIPT.format(tests=str(REPO / "tests"), steps=STEPS, out=str(out))
        env = {**os.environ, "NUMBA_NUM_THREADS": str(threads)}
        done = subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        with np.load(out) as data:
            results[threads] = {name: data[name] for name in data.files}
        assert int(results[threads].pop("threads")) == threads
    assert_same(results[1], results[2], "1 vs 2 threads")
    assert results[1]["env_i"][:, EI_STEP].min() == STEPS  # every environment really ran


def test_an_episode_alone_equals_the_same_episode_inside_a_batch(train_track):
    episode, density, seed, slot = 5, 25.0, 3, 37
    alone = BatchSim(train_track, 1)
    alone.reset([episode], [density], seed=seed)
    rng = np.random.default_rng(0)
    n = 64
    batch = BatchSim(train_track, n)
    batch.reset(100 + np.arange(n), rng.uniform(0.0, 35.0, n), seed=seed,
                behaviour_mix=rng.dirichlet(np.ones(3), n))
    rollout(batch, 50)  # the batch has been running for a while when the episode starts in `slot`
    batch.reset([episode], [density], seed=seed, env_ids=[slot])
    a = alone.snapshot()
    b = batch.snapshot()
    for name in a:
        assert np.array_equal(a[name][0], b[name][slot]), name
    ta_states = set()
    for t in range(STEPS):
        lane, speed = commands(t, 1)
        others_lane, others_speed = commands(t + 50, n)
        others_lane[slot], others_speed[slot] = lane[0], speed[0]
        alone.step(lane, speed)
        batch.step(others_lane, others_speed)
        ta_states.add(int(alone.ego.ta_state[0]))
    a = alone.snapshot()
    b = batch.snapshot()
    for name in a:
        assert np.array_equal(a[name][0], b[name][slot]), name
    assert alone.episodes.step[0] == STEPS and not alone.episodes.done[0]
    assert len(ta_states) >= 3  # the episode saw Travel Assist activity, not just cruising


def test_same_seed_and_episode_twice_is_identical_other_seeds_differ(train_track):
    def run(seed, episodes):
        sim = BatchSim(train_track, 4)
        sim.reset(episodes, [5.0, 15.0, 25.0, 35.0], seed=seed)
        start = sim.snapshot()
        rollout(sim, 200)
        return start, sim.snapshot()

    first = run(1, [0, 1, 2, 3])
    again = run(1, [0, 1, 2, 3])
    assert_same(first[0], again[0], "reset")
    assert_same(first[1], again[1], "rollout")
    other_seed = run(2, [0, 1, 2, 3])
    other_episodes = run(1, [4, 5, 6, 7])
    for other in (other_seed, other_episodes):
        for e in range(4):
            assert not np.array_equal(first[0]["vehicle_f"][e], other[0]["vehicle_f"][e])  # other spawn
            assert not np.array_equal(first[1]["vehicle_f"][e], other[1]["vehicle_f"][e])
            assert first[0]["key"][e] != other[0]["key"][e]


def test_reset_overwrites_everything_of_the_previous_episode(train_track):
    fresh = BatchSim(train_track, 2)
    fresh.reset([3, 4], [20.0, 30.0], seed=5)
    used = BatchSim(train_track, 2)
    used.reset([0, 1], [35.0, 10.0], seed=6)
    rollout(used, 200)
    used.reset([3, 4], [20.0, 30.0], seed=5)
    assert_same(fresh.snapshot(), used.snapshot(), "reset after use")


@pytest.mark.parametrize("n_substeps", [2, 10])
def test_substeps_equal_single_steps(train_track, n_substeps):
    """step(n_substeps=k) equals k single steps, and its events are the OR of their events."""
    a = BatchSim(train_track, 3)
    b = BatchSim(train_track, 3)
    for sim in (a, b):
        sim.reset(np.arange(3), 20.0, seed=8)
    lane = np.array([CMD_LEFT, CMD_KEEP, CMD_RIGHT])
    speed = np.array([15.0, 20.0, 25.0])
    events = int(EI_EVENTS)
    differs_from_last = 0
    for _ in range(400 // n_substeps):
        a.step(lane, speed, n_substeps=n_substeps)
        ored = np.zeros(3, np.int64)
        for _ in range(n_substeps):
            b.step(lane, speed)
            ored |= b.episodes.events
        sa, sb = a.snapshot(), b.snapshot()
        for name in ("vehicle_f", "vehicle_i", "env_f", "key"):
            assert np.array_equal(sa[name], sb[name]), name
        assert np.array_equal(np.delete(sa["env_i"], events, axis=1), np.delete(sb["env_i"], events, axis=1))
        assert np.array_equal(a.episodes.events, ored)
        differs_from_last += int(np.any(ored != b.episodes.events))
    assert differs_from_last > 0  # some step's bits were not raised by the last substep: the OR was checked


def test_an_episode_does_not_depend_on_the_capacity_nor_the_slot(train_track):
    """(seed, episode, density, mix) alone name an episode: a simulator sized for 15 veh/km and one sized for
    60 veh/km, with the episodes in other slots, give the same vehicles (slots < count) and trajectories,
    incidents included."""
    small = BatchSim(train_track, 2, max_density_per_km=15.0)
    big = BatchSim(train_track, 3, max_density_per_km=60.0)
    assert big.capacity > 3 * small.capacity
    small.reset([4, 9], [15.0, 10.0], seed=3)
    big.reset([7, 9, 4], [50.0, 10.0, 15.0], seed=3)
    pairs = [(0, 2), (1, 1)]  # (slot in small, slot in big)

    def same():
        for a, b in pairs:
            n = int(small.episodes.count[a])
            assert n == big.episodes.count[b] and n > 1
            assert np.array_equal(small.state.vehicle_f[a][:, :n], big.state.vehicle_f[b][:, :n])
            assert np.array_equal(small.state.vehicle_i[a][:, :n], big.state.vehicle_i[b][:, :n])
            assert np.array_equal(small.state.env_f[a], big.state.env_f[b])
            assert np.array_equal(small.state.env_i[a], big.state.env_i[b])
            assert small.state.key[a] == big.state.key[b]

    same()
    for t in range(STEPS):
        lane, speed = commands(t, 2)
        small.step(lane, speed)
        big.step(np.array([CMD_KEEP, lane[1], lane[0]]), np.array([20.0, speed[1], speed[0]]))
    same()
    assert np.all(small.episodes.step == STEPS)


def test_episodes_with_incidents_at_the_same_ids_are_the_same_whatever_the_batch(train_track):
    """Which vehicle breaks down, when and for how long is part of the episode (drawn from its key)."""
    a = BatchSim(train_track, 64)
    a.reset(np.arange(64), 30.0, seed=5)
    with_incident = np.flatnonzero(a.episodes.incident_slot > 0)
    assert 0.15 * 64 < len(with_incident) < 0.6 * 64  # incident_share 0.35 of the episodes
    b = BatchSim(train_track, 1, max_density_per_km=30.0)
    for e in with_incident[:3]:
        b.reset([e], [30.0], seed=5)
        assert b.episodes.incident_slot[0] == a.episodes.incident_slot[e]
        assert b.episodes.incident_start[0] == a.episodes.incident_start[e]
        assert b.episodes.incident_end[0] == a.episodes.incident_end[e]


def test_seed_0_is_a_seed_like_any_other(train_track):
    """Guards against seed 0 handled as "no seed" (`if seed:` / `seed or clock`): two fresh simulators reset with
    seed 0 give the bit-identical episode start and rollout, and seed 0 differs from seed 1."""
    def run(seed):
        sim = BatchSim(train_track, 2)
        sim.reset([0, 1], [15.0, 30.0], seed=seed)
        start = sim.snapshot()
        rollout(sim, 100)
        return start, sim.snapshot()

    first, again, other = run(0), run(0), run(1)
    assert_same(first[0], again[0], "reset, seed 0")
    assert_same(first[1], again[1], "rollout, seed 0")
    for e in range(2):
        assert not np.array_equal(first[0]["vehicle_f"][e], other[0]["vehicle_f"][e])
        assert first[0]["key"][e] != other[0]["key"][e]
