"""`hwysim train --snapshot-samples B1,B2,...`: one run that keeps a copy of its checkpoint at several budgets.

A learning curve needs the model after B1, B2, ... samples seen without one run per budget. The run trains in
stages with training's own machinery: `--max-steps steps(B1)`, then `--resume` to steps(B2), ..., then to
--max-steps; after each stage RUN/checkpoint.pt (written at the stop, with its validation) is copied to
RUN/snapshots/samples-<B>.pt (atomically: a temporary next to it, then a rename). A resume is exact
(planner/train.py), so the weights at every budget and at the end are the uninterrupted run's.

    steps(B) = ceil(B / (batch size x processes))    optimiser steps of B samples seen

Resume: a snapshot that exists is kept; a stage whose checkpoint already reached its step only copies it. A
checkpoint past a missing snapshot's step (the run was trained without it) is refused: that snapshot can no
longer be taken.
"""
from __future__ import annotations

import math
import os
import shutil
from dataclasses import replace
from pathlib import Path

import torch

from hwysim.atomic import remove_stale_temporaries, temp_name
from hwysim.errors import ConfigError
from planner.train import CHECKPOINT_NAME, DEFAULTS, TrainOptions, train
from planner.train_ddp import distributed_env

SNAPSHOT_DIR = "snapshots"


def snapshot_name(samples: int) -> str:
    return f"samples-{int(samples)}.pt"


def snapshot_path(run: Path, samples: int) -> Path:
    return Path(run) / SNAPSHOT_DIR / snapshot_name(samples)


def budget_steps(samples: int, batch_size: int, world: int = 1) -> int:
    """Optimiser steps that see at least `samples` samples (batch_size per process, `world` processes)."""
    return int(math.ceil(int(samples) / (int(batch_size) * int(world))))


def _checkpoint_step(path: Path) -> int | None:
    if not path.is_file():
        return None
    return int(torch.load(path, weights_only=True, map_location="cpu")["global_step"])


def _copy_atomic(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(temp_name(target.name))
    try:
        with open(source, "rb") as src, open(tmp, "wb") as dst:
            shutil.copyfileobj(src, dst)
            dst.flush()
            os.fsync(dst.fileno())
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def train_with_snapshots(opts: TrainOptions, budgets: list[int]) -> dict:
    """Train to opts.max_steps (default: the largest budget's steps), copying checkpoint.pt to
    RUN/snapshots/samples-<B>.pt at every budget B; returns the last stage's summary (planner.train.train)."""
    budgets = sorted({int(b) for b in budgets})
    if not budgets or budgets[0] < 1:
        raise ConfigError(f"--snapshot-samples needs positive sample counts, got {budgets}")
    out = Path(opts.out)
    rank, world, _ = distributed_env()
    batch_size = opts.batch_size
    if batch_size is None:  # a resumed run's own batch size, else the default
        stored = out / CHECKPOINT_NAME
        config = torch.load(stored, weights_only=True, map_location="cpu")["train_config"] if stored.is_file() else {}
        batch_size = int(config.get("batch_size", DEFAULTS["batch_size"]))
    steps = {b: budget_steps(b, batch_size, world) for b in budgets}
    final = opts.max_steps if opts.max_steps is not None else steps[budgets[-1]]
    if steps[budgets[-1]] > final:
        raise ConfigError(f"--snapshot-samples {budgets[-1]} needs {steps[budgets[-1]]} steps of batch "
                          f"{batch_size} x {world} process(es), past --max-steps {final}")
    if opts.lr_decay_steps is None and (opts.lr_schedule or DEFAULTS["lr_schedule"]) == "cosine" \
            and not (out / CHECKPOINT_NAME).is_file():
        opts = replace(opts, lr_decay_steps=final)  # the cosine spans the whole run, not its first stage
    remove_stale_temporaries(out / SNAPSHOT_DIR)
    resume = opts.resume
    for budget in budgets:
        target = snapshot_path(out, budget)
        if target.is_file():
            continue
        done = _checkpoint_step(out / CHECKPOINT_NAME)
        if done is not None and done > steps[budget]:
            raise ConfigError(f"{out / CHECKPOINT_NAME} is at step {done}, past the snapshot of {budget} samples "
                              f"(step {steps[budget]}): it can no longer be taken; train afresh in another --out")
        train(replace(opts, max_steps=steps[budget], resume=resume))
        resume = "auto"  # RUN holds this run's checkpoint from now on
        if rank == 0:
            reached = _checkpoint_step(out / CHECKPOINT_NAME)
            if reached != steps[budget]:
                raise ConfigError(f"{out / CHECKPOINT_NAME}: stopped at step {reached}, not {steps[budget]} "
                                  f"(--epochs ends the run before {budget} samples)")
            _copy_atomic(out / CHECKPOINT_NAME, target)
            print(f"train: snapshot of {budget:,} samples (step {steps[budget]}) -> {target}")
    return train(replace(opts, max_steps=final, resume=resume))
