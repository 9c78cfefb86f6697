"""The learning-rate schedules of `hwysim train --lr-schedule constant|cosine` (planner/train.py).

    constant   --lr at every step (the paper's)
    cosine     lr_k = --lr x (1 + cos(pi k / N)) / 2 for optimiser step k = 0, 1, ... (0-based): --lr at the first
               step, falling to 0 at step N, and 0 after it; N = --lr-decay-steps, by default --max-steps, else
               every batch of every epoch. N is fixed when a run starts and kept in its checkpoint
               (train_config["lr_decay_steps"]), so a resumed run follows the uninterrupted run's rates.

Measured (2026-12-15, the published ablation's data and settings, `transformer` seed 0, 1,954 steps of 256 at
lr 1e-3, bf16): constant against cosine, validation loss 0.440 / 0.433, step-0 macro-F1 0.552 / 0.554, step-0
speed MAE 0.76 / 0.73 m/s; closed loop (50 episodes per density) 203.1 / 217.1 / 231.0 s against 205.6 /
218.8 / 231.8 s to finish, right passes 0.08 / 0.10 / 0.12 against 0.04 / 0.06 / 0.16 per episode. No clear
difference at this budget, so the ablation keeps the constant rate.
"""
from __future__ import annotations

import math

from planner.checkpoint import CheckpointError

LR_SCHEDULES = ("constant", "cosine")


def scheduled_lr(base_lr: float, schedule: str, step: int, total_steps: int) -> float:
    """Learning rate of optimiser step `step` (0-based) of a `total_steps` schedule (module docstring)."""
    if schedule == "constant":
        return base_lr
    fraction = min(max(step / max(total_steps, 1), 0.0), 1.0)
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * fraction))


def lr_decay_steps(given: int | None, max_steps: int | None, epochs: int, batches_per_epoch: int,
                   checkpoint: dict | None) -> int:
    """The schedule's length N: `given` (--lr-decay-steps), else --max-steps, else epochs x batches per epoch;
    on --resume the checkpoint's (another --lr-decay-steps is refused: it would break the exact resume)."""
    if checkpoint is not None and "lr_decay_steps" in checkpoint["train_config"]:
        stored = int(checkpoint["train_config"]["lr_decay_steps"])
        if given is not None and given != stored:
            raise CheckpointError(f"--resume: the checkpoint was trained with --lr-decay-steps {stored}, not "
                                  f"{given}; leave --lr-decay-steps out to continue it")
        return stored
    if checkpoint is not None and given is not None:
        raise CheckpointError("--resume: the checkpoint has no --lr-decay-steps (it predates the schedules and "
                              "trained at a constant rate); leave --lr-decay-steps out to continue it")
    if given is not None:
        return int(given)
    return int(max_steps) if max_steps is not None else int(epochs) * batches_per_epoch
