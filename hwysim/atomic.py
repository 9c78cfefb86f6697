"""Files written under a temporary name and renamed, and the clean-up of what killed writers left.

A temporary is named ".<name>.tmp-<host>-<pid>" (temp_name). When a command starts in a folder, the
temporaries of this host's dead processes are removed (remove_stale_temporaries): a run killed at any
moment, even inside its first write, leaves nothing the next run trips over. Temporaries of live
processes and of other hosts (a shared file system) are left alone. A folder that holds nothing but such
dead temporaries is an empty folder (is_effectively_empty).
"""
from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path

TEMP_MARK = ".tmp-"


def temp_name(name: str) -> str:
    """The temporary name of file or folder `name` for this process: .<name>.tmp-<host>-<pid>."""
    return f".{name}{TEMP_MARK}{socket.gethostname()}-{os.getpid()}"


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def is_dead_temporary(path: Path) -> bool:
    """A temporary (temp_name) of a dead process of this host."""
    name = path.name
    if not name.startswith(".") or TEMP_MARK not in name:
        return False
    owner, _, pid = name.rsplit(TEMP_MARK, 1)[1].rpartition("-")
    return owner == socket.gethostname() and pid.isdigit() and not _process_alive(int(pid))


def remove_stale_temporaries(*folders: Path) -> list[Path]:
    """Remove the temporaries that dead processes of this host left in `folders`; returns them."""
    removed = []
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            if not is_dead_temporary(path):
                continue
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def is_effectively_empty(folder: Path) -> bool:
    """True when `folder` holds nothing but dead temporaries of this host (or nothing at all)."""
    return all(is_dead_temporary(path) for path in Path(folder).iterdir())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write `data` to a temporary next to `path`, fsync, rename over `path`; no temporary survives an error."""
    path = Path(path)
    tmp = path.with_name(temp_name(path.name))
    try:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())
