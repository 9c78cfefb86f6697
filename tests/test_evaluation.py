"""Evaluation metrics on scripted runs with known answers, and the `hwysim eval` protocol end to end."""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import assert_one_line_error, hwysim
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


def test_eval_expert_protocol_is_reproducible(tmp_path):
    figures = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        result = hwysim("eval", "--policy", "expert", "--episodes", "2", "--max-steps", "1500", "--out", str(out),
                        "--no-progress")
        assert result.returncode == 0, result.stderr
        assert "| expert | 5 |" in result.stdout and "| expert | 25 |" in result.stdout
        assert (out / "table.md").read_text().startswith("| Policy |")
        data = json.loads((out / "results.json").read_text())
        assert len(data["episodes"]) == 6 and data["config"]["track"] == "eval"
        figures.append([{k: v for k, v in row.items()} for row in data["episodes"]])
    assert figures[0] == figures[1]


@pytest.mark.parametrize("args, fragment", [
    (("--densities", "5,70"), "densities"),
    (("--densities", "a,b"), "densities"),
    (("--track", "nowhere"), "nowhere"),
    (("--episodes", "0"), "episodes"),
    (("--policy", "expert,tailgater"), "tailgater"),
    (("--checkpoint", "/nonexistent/model.pt"), "checkpoint"),
    (("--out", "/proc/hwysim-cannot-write"), "not writable"),
])
def test_eval_bad_input_is_one_line(args, fragment):
    assert_one_line_error(hwysim("eval", *args, "--no-progress"), fragment)


@pytest.mark.slow
def test_eval_of_a_trained_checkpoint_beside_the_expert(planner_tiny_dataset, tmp_path, capsys):
    """A tiny trained model drives closed loop through the same protocol as the expert (rows for both); the
    commands run in this process (the CLI's own process contract is tested elsewhere)."""
    from hwysim.cli import main

    run = tmp_path / "run"
    assert main(["train", "--data", str(planner_tiny_dataset), "--out", str(run), "--model", "swap_aux", "--preset",
                 "small", "--epochs", "1", "--max-steps", "3", "--batch-size", "16", "--val-fraction", "0.5",
                 "--limit-val-batches", "4", "--no-progress", "--no-rerun"]) == 0, capsys.readouterr().err
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--policy", "expert", "--episodes", "1",
                 "--densities", "15", "--max-steps", "400", "--out", str(out), "--no-progress"]) == 0, \
        capsys.readouterr().err
    rows = json.loads((out / "results.json").read_text())["episodes"]
    assert sorted(r["policy"].split(" ")[0] for r in rows) == ["expert", "swap_aux"]
    assert all(r["steps"] > 0 for r in rows)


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


class ScriptedEgo:
    """The ego's lane commands by step of the episode (CMD_KEEP otherwise) at a fixed ACC set speed [m/s]."""

    def __init__(self, set_speed: float, commands: dict | None = None):
        self.set_speed, self.commands, self.t = set_speed, commands or {}, 0

    def reset(self, env_ids) -> None:
        self.t = 0

    def act(self, obs):
        command = self.commands.get(self.t, CMD_KEEP)
        self.t += 1
        return np.array([command], np.int64), np.array([self.set_speed], np.float64)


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


def test_expert_ranks_ahead_of_the_left_camper_at_every_density(eval_track):
    """Table 2's new columns reward keeping right and real overtakes: at 5, 15 and 25 veh/km (3 laps each) the
    expert has fewer keep-right violations and a higher left overtake ratio than the left-lane camper, and
    passes (nearly) nobody on the right."""
    from hwysim.eval_protocol import evaluate_policies

    result = evaluate_policies(eval_track, ["expert", "left-camper"], [5.0, 15.0, 25.0], 3, 0, 20_000, 18,
                               progress=False)
    summary = {(e["policy"], e["density"]): e for e in result["json"]["summary"]}
    for density in (5.0, 15.0, 25.0):
        expert, camper = summary[("expert", density)], summary[("left-camper", density)]
        assert expert["keep_right_violation_share"]["mean"] < camper["keep_right_violation_share"]["mean"], density
        assert expert["left_overtake_ratio"]["mean"] > camper["left_overtake_ratio"]["mean"], density
        assert expert["right_passes"]["mean"] <= 1 / 3, density  # at most one in the three episodes
        assert expert["collision"]["mean"] == 0.0


