"""`hwysim train`: supervised training of the planner variants (SPEC section 6).

    hwysim train --data DATA [--data DATA2 ...] --out RUN --model swap_aux [--preset small|paper] [--epochs 10]
                 [--batch-size 256] [--lr 1e-4] [--lr-schedule constant|cosine] [--lr-decay-steps N] [--seed 0] [--workers 0]
                 [--val-fraction 0.1] [--max-steps N] [--val-every N] [--speed-target future|set]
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
       +2.5 s, on average 1.9 m/s below the set speed behind leaders, so fed back it compounds; the README
       has the measurement). --speed-expectile tau weighs a speed above the target 2 (1 - tau), one below it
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
"""
from __future__ import annotations

import math
import os
import random
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hwysim.atomic import remove_stale_temporaries
from hwysim.dataset.reader import Dataset
from hwysim.dataset.storage import DatasetError
from hwysim.errors import ConfigError
from planner.checkpoint import (CheckpointError, check_resume, dataset_identity, load_checkpoint, rng_state,
                                save_checkpoint, set_rng_state)
from planner.cpu_memory import keep_freed_memory
from planner.data import INPUT_KEYS, TARGET_KEYS, EpochBatchSampler, PlannerData, class_counts, make_loader
from planner.data import SPEED_TARGETS, split_episodes
from planner.losses import CLASS_WEIGHTINGS, class_weights_for, planner_loss
from planner.lr_schedule import LR_SCHEDULES, lr_decay_steps, scheduled_lr
from planner.metrics import CLASS_NAMES, MetricAccumulator, selection_score
from planner.model import PRESETS, VARIANTS, ModelConfig, Planner, make_config, uses_aux
from planner.normalise import OBJECT_COLUMNS, Normaliser
from planner.precision import PRECISIONS, check_precision, forward, prepare_inputs, prepare_model
from planner.train_logs import write_metrics_jsonl, write_rerun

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


# ---------------------------------------------------------------------------------------------- helpers
def _distributed() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError:
        raise ConfigError("RANK / WORLD_SIZE / LOCAL_RANK must be integers (set by torchrun)") from None
    return rank, max(world, 1), local


def _resolve_device(name: str, local_rank: int) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda, but torch sees no CUDA device; use --device cpu or auto")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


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
    from hwysim.dataset.multi import MultiDataset

    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    parts = [open_dataset(path, verify=verify) for path in paths]
    return parts[0] if len(parts) == 1 else MultiDataset(parts)


def _check_out(out: Path, resume_path: Path | None) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory")
    if resume_path is None:
        held = [name for name in RUN_FILES if (out / name).exists()]
        if held:
            raise ConfigError(f"--out {out} already holds a training run ({', '.join(held)}); pass --resume to "
                              f"continue it or choose another --out")
    elif (out / CHECKPOINT_NAME).exists() and (out / CHECKPOINT_NAME).resolve() != resume_path.resolve():
        raise ConfigError(f"--out {out} holds another run's checkpoint; resume into an empty --out or "
                          f"--resume {out / CHECKPOINT_NAME}")


def _resolve_settings(opts: TrainOptions, checkpoint: dict | None) -> dict:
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


def _to_device(batch: dict, device: torch.device, normaliser: Normaliser, precision: str = "fp32"):
    non_blocking = device.type == "cuda"
    inputs = {key: batch[key].to(device, non_blocking=non_blocking) for key in INPUT_KEYS}
    inputs["images"] = normaliser.images_torch(inputs["images"], precision)  # uint8 -> [0, 1] on the device
    targets = {key: batch[key].to(device, non_blocking=non_blocking) for key in TARGET_KEYS}
    return prepare_inputs(inputs), targets


def training_image_dtype(device: torch.device, precision: str) -> str:
    """What the loader ships: "uint8" to a GPU and to CPU bf16 (converted in the training process, bf16 straight
    to bf16 channels_last: Normaliser.images_torch); "float32" in channels_last to CPU fp32
    (Normaliser.images_channels_last, in the loader's process)."""
    return "uint8" if device.type == "cuda" or precision == "bf16" else "float32"


