"""Evaluation metrics (hwysim.eval_metrics, the paper's Table 2 cells) on scripted runs with known answers,
through the real rollout loop where the row is what is checked."""
from __future__ import annotations

import numpy as np
import pytest

from helpers import ScriptedEgo
from hwysim.eval_metrics import MetricsSink, summarise
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT, TA_NONE

SPEC = EpisodeSpec(episode=0, density=0.0, behaviour_mix=(0.3, 0.5, 0.2))


def scripted_runs(track, steps, scenes, params=None, command=None, trace=None):
    """Drive scripted environments (one per scene: set_vehicles keywords) for `steps` steps; episode metrics.

    The ego keeps its set speed; command(sim, t) -> (E,) CMD_* gives its lane requests (default: keep).
    Traffic never changes lanes (cooldown forever), so the scenes stay as scripted. trace(sim) is called
    after every step."""
    sim = BatchSim(track, len(scenes), max_density_per_km=5.0, params=params or SimParams(cut_in_share=0.0))
    for e, scene in enumerate(scenes):
        sim.set_vehicles(e, **scene)
    sim.vehicles.lc_cooldown[:, 1:] = 1.0e9
    observer = Observer(sim)
    sink = MetricsSink(sim, "scripted")
    for e in range(len(scenes)):
        sink.episode_started(sim, e, SPEC)
    ended: list[int] = []
    for t in range(steps):
        running = np.flatnonzero(sim.episodes.done == 0)
        if running.size == 0:
            break
        obs = observer.observe()
        cmd_lane = np.full(len(scenes), CMD_KEEP) if command is None else command(sim, t)
        cmd_speed = sim.ego.cmd_speed.copy()
        sink.before_step(sim, obs, cmd_lane, cmd_speed, running, sim.episodes.step[running].copy())
        sim.step(cmd_lane, cmd_speed)
        sink.after_step(sim, running, sim.episodes.step[running] - 1)
        if trace is not None:
            trace(sim)
        for e in running[sim.episodes.done[running] != 0]:
            sink.episode_ended(sim, int(e), SPEC)
            ended.append(int(e))
    order = [e for e in ended]
    for e in range(len(scenes)):
        if e not in ended:
            sink.episode_ended(sim, e, SPEC)
            order.append(e)
    rows = [None] * len(scenes)
    for e, row in zip(order, sink.episodes):  # episode_ended order -> scene order
        rows[e] = row
    return rows, sim


def scripted_run(track, steps, params=None, command=None, **vehicles):
    """scripted_runs for one scene."""
    rows, sim = scripted_runs(track, steps, [vehicles], params=params, command=command)
    return rows[0], sim


def test_speed_difference_is_mean_abs_difference_to_the_limit(train_track):
    # zone 0 of the train track: 0-700 m at 80 km/h; 20 s at 15 m/s stays inside it
    row, _ = scripted_run(train_track, 1000, s=[10.0], lane=[0], v=[15.0])
    assert row["speed_diff_mps"] == pytest.approx(80 / 3.6 - 15.0, abs=1e-6)
    assert not row["completed"] and row["time_to_finish_s"] is None


def test_lap_time_of_a_lone_ego(train_track):
    v = 12.0
    row, sim = scripted_run(train_track, 40_000, s=[0.0], lane=[0], v=[v])
    assert row["completed"]
    assert row["time_to_finish_s"] == pytest.approx(train_track.lane_lengths_m[0] / v, rel=0.005)
    assert row["left_overtakes"] == 0 and row["collision"] is False


def test_a_pass_without_a_lane_change_is_not_an_overtake(train_track):
    # ego in the middle lane passes a stopped car in the right lane: it never followed it, nor changed lanes
    row, _ = scripted_run(train_track, 600, s=[100.0, 150.0], lane=[1, 0], v=[15.0, 0.0],
                          speed_factor=[1.0, 0.0])
    assert row["left_overtakes"] == 0 and row["right_passes"] == 0
    assert row["left_lane_changes"] == 0


def left_at_start(sim, t):
    return np.full(sim.n_envs, CMD_LEFT if t == 0 else CMD_KEEP)


