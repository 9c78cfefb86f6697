"""Where numba keeps the compiled kernels: one folder per version of the sources.

numba's on-disk cache (`cache=True`) checks only the source file of the function it loads. A kernel that calls
kernels of another file keeps their machine code from the day it was compiled: after an edit to
hwysim/kinematics.py (say, a `git pull` into an editable install), `step_batch` of hwysim/step.py would go on
running the old motion code, silently. Keying the cache folder on a hash of every source file of the project's
packages makes any edit start a fresh cache, while unchanged sources find theirs.

The folder is <base>/<key>: base is $NUMBA_CACHE_DIR when set, else $XDG_CACHE_HOME/hwysim/numba (default
~/.cache/hwysim/numba); key is `source_key`. `configure` runs on `import hwysim`, before any kernel is defined,
and sets NUMBA_CACHE_DIR to the folder, which child processes inherit (a base already ending in the key is kept
as it is). Key folders unused for PRUNE_AFTER_DAYS are removed; nothing else under the base is touched.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

PACKAGES = ("hwysim", "expert", "planner", "viz")  # the packages whose files hold numba kernels
KEY_LENGTH = 16  # hex digits of the sha256
PRUNE_AFTER_DAYS = 30.0
_KEY_NAME = re.compile(rf"^[0-9a-f]{{{KEY_LENGTH}}}$")


def package_roots() -> list[Path]:
    """The project's package folders beside this one (in the repository, or in site-packages)."""
    parent = Path(__file__).resolve().parent.parent
    return [parent / name for name in PACKAGES if (parent / name).is_dir()]


def source_key(roots: list[Path]) -> str:
    """Hash of the path (relative to its package's parent) and contents of every .py file under roots; file
    times do not enter it."""
    digest = hashlib.sha256()
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            digest.update(path.relative_to(root.parent).as_posix().encode())
            digest.update(b"\0")
            digest.update(path.read_bytes())
            digest.update(b"\0")
    return digest.hexdigest()[:KEY_LENGTH]


def default_base() -> Path:
    """$XDG_CACHE_HOME/hwysim/numba, ~/.cache/hwysim/numba, or under the temporary folder without a home."""
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]) / "hwysim" / "numba"
    try:
        return Path.home() / ".cache" / "hwysim" / "numba"
    except RuntimeError:  # no home directory to be found
        return Path(tempfile.gettempdir()) / "hwysim-numba"


def cache_folder(key: str, given: str | None) -> Path:
    """<given or default_base()>/<key>, or `given` itself when it already ends in the key (inherited)."""
    if given and Path(given).name == key:
        return Path(given)
    return Path(given or default_base()) / key


def prune(base: Path, keep: Path, max_age_days: float = PRUNE_AFTER_DAYS) -> list[Path]:
    """Remove key folders under base (names of KEY_LENGTH hex digits) other than `keep` last used more than
    max_age_days ago; returns them."""
    removed = []
    if not base.is_dir():
        return removed
    cutoff = time.time() - max_age_days * 86400.0
    for child in base.iterdir():
        if child == keep or not _KEY_NAME.match(child.name) or not child.is_dir():
            continue
        try:
            if child.stat().st_mtime < cutoff:
                shutil.rmtree(child)
                removed.append(child)
        except OSError:
            pass  # another process's, or gone already
    return removed


def configure(roots: list[Path] | None = None) -> Path:
    """Point numba's cache at the folder of these sources (see the module docstring); returns it."""
    folder = cache_folder(source_key(package_roots() if roots is None else roots), os.environ.get("NUMBA_CACHE_DIR"))
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)  # "last used", for prune
        prune(folder.parent, folder)
    except OSError:
        pass  # an unwritable cache: numba falls back to compiling, as it would without a folder
    if "numba" in sys.modules:  # imported before hwysim: make it read the variable again
        from numba.core import config

        config.reload_config()
    return folder
