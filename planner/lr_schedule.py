"""The learning-rate schedules of `hwysim train --lr-schedule constant|cosine` (planner/train.py).

    constant   --lr at every step (the paper's)
    cosine     lr_k = --lr x (1 + cos(pi k / N)) / 2 for optimiser step k = 0, 1, ... (0-based): --lr at the first
               step, falling to 0 at step N, and 0 after it; N = --lr-decay-steps, by default --max-steps, else
               every batch of every epoch. N is fixed when a run starts and kept in its checkpoint
               (train_config["lr_decay_steps"]), so a resumed run follows the uninterrupted run's rates.

At the ablation's budget the cosine schedule gave no clear difference from the constant rate, offline or in
closed loop (docs/results/ablation.md), so the ablation keeps the constant rate, the paper's.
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