def test_following_then_passing_after_a_left_change_is_an_overtake(train_track):
    # ego behind a slow car in the right lane changes left and passes it: one overtake, counted once
    row, _ = scripted_run(train_track, 1500, s=[100.0, 140.0], lane=[0, 0], v=[15.0, 8.0],
                          speed_factor=[1.0, 8.0 / (80 / 3.6)], command=left_at_start)
    assert row["left_lane_changes"] == 1
    assert row["left_overtakes"] == 1 and row["right_passes"] == 0
    assert row["left_overtake_ratio"] == pytest.approx(1.0)  # one traffic vehicle on the track


def test_passing_a_followed_car_that_moved_right_is_not_an_overtake(train_track):
    """The ego follows a slow car in the middle lane; the car moves to the right lane and the ego, keeping its
    lane, passes it: it followed it, but passed it without a left change."""

    def car_moves_right(sim, t):
        if t == 100:  # a 3.5 s lateral motion from lane 1 to lane 0
            v = sim.vehicles
            v.lane[0, 1], v.lane_from[0, 1], v.lc_duration[0, 1], v.lc_elapsed[0, 1] = 0, 1, 3.5, 0.0
        return np.array([CMD_KEEP])

    row, sim = scripted_run(train_track, 1500, s=[100.0, 130.0], lane=[1, 1], v=[12.0, 8.0],
                            speed_factor=[1.0, 8.0 / (80 / 3.6)], ego_set_speed=15.0, command=car_moves_right)
    assert sim.vehicles.s[0, 0] > sim.vehicles.s[0, 1] + 20.0  # passed it
    assert row["left_overtakes"] == 0 and row["right_passes"] == 0 and row["left_lane_changes"] == 0


@pytest.mark.parametrize("v_ego, expected", [(20.0, 1), (15.0, 0)])
def test_pass_on_the_right_counts_above_the_congestion_speed(train_track, v_ego, expected):
    """The ego in the right lane passes a stopped car in the middle lane: a right pass at 72 km/h, none at 54 km/h
    (below the congestion speed, 60 km/h, lanes flow independently)."""
    row, _ = scripted_run(train_track, 900, s=[100.0, 200.0], lane=[0, 1], v=[v_ego, 0.0],
                          speed_factor=[1.0, 0.0])
    assert row["right_passes"] == expected
    assert row["left_overtakes"] == 0


@pytest.mark.parametrize("what, scene, share", [
    ("middle lane, right lane empty", dict(s=[100.0], lane=[1], v=[15.0]), 1.0),
    ("right lane", dict(s=[100.0], lane=[0], v=[15.0]), 0.0),
    ("middle lane, a car 60 m ahead in the right lane at the same speed",
     dict(s=[100.0, 160.0], lane=[1, 0], v=[15.0, 15.0], speed_factor=[1.0, 15.0 / (80 / 3.6)]), 0.0),
    ("middle lane, a car 3 m behind the ego's rear bumper in the right lane",
     dict(s=[100.0, 100.0 - 4.6 - 3.0], lane=[1, 0], v=[15.0, 15.0], speed_factor=[1.0, 15.0 / (80 / 3.6)]), 0.0),
    ("middle lane, a car 250 m ahead in the right lane at the same speed (beyond 10 s x 15 m/s)",
     dict(s=[100.0, 350.0], lane=[1, 0], v=[15.0, 15.0], speed_factor=[1.0, 15.0 / (80 / 3.6)]), 1.0),
])
def test_keep_right_violation_counted_when_the_right_lane_is_free(train_track, what, scene, share):
    row, _ = scripted_run(train_track, 200, **scene)
    assert row["keep_right_violation_share"] == pytest.approx(share), what


def test_being_overtaken_is_not_a_pass(train_track):
    # a fast car from behind in the left lane overtakes the slow ego
    row, _ = scripted_run(train_track, 600, s=[150.0, 100.0], lane=[0, 1], v=[8.0, 20.0],
                          speed_factor=[1.0, 1.0], ego_set_speed=8.0)
    assert row["left_overtakes"] == 0 and row["right_passes"] == 0


def test_rear_end_collision_is_the_egos_fault(train_track):
    row, _ = scripted_run(train_track, 600, s=[100.0, 140.0], lane=[0, 0], v=[20.0, 0.0],
                          speed_factor=[1.0, 0.0], ego_set_speed=20.0,
                          params=SimParams(cut_in_share=0.0, acc_max_brake=0.5))
    assert row["collision"] and row["ego_fault"]
    assert row["collision_kind"] == "ego_rear_end"


