"""Integrity checks of a dataset directory, shared by every reader (Dataset runs them when it opens).

check_structure (always, cheap: file sizes and .npy headers, no array data):
    - manifest.json agrees with every shard's own shard.json (samples, episodes, bytes) and its totals are
      the sums over the shards, so an edited manifest is refused;
    - every column file of the schema is listed in shard.json, exists, has the listed size (a truncated
      file is refused), and its .npy header has the schema's dtype and shape with one row per sample
      (episode-table files: one row per episode);
    - the episode table tiles the shard's samples (start rows in order, samples summing to the shard's).
check_contents (with verify, after the checksums): the figures `hwysim stats` prints hold in the data:
    - each episode's samples are its raw steps less the dropped tail (dataset/process.kept_steps), its
      rows carry its episode id and steps 0, 1, ...;
    - its raw left / right command counts are at least those of its kept samples;
    - labels are valid classes, speeds finite and non-negative, densities within the collection's range.
Every failure is a DatasetError naming the shard and the file.
"""
from __future__ import annotations

import numpy as np

from hwysim.dataset.process import kept_steps
from hwysim.dataset.schema import COLUMNS, EPISODE_COLUMNS, LABEL_NAMES, SCHEMA_VERSION
from hwysim.dataset.storage import SHARDS, DatasetError, read_shard_meta
from hwysim.state import CMD_LEFT, CMD_RIGHT, DONE_COLLISION


def _npy_header(path):
    """(shape, dtype) of a .npy file from its header alone."""
    with open(path, "rb") as handle:
        version = np.lib.format.read_magic(handle)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(handle)
    return shape, dtype


def check_structure(root, manifest: dict) -> list[dict]:
    """Check manifest.json against the shards (see the module docstring); returns the shards' metadata."""
    entries = manifest.get("shards")
    totals = manifest.get("totals")
    if not isinstance(entries, list) or not isinstance(totals, dict):
        raise DatasetError(f"{root}/manifest.json: no shard list or totals (corrupt manifest)")
    metas = []
    for entry in entries:
        name = entry.get("name") if isinstance(entry, dict) else None
        if not isinstance(name, str) or not name.startswith("shard-") or "/" in name:
            raise DatasetError(f"{root}/manifest.json: bad shard entry {entry!r} (corrupt manifest)")
        meta = read_shard_meta(root, name)
        if not isinstance(meta, dict) or not isinstance(meta.get("files"), dict) or \
                not all(isinstance(meta.get(k), int) for k in ("samples", "episodes")):
            raise DatasetError(f"shard {name}: shard.json lacks its samples, episodes or files (corrupt shard)")
        if meta.get("schema_version") != SCHEMA_VERSION or meta.get("name") != name:
            raise DatasetError(f"shard {name}: shard.json is of another shard or schema version "
                               f"({meta.get('name')!r}, version {meta.get('schema_version')!r})")
        files = meta.get("files", {})
        own = {"samples": meta.get("samples"), "episodes": meta.get("episodes"),
               "bytes": sum(int(f.get("bytes", 0)) for f in files.values())}
        for key, value in own.items():
            if entry.get(key) != value:
                raise DatasetError(f"shard {name}: manifest.json says {key} = {entry.get(key)!r}, the shard's "
                                   f"shard.json {value!r} (edited or corrupt manifest)")
        _check_files(root, name, meta)
        metas.append(meta)
    sums = {"shards": len(metas), "samples": sum(m["samples"] for m in metas),
            "episodes": sum(m["episodes"] for m in metas),
            "bytes": sum(int(f["bytes"]) for m in metas for f in m["files"].values())}
    for key, value in sums.items():
        if totals.get(key) != value:
            raise DatasetError(f"{root}/manifest.json: totals {key} = {totals.get(key)!r}, but its shards sum to "
                               f"{value!r} (edited or corrupt manifest)")
    return metas


def check_shard(root, name: str) -> None:
    """One shard's structure on its own (shard.json, then every file's size and header)."""
    meta = read_shard_meta(root, name)
    if not isinstance(meta, dict) or not isinstance(meta.get("files"), dict) or \
            not all(isinstance(meta.get(k), int) for k in ("samples", "episodes")):
        raise DatasetError(f"shard {name}: shard.json lacks its samples, episodes or files (corrupt shard)")
    _check_files(root, name, meta)