def _loss_keys(variant: str) -> tuple[str, ...]:
    return ("lane_change", "speed", "bezier", "car_network", "total") if uses_aux(variant) else \
        ("lane_change", "speed", "total")


def _curves_to_tensors(curves: dict) -> dict:
    return {name: torch.tensor(points, dtype=torch.float64).reshape(-1, 2) for name, points in curves.items()}


def _curves_from_tensors(curves: dict) -> dict:
    return {name: [(int(row[0]), float(row[1])) for row in tensor.tolist()] for name, tensor in curves.items()}


# ---------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(module: Planner, data: PlannerData, sampler: EpochBatchSampler, normaliser: Normaliser, variant: str,
             class_weights: torch.Tensor, device: torch.device, workers: int = 0, bezier_weight: float = 1.0,
             precision: str = "fp32", speed_expectile: float = 0.5) -> dict:
    """Validation metrics of the unwrapped model on this rank's share of `data`, all-reduced over ranks."""
    was_training = module.training
    module.eval()
    accumulator = MetricAccumulator(normaliser, loss_keys=_loss_keys(variant), events=(data.dataset, data.rows))
    for batch in make_loader(data, sampler, workers=workers, pin_memory=device.type == "cuda"):
        inputs, targets = _to_device(batch, device, normaliser, precision)
        outputs = forward(module, inputs, precision, device)
        losses = planner_loss(outputs, targets, variant, class_weights, normaliser.points_scale, bezier_weight,
                              speed_expectile)
        accumulator.update(outputs, targets, {k: float(v) for k, v in losses.items()}, rows=batch["row"])
    accumulator.all_reduce()
    module.train(was_training)
    return accumulator.compute()