# ---------------------------------------------------------------- episodes named by what names them

def test_evaluation_episode_ids_depend_on_the_density_value_only():
    from hwysim.eval_protocol import evaluation_episode_id, evaluation_specs

    alone = [s.episode for s in evaluation_specs([15.0], 4)]
    among = [s.episode for s in evaluation_specs([5.0, 15.0, 25.0], 4) if s.density == 15.0]
    assert alone == among == [evaluation_episode_id(15.0, k) for k in range(4)]
    every = [s.episode for s in evaluation_specs([5.0, 15.0, 25.0, 15.5], 4)]
    assert len(set(every)) == len(every)  # no two episodes of a run share an id


def _spawn_is_capacity_independent(track) -> bool:
    """Whether BatchSim gives the same episode whatever its capacity."""
    states = []
    for max_density in (15.0, 25.0):
        sim = BatchSim(track, 1, max_density_per_km=max_density)
        sim.reset([7], [15.0], seed=0)
        count = int(sim.episodes.count[0])
        states.append(sim.state.vehicle_f[0][:, :count].copy())
    return states[0].shape == states[1].shape and np.array_equal(states[0], states[1])


def _eval_rows(out, *args):
    """`hwysim eval` of the expert in this process (a fresh process gives the same rows: the record test)."""
    from hwysim.cli import main

    assert main(["eval", "--policy", "expert", "--episodes", "2", "--max-steps", "1000", "--out", str(out),
                 "--no-progress", *args]) == 0
    return json.loads((out / "results.json").read_text())


def test_eval_of_one_density_drives_the_episodes_of_that_density_in_a_list(tmp_path, eval_track):
    """`--densities 15` sizes its simulator for 15 veh/km, `--densities 5,15,25` for 25: the 15 veh/km episodes
    must be the same. Guards against spawning that depends on the batch capacity (this test once skipped
    itself when it did, the very property it guards; now that is a failure)."""
    assert _spawn_is_capacity_independent(eval_track), "an episode depends on the simulator's capacity"
    alone = _eval_rows(tmp_path / "alone", "--densities", "15")["episodes"]
    among = [r for r in _eval_rows(tmp_path / "among", "--densities", "5,15,25")["episodes"] if r["density"] == 15.0]
    assert alone == among


