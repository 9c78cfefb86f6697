"""On-disk layout of a dataset directory; every write goes to a temporary name and is renamed.

Temporary names end in ".tmp-<host>-<pid>"; those of this host's dead processes (killed runs) are removed
when a collection starts in the directory, those of live processes and of other hosts are left alone.

    DIR/manifest.json                  schema version, the collection config, the completed shards, totals
    DIR/shards/shard-00007/            one work unit of episodes, written whole or not at all
        shard.json                     samples, episodes and, per file, bytes and sha256
        <column>.npy                   one memory-mappable array per sample column (rows = samples)
        episodes.<column>.npy          the per-episode table (rows = episodes)
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from hwysim.dataset.schema import SCHEMA_VERSION
from hwysim.errors import ConfigError

MANIFEST = "manifest.json"
SHARDS = "shards"
SHARD_META = "shard.json"
DATASET_KIND = "hwysim-dataset"


class DatasetError(ConfigError):
    """A dataset directory is missing, of another schema, or corrupt (the message names the file)."""


def shard_name(unit: int) -> str:
    return f"shard-{unit:05d}"


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


from hwysim.atomic import TEMP_MARK, is_effectively_empty, temp_name  # noqa: F401  (re-exported)
from hwysim.atomic import remove_stale_temporaries as _remove_stale


def remove_stale_temporaries(root: Path) -> list[Path]:
    """Remove the temporaries in root and root/shards left by dead processes of this host; returns them."""
    return _remove_stale(root, root / SHARDS)


def write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(temp_name(path.name))
    with open(tmp, "w") as handle:
        json.dump(data, handle, indent=1, sort_keys=True)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def write_shard(root: Path, unit: int, columns: dict[str, np.ndarray], episodes: dict[str, np.ndarray]) -> dict:
    """Write one shard atomically (a temporary folder renamed into place); returns its metadata."""
    shards = root / SHARDS
    shards.mkdir(parents=True, exist_ok=True)
    name = shard_name(unit)
    tmp = shards / temp_name(name)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    files = {}
    arrays = {**columns, **{f"episodes.{k}": v for k, v in episodes.items()}}
    for key, array in arrays.items():
        path = tmp / f"{key}.npy"
        np.save(path, np.ascontiguousarray(array), allow_pickle=False)
        files[f"{key}.npy"] = {"bytes": path.stat().st_size, "sha256": file_sha256(path),
                               "dtype": str(array.dtype), "shape": list(array.shape)}
    samples = int(next(iter(columns.values())).shape[0]) if columns else 0
    meta = {"schema_version": SCHEMA_VERSION, "name": name, "unit": unit, "samples": samples,
            "episodes": int(len(next(iter(episodes.values())))), "files": files}
    write_json_atomic(tmp / SHARD_META, meta)
    final = shards / name
    if final.exists():  # another process finished the same unit first; identical by determinism
        shutil.rmtree(tmp)
    else:
        os.rename(tmp, final)
    return meta


def completed_shards(root: Path) -> list[str]:
    """Names of the shard folders that were renamed into place (complete by construction)."""
    shards = root / SHARDS
    if not shards.is_dir():
        return []
    return sorted(p.name for p in shards.iterdir() if p.name.startswith("shard-") and (p / SHARD_META).exists())


def read_shard_meta(root: Path, name: str) -> dict:
    path = root / SHARDS / name / SHARD_META
    try:
        with open(path) as handle:
            return json.load(handle)
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: unreadable shard metadata ({error.__class__.__name__})") from None


def verify_shard(root: Path, name: str) -> None:
    """Check every file of a shard against its size and sha256; DatasetError names the first bad file."""
    meta = read_shard_meta(root, name)
    for file_name, info in meta["files"].items():
        path = root / SHARDS / name / file_name
        if not path.exists():
            raise DatasetError(f"shard {name}: file {file_name} is missing")
        if path.stat().st_size != info["bytes"] or file_sha256(path) != info["sha256"]:
            raise DatasetError(f"shard {name}: file {file_name} is corrupt (checksum mismatch)")


def read_manifest(root: Path) -> dict:
    path = root / MANIFEST
    if not path.exists():
        raise DatasetError(f"{root}: not a hwysim dataset (no {MANIFEST})")
    try:
        with open(path) as handle:
            manifest = json.load(handle)
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: unreadable manifest ({error.__class__.__name__})") from None
    if not isinstance(manifest, dict) or manifest.get("kind") != DATASET_KIND:
        raise DatasetError(f"{path}: not a hwysim dataset manifest")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(f"{root}: dataset schema version {version}, this hwysim reads version {SCHEMA_VERSION}")
    for key, kind in (("config", dict), ("shards", list), ("totals", dict)):
        if not isinstance(manifest.get(key), kind):
            raise DatasetError(f"{path}: incomplete manifest (no {key}; corrupt manifest)")
    return manifest


def _manifest_data(root: Path, config: dict, shards: list[str]) -> dict:
    metas = [read_shard_meta(root, name) for name in shards]
    return {
        "kind": DATASET_KIND, "schema_version": SCHEMA_VERSION, "config": config,
        "shards": [{"name": m["name"], "unit": m["unit"], "samples": m["samples"], "episodes": m["episodes"],
                    "bytes": sum(f["bytes"] for f in m["files"].values())} for m in metas],
        "totals": {"shards": len(metas), "samples": sum(m["samples"] for m in metas),
                   "episodes": sum(m["episodes"] for m in metas),
                   "bytes": sum(f["bytes"] for m in metas for f in m["files"].values())},
    }


def write_manifest(root: Path, config: dict) -> dict:
    """(Re)write the manifest from the config and the shards completed so far; returns it.

    Several processes (shards of one dataset, on one machine or several hosts sharing the folder) rewrite it
    as they finish units, so one may list the shards, another finish a shard and write, and the first then
    write its older list over it. Hence: write, list the shards again, and write again until the list did not
    change. The last write of all then lists every shard completed before it: a shard renamed into place after
    that writer's last listing would have been followed by its own process's write, a later one.
    """
    while True:
        shards = completed_shards(root)
        manifest = _manifest_data(root, config, shards)
        write_json_atomic(root / MANIFEST, manifest)
        if completed_shards(root) == shards:
            return manifest


def create_manifest(root: Path, config: dict) -> bool:
    """Write the first manifest of a new dataset unless one exists; True when this process wrote it.

    Exclusive: the manifest is written to a temporary and hard-linked to its name, which fails when another
    process (another shard started at the same moment, on this host or another sharing the folder) got there
    first; then the manifest already there stands (the caller checks that its config is this one)."""
    manifest = _manifest_data(root, config, [])
    path = root / MANIFEST
    tmp = path.with_name(temp_name(path.name))
    try:
        with open(tmp, "w") as handle:
            json.dump(manifest, handle, indent=1, sort_keys=True)
            handle.flush()
            os.fsync(handle.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError as error:  # a file system without hard links: not exclusive, but never a torn manifest
            if error.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
                raise
            if path.exists():
                return False
            os.replace(tmp, path)
        return True
    finally:
        tmp.unlink(missing_ok=True)


def manifest_temporary_prefix() -> str:
    """The name start of every process's temporary of the manifest (temp_name): '.manifest.json.tmp-'."""
    return f".{MANIFEST}{TEMP_MARK}"