# ---------------------------------------------------------------------------------------------- training
def train(opts: TrainOptions) -> dict:
    """Run (or resume) a training run; returns a summary dict. Raises ConfigError on bad input."""
    opts.validate()
    rank, world, local_rank = _distributed()
    is_main = rank == 0
    out = Path(opts.out)
    # ---- 1. everything that can be wrong is checked before RUN is touched
    dataset = open_datasets(opts.data, verify=opts.verify)
    from hwysim.track import TrackError, load_track

    try:
        track = load_track(dataset.config.get("track", "train"))
    except TrackError as error:
        raise DatasetError(f"{dataset.root}: cannot load the dataset's track ({error})") from None
    identity = dataset_identity(dataset)
    resume_path = None
    checkpoint = None
    if opts.resume is not None:
        resume_path = out / CHECKPOINT_NAME if opts.resume == "auto" else Path(opts.resume)
        checkpoint = load_checkpoint(resume_path)
        check_resume(checkpoint, resume_path, opts.model, identity)
        if opts.preset is not None and opts.preset != checkpoint.get("preset"):
            raise CheckpointError(f"{resume_path}: checkpoint of preset {checkpoint.get('preset')!r}, but --preset "
                                  f"is {opts.preset!r}")
    _check_out(out, resume_path)
    settings = _resolve_settings(opts, checkpoint)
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
    device = _resolve_device(opts.device, local_rank)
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
    group_started = False
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
            group_started = True
    try:
        return _train_loop(opts, out, dataset, track, split, normaliser, counts, weights, config, preset, settings,
                           checkpoint, identity, device, rank, world, seed, batch_size, lr)
    finally:
        if group_started:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train_loop(opts, out, dataset, track, split, normaliser, counts, weights, config, preset, settings,
                checkpoint, identity, device, rank, world, seed, batch_size, lr) -> dict:
    is_main = rank == 0
    variant = config.variant
    if device.type == "cuda":
        torch.cuda.set_device(device)
        torch.backends.cudnn.benchmark = False
    else:
        keep_freed_memory()  # big tensors reuse the last step's pages (planner/cpu_memory.py)
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)
    precision = str(settings["precision"])
    model = prepare_model(Planner(config).to(device), device)
    n_params = model.num_parameters()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr, betas=ADAM_BETAS)
    epoch, batch_in_epoch, global_step = 0, 0, 0
    history: list[dict] = []
    curves: dict[str, list] = {key: [] for key in _loss_keys(variant)}
    epoch_sums = torch.zeros(len(_loss_keys(variant)) + 1, dtype=torch.float64)  # pieces..., n_batches
    recording_id = f"hwysim-train-{uuid.uuid4()}"
    best = {"score": None, "step": None, "epoch": None}  # the validation score of RUN/best.pt
    if checkpoint is not None:
        try:
            model.load_state_dict(checkpoint["model_state"])
            optimizer.load_state_dict(checkpoint["optimizer_state"])
        except (RuntimeError, ValueError, KeyError) as error:
            raise CheckpointError(f"{opts.resume}: the checkpoint's weights do not fit its model config "
                                  f"({str(error).splitlines()[0][:160]})") from None
        for group in optimizer.param_groups:
            group["lr"] = lr
        epoch, batch_in_epoch = int(checkpoint["epoch"]), int(checkpoint["batch_in_epoch"])
        global_step = int(checkpoint["global_step"])
        history = [dict(r) for r in checkpoint["history"]]
        curves.update(_curves_from_tensors(checkpoint.get("curves", {})))
        epoch_sums = checkpoint.get("epoch_sums", epoch_sums).double().clone()
        recording_id = checkpoint["train_config"].get("recording_id", recording_id)
        best = dict(checkpoint.get("best", best))
        set_rng_state(checkpoint["rng"])
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                      find_unused_parameters=not uses_aux(variant))
    class_weights = weights.to(device)
    image_dtype = training_image_dtype(device, precision)
    speed_target = str(settings["speed_target"])
    train_data = PlannerData(dataset, split.train_rows, normaliser, track, image_dtype, speed_target)
    val_data = PlannerData(dataset, split.val_rows, normaliser, track, image_dtype, speed_target)
    points_scale = torch.as_tensor(normaliser.points_scale, device=device)  # (2,) [m] for L_BZ in metres
    bezier_weight = float(settings["bezier_weight"])
    speed_expectile = float(settings["speed_expectile"])
    sampler = EpochBatchSampler(len(train_data), batch_size, seed=seed, shuffle=True, rank=rank, world_size=world,
                                drop_last=True, limit=opts.limit_train_batches)
    lr_schedule = str(settings["lr_schedule"])
    total_steps = lr_decay_steps(opts.lr_decay_steps, opts.max_steps, opts.epochs, len(sampler), checkpoint)
    # validation in one fixed shuffled order (the same for every seed and run): the full set gives the same
    # metrics in any order, and --limit-val-batches then picks samples from every validation episode
    val_sampler = EpochBatchSampler(len(val_data), batch_size, seed=VAL_ORDER_SEED, shuffle=True, rank=rank,
                                    world_size=world, pad=False, limit=opts.limit_val_batches)
    train_config = {"variant": variant, "preset": preset, **settings, "epochs": opts.epochs, "world_size": world,
                    "limit_train_batches": opts.limit_train_batches, "recording_id": recording_id,
                    "log_every": opts.log_every, "val_every": opts.val_every, "adam_betas": list(ADAM_BETAS),
                    "lr_decay_steps": total_steps}
    if is_main:
        n_train_ep, n_val_ep = len(split.train_episodes), len(split.val_episodes)
        print(f"train: {variant} ({preset} preset), {n_params:,} parameters, device {device}, {world} process(es), "
              f"batch {batch_size} per process, Adam lr {lr:g} betas {ADAM_BETAS}, seed {seed}, speed target "
              f"{speed_target}" + (f" (expectile {speed_expectile:g})" if speed_expectile != 0.5 else "")
              + f", precision {precision}")
        print(f"data: {dataset.root}: train {n_train_ep} episode(s) / {len(train_data):,} samples, validation "
              f"{n_val_ep} episode(s) / {len(val_data):,} samples (split by episode)")
        shown = ", ".join(f"{name} {float(w):.3f} (n={int(c):,})" for name, w, c in zip(CLASS_NAMES, weights, counts))
        print(f"class weights ({settings['class_weights']}, from the training split's future labels, 5 steps): "
              f"{shown}")
        if checkpoint is not None:
            source = out / CHECKPOINT_NAME if opts.resume == "auto" else opts.resume
            print(f"resume: epoch {epoch + 1}, batch {batch_in_epoch}, step {global_step} from {source}")
        out.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(out)  # what a run killed while saving left (.checkpoint.pt.tmp-<host>-<pid>)
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
    loss_keys = _loss_keys(variant)
    rerun_written = None
    stop = False
    t_start = time.perf_counter()
    samples_seen = 0
    while epoch < opts.epochs and not stop:
        sampler.set_epoch(epoch, batch_in_epoch)
        n_batches = len(sampler.all_batches())
        loader = make_loader(train_data, sampler, workers=opts.workers, pin_memory=device.type == "cuda",
                             seed=seed * 1_000_003 + epoch)
        bar = None
        if is_main and opts.progress:
            from tqdm import tqdm

            bar = tqdm(total=n_batches, initial=batch_in_epoch, desc=f"epoch {epoch + 1}/{opts.epochs}",
                       unit="batch", dynamic_ncols=True, file=sys.stderr)
        net.train()
        t_epoch = time.perf_counter()
        epoch_samples = 0
        running = torch.zeros(len(loss_keys), dtype=torch.float64, device=device)
        batches_run = 0
        for batch in loader:
            inputs, targets = _to_device(batch, device, normaliser, precision)
            outputs = forward(net, inputs, precision, device)  # float32 outputs: the loss terms in float32
            losses = planner_loss(outputs, targets, variant, class_weights, points_scale, bezier_weight,
                                  speed_expectile)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            step_lr = scheduled_lr(lr, lr_schedule, global_step, total_steps)
            for group in optimizer.param_groups:
                group["lr"] = step_lr
            optimizer.step()
            global_step += 1
            batch_in_epoch += 1
            batches_run += 1
            n = int(batch["objects"].shape[0])
            epoch_samples += n
            samples_seen += n
            piece = torch.stack([losses[k].detach().double() for k in loss_keys])
            running += piece
            if global_step % opts.log_every == 0 or global_step == 1:
                values = piece.tolist()
                for key, value in zip(loss_keys, values):
                    curves[key].append((global_step, value))
            if bar is not None:
                bar.update(1)
                if batch_in_epoch % 5 == 0 or batch_in_epoch == n_batches:
                    rate = epoch_samples * world / max(time.perf_counter() - t_epoch, 1e-9)
                    bar.set_postfix(loss=f"{float(losses['total'].detach()):.4f}", samples_per_s=f"{rate:,.0f}")
            if opts.max_steps is not None and global_step >= opts.max_steps:
                stop = True
                break
            if opts.val_every is not None and global_step % opts.val_every == 0 and batch_in_epoch < n_batches:
                break  # validate mid-epoch, then go on with the rest of this epoch
        if bar is not None:
            bar.close()
        epoch_sums[:-1] += running.cpu()
        epoch_sums[-1] += batches_run
        seconds = time.perf_counter() - t_epoch
        finished = batch_in_epoch >= n_batches
        record = _epoch_record(epoch, global_step, batch_in_epoch, n_batches, epoch_sums, loss_keys, world, finished,
                               epoch_samples * world / max(seconds, 1e-9),
                               scheduled_lr(lr, lr_schedule, max(global_step - 1, 0), total_steps), device, precision)
        if len(val_data) and (opts.limit_val_batches is None or opts.limit_val_batches > 0):
            val_sampler.set_epoch(0)
            metrics = evaluate(model, val_data, val_sampler, normaliser, variant, class_weights, device, opts.workers,
                               bezier_weight, precision, speed_expectile)
            record.update({f"val_{k}": v for k, v in metrics.items()})
        record["class_weights"] = str(settings["class_weights"])
        score = selection_score(record)
        record["val_score"] = score
        is_best = score is None or best["score"] is None or score > best["score"]
        if is_best:
            best = {"score": score, "step": global_step, "epoch": record["epoch"]}
        history.append(record)
        if finished:
            epoch += 1
            batch_in_epoch = 0
            epoch_sums.zero_()
        if is_main:
            payload = {
                "model_state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "model_config": config.to_dict(), "preset": preset,
                "normalisation": normaliser.to_dict(),
                "class_weights": weights.cpu(), "class_counts": [int(c) for c in counts],
                "optimizer_state": optimizer.state_dict(),
                "epoch": epoch, "batch_in_epoch": batch_in_epoch, "global_step": global_step,
                "epoch_sums": epoch_sums.clone(),
                "rng": rng_state(), "history": history, "curves": _curves_to_tensors(curves),
                "dataset": identity,
                "split": {"train_episodes": [int(e) for e in split.train_episodes],
                          "val_episodes": [int(e) for e in split.val_episodes]},
                "train_config": train_config, "best": dict(best),
                "versions": {"torch": str(torch.__version__), "hwysim": _hwysim_version()},
            }
            if is_best:  # first, so that a kill between the two writes never leaves best.pt behind the history
                save_checkpoint(out / BEST_NAME, payload)
            save_checkpoint(out / CHECKPOINT_NAME, payload)
            write_metrics_jsonl(out / METRICS_NAME, history)
            if opts.rerun:
                rerun_written = write_rerun(out / RERUN_NAME, curves, history, recording_id)
            print(_summary_line(record, out) + (f" (best: {out / BEST_NAME})" if is_best else ""))
        if world > 1:
            import torch.distributed as dist

            dist.barrier()
    if is_main and opts.rerun and rerun_written is False:
        print("train: rerun-sdk is not installed; no training.rrd written (pip install rerun-sdk)")
    return {"out": str(out), "epochs_done": epoch, "global_step": global_step, "history": history, "best": best,
            "parameters": n_params, "class_weights": [float(w) for w in weights], "class_counts": [int(c) for c in counts],
            "seconds": time.perf_counter() - t_start, "samples": samples_seen * world}


