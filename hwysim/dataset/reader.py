"""Reading a dataset (numpy only): samples, episodes, 6-frame histories, images and car networks on demand.

    ds = Dataset("data/")                      # checks the manifest, schema version and structure (integrity.py)
    ds.column("ego_speed")                     # (n,) all samples, shards concatenated
    rows, valid = ds.history_rows(idx)         # (B, 6): t, t-1 s, ... t-5 s, newest first, same episode only
    images = ds.images(idx, track)             # (B, 6, 100, 50) uint8, rendered now
    dist, mask = ds.car_network(idx)           # (B, 21, 21) ego + 20 objects, Euclidean, masked

Sample rows are global: shards in manifest order, samples of one episode contiguous in step order.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hwysim.dataset.schema import COLUMNS, EPISODE_COLUMNS, N_OBJECTS
from hwysim.dataset.integrity import check_contents, check_episode_table, check_structure
from hwysim.dataset.storage import SHARDS, DatasetError, read_manifest, verify_shard

HISTORY_FRAMES = 6
HISTORY_SPACING_STEPS = 50  # 1 s at 50 Hz


class RowGroups:
    """Global rows grouped by the block holding them (blocks of consecutive rows starting at starts (K,) int64:
    a dataset's shards, or the datasets of a MultiDataset): calling it on flat (n,) int64 rows gives
    [(block k, positions in flat, rows within block k)] for the blocks that hold any of them.

    A training batch takes its ~25 columns in runs at the same rows (19 at the history's, then those at the
    samples'), so the last grouping is kept and reused while the rows are equal (compared, not trusted by
    identity)."""

    def __init__(self, starts: np.ndarray):
        self.starts = np.asarray(starts, np.int64)
        self._last = None  # (rows, groups) of the last call

    def __call__(self, flat: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        last = self._last
        if last is not None and last[0].shape == flat.shape and np.array_equal(last[0], flat):
            return last[1]
        block = np.searchsorted(self.starts, flat, side="right") - 1  # (n,)
        order = np.argsort(block, kind="stable")  # positions grouped by block
        bounds = np.searchsorted(block[order], np.arange(len(self.starts) + 1))  # (K + 1,)
        groups = []
        for k in np.flatnonzero(bounds[1:] > bounds[:-1]):
            positions = order[bounds[k]:bounds[k + 1]]
            groups.append((int(k), positions, flat[positions] - self.starts[k]))
        self._last = (flat.copy(), groups)
        return groups


class Dataset:
    def __init__(self, root, verify: bool = False):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        self.config = self.manifest["config"]
        metas = check_structure(self.root, self.manifest)  # every reader: sizes, headers, manifest vs shards
        self.shard_names = [m["name"] for m in metas]
        if not self.shard_names:
            raise DatasetError(f"{self.root}: the dataset has no completed shards yet")
        if verify:
            for name in self.shard_names:
                verify_shard(self.root, name)
        self._columns: dict[str, list[np.ndarray]] = {}
        self.shard_samples = np.array([m["samples"] for m in metas], dtype=np.int64)
        self.shard_start = np.concatenate([[0], np.cumsum(self.shard_samples)[:-1]]).astype(np.int64)
        self._by_shard = RowGroups(self.shard_start)
        check_episode_table(self)
        self.episodes = self._episode_table()
        if verify:
            check_contents(self)
        # (n,) global row of the first sample of each sample's episode
        self.episode_start_of_row = np.repeat(self.episodes["start_row"], self.episodes["samples"])

    def __len__(self) -> int:
        return int(self.shard_samples.sum())

    # ------------------------------------------------------------------ columns
    def _load(self, shard: str, file_name: str) -> np.ndarray:
        path = self.root / SHARDS / shard / file_name
        try:
            return np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as error:
            raise DatasetError(f"shard {shard}: cannot read {file_name} ({error.__class__.__name__})") from None

    def shard_column(self, name: str) -> list[np.ndarray]:
        """One memory-mapped array per shard (no copy)."""
        if name not in COLUMNS:
            raise DatasetError(f"unknown column {name!r}; columns: {', '.join(COLUMNS)}")
        if name not in self._columns:  # plain ndarray views of the memory maps: np.memmap's own indexing runs
            # Python code on every call, once per shard in every take
            self._columns[name] = [self._load(s, f"{name}.npy").view(np.ndarray) for s in self.shard_names]
        return self._columns[name]

    def column(self, name: str) -> np.ndarray:
        """All samples of a column, shards concatenated (a copy in memory)."""
        parts = self.shard_column(name)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def take(self, name: str, rows: np.ndarray) -> np.ndarray:
        """column[rows] for global rows of any shape, without loading whole columns: one fancy index per shard
        that holds any of the rows."""
        rows = np.asarray(rows, dtype=np.int64)
        flat = rows.ravel()
        parts = self.shard_column(name)
        dtype, shape, _ = COLUMNS[name]
        out = np.empty((flat.shape[0],) + shape, dtype)
        for k, positions, local in self._by_shard(flat):
            out[positions] = parts[k][local]
        return out.reshape(rows.shape + shape)

    def _episode_table(self) -> dict[str, np.ndarray]:
        table = {name: [] for name in EPISODE_COLUMNS}
        for k, shard in enumerate(self.shard_names):
            for name in EPISODE_COLUMNS:
                values = np.asarray(self._load(shard, f"episodes.{name}.npy"))
                table[name].append(values + self.shard_start[k] if name == "start_row" else values)
        return {name: np.concatenate(parts) for name, parts in table.items()}

    # ------------------------------------------------------------------ derived inputs
    def history_rows(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """(B, 6) rows of t, t-1 s, ... t-5 s (newest first) and (B, 6) validity (inside the same episode).

        Invalid frames point at the episode's first sample (a real row, to be masked by the caller).
        """
        rows = np.asarray(rows, dtype=np.int64)
        offsets = HISTORY_SPACING_STEPS * np.arange(HISTORY_FRAMES)  # (6,)
        history = rows[:, None] - offsets[None, :]  # (B, 6)
        start = self.episode_start_of_row[rows][:, None]  # (B, 1)
        valid = history >= start
        return np.where(valid, history, start), valid

    def car_network(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """(B, 21, 21) float32 distances [m] between the ego (node 0, at the origin) and the 20 objects, and the
        (B, 21, 21) bool mask of pairs whose both nodes exist."""
        rows = np.asarray(rows, dtype=np.int64)
        x = np.zeros((rows.shape[0], N_OBJECTS + 1), np.float32)
        y = np.zeros_like(x)
        present = np.ones((rows.shape[0], N_OBJECTS + 1), bool)
        x[:, 1:] = self.take("obj_x", rows)
        y[:, 1:] = self.take("obj_y", rows)
        present[:, 1:] = self.take("obj_lane_id", rows) > 0
        dist = np.hypot(x[:, :, None] - x[:, None, :], y[:, :, None] - y[:, None, :])
        mask = present[:, :, None] & present[:, None, :]
        return np.where(mask, dist, 0.0).astype(np.float32), mask

    def images(self, rows, track, out=None) -> np.ndarray:
        """(B, 6, 100, 50) uint8 lane-ID images of the 6 history frames, rendered from the stored poses and
        object lists (frames before the episode start are all zero)."""
        from hwysim.raster import IMAGE_COLS, IMAGE_ROWS, render_lane_images  # lazy: numba only for images

        history, valid = self.history_rows(rows)
        flat = history.ravel()
        images = render_lane_images(
            track, self.take("ego_x", flat).astype(np.float64), self.take("ego_y", flat).astype(np.float64),
            self.take("ego_heading", flat).astype(np.float64), self.take("obj_x", flat).astype(np.float64),
            self.take("obj_y", flat).astype(np.float64), self.take("obj_length", flat).astype(np.float64),
            self.take("obj_lane_id", flat) > 0, threads=1,
        ).reshape(history.shape + (IMAGE_ROWS, IMAGE_COLS))
        images[~valid] = 0
        if out is not None:
            out[...] = images
            return out
        return images
