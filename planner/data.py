"""Training data for the planner: a torch Dataset over a hwysim dataset, the episode split and the samplers.

    ds = Dataset("data/")                                   # hwysim.dataset.reader.Dataset
    split = split_episodes(ds, val_fraction=0.1)            # by EPISODE, deterministic
    norm = Normaliser.fit(ds, split.train_rows)             # planner/normalise.py, training split only
    data = PlannerData(ds, split.train_rows, norm, track)   # torch Dataset
    data[i]                                                 # one sample (dict of tensors, below)
    data[[i, j, k]]                                         # one BATCH, read and rendered in one go
    loader = make_loader(data, EpochBatchSampler(len(data), 256, seed=0), workers=4)

One sample (a batch adds a leading B):
    objects          (6, 106) float32  normalised object-list history, newest first (t, t-1 s, ... t-5 s);
                                       absent vehicles and frames before the episode start are 0
    frame_mask       (6,) bool         True where the frame lies inside the episode (frame 0 always)
    object_mask      (6, 20) bool      True where the vehicle slot holds a vehicle (and the frame exists)
    images           (6, 100, 50)      lane-ID images of the same frames: float32 in [0, 1] (the
                                       normaliser's lookup table; a batch's in channels_last memory format,
                                       the image encoder's), or the raw uint8 with image_dtype="uint8"
                                       (the trainer ships uint8 and converts on the device: 4x less to move)
    lane_change      (5,) int64        future_label: 0 keep, 1 left, 2 right, 3 transition
    speed            (5,) float32      normalised speed targets: speed_target "future" (the paper's): the
                                       ego's realised speed at t+0.5 ... t+2.5 s (future_speed); "set": the
                                       expert's set speed at t, t+0.5 ... t+2.0 s (set_speed rows 25 steps
                                       apart, the last sample of the episode where the episode ends first)
    future_points    (5, 2) float32    normalised future_xy (per-axis scale, no shift)
    car_network      (21, 21) float32  normalised ego + 20 objects distance matrix (0 outside the mask)
    car_network_mask (21, 21) bool     both nodes exist
    row              () int64          global dataset row (for debugging and metrics)

Batched path. `PlannerData.__getitem__` accepts a list of indices and returns the whole batch: every column
is read with one `Dataset.take` per batch and the 6 x B images are rendered in one `render_lane_images`
call (threads=1). `make_loader` uses it with a batch sampler as the DataLoader's sampler and
batch_size=None, so each worker builds whole batches. It is several times faster than the per-sample path
(DataLoader batch_size=B + default collate); `measure_loader_samples_per_s_per_worker` in hwysim/benchmarks/training.py
measures both.

Threads. DataLoader workers each run one thread: images are rendered with threads=1 and `worker_init`
calls torch.set_num_threads(1) (and sets NUMBA_NUM_THREADS=1 for anything numba starts there).

Sampler. `EpochBatchSampler` draws the epoch's permutation from numpy's PCG64 seeded with
(seed, epoch), cuts it into batches and hands rank r of W the batches r, r + W, r + 2W, ... (the list is
padded by wrapping around so every rank gets the same number of batches: DDP needs equal step counts).
`start_batch` skips the first batches of the epoch: this is how a resumed run continues mid-epoch exactly.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from hwysim.errors import ConfigError
from planner.normalise import OBJECT_COLUMNS, Normaliser, cell_validity, object_features

SPLIT_SALT = 0x5EED_5911  # the episode split does not depend on the training seed
SAMPLE_KEYS = ("objects", "frame_mask", "object_mask", "images", "lane_change", "speed", "future_points",
               "car_network", "car_network_mask", "row")
INPUT_KEYS = ("objects", "frame_mask", "object_mask", "images")
TARGET_KEYS = ("lane_change", "speed", "future_points", "car_network", "car_network_mask")


# ---------------------------------------------------------------------------------------------- split
@dataclass(frozen=True)
class Split:
    train_episodes: np.ndarray  # episode ids
    val_episodes: np.ndarray
    train_rows: np.ndarray  # global dataset rows, ascending
    val_rows: np.ndarray


def _episode_hash(episodes: np.ndarray) -> np.ndarray:
    """splitmix64 of (episode id ^ salt): a fixed pseudo-random key per episode id."""
    z = (episodes.astype(np.uint64) ^ np.uint64(SPLIT_SALT)) + np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def split_episodes(dataset, val_fraction: float) -> Split:
    """Validation split by EPISODE: episodes ordered by a fixed hash of their id, the first
    max(1, round(val_fraction * n_episodes)) go to validation (none for val_fraction 0).

    Deterministic, independent of the training seed and of the shard layout; no episode is in both.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError(f"--val-fraction must be in [0, 1), got {val_fraction:g}")
    table = dataset.episodes
    ids = np.asarray(table["episode"], np.int64)
    counts = np.asarray(table["samples"], np.int64)
    keep = counts > 0
    unique = np.unique(ids[keep])
    if unique.size == 0:
        raise ConfigError(f"{dataset.root}: the dataset holds no samples")
    n_val = 0 if val_fraction == 0 else max(1, int(round(val_fraction * unique.size)))
    if n_val >= unique.size:
        raise ConfigError(f"--val-fraction {val_fraction:g} leaves no training episode ({unique.size} episode(s) "
                          f"in {dataset.root}); lower it or pass --val-fraction 0")
    order = unique[np.argsort(_episode_hash(unique), kind="stable")]
    val_ids = np.sort(order[:n_val])
    train_ids = np.sort(order[n_val:])
    in_val = np.isin(ids, val_ids)
    starts = np.asarray(table["start_row"], np.int64)

    def rows_of(mask):
        parts = [np.arange(s, s + c, dtype=np.int64) for s, c in zip(starts[mask], counts[mask])]
        return np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)

    return Split(train_ids, val_ids, rows_of(~in_val & keep), rows_of(in_val & keep))


