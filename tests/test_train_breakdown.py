"""`python -m hwysim.benchmarks.train_breakdown`: a training step and a decision split into parts that cover them."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hwysim.benchmarks.train_breakdown import (DECISION_PARTS, TRAIN_PARTS, breakdown_eval_decisions,
                                               breakdown_train_step, decision_table, main, train_table)
from hwysim.dataset.reader import Dataset
from planner.model import Planner, make_config
from planner.normalise import Normaliser


@pytest.mark.parametrize("variant", ["swap_aux", "mlp"])
def test_training_parts_are_non_negative_and_sum_to_each_step(planner_tiny_dataset, variant):
    result = breakdown_train_step(planner_tiny_dataset, "small", variant, batch_size=8, steps=2, warmup=1)
    assert len(result["per_step"]) == 2 == len(result["step_walls_s"])
    for parts, wall in zip(result["per_step"], result["step_walls_s"]):
        assert set(parts) == {key for key, _ in TRAIN_PARTS}
        # a negative backward part would mean autograd did not run heads, torso, encoder in that order
        assert all(value >= 0.0 for value in parts.values()), parts
        assert math.isclose(sum(parts.values()), wall, rel_tol=1e-6, abs_tol=1e-9)
    assert result["samples_per_s"] == pytest.approx(8 / result["step_s"])
    assert result["model_samples_per_s"] >= result["samples_per_s"]
    table = train_table(result)
    assert all(label in table for _, label in TRAIN_PARTS) and "samples/s" in table


def test_decision_parts_are_non_negative_and_sum_to_each_act(planner_tiny_dataset):
    dataset = Dataset(planner_tiny_dataset)
    normaliser = Normaliser.fit(dataset, np.arange(len(dataset)))
    torch.manual_seed(0)
    result = breakdown_eval_decisions(Planner(make_config("swap_aux", "small")), normaliser, steps=2, n_envs=3)
    for parts, wall in zip(result["per_step"], result["act_walls_s"]):
        assert set(parts) == {key for key, _ in DECISION_PARTS}
        assert all(value >= 0.0 for value in parts.values()), parts
        assert math.isclose(sum(parts.values()), wall, rel_tol=1e-6, abs_tol=1e-9)
    assert result["parts_s"]["forward"] > 0 and result["parts_s"]["render"] > 0
    assert "decisions/s" in decision_table(result)


def test_cli_prints_both_tables_and_refuses_a_batch_larger_than_the_data(planner_tiny_dataset, capsys):
    assert main(["--data", str(planner_tiny_dataset), "--batch-size", "4", "--steps", "1", "--warmup", "0",
                 "--decision-steps", "1"]) == 0
    out = capsys.readouterr().out
    assert "backward: torso" in out and "decisions/s" in out and "capability" in out
    assert main(["--data", str(planner_tiny_dataset), "--batch-size", "100000", "--decision-steps", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fewer than --batch-size" in err


def test_the_trainers_foreach_adam_steps_the_per_tensor_adams_values_bit_for_bit():
    from planner.train_loop import make_optimizer
    from planner.train_options import ADAM_BETAS

    models = []
    for _ in range(2):
        torch.manual_seed(0)
        models.append(Planner(make_config("swap_aux", "small")))
    optimizers = [make_optimizer(models[0], 1e-3),
                  torch.optim.Adam(models[1].parameters(), lr=1e-3, betas=ADAM_BETAS, foreach=False)]
    generator = torch.Generator().manual_seed(1)
    for _ in range(3):
        grads = [torch.randn(p.shape, generator=generator) for p in models[0].parameters()]
        for model, optimizer in zip(models, optimizers):
            for parameter, grad in zip(model.parameters(), grads):
                parameter.grad = grad.clone()
            optimizer.step()
    assert optimizers[0].param_groups[0]["foreach"] is True
    for a, b in zip(models[0].parameters(), models[1].parameters()):
        assert torch.equal(a, b)
