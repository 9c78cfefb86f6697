"""Defaults of the evaluation protocol that the CLI's light modules share (no numba, no torch here)."""
from __future__ import annotations

from pathlib import Path

from hwysim.errors import ConfigError

EVAL_STEPS = 20_000  # [steps of 20 ms] an evaluation episode's budget: `hwysim eval --max-steps`'s default,
# and `hwysim record --episode ID`'s default --steps, so that it replays the evaluated episode


def split_checkpoint_value(value: str) -> tuple[str | None, str]:
    """An `hwysim eval --checkpoint` value, PATH or NAME=PATH, as (NAME or None, PATH). A value naming an
    existing file is a PATH even when it holds "=" (so a file called a=b.pt stays usable)."""
    if "=" in value and not Path(value).is_file():
        name, path = value.split("=", 1)
        if not name.strip() or not path:
            raise ConfigError(f"--checkpoint {value!r}: NAME=PATH needs a name and a path")
        return name.strip(), path
    return None, value