def test_being_rear_ended_is_not_the_egos_fault(train_track):
    row, _ = scripted_run(train_track, 300, s=[100.0, 93.0], lane=[0, 0], v=[0.0, 30.0],
                          speed_factor=[1.0, 1.5], ego_set_speed=0.0,
                          params=SimParams(cut_in_share=0.0, max_brake=1.0))
    assert row["collision"] and not row["ego_fault"]
    assert row["collision_kind"] == "rear_ended"


def test_summary_means_and_time_over_completed_only():
    extra = {"mean_speed_mps": 15.0, "left_overtakes": 1, "right_passes": 0, "keep_right_violation_share": 0.1}
    rows = [{"policy": "p", "density": 5.0, "speed_diff_mps": 1.0, "time_to_finish_s": 100.0, "completed": True,
             "left_overtake_ratio": 0.5, "left_lane_changes": 2, "right_lane_changes": 1, "collision": False,
             "ego_fault": False, "ta_failures": 0, **extra},
            {"policy": "p", "density": 5.0, "speed_diff_mps": 3.0, "time_to_finish_s": None, "completed": False,
             "left_overtake_ratio": 0.0, "left_lane_changes": 0, "right_lane_changes": 1, "collision": True,
             "ego_fault": True, "ta_failures": 2, **extra}]
    (entry,) = summarise(rows)
    assert entry["speed_diff_mps"]["mean"] == pytest.approx(2.0)
    assert entry["speed_diff_mps"]["std"] == pytest.approx(1.0)
    assert entry["time_to_finish_s"] == {"mean": 100.0, "std": 0.0, "n": 1}
    assert entry["completed"]["mean"] == pytest.approx(0.5)
    assert entry["collision"]["mean"] == pytest.approx(0.5)


def test_exact_table_row_of_a_scripted_scene(train_track):
    """Two scripted episodes, one Table 2 row. Episode 0: the ego (20 m/s, right lane) follows car A and changes
    left at once, passes A (an overtake) and then car B in the right lane (never followed: no overtake), and asks
    for a right change while B is alongside: Interrupted, Failed. Episode 1: the ego runs into a stopped car
    (its fault). 2 + 1 traffic vehicles: ratios 1/2 and 0."""
    from hwysim.eval_metrics import format_table

    limit = 80 / 3.6
    scenes = [dict(s=[100.0, 150.0, 260.0], lane=[0, 0, 0], v=[20.0, 10.0, 12.0],
                   speed_factor=[1.0, 10.0 / limit, 12.0 / limit]),
              dict(s=[100.0, 125.0], lane=[0, 0], v=[30.0, 0.0], speed_factor=[1.0, 0.0])]
    asked_right = [False]

    def command(sim, t):
        cmd = np.full(2, CMD_KEEP)
        if t == 0:
            cmd[0] = CMD_LEFT
        v = sim.vehicles
        alongside = abs(v.s[0, 0] - v.s[0, 2]) < 1.0 and v.lane[0, 0] == 1
        if alongside and not asked_right[0] and sim.ego.ta_state[0] == TA_NONE:
            cmd[0] = CMD_RIGHT
            asked_right[0] = True
        return cmd

    speeds = []

    def trace(sim):
        speeds.append(sim.vehicles.v[0, 0])

    rows, sim = scripted_runs(train_track, 1500, scenes, command=command, trace=trace)
    assert asked_right[0]
    r0, r1 = rows
    assert (r0["left_overtakes"], r0["right_passes"], r0["left_lane_changes"], r0["right_lane_changes"],
            r0["ta_failures"], r0["collision"]) == (1, 0, 1, 0, 1, False)
    assert r1["collision"] and r1["collision_kind"] == "ego_rear_end" and r1["steps"] < 100
    (entry,) = summarise(rows)
    row = format_table([entry]).splitlines()[2]
    sd = np.array([r0["speed_diff_mps"], r1["speed_diff_mps"]])
    ms = np.array([r0["mean_speed_mps"], r1["mean_speed_mps"]])
    kr = np.array([r0["keep_right_violation_share"], 0.0])
    assert r1["keep_right_violation_share"] == 0.0
    assert 0.0 < kr[0] < 1.0  # in the middle lane with the right lane free for part of the time
    expected = (f"| scripted | 0 | {sd.mean():.2f} ± {sd.std():.2f} | {ms.mean():.2f} ± {ms.std():.2f} | n/a | 0% | "
                f"0.250 ± 0.250 | 0.00 ± 0.00 | {kr.mean():.3f} ± {kr.std():.3f} | 0.5 ± 0.5 | 0.0 ± 0.0 | "
                f"1 (1) | 0.5 ± 0.5 |")
    assert row == expected
    # the speed figures themselves, from the trace: the speed difference to the 80 km/h limit of s 0..700
    assert r0["speed_diff_mps"] == pytest.approx(np.mean(np.abs(limit - np.array([20.0] + speeds[:-1]))), rel=1e-9)
    travelled = sim.vehicles.travelled[0, 0]
    assert r0["mean_speed_mps"] == pytest.approx(travelled / (1500 * sim.params.dt))


