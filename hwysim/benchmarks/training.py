"""Throughput of the planner's data loader and optimiser steps, for `hwysim bench` (hwysim/benchmarks/suite.py)."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import torch

from hwysim.track import load_track
from planner.cpu_memory import keep_freed_memory
from planner.data import (
    EpochBatchSampler, PlannerData, make_loader, make_per_sample_loader, split_episodes, worker_init,
)
from planner.losses import planner_loss
from planner.model import PRESETS, Planner, make_config
from planner.normalise import Normaliser
from planner.precision import check_precision, forward, prepare_model
from planner.train import _resolve_device, _to_device, open_dataset, training_image_dtype
from planner.train_loop import make_optimizer

__all__ = ["measure_loader_samples_per_s_per_worker", "measure_train_samples_per_s"]


def _bench_data(data_dir, image_dtype: str = "float32") -> PlannerData:
    dataset = open_dataset(data_dir)
    split = split_episodes(dataset, 0.0)
    normaliser = Normaliser.fit(dataset, split.train_rows, max_rows=20_000)
    return PlannerData(dataset, split.train_rows, normaliser, load_track(dataset.config.get("track", "train")),
                       image_dtype=image_dtype)


def measure_loader_samples_per_s_per_worker(data_dir, batch_size: int = 256, batches: int = 10, warmup: int = 1,
                                            path: str = "batched", image_dtype: str = "float32") -> float:
    """Samples/s that ONE DataLoader worker produces (6-frame history + 6 rendered images per sample).

    Runs the worker's job in a process of its own, set up as a DataLoader worker is (planner.data.worker_init:
    one torch thread, threads=1 rendering): changing torch's thread count in this process would leave the
    training and decision figures measured after it slower, even with MKL's thread choice given back
    (planner/torch_threads.py; docs/results/performance-log.md). path "batched" (the trainer's: one take per column
    and one render call per batch) or "per_sample" (one __getitem__ per sample and default collate).
    image_dtype "float32" (CPU fp32 training: channels_last) or "uint8" (GPU and CPU bf16 training ship uint8
    and convert in the training process). Median over `batches` batches after `warmup`.
    """
    if path not in ("batched", "per_sample"):
        raise ValueError(f"path must be batched or per_sample, got {path!r}")
    args = [str(data_dir), str(batch_size), str(batches), str(warmup), path, image_dtype]
    done = subprocess.run([sys.executable, "-c", _IN_A_WORKER, *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"the loader measurement's process failed: {done.stderr[-500:]}")
    return float(done.stdout.strip().splitlines()[-1])


# A fresh interpreter (not multiprocessing, which would import the caller's __main__ again)
_IN_A_WORKER = """
import sys
import hwysim  # noqa: F401  (first: the OpenMP set-up every hwysim process has)
from hwysim.benchmarks.training import loader_rate_in_a_worker
data_dir, batch_size, batches, warmup, path, image_dtype = sys.argv[1:7]
print(loader_rate_in_a_worker(data_dir, int(batch_size), int(batches), int(warmup), path, image_dtype))
"""


def loader_rate_in_a_worker(data_dir: str, batch_size: int, batches: int, warmup: int, path: str,
                            image_dtype: str) -> float:
    """measure_loader_samples_per_s_per_worker's work, in the process that runs it (it becomes a worker's)."""
    worker_init(0)
    data = _bench_data(data_dir, image_dtype)
    if path == "batched":
        loader = make_loader(data, EpochBatchSampler(len(data), batch_size, seed=0))
    else:
        loader = make_per_sample_loader(data, batch_size)
    rates = []
    iterator = iter(loader)
    for i in range(warmup + batches):
        t0 = time.perf_counter()
        try:
            batch = next(iterator)
        except StopIteration:
            iterator = iter(loader)
            batch = next(iterator)
        if i >= warmup:
            rates.append(batch["objects"].shape[0] / (time.perf_counter() - t0))
    return float(np.median(rates))


def measure_train_samples_per_s(data_dir, preset: str = "small", variant: str = "swap_aux", batch_size: int = 64,
                                steps: int = 5, warmup: int = 2, device: str = "cpu", precision: str = "fp32") -> float:
    """Optimiser-step throughput (forward + backward + Adam), samples/s, median over `steps` after `warmup`.

    Batches are built beforehand (the loader is measured separately), so this is the model's cost alone.
    precision: "fp32" or "bf16", as `hwysim train --precision` runs it (ConfigError where not native).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    dev = _resolve_device(device, 0)
    check_precision(precision, dev)
    if dev.type == "cpu":
        keep_freed_memory()  # as `hwysim train` runs on a CPU (planner/cpu_memory.py)
    data = _bench_data(data_dir, training_image_dtype(dev, precision))  # what `hwysim train` ships
    torch.manual_seed(0)
    model = prepare_model(Planner(make_config(variant, preset)).to(dev), dev)
    optimizer = make_optimizer(model, 1e-4)
    sampler = EpochBatchSampler(len(data), batch_size, seed=0)
    batches = [batch for _, batch in zip(range(min(warmup + steps, len(sampler))), make_loader(data, sampler))]
    weights = torch.ones(4, device=dev)
    rates = []
    for i in range(warmup + steps):
        inputs, targets = _to_device(batches[i % len(batches)], dev, data.normaliser, precision)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        outputs = forward(model, inputs, precision, dev)
        losses = planner_loss(outputs, targets, variant, weights, data.normaliser.points_scale)
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        optimizer.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            rates.append(inputs["objects"].shape[0] / (time.perf_counter() - t0))
    return float(np.median(rates))