def _check_files(root, name: str, meta: dict) -> None:
    folder = root / SHARDS / name
    files = meta["files"]
    samples, episodes = int(meta["samples"]), int(meta["episodes"])
    expected = {f"{c}.npy": (np.dtype(d), (samples,) + s) for c, (d, s, _) in COLUMNS.items()}
    expected.update({f"episodes.{c}.npy": (np.dtype(d), (episodes,)) for c, d in EPISODE_COLUMNS.items()})
    for file_name, (dtype, shape) in expected.items():
        info = files.get(file_name)
        if info is None:
            raise DatasetError(f"shard {name}: file {file_name} is not listed in shard.json (corrupt shard)")
        path = folder / file_name
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise DatasetError(f"shard {name}: file {file_name} is missing") from None
        if size != info.get("bytes"):
            raise DatasetError(f"shard {name}: file {file_name} has {size:,} bytes, shard.json says "
                               f"{info.get('bytes')!r} (truncated or corrupt)")
        try:
            have_shape, have_dtype = _npy_header(path)
        except (OSError, ValueError) as error:
            raise DatasetError(f"shard {name}: cannot read {file_name} ({error.__class__.__name__})") from None
        if tuple(have_shape) != shape or have_dtype != dtype:
            raise DatasetError(f"shard {name}: {file_name} holds {have_dtype}{list(have_shape)}, the schema "
                               f"{dtype}{list(shape)} (corrupt shard)")


def check_episode_table(ds) -> None:
    """The episode table tiles the samples: every shard's episodes start where the previous one ended."""
    for k, name in enumerate(ds.shard_names):
        starts = np.asarray(ds._load(name, "episodes.start_row.npy"))
        counts = np.asarray(ds._load(name, "episodes.samples.npy"))
        tiles = np.concatenate([[0], np.cumsum(counts)[:-1]]) if counts.size else counts
        if np.any(counts < 0) or not np.array_equal(starts, tiles) or int(counts.sum()) != ds.shard_samples[k]:
            raise DatasetError(f"shard {name}: the episode table does not tile the shard's samples (corrupt shard)")


def check_contents(ds) -> None:
    """The per-episode figures that `hwysim stats` prints agree with the samples (see the module docstring)."""
    ep = ds.episodes
    low, high = ds.config.get("density_min", 0.0), ds.config.get("density_max", 60.0)
    for k, name in enumerate(ds.shard_names):
        start = int(ds.shard_start[k])
        episode, step = ds._load(name, "episode.npy"), ds._load(name, "step.npy")
        command, label = ds._load(name, "command.npy"), ds._load(name, "future_label.npy")
        speed = ds._load(name, "ego_speed.npy")
        if not (np.all(np.isfinite(speed)) and np.all(speed >= 0)):
            raise DatasetError(f"shard {name}: ego_speed.npy holds negative or non-finite speeds")
        if np.any((label < 0) | (label >= len(LABEL_NAMES))):
            raise DatasetError(f"shard {name}: future_label.npy holds labels outside 0..{len(LABEL_NAMES) - 1}")
        rows = np.flatnonzero((ep["start_row"] >= start) & (ep["start_row"] < start + ds.shard_samples[k]))
        for i in rows:
            lo = int(ep["start_row"][i]) - start
            n = int(ep["samples"][i])
            collided = int(ep["done_reason"][i]) == DONE_COLLISION
            where = f"shard {name}: episode {int(ep['episode'][i])}"
            if n != kept_steps(int(ep["raw_steps"][i]), collided):
                raise DatasetError(f"{where}: {n} samples do not follow from its {int(ep['raw_steps'][i])} raw steps "
                                   f"(episodes.samples.npy / episodes.raw_steps.npy)")
            if np.any(episode[lo:lo + n] != ep["episode"][i]) or np.any(step[lo:lo + n] != np.arange(n)):
                raise DatasetError(f"{where}: episode.npy / step.npy do not hold the episode's rows in step order")
            for code, column in ((CMD_LEFT, "raw_left_commands"), (CMD_RIGHT, "raw_right_commands")):
                if int((command[lo:lo + n] == code).sum()) > int(ep[column][i]):
                    raise DatasetError(f"{where}: episodes.{column}.npy counts fewer commands than command.npy")
            if not low <= float(ep["density"][i]) <= high:
                raise DatasetError(f"{where}: density {float(ep['density'][i]):g} outside the collection's "
                                   f"{low:g}-{high:g} veh/km (episodes.density.npy)")
