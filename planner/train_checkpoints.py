"""What a training run saves and when: after every validation, RUN/checkpoint.pt (everything a resume needs),
RUN/best.pt (the same, when the validation score is the best so far: written first, so a kill between the two
writes never leaves best.pt behind the history), RUN/metrics.jsonl and RUN/training.rrd."""
from __future__ import annotations

from importlib.metadata import version
from pathlib import Path

import torch

from planner.checkpoint import rng_state, save_checkpoint
from planner.train_logs import write_metrics_jsonl, write_rerun
from planner.train_options import BEST_NAME, CHECKPOINT_NAME, METRICS_NAME, RERUN_NAME


def curves_to_tensors(curves: dict) -> dict:
    return {name: torch.tensor(points, dtype=torch.float64).reshape(-1, 2) for name, points in curves.items()}


def checkpoint_payload(state: dict) -> dict:
    """The checkpoint of the run's `state` (the loop's model, optimiser, counters, history, ...) right now."""
    split = state["split"]
    return {
        "model_state": {k: v.detach().cpu() for k, v in state["model"].state_dict().items()},
        "model_config": state["config"].to_dict(), "preset": state["preset"],
        "normalisation": state["normaliser"].to_dict(),
        "class_weights": state["weights"].cpu(), "class_counts": [int(c) for c in state["counts"]],
        "optimizer_state": state["optimizer"].state_dict(),
        "epoch": state["epoch"], "batch_in_epoch": state["batch_in_epoch"], "global_step": state["global_step"],
        "epoch_sums": state["epoch_sums"].clone(),
        "rng": rng_state(), "history": state["history"], "curves": curves_to_tensors(state["curves"]),
        "dataset": state["identity"],
        "split": {"train_episodes": [int(e) for e in split.train_episodes],
                  "val_episodes": [int(e) for e in split.val_episodes]},
        "train_config": state["train_config"], "best": dict(state["best"]),
        "versions": {"torch": str(torch.__version__), "hwysim": hwysim_version()},
    }


def save_run(out: Path, state: dict, is_best: bool, rerun: bool, recording_id: str) -> bool | None:
    """Write best.pt (if is_best), checkpoint.pt, metrics.jsonl and (if rerun) training.rrd; returns whether
    training.rrd was written (None without rerun)."""
    payload = checkpoint_payload(state)
    if is_best:
        save_checkpoint(out / BEST_NAME, payload)
    save_checkpoint(out / CHECKPOINT_NAME, payload)
    write_metrics_jsonl(out / METRICS_NAME, state["history"])
    if rerun:
        return write_rerun(out / RERUN_NAME, state["curves"], state["history"], recording_id)
    return None


def hwysim_version() -> str:
    try:
        return version("hwysim")
    except Exception:
        return "unknown"
