"""The CLI's one validation layer: every flag of every command is checked here before its command runs.

hwysim.cli.main calls check_args(args) after parsing and before args.run(args), so a bad value is refused
before anything is read, written or allocated: one line naming the flag, what it got and what is allowed
(a ConfigError; the CLI prints it and exits 2). What is checked:

- integer flags: a range, with the documented maxima of hwysim/limits.py;
- float flags: a range that NaN and infinities fail;
- choice flags (--device): the allowed values;
- paths: --out must be a folder that can be written, or creatable (nothing is created here);
  --checkpoint must be an existing regular file (`hwysim eval` also takes NAME=PATH);
- size estimates: the memory a command would allocate (simulator state, collection buffers, training
  batches), against limits.memory_limit_bytes() (hwysim/commands/estimates.py).

A rule is keyed by argparse dest, so a flag means the same everywhere; COMMAND_RULES holds the exceptions.
Flags left at None (not given, no default) are skipped.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

from hwysim import limits
from hwysim.commands.estimates import DENSITY_MAX, ESTIMATES
from hwysim.errors import ConfigError
from hwysim.eval_defaults import split_checkpoint_value

DT_S = 0.02  # [s] simulator step


class Int:
    def __init__(self, low: int, high: int):
        self.low, self.high = low, high

    def check(self, flag: str, value) -> None:
        if value < self.low:
            allowed = "non-negative" if self.low == 0 else f"at least {self.low}"
            raise ConfigError(f"{flag} must be {allowed}, got {value}")
        if value > self.high:
            raise ConfigError(f"{flag} must be at most {self.high:,} (the documented maximum), got {value:,}")


class Ints(Int):
    """Every value of a list within Int's range (hwysim calibrate --decision-hold 5,15)."""

    def check(self, flag: str, value) -> None:
        for v in value:
            super().check(flag, v)


class Float:
    """low <= value <= high (low_open: low < value); NaN and infinities never pass."""

    def __init__(self, low: float, high: float, unit: str = "", low_open: bool = False, high_open: bool = False):
        self.low, self.high, self.unit = low, high, unit
        self.low_open, self.high_open = low_open, high_open

    def check(self, flag: str, value) -> None:
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        if not (math.isfinite(value) and above and below):
            left = "(" if self.low_open else "["
            right = ")" if self.high_open else "]"
            unit = f" {self.unit}" if self.unit else ""
            if not self.low_open and not self.high_open:
                allowed = f"between {self.low:g} and {self.high:g}{unit}"
            else:
                allowed = f"a number in {left}{self.low:g}, {self.high:g}{right}{unit}"
            raise ConfigError(f"{flag} must be {allowed}, got {value:g}")


class Device:
    """A torch device name: cpu, cuda or cuda:N (auto too where the command offers it)."""
    PATTERN = re.compile(r"^(cpu|cuda(:[0-9]+)?)$")

    def check(self, flag: str, value) -> None:
        if value == "auto" or self.PATTERN.match(value):
            return
        raise ConfigError(f"{flag} {value!r} is not a device; allowed: cpu, cuda, cuda:N")


class OutDir:
    def check(self, flag: str, value) -> None:
        check_out_dir(value, flag)


class InFile:
    def check(self, flag: str, value) -> None:
        for path in value if isinstance(value, list) else [value]:
            p = Path(path)
            if not p.exists():
                raise ConfigError(f"{flag} {path}: no such file")
            if not p.is_file():
                raise ConfigError(f"{flag} {path}: not a regular file")


class NamedInFile(InFile):
    """InFile for values PATH or NAME=PATH (split_checkpoint_value): the PATH must be a regular file."""

    def check(self, flag: str, value) -> None:
        values = value if isinstance(value, list) else [value]
        super().check(flag, [split_checkpoint_value(v)[1] for v in values])


