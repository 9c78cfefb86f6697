"""planner/diagnostics/lane_change_probe.py: its per-lane summary of the object list, the expert's timer it reads back from
the commands, and a deterministic probe."""

import numpy as np
import pytest

from planner.diagnostics import lane_change_probe

pytest.importorskip("torch")


def test_lane_neighbours_picks_the_nearest_vehicle_ahead_and_behind_in_each_lane():
    probe = lane_change_probe
    # the ego in lane 2 of 3 at a 30 m/s limit; 5 object slots, the last one padding (lane 0)
    lane_id = np.array([2])
    obj_lane = np.array([[2, 2, 3, 1, 0]])
    obj_x = np.array([[50.0, 30.0, -10.0, 0.0, 5.0]])  # [m] forward of the ego's centre
    obj_speed = np.array([[20.0, 25.0, 33.0, 28.0, 99.0]])
    obj_length = np.array([[4.0, 4.0, 5.0, 4.0, 4.0]])
    f = probe.lane_neighbours(lane_id, obj_lane, obj_x, obj_speed, obj_length, np.array([30.0]))
    assert f.shape == (1, 6 * len(probe.RELATIVE_LANES))
    by_lane = dict(zip(probe.RELATIVE_LANES, f[0].reshape(len(probe.RELATIVE_LANES), 6)))
    # [ahead distance, ahead speed, behind distance, behind speed, ahead present, behind present]
    np.testing.assert_allclose(by_lane[0], [28.0, 25.0, 100.0, 0.0, 1.0, 0.0])  # the nearer of the two leaders
    np.testing.assert_allclose(by_lane[1], [100.0, 30.0, 7.5, 33.0, 0.0, 1.0])  # behind in the left lane
    np.testing.assert_allclose(by_lane[-1], [100.0, 30.0, -2.0, 28.0, 0.0, 1.0])  # alongside counts as behind
    np.testing.assert_allclose(by_lane[2], [100.0, 30.0, 100.0, 0.0, 0.0, 0.0])  # nobody; padding is not a car


def test_steps_since_previous_command_stays_within_the_episode():
    probe = lane_change_probe
    episode = np.array([0, 0, 0, 0, 0, 1, 1, 1])
    step = np.array([0, 1, 2, 3, 4, 0, 1, 2])
    command = np.array([0, 1, 0, 0, 2, 0, 0, 1])
    since = probe.steps_since_previous_command(episode, step, command, np.arange(8))
    # row 1's own command does not count; row 4's timer runs from row 1; episode 1 starts afresh
    np.testing.assert_array_equal(since, [np.inf, np.inf, 1, 2, 3, np.inf, np.inf, np.inf])


@pytest.mark.parametrize("features", ["raw", "lanes", "lanes+timer"])
def test_probe_is_deterministic_and_reports_the_trainers_metrics(planner_tiny_dataset, features):
    probe = lane_change_probe
    run = dict(features=features, steps=6, batch_size=64, train_every=1, val_every=1, seed=3, reports=2)
    first, again = probe.probe(str(planner_tiny_dataset), **run), probe.probe(str(planner_tiny_dataset), **run)
    assert first == again
    assert [h["step"] for h in first["history"]] == [3, 6]
    width = {"raw": 106 + 5, "lanes": 5 + 6 + 24, "lanes+timer": 5 + 6 + 24 + 1}[features]
    assert first["n_features"] == width
    for h in first["history"]:
        assert set(h["scores"]) == set(probe.DECISION_OFFSETS)
        assert all(0.0 <= s["macro_f1"] <= 1.0 for s in h["scores"].values())


def test_cooldown_share_counts_only_commands_after_a_first_one(planner_tiny_dataset):
    from planner.train import open_dataset

    share = lane_change_probe.cooldown_bound_share(str(planner_tiny_dataset))
    command = open_dataset(str(planner_tiny_dataset)).column("command")
    assert share["commands"] == int((command != 0).sum())
    assert 0 <= share["cooldown_bound"] <= share["with_previous"] <= share["commands"]
    assert share["left_bound"] <= share["left"] <= share["commands"]


def test_a_missing_dataset_is_one_line_and_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        lane_change_probe.main(["--data", str(tmp_path / "nope")])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such dataset directory" in err[0]