def _epoch_record(epoch, step, batch_in_epoch, n_batches, sums, loss_keys, world, finished, rate, lr, device,
                  precision) -> dict:
    """One metrics.jsonl record: the epoch's mean training loss pieces over all ranks (sums[-1] = batches)."""
    totals = sums.clone()
    if world > 1:
        import torch.distributed as dist

        totals = totals.to(device)  # nccl reduces device tensors only
        dist.all_reduce(totals)
        totals = totals.cpu()
    record = {"epoch": epoch + 1, "step": step, "partial": not finished, "batches": batch_in_epoch,
              "batches_per_epoch": n_batches, "samples_per_s": rate, "lr": lr, "precision": precision}
    count = float(totals[-1])
    for k, key in enumerate(loss_keys):
        record[f"train_loss_{key}"] = float(totals[k]) / count if count > 0 else None
    return record


def _summary_line(record: dict, out: Path) -> str:
    parts = [f"epoch {record['epoch']}" + (" (partial)" if record["partial"] else ""), f"step {record['step']}"]
    if record.get("train_loss_total") is not None:
        parts.append(f"train loss {record['train_loss_total']:.4f}")
    for key, label, fmt in (("val_loss_total", "val loss", ".4f"), ("val_lc_accuracy", "val acc", ".3f"),
                            ("val_lc_macro_f1", "macro-F1", ".3f"), ("val_event_both_f1", "event F1", ".3f"),
                            ("val_speed_mae", "speed MAE", ".2f"),
                            ("val_ade", "ADE", ".2f"), ("val_fde", "FDE", ".2f")):
        if isinstance(record.get(key), (int, float)):
            parts.append(f"{label} {record[key]:{fmt}}")
    return "train: " + ", ".join(parts) + f" -> {out / CHECKPOINT_NAME}"


def _hwysim_version() -> str:
    try:
        from importlib.metadata import version

        return version("hwysim")
    except Exception:
        return "unknown"


__all__ = ["TrainOptions", "train", "evaluate", "open_dataset", "CHECKPOINT_NAME", "METRICS_NAME", "RERUN_NAME"]
