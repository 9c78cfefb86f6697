"""Planner checkpoints: one torch.save file holding everything to resume training or to drive.

Contents (plain containers, numbers, strings and tensors only, so `torch.load(weights_only=True)` reads it):
    kind, format_version          "hwysim-planner-checkpoint", CHECKPOINT_VERSION
    model_state                   Planner state_dict (the unwrapped module, never the DDP wrapper)
    model_config                  ModelConfig.to_dict(): rebuilds the network without other input
    preset                        the preset name the config came from
    normalisation                 Normaliser.to_dict() (planner/normalise.py)
    class_weights, class_counts   (4,) CE weights and the training split's future_label counts they came from
    optimizer_state               Adam state_dict
    epoch, batch_in_epoch         where training continues: `epoch` epochs are complete, and the next one
                                  (0-based index `epoch`) already ran its first `batch_in_epoch` batches
                                  (history records count epochs from 1)
    global_step                   optimiser steps done
    epoch_sums                    running sums of the current epoch's training loss pieces (exact resume)
    rng                           torch (and cuda), numpy and python RNG states of rank 0
    history                       list of per-epoch metric dicts (what OUT/metrics.jsonl holds)
    curves                        {name: (n, 2) float64 tensor of (step, value)} training curves
    dataset                       identity of the training data: schema_version, totals, config, shards
    split                         train / validation episode ids
    train_config                  the training settings (seed, batch size, lr, val fraction, ...)
    versions                      hwysim, torch

Writes are atomic (a temporary file in the same folder, fsync, rename). Every load problem is a
CheckpointError (a ConfigError: the CLI prints one line and exits 2).
"""
from __future__ import annotations

import os
import random
import re
from pathlib import Path

import numpy as np
import torch

from hwysim.atomic import temp_name
from hwysim.errors import ConfigError
from planner.model import ModelConfig, Planner
from planner.normalise import Normaliser

CHECKPOINT_KIND = "hwysim-planner-checkpoint"
CHECKPOINT_VERSION = 1
REQUIRED_KEYS = ("model_state", "model_config", "normalisation", "class_weights", "optimizer_state", "epoch",
                 "batch_in_epoch", "global_step", "rng", "history", "dataset", "train_config")


class CheckpointError(ConfigError):
    """A checkpoint is missing, unreadable, truncated, or does not fit the run (the message says which)."""


def save_checkpoint(path, payload: dict) -> None:
    """torch.save to a temporary file next to `path`, fsync, then rename over `path` (atomic)."""
    path = Path(path)
    payload = {"kind": CHECKPOINT_KIND, "format_version": CHECKPOINT_VERSION, **payload}
    tmp = path.with_name(temp_name(path.name))  # .checkpoint.pt.tmp-<host>-<pid>: removed by the next run if killed
    try:
        with open(tmp, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read and check a checkpoint (weights_only=True: no pickled objects are ever executed)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # truncated zip, garbage, a non-weights pickle, ...
        raise CheckpointError(f"{path}: unreadable or truncated checkpoint ({_reason(error)})") from None
    if not isinstance(data, dict) or data.get("kind") != CHECKPOINT_KIND:
        raise CheckpointError(f"{path}: not a hwysim planner checkpoint")
    version = data.get("format_version")
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version}, this planner reads version "
                              f"{CHECKPOINT_VERSION}")
    missing = [key for key in REQUIRED_KEYS if key not in data]
    if missing:
        raise CheckpointError(f"{path}: incomplete checkpoint (missing {', '.join(missing)})")
    return data


def _reason(error: Exception) -> str:
    """One short line naming why torch.load failed (its messages span many lines, with ANSI codes)."""
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", line).strip() for line in str(error).splitlines()]
    lines = [line for line in lines if line]
    pick = next((line for line in lines if "WeightsUnpickler error" in line), lines[0] if lines else "")
    pick = pick[:160]
    return f"{error.__class__.__name__}: {pick}" if pick else error.__class__.__name__


def check_resume(data: dict, path, variant: str, dataset_identity: dict) -> None:
    """A checkpoint fits a resumed run: same variant, same dataset schema and the same dataset."""
    config_variant = data["model_config"].get("variant")
    if config_variant != variant:
        raise CheckpointError(f"{path}: checkpoint of model {config_variant!r}, but --model is {variant!r}")
    have = data["dataset"].get("schema_version")
    want = dataset_identity.get("schema_version")
    if have != want:
        raise CheckpointError(f"{path}: checkpoint trained on dataset schema version {have}, the dataset has "
                              f"schema version {want}")
    for key in ("totals", "config", "shards"):
        if data["dataset"].get(key) != dataset_identity.get(key):
            raise CheckpointError(f"{path}: checkpoint trained on another dataset (its {key} differ from "
                                  f"--data's); resume with the same --data")


def dataset_identity(dataset) -> dict:
    """What identifies a hwysim dataset for a checkpoint (plain JSON-like values)."""
    manifest = dataset.manifest
    return {"schema_version": int(manifest["schema_version"]), "totals": dict(manifest["totals"]),
            "config": dict(manifest["config"]), "shards": list(dataset.shard_names), "root": str(dataset.root)}


# ---------------------------------------------------------------------------------------------- RNG states
def rng_state() -> dict:
    """torch / cuda / numpy / python RNG states as tensors and plain tuples (weights_only-safe)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
             "python": {"version": int(version), "internal": list(internal), "gauss": gauss}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"].cpu())
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["kind"], numpy_state["keys"].numpy().astype(np.uint32), numpy_state["pos"],
                         numpy_state["has_gauss"], numpy_state["cached_gaussian"]))
    python_state = state["python"]
    random.setstate((python_state["version"], tuple(python_state["internal"]), python_state["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        try:
            torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
        except (RuntimeError, IndexError):  # another GPU count: the cuda streams restart, the rest resumes
            pass


# ---------------------------------------------------------------------------------------------- inference
def checkpoint_label(path, variant: str) -> str:
    """The default row label of a checkpoint: "<variant> (<run folder>/<file stem>)", e.g. "swap_aux (runA/best)",
    so that two checkpoints of one variant (two runs, or best.pt and checkpoint.pt) get rows of their own."""
    path = Path(path).resolve()
    return f"{variant} ({path.parent.name}/{path.stem})"


def load_planner(path, map_location="cpu"):
    """(model in eval mode, Normaliser, checkpoint dict) for inference from a training checkpoint."""
    data = load_checkpoint(path, map_location=map_location)
    try:
        config = ModelConfig.from_dict(data["model_config"])
        model = Planner(config)
        model.load_state_dict(data["model_state"])
        normaliser = Normaliser.from_dict(data["normalisation"])
    except (ValueError, KeyError, RuntimeError, TypeError) as error:
        raise CheckpointError(f"{path}: checkpoint does not fit this planner ({error.__class__.__name__}: "
                              f"{str(error).splitlines()[0][:160]})") from None
    model.eval()
    return model, normaliser, data
