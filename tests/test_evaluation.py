"""Evaluation metrics on scripted runs with known answers, and the `hwysim eval` protocol end to end."""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import assert_one_line_error, hwysim, run_scripted
from hwysim.evaluation import MetricsSink, summarise
from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP


class KeepLaneAndSetSpeed:
    """The ego keeps its lane and the set speed its scene gave it."""

    def __init__(self, sim):
        self.sim = sim

    def reset(self, env_ids):
        pass

    def act(self, obs):
        return np.full(self.sim.n_envs, CMD_KEEP), self.sim.ego.cmd_speed.copy()


def scripted_run(track, steps, params=None, **vehicles):
    """One scripted episode through the rollout loop, at most `steps` steps (ego keeps its lane and set
    speed); returns its metrics row and the simulator."""
    params = (params or SimParams(cut_in_share=0.0))._replace(max_steps=steps)
    sim = BatchSim(track, 1, max_density_per_km=5.0, params=params)
    sink = MetricsSink(sim, "scripted")
    run_scripted(sim, KeepLaneAndSetSpeed(sim), [sink], vehicles)
    return sink.episodes[0], sim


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


def test_scripted_left_overtake_is_counted_once(train_track):
    # ego in the middle lane passes a stopped car in the right lane
    row, _ = scripted_run(train_track, 600, s=[100.0, 150.0], lane=[1, 0], v=[15.0, 0.0],
                          speed_factor=[1.0, 0.0])
    assert row["left_overtakes"] == 1
    assert row["right_passes"] == 0
    assert row["left_overtake_ratio"] == pytest.approx(1.0)  # one traffic vehicle on the track


def test_pass_on_the_right_counts_as_right(train_track):
    row, _ = scripted_run(train_track, 600, s=[100.0, 150.0], lane=[0, 1], v=[15.0, 0.0],
                          speed_factor=[1.0, 0.0])
    assert row["right_passes"] == 1
    assert row["left_overtakes"] == 0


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
    rows = [{"policy": "p", "density": 5.0, "speed_diff_mps": 1.0, "time_to_finish_s": 100.0, "completed": True,
             "left_overtake_ratio": 0.5, "left_lane_changes": 2, "right_lane_changes": 1, "collision": False,
             "ego_fault": False, "ta_failures": 0},
            {"policy": "p", "density": 5.0, "speed_diff_mps": 3.0, "time_to_finish_s": None, "completed": False,
             "left_overtake_ratio": 0.0, "left_lane_changes": 0, "right_lane_changes": 1, "collision": True,
             "ego_fault": True, "ta_failures": 2}]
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
    (("--checkpoint", "/nonexistent/model.pt"), "checkpoint"),
    (("--out", "/proc/hwysim-cannot-write"), "not writable"),
])
def test_eval_bad_input_is_one_line(args, fragment):
    assert_one_line_error(hwysim("eval", *args, "--no-progress"), fragment)


@pytest.mark.slow
def test_eval_of_a_trained_checkpoint_beside_the_expert(tmp_path):
    """A tiny trained model drives closed loop through the same protocol as the expert (rows for both)."""
    from hwysim.dataset.collect import CollectConfig, collect

    data = tmp_path / "data"
    collect(data, CollectConfig(episodes=2, steps_per_episode=600, episodes_per_shard=2), n_envs=2,
            progress=False)
    run = tmp_path / "run"
    trained = hwysim("train", "--data", data, "--out", run, "--model", "swap_aux", "--preset", "small", "--epochs",
                     "1", "--max-steps", "3", "--batch-size", "16", "--val-fraction", "0.5", "--no-progress",
                     "--no-rerun", timeout=600)
    assert trained.returncode == 0, trained.stderr
    out = tmp_path / "eval"
    result = hwysim("eval", "--checkpoint", str(run / "checkpoint.pt"), "--policy", "expert", "--episodes", "1",
                    "--densities", "15", "--max-steps", "400", "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stderr
    rows = json.loads((out / "results.json").read_text())["episodes"]
    assert sorted(r["policy"].split(" ")[0] for r in rows) == ["expert", "swap_aux"]
    assert all(r["steps"] > 0 for r in rows)
