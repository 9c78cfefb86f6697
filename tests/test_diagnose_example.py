"""planner/diagnostics/diagnose.py: its shadow expert and its offline metrics agree with what they re-measure."""

import pytest

from planner.diagnostics import diagnose
from hwysim.cli import main as hwysim_main
from planner.checkpoint import load_checkpoint

pytest.importorskip("torch")


def test_the_expert_beside_itself_has_no_set_speed_excess():
    """Driving the expert with the expert deciding beside it: the same set speed at every step, so 0 excess."""
    result = diagnose.main(["right-passes", "--checkpoint", "expert", "--density", "15",
                                                     "--episodes", "2", "--max-steps", "400"])
    assert result["label"] == "expert" and result["steps"] == 2 * 400
    assert result["mean_excess_mps"] == 0.0
    assert all(float(abs(excess).max()) == 0.0 for _, excess in result["passes"])


def test_offline_reproduces_the_trainers_validation_metrics(planner_tiny_dataset, tmp_path):
    run = tmp_path / "run"
    assert hwysim_main(["train", "--data", str(planner_tiny_dataset), "--out", str(run), "--model", "transformer",
                        "--epochs", "1", "--limit-train-batches", "5", "--limit-val-batches",
                        "2", "--val-fraction", "0.25", "--no-progress", "--no-rerun", "--seed", "1",
                        "--batch-size", "256"]) == 0
    record = load_checkpoint(run / "checkpoint.pt")["history"][-1]
    result = diagnose.main(["offline", "--checkpoint", str(run / "checkpoint.pt"),
                                                     "--data", str(planner_tiny_dataset), "--val-batches", "2"])
    assert int(result["confusion"].sum()) == record["val_samples"]
    assert result["macro_f1"] == pytest.approx(record["val_lc0_macro_f1"], abs=1e-12)
    assert result["speed0_mae"] == pytest.approx(record["val_speed0_mae"], rel=1e-5)
    assert 0.0 <= result["cap_held_share"] <= 1.0
