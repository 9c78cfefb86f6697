"""DDP really synchronises: `hwysim train` under torchrun with 2 ranks of batch 4 (gloo on CPU) ends with the
weights of one process that averages, every step, the gradients of the same two batches of 4 (the two halves
of one process's batch of 8 in the same sample order).

Why not simply "one process with batch 8": the image encoders use BatchNorm, whose batch statistics DDP
keeps per process (SyncBatchNorm is not available on CPU), and the class-weighted cross-entropy and the
car-network MSE (aux variants) are normalised per batch; so 2 x 4 is not 8. Everything else is the same: the reference
below computes each rank's batch on its own (BatchNorm statistics of 4 samples, running buffers of rank 0,
which DDP broadcasts) and steps Adam with the mean of the two gradients, as DDP's all-reduce does.
"""

import os
import random
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from helpers import track as load_track  # built once per session
from planner.checkpoint import load_checkpoint
from planner.data import EpochBatchSampler, PlannerData, class_counts, make_loader, split_episodes
from planner.losses import inverse_frequency_weights, planner_loss
from planner.model import Planner, make_config
from planner.normalise import Normaliser
from planner.train import ADAM_BETAS, DEFAULTS, _to_device, open_dataset

# a non-aux variant: its aux heads get no gradient, so DDP runs with find_unused_parameters=True
VARIANT, SEED, BATCH, EPOCHS, STEPS, VAL_FRACTION, LR = "transformer", 5, 4, 2, 2, 0.25, 1e-4  # STEPS per epoch
ARGS = ["--model", VARIANT, "--epochs", str(EPOCHS), "--batch-size", str(BATCH), "--limit-train-batches", str(STEPS),
        "--limit-val-batches", "2", "--val-fraction", str(VAL_FRACTION), "--seed", str(SEED), "--log-every", "1",
        "--no-progress"]
# the settings the reference trains with; the run's checkpoint must record the same (train_config), so a
# change of the trainer's defaults (betas, speed target, Bezier weight) fails loudly here, not as a weight gap
REFERENCE = {"variant": VARIANT, "preset": DEFAULTS["preset"], "seed": SEED, "batch_size": BATCH, "lr": LR,
             "val_fraction": VAL_FRACTION, "epochs": EPOCHS, "limit_train_batches": STEPS,
             "speed_target": DEFAULTS["speed_target"], "bezier_weight": DEFAULTS["bezier_weight"],
             "speed_expectile": DEFAULTS["speed_expectile"], "adam_betas": list(ADAM_BETAS)}