def class_counts(dataset, rows, n_classes: int = 4) -> np.ndarray:
    """(n_classes,) int64 counts of future_label over all 5 steps of the given rows."""
    counts = np.zeros(n_classes, np.int64)
    rows = np.asarray(rows, np.int64)
    for start in range(0, rows.size, 1 << 18):
        labels = dataset.take("future_label", rows[start:start + (1 << 18)]).astype(np.int64).ravel()
        counts += np.bincount(labels, minlength=n_classes)[:n_classes]
    return counts


# ---------------------------------------------------------------------------------------------- dataset
SPEED_TARGETS = ("future", "set")
SET_SPEED_SPACING_STEPS = 25  # 0.5 s at 50 Hz, the spacing of the future labels


def episode_end_of_row(dataset) -> np.ndarray:
    """(n_samples,) int64: one past the last row of each row's episode."""
    counts = np.asarray(dataset.episodes["samples"], np.int64)
    return np.repeat(np.asarray(dataset.episodes["start_row"], np.int64) + counts, counts)


def set_speed_targets(dataset, rows, episode_end=None) -> np.ndarray:
    """(B, 5) float32 [m/s]: the expert's set speed at t, t+0.5 s, ... t+2.0 s of each row (the times of
    future_label), taken from the rows 25 steps apart in the same episode, clamped to its last sample.
    episode_end: episode_end_of_row(dataset), if already computed."""
    rows = np.asarray(rows, np.int64)
    episode_end = episode_end_of_row(dataset) if episode_end is None else episode_end
    future = rows[:, None] + SET_SPEED_SPACING_STEPS * np.arange(5)[None, :]  # (B, 5)
    future = np.minimum(future, episode_end[rows][:, None] - 1)
    return dataset.take("set_speed", future.reshape(-1)).reshape(future.shape).astype(np.float32)


class PlannerData(torch.utils.data.Dataset):
    """Samples of the given rows of a hwysim dataset; see the module docstring for the fields."""

    def __init__(self, dataset, rows, normaliser: Normaliser, track, image_dtype: str = "float32",
                 speed_target: str = "set"):
        if image_dtype not in ("float32", "uint8"):
            raise ValueError(f"image_dtype must be float32 or uint8, got {image_dtype!r}")
        if speed_target not in SPEED_TARGETS:
            raise ValueError(f"speed_target must be one of {', '.join(SPEED_TARGETS)}, got {speed_target!r}")
        self.speed_target = speed_target
        self.episode_end = episode_end_of_row(dataset) if speed_target == "set" else None
        self.dataset = dataset
        self.rows = np.asarray(rows, np.int64)
        self.normaliser = normaliser
        self.track = track
        self.image_dtype = image_dtype

    def __len__(self) -> int:
        return int(self.rows.size)

    def __getitem__(self, index):
        if isinstance(index, (int, np.integer)):
            batch = self.batch(np.array([int(index)]))
            return {key: value[0] for key, value in batch.items()}
        return self.batch(np.asarray(index, np.int64))

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        """A batch of samples at positions `indices` of this split (one take per column, one render)."""
        ds, norm = self.dataset, self.normaliser
        if indices.size and (indices.min() < 0 or indices.max() >= self.rows.size):
            raise IndexError(f"sample index out of range [0, {self.rows.size})")
        rows = self.rows[indices]  # (B,)
        history, frame_valid = ds.history_rows(rows)  # (B, 6) rows, (B, 6) bool
        columns = {name: ds.take(name, history) for name in OBJECT_COLUMNS}  # (B, 6[, 20])
        features, present = object_features(columns)  # (B, 6, 106), (B, 6, 20)
        object_mask = present & frame_valid[:, :, None]  # (B, 6, 20)
        objects = norm.objects(features, cell_validity(frame_valid, present))  # (B, 6, 106)
        images = torch.from_numpy(ds.images(rows, self.track))  # (B, 6, 100, 50) uint8, 0 for invalid frames
        if self.image_dtype == "float32":  # (B, 6, 100, 50) view of (B, 100, 50, 6): channels_last strides
            images = torch.from_numpy(norm.images_channels_last(images.numpy())).permute(0, 3, 1, 2)
        dist, cn_mask = ds.car_network(rows)  # (B, 21, 21)
        if self.speed_target == "future":
            speed = ds.take("future_speed", rows)  # (B, 5) [m/s]
        else:
            speed = set_speed_targets(ds, rows, self.episode_end)  # (B, 5) [m/s]
        return {
            "objects": torch.from_numpy(objects),
            "frame_mask": torch.from_numpy(frame_valid),
            "object_mask": torch.from_numpy(object_mask),
            "images": images,
            "lane_change": torch.from_numpy(ds.take("future_label", rows).astype(np.int64)),
            "speed": torch.from_numpy(norm.speed(speed)),  # (B, 5)
            "future_points": torch.from_numpy(norm.points(ds.take("future_xy", rows))),
            "car_network": torch.from_numpy(norm.car_network(dist, cn_mask)),
            "car_network_mask": torch.from_numpy(cn_mask),
            "row": torch.from_numpy(rows.copy()),
        }


