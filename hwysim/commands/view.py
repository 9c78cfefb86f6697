"""`hwysim view FILE.rrd`: open a recording in the Rerun viewer of the installed rerun-sdk (`rerun FILE`).

Without a display (Linux with neither DISPLAY nor WAYLAND_DISPLAY set) it says so in one line and exits 2
instead of starting a viewer that cannot open a window.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from hwysim.errors import ConfigError

RRD_MAGIC = b"RRF2"  # first bytes of a .rrd file written by rerun 0.41


def register(sub) -> None:
    p = sub.add_parser("view", help="open a .rrd recording in the Rerun viewer")
    p.add_argument("file", help="a .rrd file written by `hwysim record`")
    p.set_defaults(run=run)


def has_display() -> bool:
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True  # macOS and Windows always have a window server for a desktop session


def run(args) -> int:
    path = Path(args.file)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        with open(path, "rb") as handle:
            magic = handle.read(len(RRD_MAGIC))
    except OSError as error:
        raise ConfigError(f"{path}: cannot read ({error.strerror or error.__class__.__name__})") from None
    if magic != RRD_MAGIC:
        raise ConfigError(f"{path}: not a Rerun recording (.rrd)")
    if not has_display():
        raise ConfigError(f"no display to open the viewer on (DISPLAY and WAYLAND_DISPLAY are unset); copy {path} "
                          f"to a machine with a display and run `rerun {path.name}` there")
    # the rerun-sdk package ships the viewer binary behind `python -m rerun` (the `rerun` command)
    return subprocess.call([sys.executable, "-m", "rerun", str(path)])
