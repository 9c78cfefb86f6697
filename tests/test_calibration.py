"""`hwysim calibrate` (planner/calibration.py): the bias search on made-up rate curves, and once in closed loop
with the shipped model, where the printed flags must give `hwysim eval` the very figures the search measured."""
from __future__ import annotations

import json
import math
import shlex
from pathlib import Path

import numpy as np
import pytest

from hwysim.cli import build_parser, main
from hwysim.commands.decision_flags import decision_settings
from planner.calibration import search_bias

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "small" / "best.pt"


class Recorded:
    """A ratio curve that remembers where it was measured."""

    def __init__(self, curve):
        self.curve, self.at = curve, []

    def __call__(self, bias):
        self.at.append(bias)
        return self.curve(bias)


def test_search_halves_the_bracket_to_the_largest_bias_meeting_the_target():
    ratio = Recorded(lambda b: 2.0 * math.exp(b))  # 2x the expert's at bias 0; 1x at -ln 2
    bias, reached = search_bias(ratio, target_ratio=1.0, min_bias=-3.0, rounds=5)
    assert reached and ratio.curve(bias) <= 1.0
    assert -math.log(2.0) - 3.0 / 2 ** 5 <= bias <= -math.log(2.0)  # within the last bracket's width
    assert ratio.at[:2] == [0.0, -3.0] and len(ratio.at) == 2 + 5


def test_search_never_raises_the_rate_and_says_when_the_bracket_cannot_reach_it():
    low_rate = Recorded(lambda b: 0.8 + b)
    assert search_bias(low_rate, 1.0) == (0.0, True) and low_rate.at == [0.0]  # already at or below: bias 0
    stubborn = Recorded(lambda b: 5.0)
    assert search_bias(stubborn, 1.0, min_bias=-2.0) == (-2.0, False) and stubborn.at == [0.0, -2.0]
    with pytest.raises(ValueError, match="negative"):
        search_bias(stubborn, 1.0, min_bias=0.0)


def test_search_may_raise_a_rate_under_the_target_up_to_max_bias():
    ratio = Recorded(lambda b: 0.8 * math.exp(b))  # 0.8x at bias 0; 1x at ln 1.25
    bias, reached = search_bias(ratio, target_ratio=1.0, min_bias=-3.0, rounds=5, max_bias=2.0)
    assert reached and ratio.curve(bias) <= 1.0
    assert math.log(1.25) - 2.0 / 2 ** 5 <= bias <= math.log(1.25)  # within the last bracket's width
    assert ratio.at[:2] == [0.0, 2.0] and len(ratio.at) == 2 + 5 and -3.0 not in ratio.at
    low = Recorded(lambda b: 0.1 + 0.1 * b)  # under the target even at max_bias: max_bias itself
    assert search_bias(low, 1.0, max_bias=2.0) == (2.0, True) and low.at == [0.0, 2.0]
    with pytest.raises(ValueError, match="non-negative"):
        search_bias(low, 1.0, max_bias=-1.0)
    high = Recorded(lambda b: 2.0 * math.exp(b))  # over the target at 0: max_bias plays no part
    assert search_bias(high, 1.0, max_bias=2.0) == search_bias(Recorded(high.curve), 1.0)
    assert max(high.at) == 0.0


def test_search_on_a_noisy_curve_returns_a_measured_bias_that_met_the_target():
    rng = np.random.default_rng(0)
    for _ in range(50):
        noise = {}
        curve = Recorded(lambda b: noise.setdefault(b, 1.5 * math.exp(b) + rng.normal(0.0, 0.2)))
        bias, reached = search_bias(curve, target_ratio=1.0, rounds=4)
        if reached:
            assert bias in curve.at and noise[bias] <= 1.0
        else:
            assert bias == -3.0 and noise[-3.0] > 1.0