# ---------------------------------------------------------------------------------------------- sampling
class EpochBatchSampler(Sampler):
    """Index batches of one epoch for one rank (see the module docstring); deterministic in (seed, epoch).

    shuffle False keeps the natural order (validation). drop_last drops a final partial batch (only when at
    least one full batch per rank remains). limit caps the batches per rank (smoke tests, `--limit-*`).
    """

    def __init__(self, n: int, batch_size: int, seed: int = 0, shuffle: bool = True, rank: int = 0,
                 world_size: int = 1, drop_last: bool = False, limit: int | None = None, pad: bool = True):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.n, self.batch_size, self.seed, self.shuffle = int(n), int(batch_size), int(seed), shuffle
        self.rank, self.world_size, self.drop_last, self.limit, self.pad = rank, world_size, drop_last, limit, pad
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = int(epoch), int(start_batch)

    def all_batches(self) -> list[np.ndarray]:
        """This rank's batches of the current epoch (before start_batch is applied)."""
        order = (np.random.default_rng([self.seed, self.epoch, 0xBA7C4]).permutation(self.n) if self.shuffle
                 else np.arange(self.n))
        batches = [order[i:i + self.batch_size] for i in range(0, self.n, self.batch_size)]
        if self.drop_last and len(batches) > self.world_size and batches[-1].size < self.batch_size:
            batches = batches[:-1]
        if self.world_size > 1:
            if self.pad:  # wrap around: every rank gets ceil(n_batches / W) batches
                per_rank = -(-len(batches) // self.world_size)
                batches = [batches[i % len(batches)] for i in range(per_rank * self.world_size)]
            batches = batches[self.rank::self.world_size]
        if self.limit is not None:
            batches = batches[:self.limit]
        return batches

    def __iter__(self):
        for batch in self.all_batches()[self.start_batch:]:
            yield batch.tolist()

    def __len__(self) -> int:
        return max(0, len(self.all_batches()) - self.start_batch)


def worker_init(worker_id: int) -> None:
    """DataLoader worker setup: one thread for torch and numba (workers must not fight over the cores)."""
    os.environ["NUMBA_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


def make_loader(data: PlannerData, sampler: EpochBatchSampler, workers: int = 0, pin_memory: bool = False,
                seed: int = 0) -> DataLoader:
    """Batched DataLoader: the sampler yields index lists, each worker builds whole batches.

    A private torch.Generator (seeded with `seed`) feeds the DataLoader's per-iterator base seed, so
    iterating never consumes the global torch RNG (which drives dropout and must resume exactly).
    """
    generator = torch.Generator()
    generator.manual_seed(int(seed))
    return DataLoader(data, sampler=sampler, batch_size=None, num_workers=workers, pin_memory=pin_memory,
                      worker_init_fn=worker_init if workers > 0 else None, generator=generator,
                      prefetch_factor=2 if workers > 0 else None, persistent_workers=False)


def make_per_sample_loader(data: PlannerData, batch_size: int, workers: int = 0, seed: int = 0) -> DataLoader:
    """The slow reference path (one __getitem__ per sample + default collate); for the benchmark only."""
    generator = torch.Generator()
    generator.manual_seed(int(seed))
    return DataLoader(data, batch_size=batch_size, shuffle=True, num_workers=workers, generator=generator,
                      worker_init_fn=worker_init if workers > 0 else None)
