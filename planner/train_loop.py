"""The training loop of planner/train.py: optimiser steps over the epochs' batches, validation after each
epoch and every --val-every steps, and one progress bar over the run's optimiser steps.

The bar counts steps, not batches of one epoch: its total is what the run will do, --max-steps when it stops
the run first, else --epochs x the batches of an epoch (per process), started at the steps a resumed run has
done; so `hwysim train --max-steps 400` shows 400 steps and their ETA. The epoch is in the bar's postfix.
"""
from __future__ import annotations

import random
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hwysim.atomic import remove_stale_temporaries
from planner.checkpoint import CheckpointError, set_rng_state
from planner.cpu_memory import keep_freed_memory
from planner.data import INPUT_KEYS, TARGET_KEYS, EpochBatchSampler, PlannerData, make_loader
from planner.losses import planner_loss
from planner.lr_schedule import lr_decay_steps, scheduled_lr
from planner.metrics import CLASS_NAMES, MetricAccumulator, selection_score
from planner.model import Planner, uses_aux
from planner.normalise import Normaliser
from planner.precision import forward, prepare_inputs, prepare_model
from planner.train_checkpoints import save_run
from planner.train_ddp import all_reduce_sum, barrier, wrap_model
from planner.train_options import ADAM_BETAS, BEST_NAME, CHECKPOINT_NAME, VAL_ORDER_SEED


def run_steps(opts, steps_per_epoch: int) -> int:
    """Optimiser steps the whole run does: --epochs x steps_per_epoch, or --max-steps when that comes first."""
    total = opts.epochs * steps_per_epoch
    return total if opts.max_steps is None else min(total, opts.max_steps)


def progress_bar(opts, steps_per_epoch: int, done_steps: int) -> tqdm:
    """The run's bar: steps done of run_steps, with tqdm's rate and ETA (on stderr)."""
    return tqdm(total=run_steps(opts, steps_per_epoch), initial=done_steps, desc="train", unit="step",
                dynamic_ncols=True, file=sys.stderr)


def to_device(batch: dict, device: torch.device, normaliser: Normaliser, precision: str = "fp32"):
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


def make_optimizer(model: torch.nn.Module, lr: float) -> torch.optim.Adam:
    """The run's Adam (betas ADAM_BETAS) in its multi-tensor form (foreach=True): on a CPU torch's default is the
    per-tensor loop, which runs a dozen small ops per parameter tensor (67 tensors in the small preset); the
    foreach form runs each op once over all of them, bit for bit the same values, in 0.6x the step time
    (docs/results/performance.md, "Training step and decision, part by part"). (fused=True is faster still but rounds
    differently, so runs made before it would no longer be retraced.)"""
    return torch.optim.Adam(model.parameters(), lr=lr, betas=ADAM_BETAS, foreach=True)


def _loss_keys(variant: str) -> tuple[str, ...]:
    return ("lane_change", "speed", "bezier", "car_network", "total") if uses_aux(variant) else \
        ("lane_change", "speed", "total")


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
        inputs, targets = to_device(batch, device, normaliser, precision)
        outputs = forward(module, inputs, precision, device)
        losses = planner_loss(outputs, targets, variant, class_weights, normaliser.points_scale, bezier_weight,
                              speed_expectile)
        accumulator.update(outputs, targets, {k: float(v) for k, v in losses.items()}, rows=batch["row"])
    accumulator.all_reduce()
    module.train(was_training)
    return accumulator.compute()



def train_loop(opts, out, dataset, track, split, normaliser, counts, weights, config, preset, settings,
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
    optimizer = make_optimizer(model, lr)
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
            group["foreach"] = True  # a checkpoint's groups carry its optimizer's form; the values are the same
        epoch, batch_in_epoch = int(checkpoint["epoch"]), int(checkpoint["batch_in_epoch"])
        global_step = int(checkpoint["global_step"])
        history = [dict(r) for r in checkpoint["history"]]
        curves.update(_curves_from_tensors(checkpoint.get("curves", {})))
        epoch_sums = checkpoint.get("epoch_sums", epoch_sums).double().clone()
        recording_id = checkpoint["train_config"].get("recording_id", recording_id)
        best = dict(checkpoint.get("best", best))
        set_rng_state(checkpoint["rng"])
    net = wrap_model(model, world, device, find_unused_parameters=not uses_aux(variant))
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
    barrier(world)
    loss_keys = _loss_keys(variant)
    rerun_written = None
    stop = False
    t_start = time.perf_counter()
    samples_seen = 0
    bar = None
    if is_main and opts.progress:
        bar = progress_bar(opts, len(sampler), global_step)
    while epoch < opts.epochs and not stop:
        sampler.set_epoch(epoch, batch_in_epoch)
        n_batches = len(sampler.all_batches())
        loader = make_loader(train_data, sampler, workers=opts.workers, pin_memory=device.type == "cuda",
                             seed=seed * 1_000_003 + epoch)
        net.train()
        t_epoch = time.perf_counter()
        epoch_samples = 0
        running = torch.zeros(len(loss_keys), dtype=torch.float64, device=device)
        batches_run = 0
        for batch in loader:
            inputs, targets = to_device(batch, device, normaliser, precision)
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
                    bar.set_postfix(epoch=f"{epoch + 1}/{opts.epochs}", loss=f"{float(losses['total'].detach()):.4f}",
                                    samples_per_s=f"{rate:,.0f}")
            if opts.max_steps is not None and global_step >= opts.max_steps:
                stop = True
                break
            if opts.val_every is not None and global_step % opts.val_every == 0 and batch_in_epoch < n_batches:
                break  # validate mid-epoch, then go on with the rest of this epoch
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
            state = {"model": model, "config": config, "preset": preset, "normaliser": normaliser, "weights": weights,
                     "counts": counts, "optimizer": optimizer, "epoch": epoch, "batch_in_epoch": batch_in_epoch,
                     "global_step": global_step, "epoch_sums": epoch_sums, "history": history, "curves": curves,
                     "identity": identity, "split": split, "train_config": train_config, "best": best}
            written = save_run(out, state, is_best, opts.rerun, recording_id)
            if opts.rerun:
                rerun_written = written
            print(_summary_line(record, out) + (f" (best: {out / BEST_NAME})" if is_best else ""))
        barrier(world)
    if bar is not None:
        bar.close()
    if is_main and opts.rerun and rerun_written is False:
        print("train: rerun-sdk is not installed; no training.rrd written (pip install rerun-sdk)")
    return {"out": str(out), "epochs_done": epoch, "global_step": global_step, "history": history, "best": best,
            "parameters": n_params, "class_weights": [float(w) for w in weights],
            "class_counts": [int(c) for c in counts],
            "seconds": time.perf_counter() - t_start, "samples": samples_seen * world}


def _epoch_record(epoch, step, batch_in_epoch, n_batches, sums, loss_keys, world, finished, rate, lr, device,
                  precision) -> dict:
    """One metrics.jsonl record: the epoch's mean training loss pieces over all ranks (sums[-1] = batches)."""
    totals = all_reduce_sum(sums.clone(), world, device)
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
