"""Reading a collected dataset: straight from the numpy files, then as a torch Dataset behind a DataLoader.

    python examples/read_dataset.py [--data DIR] [--episodes 2] [--steps-per-episode 600]

Without --data it first collects a tiny expert dataset into a temporary directory (what
`hwysim collect --out DIR --episodes 2 --steps-per-episode 600` writes). A dataset is a directory of shards;
each shard holds one .npy file per column (rows = samples), so numpy can memory-map any column without
reading the rest (docs/reference/formats.md lists the columns). hwysim.dataset.reader.Dataset does that
for every shard and adds the 6-frame histories and the lane-ID images; planner.data.PlannerData turns it
into the planner's normalised tensors.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import hwysim  # noqa: F401  (first: hwysim's OpenMP set-up must come before torch loads)
import torch
from hwysim.dataset.collect import CollectConfig, collect
from hwysim.dataset.reader import Dataset
from hwysim.track import load_track
from planner.data import PlannerData, split_episodes
from planner.normalise import Normaliser


def read_with_numpy(data: Path) -> dict:
    """One shard's columns as numpy memory maps, and the same columns over every shard through `Dataset`."""
    shard = sorted((data / "shards").iterdir())[0]
    speed = np.load(shard / "ego_speed.npy", mmap_mode="r")  # (samples,) float32 [m/s], nothing read yet
    objects_x = np.load(shard / "obj_x.npy", mmap_mode="r")  # (samples, 20) float32 [m], ego frame
    print(f"{shard.name}: {speed.shape[0]} samples, mean ego speed {speed.mean() * 3.6:.1f} km/h, "
          f"{int((objects_x != 0).any(axis=1).sum())} samples with a vehicle in the object list")

    ds = Dataset(data)  # checks the manifest and every shard's structure
    labels = ds.column("future_label")[:, 0]  # (n,) lane-change class at t: 0 keep, 1 left, 2 right, 3 transition
    rows, valid = ds.history_rows(np.array([0, len(ds) - 1]))  # (2, 6) rows of t, t-1 s, ... t-5 s
    images = ds.images(np.array([len(ds) - 1]), load_track(ds.config["track"]))  # (1, 6, 100, 50) uint8
    print(f"{len(ds)} samples in {len(ds.shard_names)} shards, {len(ds.episodes['episode'])} episodes; "
          f"labels keep/left/right/transition: {np.bincount(labels, minlength=4).tolist()}; "
          f"history frames of the last sample inside its episode: {int(valid[1].sum())}; images {images.shape}")
    return {"samples": len(ds), "label_counts": np.bincount(labels, minlength=4).tolist()}


def read_with_torch(data: Path, batch_size: int = 32) -> dict:
    """The planner's training view: an episode split, a normaliser fitted on the training rows, a DataLoader."""
    ds = Dataset(data)
    split = split_episodes(ds, val_fraction=0.5)  # by episode, deterministic
    normaliser = Normaliser.fit(ds, split.train_rows)
    train = PlannerData(ds, split.train_rows, normaliser, load_track(ds.config["track"]))
    loader = torch.utils.data.DataLoader(train, batch_size=batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))  # dict of tensors, a leading batch dimension (planner/data.py lists them)
    for key in ("objects", "images", "lane_change", "speed"):
        print(f"  {key:<12} {tuple(batch[key].shape)} {batch[key].dtype}")
    return {"train_samples": len(train), "batch_shapes": {k: tuple(v.shape) for k, v in batch.items()}}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="a collected dataset (default: collect a tiny one into a temporary directory)")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--steps-per-episode", type=int, default=600)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hwysim-read-dataset-") as tmp:
        data = Path(args.data) if args.data else Path(tmp) / "data"
        if not args.data:
            collect(data, CollectConfig(episodes=args.episodes, steps_per_episode=args.steps_per_episode,
                                        episodes_per_shard=1), n_envs=args.episodes, progress=False)
        return {**read_with_numpy(data), **read_with_torch(data)}


if __name__ == "__main__":
    main()
