"""Several datasets read as one (hwysim train --data A --data B ...: DAgger rounds aggregated with the expert's data).

    ds = MultiDataset([Dataset("expert/"), Dataset("dagger1/")])     # the same interface as Dataset

Rows are global: dataset 0's rows first, then dataset 1's, and so on. Episode ids stay distinct: dataset k's
episode e is k x EPISODE_ID_STRIDE + e (in the episode table and in the `episode` column; dataset 0's ids are
unchanged), so the split by episode (a hash of the ids) never puts two datasets' episodes under one id.
Every dataset must be of the same track and schema version. Histories, images and car networks come from
Dataset's own methods, which read only `take` and `episode_start_of_row`; a history never crosses datasets,
as it never crosses episodes.
"""
from __future__ import annotations

import numpy as np

from hwysim.dataset.reader import Dataset, RowGroups
from hwysim.dataset.schema import COLUMNS
from hwysim.dataset.storage import DatasetError

EPISODE_ID_STRIDE = 10 ** 12  # dataset k's episode ids: k x stride + id


class MultiDataset(Dataset):
    def __init__(self, parts: list[Dataset]):  # noqa: D107 (no Dataset.__init__: nothing is read from disk)
        if len(parts) < 2:
            raise ValueError("MultiDataset needs at least two datasets")
        tracks = [p.config.get("track", "train") for p in parts]
        if len(set(tracks)) != 1:
            raise DatasetError(f"--data: the datasets are of different tracks ({', '.join(map(str, tracks))}); "
                               f"train on datasets of one track")
        versions = {int(p.manifest["schema_version"]) for p in parts}
        for p in parts:
            if p.episodes["episode"].size and int(p.episodes["episode"].max()) >= EPISODE_ID_STRIDE:
                raise DatasetError(f"{p.root}: episode ids of {EPISODE_ID_STRIDE:,} and above cannot be combined")
        self.parts = parts
        self.root = parts[0].root  # for messages; every part's root is in `roots`
        self.roots = [p.root for p in parts]
        sizes = np.array([len(p) for p in parts], np.int64)
        self.part_start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)  # (K,) first global row
        self._by_part = RowGroups(self.part_start)
        self.manifest = {"schema_version": versions.pop() if len(versions) == 1 else -1,
                         "totals": {"datasets": [dict(p.manifest["totals"]) for p in parts]},
                         "config": {"track": tracks[0], "datasets": [dict(p.manifest["config"]) for p in parts]}}
        if self.manifest["schema_version"] == -1:
            raise DatasetError("--data: the datasets have different schema versions")
        self.config = self.manifest["config"]
        self.shard_names = [f"{k}:{name}" for k, p in enumerate(parts) for name in p.shard_names]
        self.shard_samples = np.concatenate([p.shard_samples for p in parts])
        self.shard_start = np.concatenate([p.shard_start + s for p, s in zip(parts, self.part_start)])
        self._columns = {}
        tables = []
        for k, (p, start) in enumerate(zip(parts, self.part_start)):
            table = {name: np.array(values) for name, values in p.episodes.items()}
            table["episode"] = table["episode"] + k * EPISODE_ID_STRIDE
            table["start_row"] = table["start_row"] + start
            tables.append(table)
        self.episodes = {name: np.concatenate([t[name] for t in tables]) for name in tables[0]}
        self.episode_start_of_row = np.concatenate([p.episode_start_of_row + s
                                                    for p, s in zip(parts, self.part_start)])

    def __len__(self) -> int:
        return int(sum(len(p) for p in self.parts))

    def shard_column(self, name: str) -> list[np.ndarray]:
        return [array for p in self.parts for array in p.shard_column(name)]

    def column(self, name: str) -> np.ndarray:
        return self.take(name, np.arange(len(self), dtype=np.int64))

    def take(self, name: str, rows: np.ndarray) -> np.ndarray:
        """column[rows] for global rows of any shape (episode ids made distinct per dataset)."""
        if name not in COLUMNS:
            raise DatasetError(f"unknown column {name!r}; columns: {', '.join(COLUMNS)}")
        rows = np.asarray(rows, dtype=np.int64)
        flat = rows.ravel()
        dtype, shape, _ = COLUMNS[name]
        out = np.empty((flat.shape[0],) + shape, dtype)
        for k, positions, local in self._by_part(flat):
            values = self.parts[k].take(name, local)
            out[positions] = values + k * EPISODE_ID_STRIDE if name == "episode" else values
        return out.reshape(rows.shape + shape)
