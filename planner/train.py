"""`hwysim train`: supervised training of the planner variants (docs/concepts/training.md).

    hwysim train --data DATA [--data DATA2 ...] --out RUN --model swap_aux [--preset small|paper] [--epochs 10]
                 [--batch-size 256] [--lr 1e-4] [--lr-schedule constant|cosine] [--lr-decay-steps N] [--seed 0]
                 [--workers 0] [--val-fraction 0.1] [--max-steps N] [--val-every N] [--speed-target future|set]
                 [--speed-expectile 0.5] [--class-weights none|inverse-frequency|sqrt] [--precision fp32|bf16]
                 [--resume [CKPT]] [--device auto|cpu|cuda]
    python -m torch.distributed.run --nproc_per_node 2 -m hwysim.cli train ...   # DDP, unchanged flags

What a run does
    1. Checks every input before anything is written: the flags, the dataset (manifest, schema version, every
       column file's header and size; --verify: checksums too), the track, the checkpoint on --resume
       (readable, same variant, same dataset schema and dataset, compatible settings), and that RUN does not
       already hold another run. Any problem: one error line, exit 2, RUN untouched.
    2. Splits the dataset by EPISODE (planner/data.py: a fixed hash of the episode ids; --val-fraction),
       fits the normalisation on the training split (planner/normalise.py) and the class weights of the
       cross-entropy from the training split's future_label counts over all 5 steps (--class-weights: none, the
       paper's plain mean; inverse-frequency, the default, w_c = n / (C n_c); sqrt, its square root;
       losses.class_weights_for; stored in the checkpoint's train_config and every metrics.jsonl record);
       prints the parameter count and the class weights.
    3. Trains with Adam (the paper's: lr 1e-4, betas (0.5, 0.999), batch 256 per process by default; the rate
       constant, the paper's, or with --lr-schedule cosine falling from --lr to 0 over --lr-decay-steps, by
       default --max-steps or every batch of --epochs, fixed when the run starts): loss =
       planner_loss (CE + MSE speed, plus Bezier in metres (times --bezier-weight, default 1: the paper's) and
       car network for the aux variants). The speed
       head learns --speed-target: "set" (default: the expert's set speed at t ... t+2.0 s, which is what the
       policy feeds back as the set speed) or "future" (the paper's: the ego's realised speed at +0.5 ...
       +2.5 s, on average 1.9 m/s below the set speed behind leaders, so fed back it compounds;
       docs/concepts/training.md). --speed-expectile tau weighs a speed above the target 2 (1 - tau), one below it
       2 tau (losses.speed_loss; 0.5, the default, is the paper's MSE; below 0.5 the speed head errs low where
       it cannot tell whether the no-passing-on-the-right cap holds). A tqdm bar shows samples/s (all ranks
       together). --precision bf16 runs the forward pass (training and validation) under bf16 autocast, the
       loss in float32 (planner/precision.py; refused on a CPU without native bf16); the precision is in the
       checkpoint's train_config and in every metrics.jsonl record.
    4. After each epoch, every --val-every steps and when --max-steps stops it: validation metrics
       (planner/metrics.py), then RUN/checkpoint.pt (atomic; planner/checkpoint.py lists its contents); when
       the validation score (metrics.selection_score: step-0 macro-F1 - 0.1 x step-0 speed MAE [m/s]) is the
       best so far, the same payload also as RUN/best.pt (without validation every checkpoint is the
       best); RUN/metrics.jsonl
       (one JSON object per epoch, rewritten atomically from the checkpoint's history) and
       RUN/training.rrd (a Rerun recording of the curves: train/* on the `step` timeline, epoch/* and val/*
       on `step` and `epoch`; rebuilt whole each time, so a resumed run still has one complete file;
       skipped with a note if rerun-sdk is missing).

Determinism and resume. torch, numpy and python RNGs are seeded with --seed; the model is built right after
seeding; the batch order of epoch e is a permutation seeded with (seed, e) (planner/data.py); DataLoader
iterators draw their base seed from a private generator, so the global torch RNG (dropout) only advances with
the model. A checkpoint stores the epoch and the number of batches already done in it, the optimiser, the RNG
states and the epoch's running loss sums; --resume skips exactly those batches, so a run stopped by
--max-steps (or any checkpoint) and resumed reproduces the uninterrupted run's weights and losses (the
resumed history additionally holds the `partial` record written at the stop). --epochs and --max-steps count
from the start of the run, not from the resume point. Determinism holds at a given --precision (bf16 and fp32
runs of one seed differ); a resume keeps the checkpoint's precision (checkpoints from before --precision
existed are fp32) and refuses another one, like --seed, since a switch would break the exact resume.

DDP (torchrun sets RANK / WORLD_SIZE / LOCAL_RANK): gloo on CPU, nccl on CUDA; --batch-size is per process
(global batch = world size x batch size); rank r takes the epoch's batches r, r + W, ... (padded by wrapping
so every rank has the same number); validation batches are split the same way and the metric sums are
all-reduced; only rank 0 writes RUN; non-aux variants use find_unused_parameters=True (their aux heads get no
gradient).

Code: planner/train_options.py (the flags, their checks, the settings resolved with the checkpoint's),
planner/train_ddp.py (torchrun's processes), planner/train_loop.py (the optimiser steps, the validations and
the progress bar), planner/train_checkpoints.py (what is saved when: checkpoint.pt, best.pt, metrics.jsonl,
training.rrd); this file checks everything up front and runs them. Every public name stays importable from
planner.train.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hwysim.dataset.storage import DatasetError
from hwysim.errors import ConfigError
from hwysim.track import TrackError, load_track
from planner.checkpoint import CheckpointError, check_resume, dataset_identity, load_checkpoint
from planner.data import class_counts, split_episodes
from planner.losses import class_weights_for
from planner.lr_schedule import lr_decay_steps
from planner.model import ModelConfig, make_config
from planner.normalise import Normaliser
from planner.precision import check_precision
from planner.train_ddp import distributed_env, end_process_group, resolve_device, start_process_group
from planner.train_loop import evaluate, train_loop, training_image_dtype, to_device
from planner.train_options import (
    ADAM_BETAS, BEST_NAME, CHECKPOINT_NAME, DEFAULTS, METRICS_NAME, NEEDED_COLUMNS, RERUN_NAME, RUN_FILES,
    VAL_ORDER_SEED, TrainOptions, check_loss_settings, check_out, open_dataset, open_datasets,
    resolve_settings,
)

_to_device = to_device  # the name planner/diagnostics and the tests use
_resolve_device = resolve_device


def train(opts: TrainOptions) -> dict:
    """Run (or resume) a training run; returns a summary dict. Raises ConfigError on bad input."""
    opts.validate()
    rank, world, local_rank = distributed_env()
    is_main = rank == 0
    out = Path(opts.out)
    # ---- 1. everything that can be wrong is checked before RUN is touched
    dataset = open_datasets(opts.data, verify=opts.verify)
    try:
        track = load_track(dataset.config.get("track", "train"))
    except TrackError as error:
        raise DatasetError(f"{dataset.root}: cannot load the dataset's track ({error})") from None
    identity = dataset_identity(dataset)
    resume_path = None
    checkpoint = None
    # `--resume` (OUT/checkpoint.pt) with no checkpoint there yet starts the run from the beginning, so that a
    # scheduler can run the same line again after any kill (before the first checkpoint or after it)
    restart = opts.resume == "auto" and not (out / CHECKPOINT_NAME).exists()
    if restart and is_main:
        print(f"--resume: {out / CHECKPOINT_NAME} does not exist yet; the run starts from the beginning")
    if opts.resume is not None and not restart:
        resume_path = out / CHECKPOINT_NAME if opts.resume == "auto" else Path(opts.resume)
        checkpoint = load_checkpoint(resume_path)
        check_resume(checkpoint, resume_path, opts.model, identity)
        if opts.preset is not None and opts.preset != checkpoint.get("preset"):
            raise CheckpointError(f"{resume_path}: checkpoint of preset {checkpoint.get('preset')!r}, but --preset "
                                  f"is {opts.preset!r}")
    check_out(out, resume_path, restart)
    settings = resolve_settings(opts, checkpoint)
    if checkpoint is not None:
        # a resume refuses another --lr-decay-steps before anything else
        lr_decay_steps(opts.lr_decay_steps, opts.max_steps, opts.epochs, 0, checkpoint)
    preset = checkpoint.get("preset") if checkpoint is not None else (opts.preset or DEFAULTS["preset"])
    seed, batch_size, lr = int(settings["seed"]), int(settings["batch_size"]), float(settings["lr"])
    split = split_episodes(dataset, float(settings["val_fraction"]))
    if checkpoint is not None:
        saved = checkpoint.get("split", {})
        if [int(e) for e in saved.get("val_episodes", [])] != [int(e) for e in split.val_episodes]:
            raise CheckpointError(f"{resume_path}: the checkpoint's validation episodes differ from this split")
        normaliser = Normaliser.from_dict(checkpoint["normalisation"])
        counts = np.asarray(checkpoint["class_counts"], np.int64)
        weights = torch.as_tensor(checkpoint["class_weights"], dtype=torch.float32)
        config = ModelConfig.from_dict(checkpoint["model_config"])
    else:
        normaliser = Normaliser.fit(dataset, split.train_rows)
        counts = class_counts(dataset, split.train_rows)
        weights = class_weights_for(counts, str(settings["class_weights"]))
        config = make_config(opts.model, preset)
    if not torch.all(torch.isfinite(weights)):
        raise ConfigError("class weights are not finite")
    device = resolve_device(opts.device, local_rank)
    check_precision(str(settings["precision"]), device)
    start_epoch = int(checkpoint["epoch"]) if checkpoint is not None else 0
    done_steps = int(checkpoint["global_step"]) if checkpoint is not None else 0
    if checkpoint is not None and (start_epoch >= opts.epochs or
                                   (opts.max_steps is not None and done_steps >= opts.max_steps)):
        if is_main:
            print(f"train: {resume_path} has finished {start_epoch} epoch(s) and {done_steps} step(s) "
                  f"(--epochs {opts.epochs}, --max-steps {opts.max_steps}): nothing to do")
        return {"out": str(out), "epochs_done": start_epoch, "global_step": int(checkpoint["global_step"]),
                "history": list(checkpoint["history"])}

    # ---- 2. distributed setup (all ranks passed the same checks)
    group_started = start_process_group(world, device)
    try:
        return train_loop(opts, out, dataset, track, split, normaliser, counts, weights, config, preset, settings,
                          checkpoint, identity, device, rank, world, seed, batch_size, lr)
    finally:
        end_process_group(group_started)


__all__ = ["TrainOptions", "train", "evaluate", "open_dataset", "open_datasets", "check_loss_settings", "training_image_dtype",
           "CHECKPOINT_NAME", "BEST_NAME", "METRICS_NAME", "RERUN_NAME", "RUN_FILES", "DEFAULTS", "ADAM_BETAS",
           "VAL_ORDER_SEED", "NEEDED_COLUMNS"]