def test_table_row_of_a_right_change_and_a_collision_not_the_egos_fault(train_track):
    """Two scripted episodes through the real rollout loop (hwysim.rollout.run_episodes) into one MetricsSink,
    then one Table 2 row. Episode A: the ego alone in the middle lane asks for a right change at once, and it
    succeeds. Episode B: the ego stands still in the right lane and a car from behind (30 m/s, 1 m/s2 brakes)
    runs into it: a collision, not the ego's fault.

    Guards against two bugs the other exact-row test cannot see (its one collision is the ego's fault, its one
    right change fails): a "Collisions (ego fault)" cell that counts every collision as the ego's, and a right
    lane change counter that counts nothing."""
    from helpers import run_scripted
    from hwysim.eval_metrics import format_table

    params = SimParams(cut_in_share=0.0, risky_cut_in_share=0.0, competition_share=0.0, incident_share=0.0,
                       max_brake=1.0, max_steps=500)
    sim = BatchSim(train_track, 1, max_density_per_km=5.0, params=params)
    sink = MetricsSink(sim, "scripted")

    def traffic_keeps_its_lane(sim, env):
        sim.vehicles.lc_cooldown[env, 1:] = 1.0e9

    run_scripted(sim, ScriptedEgo(20.0, {0: CMD_RIGHT}), [sink], dict(s=[100.0], lane=[1], v=[20.0]),
                 spec=EpisodeSpec(episode=0, density=0.0, behaviour_mix=(0.3, 0.5, 0.2)))
    run_scripted(sim, ScriptedEgo(0.0), [sink],
                 dict(s=[100.0, 93.0], lane=[0, 0], v=[0.0, 30.0], speed_factor=[1.0, 1.5], ego_set_speed=0.0),
                 spec=EpisodeSpec(episode=1, density=0.0, behaviour_mix=(0.3, 0.5, 0.2)),
                 prepare=traffic_keeps_its_lane)
    a, b = sink.episodes
    assert (a["right_lane_changes"], a["left_lane_changes"], a["ta_failures"], a["collision"]) == (1, 0, 0, False)
    assert a["steps"] == 500 and a["rightmost_lane_share"] > 0.0  # ran to the step budget, ended in lane 0
    assert b["collision"] and b["collision_kind"] == "rear_ended" and not b["ego_fault"] and b["steps"] < 100
    (entry,) = summarise(sink.episodes)
    row = format_table([entry]).splitlines()[2]
    sd = np.array([a["speed_diff_mps"], b["speed_diff_mps"]])
    ms = np.array([a["mean_speed_mps"], b["mean_speed_mps"]])
    kr = np.array([a["keep_right_violation_share"], b["keep_right_violation_share"]])
    expected = (f"| scripted | 0 | {sd.mean():.2f} ± {sd.std():.2f} | {ms.mean():.2f} ± {ms.std():.2f} | n/a | 0% | "
                f"0.000 ± 0.000 | 0.00 ± 0.00 | {kr.mean():.3f} ± {kr.std():.3f} | 0.0 ± 0.0 | 0.5 ± 0.5 | "
                f"1 (0) | 0.0 ± 0.0 |")
    assert row == expected
