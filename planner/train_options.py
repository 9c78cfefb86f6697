"""`hwysim train`'s options: the flags as TrainOptions, their checks, and the settings a run resolves from the
flags, the checkpoint (on --resume) and the defaults; the dataset and the run folder checked before anything
is written. planner/train.py runs the training with them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hwysim.dataset.multi import MultiDataset
from hwysim.dataset.reader import Dataset
from hwysim.dataset.storage import DatasetError
from hwysim.errors import ConfigError
from planner.checkpoint import CheckpointError
from planner.data import SPEED_TARGETS
from planner.losses import CLASS_WEIGHTINGS
from planner.lr_schedule import LR_SCHEDULES
from planner.model import PRESETS, VARIANTS
from planner.normalise import OBJECT_COLUMNS
from planner.precision import PRECISIONS

CHECKPOINT_NAME = "checkpoint.pt"
BEST_NAME = "best.pt"
ADAM_BETAS = (0.5, 0.999)  # the paper's code
VAL_ORDER_SEED = 0x7A11D  # seed of the validation order, independent of --seed
METRICS_NAME = "metrics.jsonl"
RERUN_NAME = "training.rrd"
RUN_FILES = (CHECKPOINT_NAME, BEST_NAME, METRICS_NAME, RERUN_NAME)
DEFAULTS = {"preset": "small", "batch_size": 256, "lr": 1e-4, "seed": 0, "val_fraction": 0.1, "bezier_weight": 1.0,
            "speed_target": "set", "precision": "fp32", "lr_schedule": "constant", "speed_expectile": 0.5,
            "class_weights": "inverse-frequency"}  # a checkpoint without a key was trained with this default
# dataset columns the trainer reads (checked up front)
NEEDED_COLUMNS = tuple(OBJECT_COLUMNS) + ("ego_x", "ego_y", "ego_heading", "future_xy", "future_speed",
                                          "future_label", "set_speed")


@dataclass
class TrainOptions:
    data: str | list[str]  # one dataset, or several read as one (hwysim/dataset/multi.py)
    out: str
    model: str
    preset: str | None = None  # None: "small", or the checkpoint's on --resume
    epochs: int = 10
    batch_size: int | None = None  # None: 256, or the checkpoint's
    lr: float | None = None  # None: 1e-4, or the checkpoint's
    seed: int | None = None  # None: 0, or the checkpoint's
    workers: int = 0
    max_steps: int | None = None
    val_fraction: float | None = None  # None: 0.1, or the checkpoint's
    speed_target: str | None = None  # None: "set", or the checkpoint's
    bezier_weight: float | None = None  # None: 1 (the paper's), or the checkpoint's
    speed_expectile: float | None = None  # in (0, 1) (losses.speed_loss); None: 0.5 (the MSE), or the checkpoint's
    class_weights: str | None = None  # CLASS_WEIGHTINGS (losses.class_weights_for); None: "inverse-frequency",
    # or the checkpoint's
    precision: str | None = None  # "fp32" or "bf16" (planner/precision.py); None: "fp32", or the checkpoint's
    lr_schedule: str | None = None  # "constant" or "cosine" (scheduled_lr); None: "constant", or the checkpoint's
    lr_decay_steps: int | None = None  # the cosine's length; None: --max-steps, else every batch of --epochs;
    # fixed when the run starts (a resume keeps the checkpoint's)
    val_every: int | None = None  # optimiser steps between validations (and checkpoints) within an epoch
    resume: str | None = None  # a checkpoint path, or "auto" for OUT/checkpoint.pt
    device: str = "auto"
    limit_train_batches: int | None = None  # batches per epoch and process (smoke tests)
    limit_val_batches: int | None = None
    log_every: int = 10  # optimiser steps between points of the train/* curves
    progress: bool = True
    verify: bool = False
    rerun: bool = True

    def validate(self) -> None:
        if self.model not in VARIANTS:
            raise ConfigError(f"unknown --model {self.model!r}; allowed: {', '.join(VARIANTS)}")
        if self.preset is not None and self.preset not in PRESETS:
            raise ConfigError(f"unknown --preset {self.preset!r}; allowed: {', '.join(PRESETS)}")
        if self.speed_target is not None and self.speed_target not in SPEED_TARGETS:
            raise ConfigError(f"unknown --speed-target {self.speed_target!r}; allowed: {', '.join(SPEED_TARGETS)}")
        if self.class_weights is not None and self.class_weights not in CLASS_WEIGHTINGS:
            raise ConfigError(f"unknown --class-weights {self.class_weights!r}; allowed: {', '.join(CLASS_WEIGHTINGS)}")
        if self.precision is not None and self.precision not in PRECISIONS:
            raise ConfigError(f"unknown --precision {self.precision!r}; allowed: {', '.join(PRECISIONS)}")
        if self.lr_schedule is not None and self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"unknown --lr-schedule {self.lr_schedule!r}; allowed: {', '.join(LR_SCHEDULES)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"unknown --device {self.device!r}; allowed: auto, cpu, cuda")
        checks = [("--epochs", self.epochs, 1), ("--workers", self.workers, 0), ("--log-every", self.log_every, 1)]
        for flag, value, low in checks + [("--batch-size", self.batch_size, 1), ("--max-steps", self.max_steps, 1),
                                          ("--val-every", self.val_every, 1),
                                          ("--lr-decay-steps", self.lr_decay_steps, 1),
                                          ("--limit-train-batches", self.limit_train_batches, 1),
                                          ("--limit-val-batches", self.limit_val_batches, 0),
                                          ("--seed", self.seed, 0)]:
            if value is not None and value < low:
                raise ConfigError(f"{flag} must be at least {low}, got {value}")
        check_loss_settings(self.lr, self.bezier_weight, self.speed_expectile)
        if self.val_fraction is not None and not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"--val-fraction must be in [0, 1), got {self.val_fraction:g}")


def check_loss_settings(lr: float | None, bezier_weight: float | None, speed_expectile: float | None) -> None:
    """ConfigError unless --lr > 0, --bezier-weight >= 0 (both finite) and --speed-expectile in (0, 1); None is
    not checked (the default or the checkpoint's). Shared by hwysim train and hwysim ablation."""
    if lr is not None and not (math.isfinite(lr) and lr > 0):
        raise ConfigError(f"--lr must be a positive number, got {lr:g}")
    if bezier_weight is not None and not (math.isfinite(bezier_weight) and bezier_weight >= 0):
        raise ConfigError(f"--bezier-weight must be a non-negative number, got {bezier_weight:g}")
    if speed_expectile is not None and not 0.0 < speed_expectile < 1.0:
        raise ConfigError(f"--speed-expectile must be in (0, 1) (0.5: the MSE), got {speed_expectile:g}")


def open_dataset(path, verify: bool = False) -> Dataset:
    """Open a dataset and check every column file the trainer reads (header and size; checksums with verify)."""
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"{root}: no such dataset directory")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    dataset = Dataset(root, verify=verify)
    for name in NEEDED_COLUMNS:
        for shard, array in zip(dataset.shard_names, dataset.shard_column(name)):
            expected = int(dataset.shard_samples[dataset.shard_names.index(shard)])
            if array.shape[0] != expected:
                raise DatasetError(f"shard {shard}: {name}.npy has {array.shape[0]} rows, the shard "
                                   f"{expected} samples (corrupt shard)")
    starts, counts = dataset.episodes["start_row"], dataset.episodes["samples"]
    if np.any(counts < 0) or np.any(starts < 0) or np.any(starts + counts > len(dataset)):
        raise DatasetError(f"{root}: episode table points outside the samples (corrupt shard)")
    return dataset