STEPS = Int(1, limits.MAX_STEPS_PER_EPISODE)
RULES = {
    "envs": Int(1, limits.MAX_ENVS),
    "episodes": Int(1, limits.MAX_EPISODES),
    "steps_per_episode": Int(200, limits.MAX_STEPS_PER_EPISODE),  # 4 s: the dataset drops 2.5 s at the end
    "steps": STEPS,
    "max_steps": STEPS,
    "seed": Int(0, limits.MAX_SEED),
    "first_episode": Int(0, limits.MAX_EPISODE_ID),
    "episode": Int(0, limits.MAX_EPISODE_ID),
    "rrd": Int(0, limits.MAX_EPISODES),
    "log_every": STEPS,
    "episodes_per_shard": Int(1, limits.MAX_EPISODES),
    "shard_index": Int(0, limits.MAX_SHARDS - 1),
    "num_shards": Int(1, limits.MAX_SHARDS),
    "batch_size": Int(1, limits.MAX_BATCH_SIZE),
    "workers": Int(0, limits.MAX_WORKERS),
    "epochs": Int(1, limits.MAX_EPOCHS),
    "limit_train_batches": Int(1, 10 ** 12),
    "limit_val_batches": Int(0, 10 ** 12),
    "augment_steps": Int(0, 500),
    "density": Float(0.0, DENSITY_MAX, "vehicles/km"),
    "density_min": Float(0.0, DENSITY_MAX, "vehicles/km"),
    "density_max": Float(0.0, DENSITY_MAX, "vehicles/km"),
    "decision_period": Float(DT_S, 10.0, "s (one 20 ms step to 10 s)"),
    "beta": Float(0.0, 1.0),  # hwysim collect --beta
    "decision_bias_left": Float(-50.0, 50.0),  # hwysim/commands/decision_flags.py
    "decision_bias_right": Float(-50.0, 50.0),
    "decision_prior_tau": Float(-10.0, 10.0),
    "decision_hold": Int(1, 1000),
    "decision_threshold": Float(0.0, 1.0),
    "decision_cooldown": Float(0.0, 600.0, "s"),
    "decision_min_interval": Float(0.0, 600.0, "s"),
    "cut_in_share": Float(0.0, 1.0),
    "target_ratio": Float(0.0, 10.0, low_open=True),  # hwysim calibrate
    "calibration_target": Float(0.0, 10.0, low_open=True),  # hwysim ablation --calibrate
    "min_bias": Float(-50.0, 0.0, high_open=True),
    "max_bias": Float(0.0, 50.0),
    "rounds": Int(1, 20),
    "lr": Float(0.0, 10.0, low_open=True),
    "val_fraction": Float(0.0, 1.0, high_open=True),
    "device": Device(),
    "out": OutDir(),
    "checkpoint": InFile(),
    "decision_bias_from": InFile(),  # a `hwysim calibrate` result (hwysim/commands/decision_flags.py)
}
COMMAND_RULES = {  # exceptions: the same dest means something else in these commands
    "train": {"max_steps": Int(1, 10 ** 12), "log_every": Int(1, 10 ** 12)},
    "eval": {"checkpoint": NamedInFile()},  # one row each, labelled NAME where given
    "calibrate": {"decision_holds": Ints(1, 1000)},  # --decision-hold K1,K2,...: every hold to calibrate
}


def check_args(args) -> None:
    """Check every flag of a parsed command line against its rule, then the command's size estimate."""
    command = getattr(args, "command", None)
    rules = {**RULES, **COMMAND_RULES.get(command, {})}
    for dest, rule in rules.items():
        value = getattr(args, dest, None)
        if value is None or isinstance(value, bool) or value == []:
            continue
        rule.check("--" + dest.replace("_", "-"), value)
    estimate = ESTIMATES.get(command)
    if estimate is not None:
        estimate(args)


# ---------------------------------------------------------------------------------------------- paths
def check_out_dir(path, flag: str = "--out") -> Path:
    """ConfigError unless `path` is a writable folder or can be created as one; creates nothing.

    Writability is probed (a file created and removed at once), so it holds for root and read-only
    file systems too.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{flag} {out} exists and is not a folder")
    parent = out
    while not parent.exists():
        if parent.is_symlink():  # a dangling link
            raise ConfigError(f"{flag} {out} is not writable ({parent} is a dangling link)")
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"{flag} {out} is not writable ({parent} is not a folder)")
    from hwysim.atomic import temp_name

    probe = parent / temp_name("hwysim-write-test")  # a dead one is removed like any dead temporary
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"{flag} {out} is not writable ({error.strerror or error.__class__.__name__} in "
                          f"{parent})") from None
    return out


def make_out_dir(path, flag: str = "--out") -> Path:
    """Create the (checked) --out folder; ConfigError if that still fails."""
    out = check_out_dir(path, flag)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"{flag} {out} cannot be created ({error.strerror or error.__class__.__name__})") from None
    return out


def require_at_least(args, minimum: int, *names: str) -> None:
    """Raise a ConfigError for the first flag of `names` (argparse dest names) whose value is below `minimum`.

    Flags left at None (not given, no default) are skipped.
    """
    for name in names:
        value = getattr(args, name)
        if value is not None and value < minimum:
            allowed = "non-negative" if minimum == 0 else f"at least {minimum}"
            raise ConfigError(f"--{name.replace('_', '-')} must be {allowed}, got {value}")


def check_model_inputs(checkpoints, device: str, flag: str = "--checkpoint") -> None:
    """Before any output exists: every checkpoint loads as a planner, and --device names a device torch has.

    Loads torch only when there is a checkpoint (the expert needs none).
    """
    checkpoints = [c for c in ([checkpoints] if isinstance(checkpoints, str) else list(checkpoints or [])) if c]
    if not checkpoints:
        return
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        raise ConfigError(f"{flag} needs torch: pip install -e '.[planner]'")
    import torch

    if device.startswith("cuda"):
        index = int(device.split(":")[1]) if ":" in device else 0
        if not torch.cuda.is_available() or index >= torch.cuda.device_count():
            raise ConfigError(f"--device {device}: torch sees {torch.cuda.device_count()} CUDA device(s); "
                              f"allowed here: cpu" + (", cuda:0.." if torch.cuda.is_available() else ""))
    from planner.checkpoint import load_planner

    for path in checkpoints:
        InFile().check(flag, path)
        load_planner(path)  # CheckpointError (a ConfigError) names the file and what is wrong
