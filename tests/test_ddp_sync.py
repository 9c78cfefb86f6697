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

from hwysim.dataset.reader import Dataset
from helpers import track as load_track  # built once per session
from planner.checkpoint import load_checkpoint
from planner.data import INPUT_KEYS, TARGET_KEYS, EpochBatchSampler, PlannerData, class_counts, split_episodes
from planner.losses import inverse_frequency_weights, planner_loss
from planner.model import Planner, make_config
from planner.normalise import Normaliser

# a non-aux variant: its aux heads get no gradient, so DDP runs with find_unused_parameters=True
VARIANT, SEED, BATCH, EPOCHS, STEPS, VAL_FRACTION, LR = "transformer", 5, 4, 2, 2, 0.25, 1e-4  # STEPS per epoch
ARGS = ["--model", VARIANT, "--epochs", str(EPOCHS), "--batch-size", str(BATCH), "--limit-train-batches", str(STEPS),
        "--limit-val-batches", "2", "--val-fraction", str(VAL_FRACTION), "--seed", str(SEED), "--log-every", "1",
        "--no-progress"]


def reference_weights(root, world):
    """The trainer's setup (split, normalisation, class weights, seeded init, Adam), then EPOCHS x STEPS steps
    with the mean of the `world` ranks' gradients (each rank's batch computed on its own)."""
    ds = Dataset(root)
    split = split_episodes(ds, VAL_FRACTION)
    normaliser = Normaliser.fit(ds, split.train_rows)
    weights = inverse_frequency_weights(class_counts(ds, split.train_rows))
    random.seed(SEED)
    np.random.seed(SEED)
    torch.manual_seed(SEED)
    model = Planner(make_config(VARIANT, "small"))
    optimizer = torch.optim.Adam(model.parameters(), lr=LR)
    data = PlannerData(ds, split.train_rows, normaliser, load_track(ds.config["track"]))
    # each epoch's batches of 4 in one process's order; step k of rank r takes batch world * k + r, so the
    # ranks' batches of step k together are one process's batch of world x 4
    sampler = EpochBatchSampler(len(data), BATCH, seed=SEED, shuffle=True, drop_last=True)
    batches = [[] for _ in range(world)]  # per rank, every step of the run
    for epoch in range(EPOCHS):
        sampler.set_epoch(epoch)
        order = sampler.all_batches()
        for rank in range(world):
            batches[rank] += [order[world * k + rank] for k in range(STEPS)]
    params = list(model.parameters())
    model.train()
    smallest = [torch.full_like(p, np.inf) for p in params]  # |mean gradient|, smallest and largest over steps
    largest = [torch.zeros_like(p) for p in params]
    for step in range(EPOCHS * STEPS):
        mean = [torch.zeros_like(p) for p in params]
        for rank in range(world):
            if rank == 1:
                rank0_buffers = {k: v.clone() for k, v in model.named_buffers()}
            batch = data[batches[rank][step]]
            out = model(**{k: batch[k] for k in INPUT_KEYS})
            loss = planner_loss(out, {k: batch[k] for k in TARGET_KEYS}, VARIANT, weights)["total"]
            for m, g in zip(mean, torch.autograd.grad(loss, params, allow_unused=True)):
                if g is not None:  # None: the aux heads of a non-aux variant
                    m += g / world
        if world > 1:  # running BatchNorm statistics: rank 0's
            for name, buffer in model.named_buffers():
                buffer.copy_(rank0_buffers[name])
        for p, g, low, high in zip(params, mean, smallest, largest):
            p.grad = g
            torch.minimum(low, g.abs(), out=low)
            torch.maximum(high, g.abs(), out=high)
        optimizer.step()
    # Adam divides by |gradient|: where the exact gradient is 0 but rounding leaves ~1e-10 (attention key biases,
    # for one), that noise moves a weight by a sizeable part of lr, so only these entries are comparable:
    # a gradient clearly away from 0 at every step, or exactly 0 at every step (absent vehicles' cells)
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