def open_datasets(paths, verify: bool = False):
    """One dataset (open_dataset), or several read as one (MultiDataset: distinct episode ids, rows in order)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    parts = [open_dataset(path, verify=verify) for path in paths]
    return parts[0] if len(parts) == 1 else MultiDataset(parts)


def check_out(out: Path, resume_path: Path | None, restart: bool = False) -> None:
    """RUN is a folder that holds no other run. restart: `--resume` found no RUN/checkpoint.pt, so what a run
    killed before its first checkpoint left (best.pt, metrics.jsonl, training.rrd) is overwritten."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory")
    if resume_path is None and not restart:
        held = [name for name in RUN_FILES if (out / name).exists()]
        if held:
            raise ConfigError(f"--out {out} already holds a training run ({', '.join(held)}); pass --resume to "
                              f"continue it or choose another --out")
    elif (out / CHECKPOINT_NAME).exists() and (out / CHECKPOINT_NAME).resolve() != resume_path.resolve():
        raise ConfigError(f"--out {out} holds another run's checkpoint; resume into an empty --out or "
                          f"--resume {out / CHECKPOINT_NAME}")


def resolve_settings(opts: TrainOptions, checkpoint: dict | None) -> dict:
    """Training settings from the flags, the checkpoint (on --resume) and the defaults."""
    settings = {}
    previous = checkpoint["train_config"] if checkpoint is not None else {}
    for key, default in DEFAULTS.items():
        given = getattr(opts, key)
        if checkpoint is None:
            settings[key] = default if given is None else given
        elif given is None:
            settings[key] = previous.get(key, default)
        else:
            before = previous.get(key, default)
            if key != "lr" and given != before:
                flag = "--" + key.replace("_", "-")
                raise CheckpointError(f"--resume: the checkpoint was trained with {flag} {before}, not "
                                      f"{given}; leave {flag} out to continue it")
            settings[key] = given
    return settings
