"""The decision layer (planner/decision.py): hand-made logit sequences, and once through the real rollout."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT, TA_FAILED, TA_NONE
from planner.decision import LABEL_TO_COMMAND, DecisionLayer, DecisionSettings, logit_offset

K, L, R = int(CMD_KEEP), int(CMD_LEFT), int(CMD_RIGHT)
KEEP_LOGITS, LEFT_LOGITS, RIGHT_LOGITS = [3.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0], [0.0, 0.0, 3.0, 0.0]
ARGMAX = DecisionSettings.argmax()  # the paper's rule: the base that each unit test below changes one part of


def setting(**changes) -> DecisionSettings:
    return replace(ARGMAX, **changes)


def run(layer, sequence, env=0, start_step=0, every=5, available=True):
    """Feed one environment a list of step-0 logits, one decision every `every` steps; returns the requests."""
    requests = []
    for k, logits in enumerate(sequence):
        step = np.array([start_step + k * every])
        flag = np.array([available])
        requests.append(int(layer.decide(np.array([env]), np.array([logits], np.float32), step, flag, flag)[0]))
    return requests


def test_the_defaults_hold_5_decisions_cool_down_3_s_check_gaps_and_the_flags_share_them():
    from hwysim.commands.decision_flags import FLAGS

    assert DecisionLayer(1).settings == DecisionSettings(hold=5, cooldown_s=3.0, gap_check=True,
                                                         right_pass_cap=True) == DecisionSettings()
    assert not DecisionSettings().is_plain_argmax and DecisionSettings.argmax().is_plain_argmax
    assert {field: default for field, _, default, _ in FLAGS.values()} == DecisionSettings().to_dict()


def test_the_argmax_setting_is_the_plain_argmax_bit_for_bit():
    rng = np.random.default_rng(0)
    logits = np.round(rng.normal(size=(500, 3, 4)), 1).astype(np.float32)  # rounded: ties occur
    layer = DecisionLayer(3, DecisionSettings.argmax())
    assert layer.settings.is_plain_argmax and layer.offset is None
    for k, batch in enumerate(logits):
        envs, steps = np.arange(3), np.full(3, 5 * k)
        layer.observe(envs, np.full(3, TA_FAILED), steps)  # no cool-down in the argmax setting
        got = layer.decide(envs, batch, steps, np.zeros(3, bool), np.zeros(3, bool))
        want = LABEL_TO_COMMAND[torch.from_numpy(batch).argmax(dim=-1).numpy()]
        assert np.array_equal(got, want)


def test_a_bias_flips_the_argmax():
    logits = [2.0, 1.5, -5.0, 0.0]  # keep by 0.5
    assert run(DecisionLayer(1, ARGMAX), [logits]) == [K]
    assert run(DecisionLayer(1, setting(bias_left=0.6)), [logits]) == [L]
    assert run(DecisionLayer(1, setting(bias_left=0.4)), [logits]) == [K]
    assert run(DecisionLayer(1, setting(bias_right=7.1)), [logits]) == [R]


def test_the_prior_adjustment_subtracts_tau_log_prior():
    counts = [900, 50, 50, 0]  # prior 0.9, 0.05, 0.05; the empty class borrows the smallest count
    offset = logit_offset(setting(prior_tau=1.0), counts)
    assert np.allclose(offset, -np.log([0.9, 0.05, 0.05, 0.05]))
    counts = [900, 50, 30, 20]  # offsets 0.105, 2.996, 3.507, 3.912
    logits = [2.0, -0.5, -1.5, -5.0]  # keep wins by 2.5; adjusted: 2.105, 2.496, 2.007, -1.088
    assert run(DecisionLayer(1, setting(prior_tau=1.0), counts), [logits]) == [L]
    assert run(DecisionLayer(1, setting(prior_tau=0.5), counts), [logits]) == [K]  # 2.053 vs 0.998
    assert run(DecisionLayer(1, setting(prior_tau=-1.0), counts), [[0.0, 2.0, 0.0, 0.0]]) == [K]
    with pytest.raises(ValueError, match="class counts"):
        DecisionLayer(1, setting(prior_tau=1.0))


def test_hysteresis_needs_k_consecutive_votes_and_restarts_after_a_request():
    layer = DecisionLayer(1, setting(hold=3))
    votes = [LEFT_LOGITS, LEFT_LOGITS, KEEP_LOGITS, LEFT_LOGITS, LEFT_LOGITS, LEFT_LOGITS,  # request at the 6th
             LEFT_LOGITS, LEFT_LOGITS, RIGHT_LOGITS, RIGHT_LOGITS, RIGHT_LOGITS, LEFT_LOGITS]
    assert run(layer, votes) == [K, K, K, K, K, L, K, K, K, K, R, K]
    # a transition vote counts as keep and breaks the run
    layer = DecisionLayer(1, setting(hold=2))
    assert run(layer, [LEFT_LOGITS, [0, 0, 0, 5.0], LEFT_LOGITS, LEFT_LOGITS]) == [K, K, K, L]


def test_windowed_mean_probability_threshold():
    # p(left) = 0.7, 0.2, 0.9, 0.9 over a window of 2: means -, 0.45, 0.55, (restart) -, ...
    def logits(p_left):
        return [np.log(1.0 - p_left), np.log(p_left), -50.0, -50.0]

    layer = DecisionLayer(1, setting(hold=2, threshold=0.5))
    assert run(layer, [logits(0.7), logits(0.2), logits(0.9), logits(0.9), logits(0.9)]) == [K, K, L, K, L]
    # with a window of 1, p(left) 0.35 passes a threshold of 0.3 though keep is the argmax
    layer = DecisionLayer(1, setting(hold=1, threshold=0.3))
    assert run(layer, [logits(0.35), logits(0.25)]) == [L, K]


def test_cool_down_after_a_failed_change_and_after_a_refused_request():
    settings = setting(cooldown_s=1.0)  # 50 steps at dt 0.02 s
    layer = DecisionLayer(2, settings, dt=0.02)
    envs = np.array([0, 1])
    layer.observe(envs, np.array([TA_FAILED, TA_NONE]), np.array([100, 100]))
    assert run(layer, [LEFT_LOGITS] * 3, env=0, start_step=120, every=15) == [K, K, L]  # 120, 135: blocked; 150
    assert run(layer, [LEFT_LOGITS], env=1, start_step=120) == [L]  # the other environment is not blocked
    # a request toward a missing lane is sent (the Travel Assist refuses it) and starts the cool-down
    assert run(layer, [RIGHT_LOGITS] * 2, env=1, start_step=200, every=49, available=False) == [R, K]
    assert run(layer, [RIGHT_LOGITS], env=1, start_step=250) == [R]
    layer.observe(envs, np.array([TA_FAILED, TA_FAILED]), np.array([300, 300]))
    layer.reset(np.array([0]))  # a new episode forgets it
    assert run(layer, [LEFT_LOGITS], env=0, start_step=0) == [L]
    assert run(layer, [LEFT_LOGITS], env=1, start_step=310) == [K]


def test_min_interval_spaces_every_request_and_a_held_vote_goes_out_when_it_ends():
    layer = DecisionLayer(2, setting(min_interval_s=1.0), dt=0.02)  # 50 steps
    # a request at step 0; votes at 10, 20, 40 wait; at 50 the interval is over and the held vote is sent
    assert run(layer, [LEFT_LOGITS, RIGHT_LOGITS, RIGHT_LOGITS], every=10) == [L, K, K]
    assert run(layer, [RIGHT_LOGITS, RIGHT_LOGITS], start_step=40, every=10) == [K, R]
    assert run(layer, [LEFT_LOGITS], start_step=70) == [K]  # 20 steps after the last request
    assert run(layer, [LEFT_LOGITS], env=1, start_step=70) == [L]  # the other environment is free
    layer.reset(np.array([0]))
    assert run(layer, [LEFT_LOGITS], start_step=0) == [L]
    # with hold: the vote keeps its run while the interval blocks it (no fresh votes needed afterwards)
    layer = DecisionLayer(1, setting(hold=2, min_interval_s=1.0), dt=0.02)
    assert run(layer, [LEFT_LOGITS] * 8, every=10) == [K, L, K, K, K, K, L, K]


def test_gap_check_holds_a_ready_vote_until_the_lanes_are_clear():
    layer = DecisionLayer(2, setting(hold=2, gap_check=True), dt=0.02)
    clear = {"left": False}

    def is_clear(command):
        assert command.shape == (1,)
        return np.where(command == L, clear["left"], True)

    def decide(logits, step, env=0):
        flag = np.array([True])
        return int(layer.decide(np.array([env]), np.array([logits], np.float32), np.array([step]), flag, flag,
                                is_clear=is_clear)[0])

    assert [decide(LEFT_LOGITS, 5 * k) for k in range(4)] == [K, K, K, K]  # ready from the 2nd vote, not clear
    clear["left"] = True
    assert decide(LEFT_LOGITS, 20) == L  # sent at once: the run of votes was kept
    assert [decide(RIGHT_LOGITS, 25), decide(RIGHT_LOGITS, 30)] == [K, R]  # right is clear throughout
    with pytest.raises(ValueError, match="is_clear"):
        DecisionLayer(1, setting(gap_check=True)).decide(np.array([0]), np.array([LEFT_LOGITS], np.float32),
                                                         np.array([0]), np.array([True]), np.array([True]))
    # off, the check is never asked
    assert run(DecisionLayer(1, ARGMAX), [LEFT_LOGITS]) == [L]


def test_stored_settings_without_a_later_part_have_it_off():
    stored = {"bias_left": 0.0, "bias_right": 0.0, "prior_tau": 0.0, "hold": 5, "threshold": 0.0, "cooldown_s": 3.0}
    assert DecisionSettings.from_dict(stored) == DecisionSettings(gap_check=False, min_interval_s=0.0,
                                                                  right_pass_cap=False)
    with_gap = {**stored, "gap_check": True, "min_interval_s": 0.0}  # stored before the right-pass cap
    assert DecisionSettings.from_dict(with_gap) == DecisionSettings(right_pass_cap=False)
    assert DecisionSettings.from_dict(DecisionSettings().to_dict()) == DecisionSettings()


def test_bad_settings_are_refused():
    for settings, fragment in ((DecisionSettings(hold=0), "hold"), (DecisionSettings(threshold=1.5), "threshold"),
                               (DecisionSettings(cooldown_s=-1.0), "cool-down"),
                               (DecisionSettings(min_interval_s=-0.5), "min interval"),
                               (DecisionSettings(min_interval_s=float("inf")), "min_interval_s"),
                               (DecisionSettings(gap_check=1), "gap_check"),
                               (DecisionSettings(bias_left=float("nan")), "bias_left")):
        with pytest.raises(ValueError, match=fragment):
            DecisionLayer(1, settings)


# ---------------------------------------------------------------------------------------------- closed loop
def drive(track, normaliser, decision, steps=300, n_envs=2, density=10.0, interrupted=False):
    """Drive a random small model with `decision`; (commands (steps, E), refused (steps, E), decisions seen).
    refused: a request refused outright (no lane there), or with interrupted=True, one the Travel Assist's safety
    check interrupted."""
    from hwysim.observe import Observer
    from hwysim.sim import BatchSim
    from hwysim.state import EV_LC_INTERRUPTED, EV_LC_REFUSED
    from planner.model import Planner, make_config

    refusal_bits = EV_LC_INTERRUPTED if interrupted else EV_LC_REFUSED
    from planner.policy import ModelPolicy

    torch.manual_seed(0)
    model = Planner(make_config("mlp", "small"))
    sim = BatchSim(track, n_envs, max_density_per_km=max(15.0, density))
    sim.reset(np.arange(n_envs), np.full(n_envs, density), seed=4)
    policy = ModelPolicy(model, normaliser, sim, decision_period=0.1, decision=decision)
    policy.reset(np.arange(n_envs))
    seen = []  # (logits, requests) of every decision
    original = policy.decision.decide

    def spy(envs, logits, *rest, **options):
        requests = original(envs, logits, *rest, **options)
        seen.append((logits.copy(), requests.copy()))
        return requests

    policy.decision.decide = spy
    observer = Observer(sim)
    commands, refused = [], []
    for _ in range(steps):
        cmd_lane, cmd_speed = policy.act(observer.observe())
        commands.append(cmd_lane.copy())
        sim.step(cmd_lane, cmd_speed)
        refused.append((sim.episodes.events & refusal_bits) != 0)
    return np.array(commands), np.array(refused), seen


@pytest.fixture(scope="module")
def normaliser(planner_tiny_dataset):
    from hwysim.dataset.reader import Dataset
    from planner.normalise import Normaliser

    ds = Dataset(planner_tiny_dataset)
    return Normaliser.fit(ds, np.arange(len(ds)))


def test_in_the_rollout_the_argmax_setting_is_the_argmax_and_a_cool_down_spaces_refused_requests(eval_track,
                                                                                               normaliser):
    _, _, seen = drive(eval_track, normaliser, DecisionSettings.argmax(), steps=60)
    assert len(seen) == 12
    for logits, requests in seen:
        assert np.array_equal(requests, LABEL_TO_COMMAND[torch.from_numpy(logits).argmax(-1).numpy()])
    # a huge right bias: every decision votes right, and in the rightmost lane the request is refused
    always = DecisionSettings.argmax()
    commands, _, _ = drive(eval_track, normaliser, replace(always, bias_right=100.0), steps=400)
    spaced, refused, _ = drive(eval_track, normaliser, replace(always, bias_right=100.0, cooldown_s=2.0), steps=400)
    assert (commands == R).sum() > (spaced == R).sum() > 0
    assert refused.any()
    for env in range(spaced.shape[1]):
        sent = np.flatnonzero(spaced[:, env] == R)
        for first, second in zip(sent[:-1], sent[1:]):
            if refused[first, env]:
                assert second - first >= 100  # 2 s at 50 Hz


def test_eval_stores_the_decision_settings_and_refuses_bad_ones(planner_tiny_checkpoint, tmp_path):
    import json

    from helpers import assert_one_line_error, hwysim
    from hwysim.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(planner_tiny_checkpoint), "--episodes", "1", "--densities", "15",
                 "--max-steps", "200", "--out", str(out), "--no-progress", "--decision-hold", "3",
                 "--decision-cooldown", "2.5", "--decision-bias-left", "-1"]) == 0
    result = json.loads((out / "results.json").read_text())
    config = result["config"]
    assert [a["episodes"] for a in result["agreement"]] == [1]  # the model's calls against the expert's
    assert all(k in result["episodes"][0] for k in ("agree_left_hits", "agree_right_predicted", "agree_left_expert"))
    assert config["decision"] == {**DecisionSettings().to_dict(), "hold": 3, "cooldown_s": 2.5, "bias_left": -1.0}
    out = tmp_path / "eval-gap"
    assert main(["eval", "--checkpoint", str(planner_tiny_checkpoint), "--episodes", "1", "--densities", "15",
                 "--max-steps", "200", "--out", str(out), "--no-progress", "--decision-gap-check",
                 "--decision-min-interval", "10"]) == 0
    config = json.loads((out / "results.json").read_text())["config"]
    assert config["decision"] == {**DecisionSettings().to_dict(), "gap_check": True, "min_interval_s": 10.0}
    for flag, value in (("--decision-hold", "0"), ("--decision-threshold", "1.5"), ("--decision-cooldown", "nan"),
                        ("--decision-min-interval", "-1")):
        assert_one_line_error(hwysim("eval", "--checkpoint", str(planner_tiny_checkpoint), flag, value,
                                     "--out", str(tmp_path / "never"), "--no-progress"), flag)
    assert not (tmp_path / "never").exists()


def test_offline_replay_of_the_decision_layer(planner_tiny_dataset):
    from hwysim.dataset.reader import Dataset
    from planner.event_metrics import offline_requests, request_event_metrics

    ds = Dataset(planner_tiny_dataset)
    rows = np.arange(len(ds))
    logits = np.random.default_rng(1).normal(size=(rows.size, 4)).astype(np.float32)
    steps = ds.take("step", rows)
    plain = offline_requests(ds, rows, logits, setting())
    decided = steps % 5 == 0
    assert np.array_equal(plain[decided], LABEL_TO_COMMAND[logits[decided].argmax(-1)])
    assert not plain[~decided].any()
    held = offline_requests(ds, rows, logits, setting(hold=3))
    assert 0 < np.count_nonzero(held) < np.count_nonzero(plain)
    metrics = request_event_metrics(ds, rows, plain)
    assert metrics["event_both_expert"] == np.count_nonzero(ds.take("command", rows))
    assert 0 < metrics["event_both_predicted"] <= np.count_nonzero(plain)


def test_offline_replay_applies_the_gap_check_to_the_recorded_object_lists(planner_tiny_dataset):
    from hwysim.dataset.reader import Dataset
    from planner.event_metrics import EGO_LENGTH_M, offline_requests, recorded_observation
    from planner.gap_check import change_is_clear

    ds = Dataset(planner_tiny_dataset)
    rows = np.arange(len(ds))
    left = np.tile(np.float32(LEFT_LOGITS), (rows.size, 1))  # every decision votes left
    plain = offline_requests(ds, rows, left, setting())
    gated = offline_requests(ds, rows, left, setting(gap_check=True))
    clear = change_is_clear(np.full(rows.size, L), recorded_observation(ds, rows), rows, EGO_LENGTH_M)
    assert np.array_equal(gated, np.where(clear, plain, K))  # no hold: each decision's vote goes out when clear
    assert 0 < np.count_nonzero(gated) < np.count_nonzero(plain)


def test_decision_sweep_on_the_validation_split(planner_tiny_checkpoint, planner_tiny_dataset, tmp_path, capsys):
    import json

    from planner.decision_sweep import main as sweep_main

    out = tmp_path / "sweep.json"
    assert sweep_main(["--checkpoint", str(planner_tiny_checkpoint), "--data", str(planner_tiny_dataset),
                       "--bias", "0,2", "--hold", "1,3", "--cooldown", "0,2", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert len(results) == 8 and len(capsys.readouterr().out.splitlines()) == 8
    assert {r["decision"]["hold"] for r in results} == {1, 3}
    assert sweep_main(["--checkpoint", str(planner_tiny_checkpoint), "--data", str(planner_tiny_dataset),
                       "--gap-check", "0,1", "--min-interval", "0,10", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert {(r["decision"]["gap_check"], r["decision"]["min_interval_s"]) for r in results} == {
        (False, 0.0), (True, 0.0), (False, 10.0), (True, 10.0)}
    capsys.readouterr()
    for flag, value, named in (("--hold", "0", "hold"), ("--gap-check", "2", "gap-check"),
                               ("--min-interval", "-1", "min interval")):
        assert sweep_main(["--checkpoint", str(planner_tiny_checkpoint), "--data", str(planner_tiny_dataset),
                           flag, value]) == 2
        assert named in capsys.readouterr().err


def test_record_drives_with_the_decision_layer_and_reports_it(planner_tiny_checkpoint, tmp_path, capsys):
    import json

    from hwysim.cli import main

    assert main(["record", "--checkpoint", str(planner_tiny_checkpoint), "--steps", "200", "--out",
                 str(tmp_path / "rec"), "--decision-cooldown", "1.5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["decision"] == {**DecisionSettings().to_dict(), "cooldown_s": 1.5} and len(result["files"]) == 1


def test_closed_loop_sweep_drives_every_setting_on_the_training_track(planner_tiny_checkpoint, tmp_path, capsys):
    import json

    from planner.diagnostics.closed_loop_sweep import main as sweep_main

    out = tmp_path / "closed.json"
    assert sweep_main(["--checkpoint", f"tiny={planner_tiny_checkpoint}", "--setting", "argmax",
                       "--setting", "hold=100000", "--densities", "15", "--episodes", "2", "--max-steps", "600",
                       "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["policy"], r["setting"]) for r in rows] == [("expert", "-"), ("tiny", "argmax"),
                                                         ("tiny", "hold=100000")]
    assert len(capsys.readouterr().out.splitlines()) == 2 + 3
    # a hold longer than the episode: the model never requests a change, so it neither changes nor is refused
    assert rows[2]["lane_changes"] == 0 and rows[2]["ta_failures"] == 0
    assert sweep_main(["--checkpoint", str(planner_tiny_checkpoint), "--track", "eval"]) == 2
    assert "eval" in capsys.readouterr().err
    assert sweep_main(["--checkpoint", str(planner_tiny_checkpoint), "--setting", "hold=2,speed=3"]) == 2
    assert "speed" in capsys.readouterr().err
    assert sweep_main(["--checkpoint", str(planner_tiny_checkpoint), "--setting", "gap=2"]) == 2
    assert "0 or 1" in capsys.readouterr().err


def test_closed_loop_settings_name_their_parts_on_the_argmax():
    from planner.diagnostics.closed_loop_sweep import parse_setting

    assert parse_setting("argmax") == DecisionSettings.argmax()
    assert parse_setting("default") == DecisionSettings()
    assert parse_setting("hold=5,cooldown=3,gap=1,rpcap=1") == DecisionSettings()
    assert parse_setting("interval=10,gap=0") == setting(min_interval_s=10.0)


def test_in_the_rollout_the_gap_check_holds_a_change_while_a_car_is_alongside(train_track, normaliser):
    """The ego (middle lane, 25 m/s) with a car alongside in the left lane at its speed, and a model whose every
    decision votes left: without the gap check the request goes out and the Travel Assist's safety check
    interrupts it; with the check nothing is requested while the car is there, so nothing is interrupted."""
    from hwysim.observe import Observer
    from hwysim.sim import BatchSim
    from hwysim.state import EV_LC_INTERRUPTED, EV_LC_REQUESTED
    from planner.model import Planner, make_config
    from planner.policy import ModelPolicy

    def interrupted_and_requested(decision):
        torch.manual_seed(0)
        sim = BatchSim(train_track, 1)
        sim.set_vehicles(0, s=[100.0, 100.5], lane=[1, 2], v=[25.0, 25.0], length=[4.7, 4.5])
        policy = ModelPolicy(Planner(make_config("mlp", "small")), normaliser, sim, decision=decision)
        policy.reset(np.arange(1))
        observer = Observer(sim)
        events = 0
        for _ in range(150):  # 3 s: the car stays alongside
            cmd_lane, cmd_speed = policy.act(observer.observe())
            sim.step(cmd_lane, cmd_speed)
            events |= int(sim.episodes.events[0])
        return bool(events & EV_LC_INTERRUPTED), bool(events & EV_LC_REQUESTED)

    always_left = replace(DecisionSettings.argmax(), bias_left=100.0)
    assert interrupted_and_requested(always_left) == (True, True)
    assert interrupted_and_requested(replace(always_left, gap_check=True)) == (False, False)
