"""`hwysim train --max-steps N` shows one bar over N optimiser steps (tqdm: its rate and ETA), not one per epoch."""
from __future__ import annotations

import pytest

pytest.importorskip("torch")

import planner.train_loop  # noqa: E402
from hwysim.cli import main  # noqa: E402


class RecordingBar:
    """Stands in for tqdm: keeps what the trainer asked of its bars."""
    bars: list["RecordingBar"] = []

    def __init__(self, total=None, initial=0, desc=None, unit=None, **_):
        self.total, self.n, self.desc, self.unit, self.closed, self.postfix = total, initial, desc, unit, False, {}
        RecordingBar.bars.append(self)

    def update(self, n=1):
        self.n += n

    def set_postfix(self, **values):
        self.postfix = values

    def close(self):
        self.closed = True


def test_max_steps_run_has_one_bar_over_its_steps(planner_tiny_dataset, tmp_path, monkeypatch):
    RecordingBar.bars = []
    monkeypatch.setattr(planner.train_loop, "tqdm", RecordingBar)
    # 2 batches per epoch, 1000 epochs, stopped by --max-steps 5 in the third epoch after two validations
    assert main(["train", "--data", str(planner_tiny_dataset), "--out", str(tmp_path / "run"), "--model", "mlp",
                 "--batch-size", "4", "--epochs", "1000", "--limit-train-batches", "2", "--limit-val-batches", "1",
                 "--val-fraction", "0.25", "--max-steps", "5", "--no-rerun"]) == 0
    [bar] = RecordingBar.bars
    assert (bar.total, bar.n, bar.unit, bar.closed) == (5, 5, "step", True)
    assert bar.postfix["epoch"].endswith("/1000")  # the epoch is shown beside the steps


def test_run_steps_is_the_smaller_of_the_epochs_and_max_steps():
    from planner.train_options import TrainOptions

    options = TrainOptions(data="d", out="o", model="mlp", epochs=3)
    assert planner.train_loop.run_steps(options, 10) == 30
    options.max_steps = 400
    assert planner.train_loop.run_steps(options, 10) == 30
    options.epochs = 1000
    assert planner.train_loop.run_steps(options, 920) == 400
