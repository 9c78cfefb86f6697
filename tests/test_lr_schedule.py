"""`hwysim train --lr-schedule constant|cosine` (planner/lr_schedule.py): the values, the rate each
optimiser step used, an exact resume, and the setting kept in (and held to by) the checkpoint."""

import math

import pytest
import torch

from helpers import assert_one_line_error, in_process
from hwysim.cli import main
from planner.checkpoint import load_checkpoint
from planner.lr_schedule import scheduled_lr

COMMON = ["--batch-size", "4", "--epochs", "1", "--limit-train-batches", "6", "--limit-val-batches", "1",
          "--log-every", "1", "--val-fraction", "0.25", "--no-progress", "--no-rerun", "--model", "transformer",
          "--seed", "5", "--lr", "0.01"]


def train_cli(*args) -> int:
    return main(["train", *[str(a) for a in args]])


def test_cosine_falls_from_the_base_rate_to_zero_and_constant_stays():
    assert [scheduled_lr(0.01, "constant", k, 10) for k in (0, 5, 9, 12)] == [0.01] * 4
    cosine = [scheduled_lr(0.01, "cosine", k, 10) for k in range(11)]
    assert cosine[0] == 0.01 and cosine[5] == pytest.approx(0.005, abs=1e-15) and cosine[10] == 0.0
    assert cosine[2] == pytest.approx(0.01 * (1 + math.cos(math.pi * 0.2)) / 2, rel=1e-15)
    assert all(a > b for a, b in zip(cosine, cosine[1:]))  # strictly decreasing
    assert scheduled_lr(0.01, "cosine", 15, 10) == 0.0  # past the end (a longer resume): stays at 0


@pytest.fixture(scope="module")
def cosine_runs(planner_tiny_dataset, tmp_path_factory):
    base = tmp_path_factory.mktemp("cosine")
    for name, extra in (("constant", []), ("cosine", ["--lr-schedule", "cosine"])):
        assert train_cli("--data", planner_tiny_dataset, "--out", base / name, *COMMON, *extra,
                         "--max-steps", "6") == 0
    # stopped after 3 steps, then resumed without --lr-schedule (the checkpoint's)
    assert train_cli("--data", planner_tiny_dataset, "--out", base / "resumed", *COMMON, "--lr-schedule", "cosine",
                     "--lr-decay-steps", "6", "--max-steps", "3") == 0
    stopped = load_checkpoint(base / "resumed" / "checkpoint.pt")
    assert train_cli("--data", planner_tiny_dataset, "--out", base / "resumed", "--resume", *COMMON,
                     "--max-steps", "6") == 0
    return base, stopped


def test_each_step_uses_the_scheduled_rate(cosine_runs):
    base, stopped = cosine_runs
    cosine = load_checkpoint(base / "cosine" / "checkpoint.pt")
    assert cosine["train_config"]["lr_schedule"] == "cosine" and cosine["global_step"] == 6
    assert cosine["train_config"]["lr_decay_steps"] == stopped["train_config"]["lr_decay_steps"] == 6
    assert cosine["optimizer_state"]["param_groups"][0]["lr"] == pytest.approx(scheduled_lr(0.01, "cosine", 5, 6))
    assert stopped["optimizer_state"]["param_groups"][0]["lr"] == pytest.approx(scheduled_lr(0.01, "cosine", 2, 6))
    assert cosine["history"][-1]["lr"] == pytest.approx(scheduled_lr(0.01, "cosine", 5, 6))
    constant = load_checkpoint(base / "constant" / "checkpoint.pt")
    assert constant["train_config"]["lr_schedule"] == "constant"
    assert constant["optimizer_state"]["param_groups"][0]["lr"] == 0.01
    # the first step is at the base rate in both, the later ones differ
    assert torch.equal(constant["curves"]["total"][:2], cosine["curves"]["total"][:2])
    assert not torch.equal(constant["model_state"]["neck.0.weight"], cosine["model_state"]["neck.0.weight"])


def test_a_resumed_cosine_run_equals_the_uninterrupted_one(cosine_runs):
    base, _ = cosine_runs
    a, b = (load_checkpoint(base / name / "checkpoint.pt") for name in ("cosine", "resumed"))
    assert b["global_step"] == 6 and b["train_config"]["lr_schedule"] == "cosine"
    for key in a["model_state"]:
        assert torch.equal(a["model_state"][key], b["model_state"][key]), key
    assert torch.equal(a["curves"]["total"], b["curves"]["total"])


def test_resume_refuses_another_schedule(cosine_runs, planner_tiny_dataset, capsys):
    run = cosine_runs[0] / "cosine"
    before = (run / "checkpoint.pt").read_bytes()
    code = train_cli("--data", planner_tiny_dataset, "--out", run, "--resume", *COMMON, "--lr-schedule", "constant",
                     "--max-steps", "8")
    assert_one_line_error(in_process(code, capsys), "--lr-schedule cosine", prefix="hwysim train: error:")
    code = train_cli("--data", planner_tiny_dataset, "--out", run, "--resume", *COMMON, "--lr-decay-steps", "9",
                     "--max-steps", "8")
    assert_one_line_error(in_process(code, capsys), "--lr-decay-steps 6", prefix="hwysim train: error:")
    assert (run / "checkpoint.pt").read_bytes() == before


def test_an_unknown_schedule_is_one_error_line(planner_tiny_dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train_cli("--data", planner_tiny_dataset, "--out", tmp_path / "r", *COMMON, "--lr-schedule", "linear")
    assert exit_info.value.code == 2
    assert "--lr-schedule" in capsys.readouterr().err and not (tmp_path / "r").exists()