@pytest.mark.slow
def test_calibrate_closed_loop_and_its_flags_reproduce_its_figures(tmp_path, capsys):
    out = tmp_path / "calibration"
    argv = ["calibrate", "--checkpoint", str(SHIPPED), "--out", str(out), "--densities", "25", "--episodes", "2",
            "--max-steps", "1500", "--rounds", "1", "--target-ratio", "0.5", "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    result = json.loads((out / "calibration.json").read_text())
    assert (out / "table.md").read_text().count("| model |") == len(result["candidates"])
    biases = [c["bias"] for c in result["candidates"]]
    assert 0.0 in biases and result["bias"] in biases
    chosen = next(c for c in result["candidates"] if c["bias"] == result["bias"])
    at_zero = next(c for c in result["candidates"] if c["bias"] == 0.0)
    if at_zero["ratio"] > 0.5:  # the search went below 0: -3, then the midpoint
        assert sorted(biases) == [-3.0, -1.5, 0.0] and (chosen["ratio"] <= 0.5) == result["reached"]
    assert result["decision"]["bias_left"] == result["decision"]["bias_right"] == result["bias"]
    assert result["decision"]["gap_check"] and result["decision"]["hold"] == 5  # the rest of the layer as given
    # the printed eval command runs the calibrated layer, and gives the lane changes the search measured
    command = shlex.split(printed[-1].removeprefix("evaluate with: "))
    args = build_parser().parse_args(command[1:] + ["--out", str(tmp_path / "eval")])
    assert decision_settings(args).to_dict() == result["decision"]
    from hwysim.eval_protocol import evaluate_policies
    from hwysim.track import load_track

    rows = evaluate_policies(load_track("train"), [f"model={SHIPPED}"], [25.0], 2, 0, 1500, 2,
                             decision=decision_settings(args), progress=False)["json"]["summary"]
    lane_changes = rows[0]["left_lane_changes"]["mean"] + rows[0]["right_lane_changes"]["mean"]
    assert lane_changes == chosen["lane_changes"]


def summary(hold, reached, worst, failures=0.1):
    return {"hold": hold, "bias": -1.0, "reached": reached, "ratio": 1.0, "worst_time_ratio": worst,
            "time_to_finish_s": 220.0, "ta_failures": failures}


def test_the_kept_hold_is_the_least_slow_at_its_worst_density_of_those_that_reached_the_target():
    from planner.calibration import choose_hold

    assert choose_hold([summary(5, True, 1.087), summary(15, True, 1.036)]) == 1
    assert choose_hold([summary(5, True, 1.087), summary(15, False, 0.99)]) == 0  # 15 missed the target
    assert choose_hold([summary(5, False, 1.02), summary(15, False, 1.01)]) == 1  # none did: the least slow
    assert choose_hold([summary(5, True, 1.0, 0.3), summary(15, True, 1.0, 0.2)]) == 1  # then fewer failures
    assert choose_hold([summary(5, True, 1.0), summary(15, True, 1.0)]) == 0  # then the first given
    assert choose_hold([summary(5, True, None), summary(15, True, 1.2)]) == 1  # a density with no finish: last


def test_the_worst_density_time_ratio_is_the_largest_model_over_expert_ratio():
    from planner.calibration import hold_summary

    expert = {"5": {"time_to_finish_s": 200.0}, "25": {"time_to_finish_s": 250.0}}
    rows = {"5": {"time_to_finish_s": 210.0, "ta_failures": 0.2}, "25": {"time_to_finish_s": 250.0, "ta_failures": 0.4}}
    result = {"decision": {"hold": 15}, "bias": -0.5, "reached": True, "expert": {"densities": expert},
              "candidates": [{"bias": 0.0, "ratio": 1.5, "densities": {}},
                             {"bias": -0.5, "ratio": 1.1, "densities": rows}]}
    s = hold_summary(result)
    assert s["worst_time_ratio"] == pytest.approx(1.05) and s["time_to_finish_s"] == 230.0
    assert s["ta_failures"] == pytest.approx(0.3) and (s["hold"], s["ratio"]) == (15, 1.1)
    rows["25"]["time_to_finish_s"] = None  # no episode of a density finished
    assert hold_summary(result)["worst_time_ratio"] is None


def calibration_file(tmp_path, **decision) -> Path:
    from planner.decision import DecisionSettings

    path = tmp_path / "calibration.json"
    layer = {**DecisionSettings().to_dict(), "bias_left": -0.5, "bias_right": -0.5, **decision}
    path.write_text(json.dumps({"bias": -0.5, "decision": layer}))
    return path


def test_a_calibrated_bias_is_refused_with_another_layer_than_it_was_calibrated_with(tmp_path):
    from hwysim.errors import ConfigError

    path = calibration_file(tmp_path, hold=15)
    parse = build_parser().parse_args
    common = ["eval", "--out", str(tmp_path / "ev"), "--decision-bias-from", str(path)]
    with pytest.raises(ConfigError, match="calibrated with --decision-hold 15, this command has 5"):
        decision_settings(parse(common))
    settings = decision_settings(parse([*common, "--decision-hold", "15"]))
    assert settings.hold == 15 and settings.bias_left == settings.bias_right == -0.5
    with pytest.raises(ConfigError, match="--no-decision-gap-check|--decision-gap-check"):
        decision_settings(parse([*common, "--decision-hold", "15", "--no-decision-gap-check"]))
    older = tmp_path / "older.json"  # a result without the layer: only its bias is read
    older.write_text(json.dumps({"bias": -0.25}))
    assert decision_settings(parse(["eval", "--out", str(tmp_path), "--decision-bias-from", str(older)])).bias_left \
        == -0.25


@pytest.mark.slow
def test_calibrate_two_holds_drives_the_expert_once_and_keeps_the_least_slow(tmp_path, capsys, monkeypatch):
    import planner.calibration as calibration

    policies = []
    real = calibration.evaluate_policies

    def spy(track, labels, *args, **kwargs):
        policies.append(labels[0])
        return real(track, labels, *args, **kwargs)

    monkeypatch.setattr(calibration, "evaluate_policies", spy)
    out = tmp_path / "calibration"
    argv = ["calibrate", "--checkpoint", str(SHIPPED), "--out", str(out), "--densities", "25", "--episodes", "1",
            "--max-steps", "1500", "--rounds", "1", "--target-ratio", "0.5", "--decision-hold", "1,15",
            "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    result = json.loads((out / "calibration.json").read_text())
    assert policies.count("expert") == 1
    assert [r["decision"]["hold"] for r in result["holds"]] == [1, 15]
    summaries = result["hold_summaries"]
    kept = calibration.choose_hold(summaries)
    assert result["decision"]["hold"] == summaries[kept]["hold"] == result["holds"][kept]["decision"]["hold"]
    assert result["bias"] == result["holds"][kept]["bias"] == summaries[kept]["bias"]
    expert = result["expert"]["densities"]["25"]["time_to_finish_s"]
    for run, line in zip(result["holds"], summaries):  # each summary is its run's chosen candidate
        chosen = next(c for c in run["candidates"] if c["bias"] == run["bias"])
        time = chosen["densities"]["25"]["time_to_finish_s"]
        assert line["ratio"] == chosen["ratio"] and line["time_to_finish_s"] == time
        assert line["worst_time_ratio"] == (None if time is None else pytest.approx(time / expert))
    table = (out / "table.md").read_text()
    assert table.count("| model, hold 1 |") == len(result["holds"][0]["candidates"])
    assert table.count("(chosen)") == 1 and table.count("(kept)") == 1
    command = shlex.split(printed[-1].removeprefix("evaluate with: "))
    args = build_parser().parse_args(command[1:] + ["--out", str(tmp_path / "eval")])
    assert decision_settings(args).to_dict() == result["decision"]
    args = build_parser().parse_args(["eval", "--out", str(tmp_path / "e2"), "--decision-hold",
                                      str(result["decision"]["hold"]), "--decision-bias-from",
                                      str(out / "calibration.json")])
    assert decision_settings(args).to_dict() == result["decision"]