@pytest.mark.parametrize("policy", ["expert", pytest.param("mobil", marks=pytest.mark.slow)])
def test_record_replays_an_evaluation_episode_bit_for_bit(tmp_path, policy):
    """`hwysim record --episode ID` with eval's policy, track, density, seed and step budget drives the very
    episode that `hwysim eval` drove (same final state fingerprint), whichever environment slot eval used.
    One density, so that both simulators have the same capacity before spawn.py's capacity fix."""
    from hwysim.cli import main

    # eval in this process, record in a fresh one: the fingerprint does not depend on the process either
    assert main(["eval", "--policy", policy, "--densities", "15", "--episodes", "3", "--max-steps", "1000",
                 "--seed", "4", "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    data = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert data["config"]["episode_ids"]["15"] == [r["episode"] for r in data["episodes"] if r["policy"] == policy]
    row = data["episodes"][-1]
    recorded = hwysim("record", "--policy", policy, "--track", "eval", "--density", "15", "--episode",
                      str(row["episode"]), "--seed", "4", "--steps", "1000", "--json", "--out", str(tmp_path / "rec"))
    assert recorded.returncode == 0, recorded.stderr
    (episode,) = json.loads(recorded.stdout)["episodes"]
    assert episode == {"episode": row["episode"], "steps": row["steps"],
                       "final_state_sha256": row["final_state_sha256"]}
    other = data["episodes"][0]
    assert other["final_state_sha256"] != row["final_state_sha256"]  # the fingerprint tells episodes apart


# ---------------------------------------------------------------- one row per checkpoint
# Guards against the pooled-checkpoint bug: `hwysim eval --checkpoint A/best.pt --checkpoint B/best.pt` with two
# checkpoints of one variant labelled both rows "mlp (best)", and the table and results.json pooled their
# episodes into one row.

TINY_TRAIN = ["--model", "mlp", "--batch-size", "4", "--epochs", "1", "--limit-train-batches", "1",
              "--limit-val-batches", "1", "--val-fraction", "0.25", "--no-progress", "--no-rerun", "--device", "cpu"]
TINY_EVAL = ["--episodes", "1", "--densities", "5", "--max-steps", "200", "--envs", "1", "--no-progress"]


@pytest.fixture(scope="module")
def two_mlp_runs(planner_tiny_dataset, tmp_path_factory):
    """Two one-step mlp runs (seeds 0 and 1) of one variant: runA/best.pt and runB/best.pt."""
    from hwysim.cli import main

    base = tmp_path_factory.mktemp("two_runs")
    for name, seed in (("runA", 0), ("runB", 1)):
        assert main(["train", "--data", str(planner_tiny_dataset), "--out", str(base / name), "--seed", str(seed),
                     *TINY_TRAIN]) == 0
    return base / "runA" / "best.pt", base / "runB" / "best.pt"


def _eval_in_process(out, *args) -> tuple[dict, str]:
    from hwysim.cli import main

    assert main(["eval", *map(str, args), "--out", str(out), *TINY_EVAL]) == 0
    return json.loads((out / "results.json").read_text()), (out / "table.md").read_text()


def test_two_checkpoints_of_one_variant_get_two_rows_labelled_by_their_run(two_mlp_runs, tmp_path, capsys):
    a, b = two_mlp_runs
    data, table = _eval_in_process(tmp_path / "eval", "--checkpoint", a, "--checkpoint", b)
    labels = ["mlp (runA/best)", "mlp (runB/best)"]
    assert [r["policy"] for r in data["episodes"]] == labels  # one episode each, never pooled
    assert sorted((e["policy"], e["episodes"]) for e in data["summary"]) == [(label, 1) for label in labels]
    assert data["config"]["labels"] == labels and data["config"]["policies"] == [str(a), str(b)]
    for label in labels:
        assert table.count(f"| {label} | 5 |") == 1, table
    # the two runs are different models: their rows are different episodes' figures, not copies
    assert data["episodes"][0]["final_state_sha256"] != data["episodes"][1]["final_state_sha256"]


def test_explicit_checkpoint_names_label_the_rows(two_mlp_runs, tmp_path, capsys):
    a, b = two_mlp_runs
    data, table = _eval_in_process(tmp_path / "eval", "--checkpoint", f"first={a}", "--checkpoint", f"second={b}",
                                   "--policy", "expert")
    assert [e["policy"] for e in data["summary"]] == ["expert", "first", "second"]
    assert "| first | 5 |" in table and "| second | 5 |" in table and "| expert | 5 |" in table


@pytest.mark.parametrize("values, label", [
    (["same={a}", "same={b}"], "same"),  # one explicit name twice
    (["{a}", "{a}"], "mlp (runA/best)"),  # one file twice
    (["expert={a}"], "expert"),  # a name of a built-in row (--policy expert)
])
def test_two_rows_with_one_label_are_refused_naming_them(two_mlp_runs, tmp_path, values, label, capsys):
    from helpers import in_process
    from hwysim.cli import main

    a, b = two_mlp_runs
    args = [x for v in values for x in ("--checkpoint", v.format(a=a, b=b))]
    code = main(["eval", *args, "--policy", "expert", "--out", str(tmp_path / "eval"), *TINY_EVAL])
    line = assert_one_line_error(in_process(code, capsys), repr(label), "NAME=PATH")
    assert str(a) in line
    assert not (tmp_path / "eval").exists()  # refused before --out is created