def reference_weights(root, world):
    """The trainer's setup (planner/train.py: split, normalisation, class weights, seeded init, Adam with its
    betas, the same data path and loss arguments), then EPOCHS x STEPS steps with the mean of the `world`
    ranks' gradients (each rank's batch computed on its own, in the trainer's per-rank sampler order)."""
    cfg = REFERENCE
    ds = open_dataset(root)
    split = split_episodes(ds, cfg["val_fraction"])
    normaliser = Normaliser.fit(ds, split.train_rows)
    weights = inverse_frequency_weights(class_counts(ds, split.train_rows))
    seed = cfg["seed"]
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)
    model = Planner(make_config(cfg["variant"], cfg["preset"]))
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg["lr"], betas=tuple(cfg["adam_betas"]))
    data = PlannerData(ds, split.train_rows, normaliser, load_track(ds.config.get("track", "train")), "float32",
                       cfg["speed_target"])  # CPU training: float32 images
    points_scale = torch.as_tensor(normaliser.points_scale)  # (2,) [m]
    # rank r's batches of an epoch, as the trainer's sampler of rank r hands them out (r, r + W, ... of one
    # process's order, so the ranks' batches of step k together are one process's batch of W x 4)
    samplers = [EpochBatchSampler(len(data), cfg["batch_size"], seed=seed, shuffle=True, rank=rank,
                                  world_size=world, drop_last=True, limit=cfg["limit_train_batches"])
                for rank in range(world)]
    params = list(model.parameters())
    model.train()
    smallest = [torch.full_like(p, np.inf) for p in params]  # |mean gradient|, smallest and largest over steps
    largest = [torch.zeros_like(p) for p in params]
    steps = 0
    for epoch in range(cfg["epochs"]):
        loaders = []
        for sampler in samplers:
            sampler.set_epoch(epoch)
            loaders.append(make_loader(data, sampler, seed=seed * 1_000_003 + epoch))
        for rank_batches in zip(*loaders, strict=True):  # one optimiser step
            mean = [None] * len(params)  # None where no rank's loss reaches the parameter (aux heads)
            for rank, batch in enumerate(rank_batches):
                if rank == 1:
                    rank0_buffers = {k: v.clone() for k, v in model.named_buffers()}
                inputs, targets = _to_device(batch, torch.device("cpu"), normaliser)
                losses = planner_loss(model(**inputs), targets, cfg["variant"], weights, points_scale,
                                      float(cfg["bezier_weight"]), float(cfg["speed_expectile"]))
                for i, g in enumerate(torch.autograd.grad(losses["total"], params, allow_unused=True)):
                    if g is not None:
                        mean[i] = g / world if mean[i] is None else mean[i] + g / world
            if world > 1:  # running BatchNorm statistics: rank 0's (DDP broadcasts them)
                for name, buffer in model.named_buffers():
                    buffer.copy_(rank0_buffers[name])
            for p, g, low, high in zip(params, mean, smallest, largest):
                p.grad = g  # None: Adam skips the parameter, as after the trainer's zero_grad(set_to_none=True)
                if g is not None:
                    torch.minimum(low, g.abs(), out=low)
                    torch.maximum(high, g.abs(), out=high)
            optimizer.step()
            steps += 1
    assert steps == cfg["epochs"] * cfg["limit_train_batches"]
    # Adam divides by |gradient|: where the exact gradient is 0 but rounding leaves ~1e-10 (attention key biases,
    # for one), that noise moves a weight by a sizeable part of lr, so only these entries are comparable:
    # a gradient clearly away from 0 at every step, or exactly 0 (or absent) at every step (absent vehicles'
    # cells, the unused aux heads)
    comparable = [(low > 1e-7) | (high == 0) for low, high in zip(smallest, largest)]
    return model, comparable


def test_two_ranks_of_batch_4_step_with_the_mean_gradient_of_both(planner_tiny_dataset, tmp_path):
    """Also what a DDP run writes: rank 0 alone writes RUN (one checkpoint, metrics.jsonl, training.rrd)."""
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "hwysim.cli",
           "train", "--data", str(planner_tiny_dataset), "--out", str(out), *ARGS]
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                               start_new_session=True)  # own process group: a hang cannot leave workers behind
    try:
        stdout, stderr = process.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        pytest.fail("torchrun did not finish in 240 s")
    assert process.returncode == 0, stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "checkpoint.pt", "metrics.jsonl", "training.rrd"]
    trained = load_checkpoint(out / "checkpoint.pt")
    assert trained["train_config"]["world_size"] == 2 and trained["global_step"] == EPOCHS * STEPS
    assert len((out / "metrics.jsonl").read_text().splitlines()) == EPOCHS
    assert trained["history"][-1]["val_loss_total"] is not None  # validation ran, its sums all-reduced
    assert stdout.count("class weights") == 1  # only rank 0 prints
    assert {key: trained["train_config"][key] for key in REFERENCE} == REFERENCE  # what the reference mirrors

    synced, comparable = reference_weights(planner_tiny_dataset, world=2)
    alone, _ = reference_weights(planner_tiny_dataset, world=1)  # one process of batch 4: no second rank
    state = trained["model_state"]
    compared, alone_off = 0, 0.0
    for (name, p), determined in zip(synced.named_parameters(), comparable):
        compared += int(determined.sum())
        a, b = state[name][determined], p.detach()[determined]
        assert torch.allclose(a, b, rtol=1e-4, atol=2e-6), name
        alone_off = max(alone_off, float((state[name] - dict(alone.named_parameters())[name].detach()).abs().max()))
    n_params = sum(p.numel() for p in synced.parameters())
    assert compared > 0.99 * n_params
    for name, buffer in synced.named_buffers():
        if buffer.dtype.is_floating_point:
            assert torch.allclose(state[name], buffer, rtol=1e-4, atol=1e-6), name
    assert alone_off > 100 * 2e-6  # without the other rank's gradient the weights are far outside the tolerance
